"""``localisation replay BAG --map MAP``: run the ESKF over a bag and print how well it did against ground truth."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import COMMANDS, add_result_options, check_inputs


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "replay",
        help=COMMANDS["replay"][1],
        description="Run the error-state Kalman filter over a bag of the localisation schema (docs/bag_schema.md) "
        "as fast as it can, and evaluate it against /ground_truth: ATE, RPE, final error, NEES/NIS consistency, "
        "gated/dropped/late counts and throughput.",
    )
    p.add_argument("bag", type=Path, help="rosbag2 directory (metadata.yaml + .mcap) or a bare .mcap file")
    p.add_argument("--map", required=True, type=Path, metavar="MAP", help="landmark map YAML")
    p.add_argument("--params", type=Path, metavar="YAML",
                   help="filter/evaluation parameters (keys: see lie_estimation.replay.ReplayParams)")
    add_result_options(p, "estimated")
    return p


def run(args: argparse.Namespace) -> int:
    from lie_estimation.replay import ReplayParams, replay, write_output

    params = ReplayParams.from_yaml(args.params) if args.params else ReplayParams()
    check_inputs(args, args.bag, args.map)
    progress = _Progress() if sys.stderr.isatty() and not args.json else None
    result = replay(args.bag, args.map, params, progress=progress)
    if progress:
        progress.done()
    if args.output is not None:
        write_output(result, args.bag, args.output, overwrite=args.force)
    if args.tum is not None:
        from lie_estimation.trajectory import write_tum

        write_tum(args.tum, result.run.estimates, overwrite=args.force)
    if args.plot is not None:
        from lie_estimation.plots import plot_run

        plot_run(args.plot, result.run.estimates, result.bag.ground_truth, report=result.report,
                 dead_reckoning=result.dead_reckoning, title=f"{args.bag.name}: {result.group.__name__} ESKF",
                 overwrite=args.force)
    calibration = result.run.calibration
    if args.json:
        out = result.report.to_dict()
        if calibration is not None:
            out["calibration"] = calibration
        print(json.dumps(out, indent=2))
    else:
        print(result.report.table())
        if calibration is not None:
            print(_calibration_table(calibration))
        for path, what in ((args.output, "bag"), (args.tum, "trajectory"), (args.plot, "plot")):
            if path is not None:
                print(f"wrote {what}: {path}")
    return 0


def _calibration_table(calibration: dict) -> str:
    """The self-calibration states at the end of the run, value ± σ (docs/eskf.md, "Self-calibration")."""
    lines = ["self-calibration (final estimate ± 1σ)"]
    for name, (value, sigma) in calibration.get("odometry", {}).items():
        if sigma > 0:
            lines.append(f"  odometry {name:<16} {value:+.5f} ± {sigma:.5f}")
    units = {"sensor_offset": "m", "sensor_delay": "s", "range_bias": "m", "twist_bias": "(m/s, rad/s)",
             "sensor_pose": "(ρ m, θ rad; Gauss-Markov, its value at the end)"}
    for name in ("sensor_offset", "sensor_delay", "range_bias", "twist_bias", "sensor_pose"):
        if name in calibration:
            v, s = calibration[name]["value"], calibration[name]["sigma"]
            text = ", ".join(f"{a:+.4f} ± {b:.4f}" for a, b in zip(v, s))
            lines.append(f"  {name:<25} {text} {units[name]}")
    return "\n".join(lines)


class _Progress:
    """A one-line progress bar on stderr (only when it is a terminal)."""

    def __init__(self) -> None:
        self._last = -1

    def __call__(self, stage: str, fraction: float) -> None:
        pct = int(100 * min(max(fraction, 0.0), 1.0))
        if pct != self._last:
            self._last = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r{stage:<8} [{bar:<25}] {pct:3d}%")
            sys.stderr.flush()

    def done(self) -> None:
        sys.stderr.write("\r" + " " * 50 + "\r")
        sys.stderr.flush()
