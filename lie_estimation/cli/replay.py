"""``localisation replay BAG --map MAP``: run the ESKF over a bag and print how well it did against ground truth."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Iterator

from ..eval.plots import plot_run  # numpy only: matplotlib waits for a --plot
from ..eval.trajectory import write_tum
from ..filter.auto_start import start_failure
from . import COMMANDS, CommandError, add_result_options, check_inputs, output_plan


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "replay",
        help=COMMANDS["replay"][1],
        description="Run the error-state Kalman filter over a bag of the localisation schema (docs/bag_schema.md) "
        "as fast as it can, and evaluate it against /ground_truth: ATE, RPE, final error, NEES/NIS consistency, "
        "gated/dropped/late counts and throughput. Without --map (or without a landmark topic in the bag) the "
        "filter runs on the odometry alone: a dead-reckoning replay, said so in the report. The start is found "
        "from the landmark readings where possible (initial_pose auto, the default; initial_pose: ground_truth in "
        "--params starts from the first ground-truth pose); the report's start: line says which start was used.",
        epilog="exit status: 0 success; 1 an input could not be read (a missing or damaged bag or file); 2 usage "
        "error (including a parameter or map file's content, and a map that does not fit the bag's clouds); "
        f"{EXIT_REJECTED} the run finished but rejected more than --max-rejected of its inputs, or accepted no "
        "landmark reading at all, or (initial_pose auto) never found its start (the report says which, in its first "
        "lines; outputs are still written).",
    )
    p.add_argument("bag", type=Path, help="rosbag2 directory (metadata.yaml + .mcap) or a bare .mcap file")
    p.add_argument("--map", type=Path, metavar="MAP",
                   help="landmark map YAML (omit for a dead-reckoning replay on the odometry alone)")
    p.add_argument("--params", type=Path, metavar="YAML",
                   help="filter/evaluation parameters (keys: see lie_estimation.pipelines.replay.ReplayParams)")
    p.add_argument("--max-rejected", type=fraction, default=DEFAULT_MAX_REJECTED, metavar="FRACTION",
                   help="fail (exit status %d) when a larger share of the landmark readings (gated, invalid, "
                   "unknown id) or of the messages (malformed, too late) was rejected (default %.2f; 1 never "
                   "fails on the share, a run accepting no reading still does)" % (EXIT_REJECTED,
                                                                                    DEFAULT_MAX_REJECTED))
    add_result_options(p, "estimated")
    p.add_argument("--write-params", type=Path, metavar="OUT.yaml",
                   help="write the --params file (or the defaults) with the noise scales in use at the end of the run "
                   "(adapted with noise_adaptation), frozen: noise_adaptation none, odometry_noise_scale, "
                   "landmark_noise_scale (docs/eskf.md, \"Noise adaptation\"); refuses an existing file without --force")
    p.add_argument("--map-output", type=Path, metavar="MAP.yaml",
                   help="with mapping: true in --params, write the map the filter built (the --map landmarks, fixed, "
                   "and the new ones with their covariance and readings; docs/mapping.md)")
    return p


EXIT_REJECTED = 3
"""Exit status of a run that finished but rejected too much of its input (see --max-rejected)."""
DEFAULT_MAX_REJECTED = 0.5


def fraction(text: str) -> float:
    """argparse type of --max-rejected (here and in ``smooth``): a float in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1], got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1], got {text!r}")
    return v


def rejection_verdict(rejections: dict, max_rejected: float) -> list[str]:
    """The error lines for a run that rejected too much (empty when it is fine); the report prints them first."""
    lines = []
    r = rejections
    if r.get("no_reading_accepted"):
        lines.append(f"error: no landmark reading accepted ({r['landmark_readings']} offered, rejected: "
                     + _reasons(r["rejected_readings"]) + "; messages rejected: "
                     + _reasons(r["rejected_messages"]) + "): the estimate is dead reckoning")
    elif r.get("rejected_fraction", 0.0) > max_rejected:
        if r["readings_rejected_fraction"] >= r["messages_rejected_fraction"]:
            what = (f"{r['readings_rejected_fraction']:.1%} of {r['landmark_readings']} landmark readings "
                    f"rejected ({_reasons(r['rejected_readings'])})")
        else:
            what = (f"{r['messages_rejected_fraction']:.1%} of {r['messages']} messages rejected "
                    f"({_reasons(r['rejected_messages'])})")
        lines.append(f"error: {what}, more than --max-rejected {max_rejected:g}: the figures below are not "
                     "those of the filter on this data")
    return lines


