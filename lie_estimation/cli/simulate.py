"""``localisation simulate``: write a simulated scenario as an MCAP bag (+ the landmark map YAML)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from lie_estimation.lie import GROUPS
from lie_estimation.pipelines.simulate import SCENARIOS, SimulationConfig, simulate

from . import COMMANDS, CommandError, output_plan

_D = SimulationConfig()

# (flags, config field, argparse keywords); the config dataclass holds the defaults.
_OPTIONS: list[tuple[str, list[tuple[str, str, dict]]]] = [
    (
        "scenario",
        [
            ("--scenario", "scenario", dict(choices=SCENARIOS, help="trajectory (default: %(default)s)")),
            ("--group", "group", dict(choices=tuple(GROUPS), help="planar se2 or 6-DoF se3 (default: %(default)s)")),
            ("--duration", "duration", dict(type=float, metavar="S", help="seconds (default: %(default)s)")),
            ("--seed", "seed", dict(type=int, metavar="N", help="random seed (default: %(default)s)")),
            ("--speed", "speed", dict(type=float, metavar="M/S", help="forward speed (default: %(default)s)")),
            ("--radius", "radius", dict(type=float, metavar="M",
                                        help="circle radius / figure-eight half-width / random-walk boundary "
                                             "(default: %(default)s)")),
            ("--climb", "climb", dict(type=float, metavar="M/S",
                                      help="se3 circle: vertical speed, making a helix (default: %(default)s)")),
            ("--start-time", "start_time", dict(type=float, metavar="S",
                                                help="stamp of the first message, s since the epoch "
                                                     "(default: %(default)s)")),
        ],
    ),
    (
        "rates",
        [
            ("--odom-rate", "odom_rate", dict(type=float, metavar="HZ", help="odometry rate (default: %(default)s)")),
            ("--landmark-rate", "landmark_rate", dict(type=float, metavar="HZ",
                                                      help="landmark readings; must divide --odom-rate "
                                                           "(default: %(default)s)")),
            ("--gt-rate", "ground_truth_rate", dict(type=float, metavar="HZ",
                                                    help="ground truth; must divide --odom-rate "
                                                         "(default: the odometry rate)")),
        ],
    ),
    (
        "odometry noise (per message: the covariance Σ written in twist.covariance is that of each message's twist)",
        [
            ("--odom-sigma-v", "odom_sigma_v", dict(type=float, metavar="M/S",
                                                    help="std of each linear twist component (default: %(default)s)")),
            ("--odom-sigma-w", "odom_sigma_w", dict(type=float, metavar="RAD/S",
                                                    help="std of each angular twist component "
                                                         "(default: %(default)s)")),
            ("--odom-dropout", "odom_dropout", dict(type=float, metavar="F",
                                                    help="fraction of odometry messages not published "
                                                         "(default: %(default)s)")),
        ],
    ),
    (
        "landmarks and sensor",
        [
            ("--landmarks", "landmarks", dict(type=int, metavar="N",
                                              help="number of landmarks, random layout (default: %(default)s)")),
            ("--layout", "layout", dict(choices=("random", "grid"), help="landmark layout (default: %(default)s)")),
            ("--grid-spacing", "grid_spacing", dict(type=float, metavar="M",
                                                    help="grid layout (default: %(default)s)")),
            ("--box", "box", dict(type=float, nargs="+", metavar="V",
                                  help="landmark box: XMIN YMIN XMAX YMAX (se3: XMIN YMIN ZMIN XMAX YMAX ZMAX); "
                                       "default: the trajectory's extent plus --margin")),
            ("--margin", "margin", dict(type=float, metavar="M",
                                        help="margin of the default box (default: %(default)s)")),
            ("--unmapped", "unmapped", dict(type=float, metavar="F",
                                            help="fraction of landmarks left out of the map (default: %(default)s)")),
            ("--range-min", "range_min", dict(type=float, metavar="M", help="sensor range (default: %(default)s)")),
            ("--range-max", "range_max", dict(type=float, metavar="M", help="sensor range (default: %(default)s)")),
            ("--fov", "fov", dict(type=float, metavar="DEG",
                                  help="horizontal field of view, full angle (default: %(default)s)")),
            ("--vfov", "vfov", dict(type=float, metavar="DEG",
                                    help="se3 vertical field of view, full angle (default: %(default)s)")),
            ("--landmark-sigma", "landmark_sigma", dict(type=float, metavar="M",
                                                        help="measurement std (default: %(default)s)")),
            ("--landmark-range-factor", "landmark_range_factor", dict(type=float, metavar="K",
                                                                      help="radial std = sigma * (1 + K * range) "
                                                                           "(default: %(default)s)")),
            ("--landmark-cov", "landmark_covariance", dict(choices=("full", "sigma"),
                                                           help="write cov_* fields or one sigma field "
                                                                "(default: %(default)s)")),
            ("--outliers", "outliers", dict(type=float, metavar="F",
                                            help="fraction of landmark observations replaced by outliers "
                                                 "(default: %(default)s)")),
            ("--outlier-magnitude", "outlier_magnitude", dict(type=float, metavar="M",
                                                              help="outlier displacement (default: %(default)s)")),
            ("--dropout", "dropout", dict(type=float, metavar="F",
                                          help="fraction of landmark messages not published (default: %(default)s)")),
            ("--latency", "landmark_latency", dict(type=float, metavar="S",
                                                   help="landmark messages are logged this late "
                                                        "(default: %(default)s)")),
        ],
    ),
]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``simulate`` subcommand."""
    p = subparsers.add_parser(
        "simulate",
        help=COMMANDS["simulate"][1],
        description=(
            "Simulate a robot moving among known landmarks and write the bag of docs/bag_schema.md: /odom "
            "(nav_msgs/Odometry: noisy body twist with its covariance, dead-reckoning pose), /landmarks "
            "(sensor_msgs/PointCloud2 per reading) and /ground_truth (geometry_msgs/PoseStamped in map), plus the "
            "landmark map YAML. The same arguments always give the same bytes."
        ),
        epilog=(
            "example: localisation simulate se2_circle.mcap --scenario circle --group se2 --duration 60 --seed 1"
        ),
    )
    p.add_argument("output", metavar="OUT", help="bag to write: a .mcap file, or a rosbag2 directory otherwise")
    p.add_argument("--map", metavar="MAP", help="landmark map YAML to write (default: OUT's stem + _map.yaml)")
    p.add_argument("--force", action="store_true",
                   help="replace OUT and MAP if they exist (OUT only if it is a bag: never a directory of other files)")
    p.add_argument("--compression", choices=("zstd", "none"), default="zstd",
                   help="MCAP chunk compression (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    for title, options in _OPTIONS:
        g = p.add_argument_group(title)
        for flag, name, kw in options:
            g.add_argument(flag, dest=name, default=getattr(_D, name), **kw)
    return p


def config_from_args(args: argparse.Namespace) -> SimulationConfig:
    """The SimulationConfig an argument namespace describes."""
    values = {name: getattr(args, name) for _, opts in _OPTIONS for _, name, _ in opts}
    if values["box"] is not None:
        values["box"] = tuple(values["box"])
    return dataclasses.replace(_D, **values)


def _default_map(out: Path) -> Path:
    stem = out.stem if out.suffix == ".mcap" else out.name
    return out.with_name(f"{stem}_map.yaml")


def run(args: argparse.Namespace) -> int:
    """Simulate and write the files; returns the exit status."""
    cfg = config_from_args(args)
    try:
        cfg.validate()
    except ValueError as err:
        raise CommandError(str(err), status=2) from None
    out = Path(args.output)
    map_path = Path(args.map) if args.map else _default_map(out)
    output_plan(args.force, [], [(out, "OUT", True), (map_path, "--map", False)])
    sim = simulate(cfg)
    counts = sim.write_bag(out, overwrite=args.force, compression=args.compression)
    sim.write_map(map_path, overwrite=args.force)
    if not args.quiet:
        size = sum(f.stat().st_size for f in out.rglob("*")) if out.is_dir() else out.stat().st_size
        topics = ", ".join(f"{t} {n}" for t, n in counts.items())
        print(f"wrote {out} ({size / 1e6:.2f} MB; {topics})")
        print(f"wrote {map_path} ({int(sim.mapped.sum())} landmarks)")
    return 0
