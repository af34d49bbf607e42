"""The ``localisation`` command line: ``localisation <command> ...`` (also ``python -m lie_estimation.cli``).

Each command is a module ``lie_estimation.cli.<module>`` exposing ``add_parser(subparsers)`` (which adds and
returns its ``argparse`` parser) and ``run(args) -> int``. Only the module of the command being run is imported,
so ``localisation --help`` stays fast and never imports rclpy, rosbags or matplotlib; a command whose module is not
installed is left out of the listing.

Exit status: 0 success, 1 runtime error (missing file, unreadable bag, refused or failed output, ...), 2 usage
error (also a parameter or map file's content, inputs that do not fit together), 3 ``replay``/``smooth`` finished
but rejected more than ``--max-rejected`` of their input, 130 after SIGINT, 143 after SIGTERM. Errors a user can
cause are printed as one line, ``localisation <command>: error: <message>``, without a traceback.

Outputs: every command lists its output paths in a :class:`lie_estimation.io.atomic.OutputPlan` and checks them
before the work starts (:func:`output_plan`); every file is written next to its target and renamed into place
when complete, so an error, SIGINT or SIGTERM leaves neither a partial output nor a temporary file.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import signal
import sys
import threading
from pathlib import Path
from typing import Optional, Sequence

# Both cheap (the standard library; the package is loaded already): the commands' heavy modules are what waits.
from .. import __version__
from ..io.atomic import OutputError, OutputPlan

__all__ = ["COMMANDS", "CommandError", "Terminated", "main", "build_parser", "add_result_options", "check_inputs",
           "output_plan"]

COMMANDS: dict[str, tuple[str, str]] = {
    # command: (module, one-line summary shown by `localisation --help`)
    "simulate": ("lie_estimation.cli.simulate", "simulate a scenario: MCAP bag with ground truth + landmark map"),
    # Registered here by their owners; listed only once their module exists.
    "replay": ("lie_estimation.cli.replay", "run the filter over a bag and evaluate it against ground truth"),
    "smooth": ("lie_estimation.cli.smooth", "smooth a bag's trajectory offline"),
    "optimize": ("lie_estimation.cli.optimize", "optimise a g2o pose graph (SE2/SE3) by Gauss-Newton or Levenberg-Marquardt"),
    "import": ("lie_estimation.cli.import_", "convert a public dataset into a bag of the localisation schema"),
    "node": ("lie_estimation.cli.node", "run the live ROS 2 localisation node"),
    "map": ("lie_estimation.cli.map", "build a landmark map from a bag (smoothing and mapping), with covariances"),
    "evaluate": ("lie_estimation.cli.evaluate", "run an experiment (bags x parameter sets x seeds), resumable, on a pool or Dask"),
}


class CommandError(Exception):
    """An error to report as one line; ``status`` 2 for a usage error, 1 (default) for a runtime error."""

    def __init__(self, message: str, status: int = 1) -> None:
        super().__init__(message)
        self.status = status


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like SIGINT's KeyboardInterrupt so that every ``finally`` (staged outputs) runs."""


def add_result_options(p: argparse.ArgumentParser, what: str) -> None:
    """The outputs ``replay`` and ``smooth`` share; ``what`` names the trajectory ("estimated", "smoothed")."""
    p.add_argument("--output", type=Path, metavar="OUT.mcap",
                   help="write the input topics plus /localisation/pose (PoseWithCovarianceStamped; an estimate "
                   "topic already in the input is replaced); a .mcap file, or a rosbag2 directory otherwise")
    p.add_argument("--tum", type=Path, metavar="TRAJ.txt", help=f"the {what} trajectory in TUM format (evo)")
    p.add_argument("--plot", type=Path, metavar="FIG.png", help="trajectory, errors with bounds and NEES")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON instead of a table")
    p.add_argument("--force", action="store_true",
                   help="replace existing outputs (files, or a bag: never a directory of other files)")


def output_plan(force: bool, inputs: Sequence[Optional[Path]], outputs: Sequence[tuple[Optional[Path], str, bool]],
                create_dirs: bool = False) -> "OutputPlan":
    """Check every output before the work starts; ``outputs`` are (path or None, option, is a bag).

    Raises CommandError (one line naming the option and the path) for an existing output without ``--force``,
    a directory of other files, an output that is or lies inside an input, a missing or read-only directory.
    """
    plan = OutputPlan(force, inputs)
    for path, option, bag in outputs:
        plan.add(path, option, bag=bag)
    try:
        plan.check(create_dirs=create_dirs)
    except OutputError as err:
        raise CommandError(str(err)) from None
    _PLANS.append(plan)
    return plan


# The plans of the command running: when it fails, main() removes the outputs it had already completed, so that a
# failed command leaves the directory as it found it (replaced outputs, given --force, stay replaced).
_PLANS: list["OutputPlan"] = []


def check_inputs(args: argparse.Namespace, bag: Path, landmark_map: Optional[Path]) -> None:
    """Name a missing bag or map, then check the outputs of :func:`add_result_options` (:func:`output_plan`)."""
    for path, what in ((bag, "bag"), (landmark_map, "map")):
        if path is not None and not path.exists():
            raise CommandError(f"{what} not found: {path}")
    output_plan(args.force, [bag, landmark_map, getattr(args, "params", None)],
                [(args.output, "--output", True), (args.tum, "--tum", False), (args.plot, "--plot", False),
                 (getattr(args, "map_output", None), "--map-output", False)])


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
        module = importlib.import_module(args._module)
    except SystemExit as exc:  # --help, --version and usage errors, already printed by argparse
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
    except KeyboardInterrupt:
        # Ctrl-C while the command's modules load: the node's convention is a quiet exit 0 (docs/node.md),
        # every other command's is "interrupted", 130.
        if command == "node":
            return 0
        print(f"localisation {command}: interrupted" if command else "localisation: interrupted", file=sys.stderr)
        return 130
    prog = f"localisation {args.command}"
    # The node shuts down on SIGTERM through rclpy; every other command unwinds like on Ctrl-C.
    restore = _catch_sigterm() if args.command != "node" else None
    _PLANS.clear()
    try:
        try:
            return int(module.run(args) or 0)
        except BaseException:
            while _PLANS:
                _PLANS.pop().remove_new_outputs()
            raise
        finally:
            _PLANS.clear()
    except CommandError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return err.status
    except (OSError, ValueError) as err:  # missing files, unreadable bags, bad parameter values
        print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
        return 1
    except Terminated:
        print(f"{prog}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    finally:
        if restore is not None:
            restore()


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


def _catch_sigterm():  # type: ignore[no-untyped-def]
    """Turn SIGTERM into :class:`Terminated` (main thread only); returns what puts the previous handler back."""
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    return lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        return f"{err.strerror}: {err.filename}"
    text = str(err) or type(err).__name__
    return " ".join(text.split())
