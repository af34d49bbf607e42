"""``localisation smooth BAG [--map MAP]``: smooth a whole bag offline and print the same metrics as ``replay``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..eval.plots import plot_run  # numpy only: matplotlib waits for a --plot
from ..eval.trajectory import write_tum
from ..io import bagio
from . import COMMANDS, CommandError, add_result_options, check_inputs
from .replay import DEFAULT_MAX_REJECTED, EXIT_REJECTED, fraction, input_errors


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
                   help="parameters, the file 'replay' takes (keys: lie_estimation.pipelines.replay.ReplayParams; the "
                   "filter-only ones are ignored)")
    p.add_argument("--calibrate", action="store_true", help="estimate a constant odometry twist bias as well")
    p.add_argument("--solver", choices=("gn", "lm"), default="lm", help="Gauss-Newton or Levenberg-Marquardt (default)")
    p.add_argument("--max-iterations", type=int, default=100, metavar="N")
    p.add_argument("--max-rejected", type=fraction, default=DEFAULT_MAX_REJECTED, metavar="FRACTION",
                   help="fail (exit status %d) when a larger share of the messages was malformed (default %.2f), "
                   "or when the bag has landmark messages and none could be read" % (EXIT_REJECTED,
                                                                                   DEFAULT_MAX_REJECTED))
    add_result_options(p, "smoothed")
    p.epilog = ("exit status: 0 success; 1 an input could not be read; 2 usage error (including a parameter or map "
                f"file's content, a map that does not fit the bag); {EXIT_REJECTED} the run finished but rejected "
                "more than --max-rejected of its messages (said in the report's first lines)")
    return p


def _verdict(res, max_rejected: float) -> list[str]:
    """The error lines of a smoothing run that could not use most of its input (printed first)."""
    c = res.counts
    landmark_messages = c.get("landmark_messages", 0) + c.get("malformed_landmarks", 0)
    if landmark_messages and not c.get("landmark_messages", 0):
        return [f"error: none of the {landmark_messages} landmark messages could be read (all malformed): the "
                "estimate rests on the odometry alone"]
    share = c.get("malformed", 0) / res.messages if res.messages else 0.0
    if share > max_rejected:
        return [f"error: {share:.1%} of {res.messages} messages malformed (odometry {c.get('malformed_odometry', 0)}"
                f", landmarks {c.get('malformed_landmarks', 0)}, ground truth "
                f"{c.get('malformed_ground_truth', 0)}), more than --max-rejected {max_rejected:g}"]
    return []


def run(args: argparse.Namespace) -> int:
    # deferred: scipy (the solver), yaml and the pipelines (rosbags on the first read), once the arguments parse
    from lie_estimation.pipelines.replay import ReplayParams, write_estimates  # deferred: yaml, the pipeline (as above)
    from lie_estimation.pipelines.smooth import smooth_bag  # deferred: scipy (as above)
    from lie_estimation.smoothing.solver import SolverOptions  # deferred: scipy (as above)

    with input_errors():
        params = ReplayParams.from_yaml(args.params) if args.params else ReplayParams()
    check_inputs(args, args.bag, args.map)
    if args.map is None and not (args.mode or params.mode):
        raise CommandError("without --map, give --mode se2|se3", status=2)
    opts = SolverOptions(method=args.solver, max_iterations=args.max_iterations)
    with input_errors():
        res = smooth_bag(args.bag, args.map, params, calibrate=args.calibrate, options=opts, mode=args.mode)
    errors = _verdict(res, args.max_rejected)
    with bagio.open_bag(args.bag, quiet=True) as bag:  # a recording that was not closed: say so first
        notes = errors + ([f"warning: {bag.truncation}"] if bag.truncation else [])
    status = EXIT_REJECTED if errors else 0
    if errors:
        print(f"localisation smooth: {errors[0]}", file=sys.stderr)
    if args.output is not None:
        write_estimates(args.bag, args.output, res.estimates, overwrite=args.force)
    if args.tum is not None:
        write_tum(args.tum, res.estimates, overwrite=args.force)
    if args.plot is not None:
        plot_run(args.plot, res.estimates, res.ground_truth, report=res.report,
                 title=f"{args.bag.name}: {res.group.__name__} smoother", overwrite=args.force)
    if args.json:
        d = res.report.to_dict()
        if res.bias is not None:
            d["bias"] = res.bias.tolist()
            d["bias_sigma"] = [float(s) for s in res.bias_covariance.diagonal() ** 0.5]
        d = {"status": "error" if errors else "ok", "notes": notes, **d}
        print(json.dumps(d, indent=2))
        return status
    for line in notes:
        print(line)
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
    return status

