"""``localisation simulate``: write a simulated scenario as an MCAP bag (+ the landmark map YAML)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from lie_estimation.lie import GROUPS
from lie_estimation.pipelines.simulate import SCENARIOS, IdlessSimulationConfig, SimulationConfig, simulate

from . import COMMANDS, CommandError, output_plan

_D = SimulationConfig()
_IDLESS = IdlessSimulationConfig()

Option = tuple[str, str, dict]


def _number(flag: str, metavar: str, text: str, name: str | None = None, type: type = float) -> Option:
    """A numeric option: the config field is the flag's name (unless ``name``), the help ends with the default."""
    return flag, name or flag[2:].replace("-", "_"), dict(type=type, metavar=metavar,
                                                          help=f"{text} (default: %(default)s)")


def _choice(flag: str, choices: tuple, text: str, name: str | None = None) -> Option:
    """An option of a few named values, otherwise as :func:`_number`."""
    return flag, name or flag[2:].replace("-", "_"), dict(choices=choices, help=f"{text} (default: %(default)s)")


# (title, [(flag, config field, argparse keywords)]) per option group; the config dataclass holds the defaults.
_OPTIONS: list[tuple[str, list[Option]]] = [
    ("scenario", [
        _choice("--scenario", SCENARIOS, "trajectory"),
        _choice("--group", tuple(GROUPS), "planar se2 or 6-DoF se3"),
        _number("--duration", "S", "seconds"),
        _number("--seed", "N", "random seed", type=int),
        _number("--speed", "M/S", "forward speed"),
        _number("--radius", "M", "circle radius / figure-eight half-width / random-walk boundary"),
        _number("--climb", "M/S", "se3 circle: vertical speed, making a helix"),
        _number("--start-time", "S", "stamp of the first message, s since the epoch"),
    ]),
    ("rates", [
        _number("--odom-rate", "HZ", "odometry rate"),
        _number("--landmark-rate", "HZ", "landmark readings; must divide --odom-rate"),
        ("--gt-rate", "ground_truth_rate", dict(type=float, metavar="HZ", help="ground truth; must divide "
                                                "--odom-rate (default: the odometry rate)")),
    ]),
    ("odometry noise (per message: the covariance Σ written in twist.covariance is that of each message's twist)", [
        _number("--odom-sigma-v", "M/S", "std of each linear twist component"),
        _number("--odom-sigma-w", "RAD/S", "std of each angular twist component"),
        _number("--odom-dropout", "F", "fraction of odometry messages not published"),
    ]),
    ("landmarks and sensor", [
        _number("--landmarks", "N", "number of landmarks, random layout", type=int),
        _choice("--layout", ("random", "grid"), "landmark layout"),
        _number("--grid-spacing", "M", "grid layout"),
        ("--box", "box", dict(type=float, nargs="+", metavar="V",
                              help="landmark box: XMIN YMIN XMAX YMAX (se3: XMIN YMIN ZMIN XMAX YMAX ZMAX); "
                                   "default: the trajectory's extent plus --margin")),
        _number("--margin", "M", "margin of the default box"),
        _number("--unmapped", "F", "fraction of landmarks left out of the map"),
        _number("--range-min", "M", "sensor range"),
        _number("--range-max", "M", "sensor range"),
        _number("--fov", "DEG", "horizontal field of view, full angle"),
        _number("--vfov", "DEG", "se3 vertical field of view, full angle"),
        _number("--landmark-sigma", "M", "measurement std"),
        _number("--landmark-range-factor", "K", "radial std = sigma * (1 + K * range)"),
        _choice("--landmark-cov", ("full", "sigma"), "write cov_* fields or one sigma field",
                name="landmark_covariance"),
        _number("--outliers", "F", "fraction of landmark observations replaced by outliers"),
        _number("--outlier-magnitude", "M", "outlier displacement"),
        _number("--dropout", "F", "fraction of landmark messages not published"),
        _number("--latency", "S", "landmark messages are logged this late", name="landmark_latency"),
        _number("--clutter", "F", "false readings (id 2^32-1) per message, a fraction of its true ones"),
        ("--no-ids", "no_ids", dict(action="store_true", help="write every reading without id (id 2^32-1; "
                                    "docs/mapping.md)")),
    ]),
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
            g.add_argument(flag, dest=name, default=getattr(_D, name, getattr(_IDLESS, name, None)), **kw)
    return p


def config_from_args(args: argparse.Namespace) -> SimulationConfig:
    """The SimulationConfig an argument namespace describes."""
    values = {name: getattr(args, name) for _, opts in _OPTIONS for _, name, _ in opts}
    if values["box"] is not None:
        values["box"] = tuple(values["box"])
    extra = {name: values.pop(name) for name in ("clutter", "no_ids")}
    if any(extra.values()):  # the options of IdlessSimulationConfig: a plain config (and bag) without them
        return IdlessSimulationConfig(**dataclasses.asdict(dataclasses.replace(_D, **values)), **extra)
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
