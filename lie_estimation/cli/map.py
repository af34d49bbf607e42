"""``localisation map BAG --output MAP.yaml``: build the landmark map of a recorded bag (full smoothing and
mapping, :mod:`lie_estimation.pipelines.mapping`) and write it as a map file the localiser can use."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import COMMANDS, CommandError, output_plan
from .replay import input_errors


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "map",
        help=COMMANDS["map"][1] if "map" in COMMANDS else "build a landmark map from a bag",
        description="Estimate every landmark of a bag of the localisation schema (docs/bag_schema.md) together with "
        "the trajectory (the smoother of 'smooth', landmarks as variables; docs/mapping.md) and write the map YAML "
        "(docs/bag_schema.md, 'Landmark map YAML'), each estimated landmark with its marginal covariance and its "
        "number of readings. The map's frame is the first pose's prior (initial_pose in --params: by default the "
        "first ground-truth pose, the identity without ground truth, i.e. the robot's start), or the frame of "
        "--map, whose landmarks are then fixed and anchor it.",
    )
    p.add_argument("bag", type=Path, help="rosbag2 directory (metadata.yaml + .mcap) or a bare .mcap file")
    p.add_argument("--output", type=Path, required=True, metavar="MAP.yaml", help="the map file to write")
    p.add_argument("--map", type=Path, metavar="PARTIAL.yaml",
                   help="known landmarks: kept fixed, they set the frame; the other ids are estimated and added")
    p.add_argument("--mode", choices=("se2", "se3"), help="group (default: --params' mode, or the partial map's "
                   "dimension)")
    p.add_argument("--params", type=Path, metavar="YAML", help="parameters, the file 'replay' takes")
    p.add_argument("--reference", type=Path, metavar="REF.yaml",
                   help="a reference map (the simulation's truth, a survey): report the map error after a rigid "
                   "alignment (se2/se3, no scale)")
    p.add_argument("--plot", type=Path, metavar="FIG.png", help="x-y figure of the map, its 2σ ellipses and the "
                   "trajectory")
    p.add_argument("--solver", choices=("gn", "lm"), default="lm", help="Gauss-Newton or Levenberg-Marquardt (default)")
    p.add_argument("--max-iterations", type=int, default=100, metavar="N")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.epilog = ("exit status: 0 success; 1 an input could not be read or an output refused; 2 usage error "
                "(including a parameter or map file's content)")
    return p


def _report(res, args: argparse.Namespace) -> dict:
    s = res.smooth
    d = {"landmarks": len(res.ids), "estimated": len(res.covariances), "known": len(res.known),
         "frame_id": res.frame_id, "readings": int(sum(res.readings.values())),
         "solver": {"converged": bool(s.solver.converged), "reason": s.solver.reason,
                    "iterations": len(s.solver.iterations), "chi2": float(s.solver.chi2)},
         "trajectory": s.report.to_dict()}
    if res.error is not None:
        d["map_error"] = res.error.to_dict()
        d["map_error_in_frame"] = res.error_in_frame.to_dict()
    return d


def run(args: argparse.Namespace) -> int:
    # deferred: scipy (the solver), yaml and the pipelines (rosbags on the first read), once the arguments parse
    from lie_estimation.pipelines.mapping import map_bag  # deferred: scipy, rosbags (as above)
    from lie_estimation.pipelines.replay import ReplayParams  # deferred: yaml (as above)
    from lie_estimation.smoothing.solver import SolverOptions  # deferred: scipy (as above)

    for path, what in ((args.bag, "bag"), (args.map, "map"), (args.reference, "reference map")):
        if path is not None and not path.exists():
            raise CommandError(f"{what} not found: {path}")
    output_plan(args.force, [args.bag, args.map, args.params, args.reference],
                [(args.output, "--output", False), (args.plot, "--plot", False)])
    with input_errors():
        params = ReplayParams.from_yaml(args.params) if args.params else ReplayParams()
    if args.map is None and not (args.mode or params.mode):
        raise CommandError("without --map, give --mode se2|se3", status=2)
    opts = SolverOptions(method=args.solver, max_iterations=args.max_iterations)
    with input_errors():
        res = map_bag(args.bag, params, args.map, args.mode, opts, args.reference)
    header = (f"# Landmark map written by `localisation map` from {args.bag.name}: {len(res.covariances)} estimated"
              f", {len(res.known)} from the partial map; covariance (m², row-major) and readings per estimated "
              "landmark")
    res.write(args.output, overwrite=args.force, header=header)
    if args.plot is not None:
        from lie_estimation.eval.map_plots import plot_map  # deferred: matplotlib (only for --plot)
        from lie_estimation.sensors.landmarks import LandmarkMap

        ref = LandmarkMap.from_file(args.reference) if args.reference is not None else None
        plot_map(args.plot, res.ids, res.positions, res.covariances, res.known, res.smooth.estimates,
                 res.smooth.ground_truth, ref, res.error, title=f"{args.bag.name}: map", overwrite=args.force)
    d = _report(res, args)
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    s = res.smooth.solver
    print(f"solver: {'converged' if s.converged else 'stopped'} ({s.reason}) after {len(s.iterations)} iterations, "
          f"chi2 {s.initial_chi2:.6e} -> {s.chi2:.6e}")
    print(f"map: {d['landmarks']} landmarks in frame {res.frame_id!r} ({d['estimated']} estimated from "
          f"{d['readings']} readings, {d['known']} from the partial map)")
    if res.error is not None:
        e, f = res.error, res.error_in_frame
        print(f"map error vs {args.reference}: RMSE {e.rmse:.4f} m, max {e.max:.4f} m over {e.common} landmarks "
              f"after {e.alignment} alignment (in the map frame, unaligned: RMSE {f.rmse:.4f} m); "
              f"{e.missing} reference landmark(s) not mapped, {e.extra} not in the reference")
    if res.smooth.ground_truth is not None:
        print(res.smooth.report.table())
    else:
        print("no /ground_truth in the bag: no trajectory error", file=sys.stderr)
    for path, what in ((args.output, "map"), (args.plot, "plot")):
        if path is not None:
            print(f"wrote {what}: {path}")
    return 0
