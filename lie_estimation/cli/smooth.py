"""``localisation smooth BAG [--map MAP]``: smooth a whole bag offline and print the same metrics as ``replay``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from . import COMMANDS, CommandError, add_result_options, check_inputs


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "smooth",
        help=COMMANDS["smooth"][1] if "smooth" in COMMANDS else "smooth a bag's trajectory offline",
        description="Estimate the whole trajectory of a bag of the localisation schema (docs/bag_schema.md) by "
        "iterated least squares over every odometry and landmark reading (a factor graph, docs/smoothing.md), "
        "and evaluate it against /ground_truth like 'replay'. Without --map the landmarks are estimated too. "
        "Cartesian or polar (range, bearing[, elevation]) landmark clouds; clouds in a sensor frame need "
        "sensor_extrinsic in --params, as for 'replay'.",
    )
    p.add_argument("bag", type=Path, help="rosbag2 directory (metadata.yaml + .mcap) or a bare .mcap file")
    p.add_argument("--map", type=Path, metavar="MAP", help="landmark map YAML (omit to estimate the landmarks)")
    p.add_argument("--mode", choices=("se2", "se3"), help="group when there is no map (default: the map's dimension)")
    p.add_argument("--params", type=Path, metavar="YAML",
                   help="parameters, the file 'replay' takes (keys: lie_estimation.replay.ReplayParams; the "
                   "filter-only ones are ignored)")
    p.add_argument("--calibrate", action="store_true", help="estimate a constant odometry twist bias as well")
    p.add_argument("--solver", choices=("gn", "lm"), default="lm", help="Gauss-Newton or Levenberg-Marquardt (default)")
    p.add_argument("--max-iterations", type=int, default=100, metavar="N")
    add_result_options(p, "smoothed")
    return p


def run(args: argparse.Namespace) -> int:
    from lie_estimation.replay import ReplayParams
    from lie_estimation.smoothing.bag import smooth_bag
    from lie_estimation.smoothing.solver import SolverOptions

    params = ReplayParams.from_yaml(args.params) if args.params else ReplayParams()
    check_inputs(args, args.bag, args.map)
    if args.map is None and not (args.mode or params.mode):
        raise CommandError("without --map, give --mode se2|se3", status=2)
    opts = SolverOptions(method=args.solver, max_iterations=args.max_iterations)
    res = smooth_bag(args.bag, args.map, params, calibrate=args.calibrate, options=opts, mode=args.mode)
    if args.output is not None:
        from lie_estimation.replay import write_estimates

        write_estimates(args.bag, args.output, res.estimates, overwrite=args.force)
    if args.tum is not None:
        from lie_estimation.trajectory import write_tum

        write_tum(args.tum, res.estimates, overwrite=args.force)
    if args.plot is not None:
        from lie_estimation.plots import plot_run

        plot_run(args.plot, res.estimates, res.ground_truth, report=res.report,
                 title=f"{args.bag.name}: {res.group.__name__} smoother", overwrite=args.force)
    if args.json:
        d = res.report.to_dict()
        if res.bias is not None:
            d["bias"] = res.bias.tolist()
            d["bias_sigma"] = [float(s) for s in res.bias_covariance.diagonal() ** 0.5]
        print(json.dumps(d, indent=2))
        return 0
    last = res.solver
    print(f"solver: {'converged' if last.converged else 'stopped'} ({last.reason}) after {len(last.iterations)} "
          f"iterations, chi2 {last.initial_chi2:.6e} -> {last.chi2:.6e}")
    print(res.report.table())
    if res.bias is not None:
        sig = res.bias_covariance.diagonal() ** 0.5
        print("estimated twist bias (tangent order), ±1σ: "
              + ", ".join(f"{b:+.5f} ± {s:.5f}" for b, s in zip(res.bias, sig)))
    for path, what in ((args.output, "bag"), (args.tum, "trajectory"), (args.plot, "plot")):
        if path is not None:
            print(f"wrote {what}: {path}")
    return 0