def _reasons(counts: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "none"


@contextlib.contextmanager
def input_errors() -> Iterator[None]:
    """Inputs a user got wrong (a parameter or map file's content, a map that does not fit the bag) as a usage
    error: one line, exit status 2."""
    # deferred: yaml and the filter pipeline (rosbags on the first read), loaded once the arguments parse
    from lie_estimation.pipelines.replay import InputMismatchError, ParameterValueError  # deferred: as above
    from lie_estimation.io.yamlio import YAMLInputError  # deferred: yaml (as above)

    try:
        yield
    except (YAMLInputError, ParameterValueError, InputMismatchError) as err:
        raise CommandError(" ".join(str(err).split()), status=2) from None


def run(args: argparse.Namespace) -> int:
    # deferred: yaml and the filter pipeline (rosbags on the first read), not loaded for `replay --help`
    from lie_estimation.pipelines.replay import ReplayParams, replay, write_output
    from lie_estimation.pipelines.noise_params import frozen_params, noise_lines, write_params  # deferred: yaml

    with input_errors():
        params = ReplayParams.from_yaml(args.params) if args.params else ReplayParams()
    check_inputs(args, args.bag, args.map)
    if args.write_params is not None:
        output_plan(args.force, [args.bag, args.map, args.params], [(args.write_params, "--write-params", False)])
    if args.map_output is not None and not params.mapping:
        raise CommandError("--map-output needs live mapping: set mapping: true in --params", status=2)
    progress = _Progress() if sys.stderr.isatty() and not args.json else None
    with input_errors():
        result = replay(args.bag, args.map, params, progress=progress)
    if progress:
        progress.done()
    if args.output is not None:
        write_output(result, args.bag, args.output, overwrite=args.force)
    if args.tum is not None:
        write_tum(args.tum, result.run.estimates, overwrite=args.force)
    if args.write_params is not None and result.run.noise is not None:
        try:
            frozen = frozen_params(result.run.noise, args.params)
        except ValueError as err:
            raise CommandError(str(err)) from None
        write_params(args.write_params, frozen, overwrite=args.force)
    if args.map_output is not None:
        from lie_estimation.filter.mapping import map_text  # deferred: only for --map-output
        from lie_estimation.io.atomic import write_text  # deferred: only for --map-output

        n = len(result.filter.landmark_ids)
        write_text(args.map_output, map_text(
            result.filter, result.landmark_map if len(result.landmark_map) else None,
            header=f"# Landmark map built live by `localisation replay` from {args.bag.name}: {n} estimated"),
            overwrite=args.force)
    if args.plot is not None:
        kind = "dead reckoning (no landmarks)" if result.dead_reckoning_only else "ESKF"
        plot_run(args.plot, result.run.estimates, result.bag.ground_truth, report=result.report,
                 dead_reckoning=result.dead_reckoning, title=f"{args.bag.name}: {result.group.__name__} {kind}",
                 overwrite=args.force)
    failed_start = start_failure(result.start)  # after the rejections: unreadable readings are its likely cause
    errors = rejection_verdict(result.rejections, args.max_rejected) + ([f"error: {failed_start}"] if failed_start
                                                                        else [])
    first = errors + result.notes  # what the reader must see before any figure
    calibration = result.run.calibration
    if args.json:
        out = result.report.to_dict()
        out = {"status": "error" if errors else "ok", "notes": first, "dead_reckoning_only":
               result.dead_reckoning_only, "rejections": dict(result.rejections, max_rejected=args.max_rejected),
               "start": result.start, **out}
        if calibration is not None:
            out["calibration"] = calibration
        if result.run.noise is not None:
            out["noise"] = result.run.noise
        print(json.dumps(out, indent=2))
    else:
        for line in first:
            print(line)
        print(result.report.table())
        if calibration is not None:
            print(_calibration_table(calibration))
        for line in noise_lines(result.run.noise):
            print(line)
        for path, what in ((args.output, "bag"), (args.tum, "trajectory"), (args.plot, "plot"),
                           (args.map_output, "map"), (args.write_params, "parameters")):
            if path is not None:
                print(f"wrote {what}: {path}")
    if errors:
        print(f"localisation replay: {errors[0]}", file=sys.stderr)
        return EXIT_REJECTED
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
