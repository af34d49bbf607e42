"""The ``localisation`` command line: ``localisation <command> ...`` (also ``python -m lie_estimation.cli``).

Each command is a module ``lie_estimation.cli.<module>`` exposing ``add_parser(subparsers)`` (which adds and
returns its ``argparse`` parser) and ``run(args) -> int``. Only the module of the command being run is imported,
so ``localisation --help`` stays fast and never imports rclpy, rosbags or matplotlib; a command whose module is not
installed is left out of the listing.

Exit status: 0 success, 1 runtime error (missing file, unreadable bag, ...), 2 usage error. Errors a user can
cause are printed as one line, ``localisation <command>: error: <message>``, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Optional, Sequence

__all__ = ["COMMANDS", "CommandError", "main", "build_parser", "add_result_options", "check_inputs"]

COMMANDS: dict[str, tuple[str, str]] = {
    # command: (module, one-line summary shown by `localisation --help`)
    "simulate": ("lie_estimation.cli.simulate", "simulate a scenario: MCAP bag with ground truth + landmark map"),
    # Registered here by their owners; listed only once their module exists.
    "replay": ("lie_estimation.cli.replay", "run the filter over a bag and evaluate it against ground truth"),
    "smooth": ("lie_estimation.cli.smooth", "smooth a bag's trajectory offline"),
    "optimize": ("lie_estimation.cli.optimize", "optimise a g2o pose graph (SE2/SE3) by Gauss-Newton or Levenberg-Marquardt"),
    "import": ("lie_estimation.cli.import_", "convert a public dataset into a bag of the localisation schema"),
    "node": ("lie_estimation.cli.node", "run the live ROS 2 localisation node"),
    "evaluate": ("lie_estimation.cli.evaluate", "run an experiment (bags x parameter sets x seeds), resumable, on a pool or Dask"),
}


class CommandError(Exception):
    """An error to report as one line; ``status`` 2 for a usage error, 1 (default) for a runtime error."""

    def __init__(self, message: str, status: int = 1) -> None:
        super().__init__(message)
        self.status = status


def add_result_options(p: argparse.ArgumentParser, what: str) -> None:
    """The outputs ``replay`` and ``smooth`` share; ``what`` names the trajectory ("estimated", "smoothed")."""
    p.add_argument("--output", type=Path, metavar="OUT.mcap",
                   help="write the input topics plus /localisation/pose (PoseWithCovarianceStamped)")
    p.add_argument("--tum", type=Path, metavar="TRAJ.txt", help=f"the {what} trajectory in TUM format (evo)")
    p.add_argument("--plot", type=Path, metavar="FIG.png", help="trajectory, errors with bounds and NEES")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON instead of a table")
    p.add_argument("--force", action="store_true", help="overwrite --output if it exists")


def check_inputs(args: argparse.Namespace, bag: Path, landmark_map: Optional[Path]) -> None:
    """Refuse to overwrite ``--output`` without ``--force``, and name a missing bag or map."""
    if args.output is not None and args.output.exists() and not args.force:
        raise CommandError(f"{args.output} exists (use --force to overwrite)")
    for path, what in ((bag, "bag"), (landmark_map, "map")):
        if path is not None and not path.exists():
            raise CommandError(f"{what} not found: {path}")


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (argparse would print the whole usage block first)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _available(name: str) -> bool:
    module = COMMANDS[name][0]
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _version() -> str:
    from lie_estimation import __version__

    return f"localisation {__version__}"


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; the full parser of ``command`` is built (its module imported), the others are stubs."""
    parser = _Parser(
        prog="localisation",
        description="On-manifold state estimation tools: simulate scenarios, replay and evaluate bags.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, summary) in COMMANDS.items():
        if not _available(name):
            continue
        if name == command:
            p = importlib.import_module(module).add_parser(sub)
            p.set_defaults(_module=module)
        else:
            sub.add_parser(name, help=summary, add_help=False)
    return parser


def _requested(argv: Sequence[str]) -> str | None:
    # Top-level options take no value, so the first positional argument names the command.
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``localisation`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = _requested(argv)
    try:
        parser = build_parser(command)
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version and usage errors, already printed by argparse
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
    module = importlib.import_module(args._module)
    prog = f"localisation {args.command}"
    try:
        return int(module.run(args) or 0)
    except CommandError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return err.status
    except (OSError, ValueError) as err:  # missing files, unreadable bags, bad parameter values
        print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        return f"{err.strerror}: {err.filename}"
    text = str(err) or type(err).__name__
    return " ".join(text.split())
