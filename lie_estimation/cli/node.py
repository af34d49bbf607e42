"""``localisation node [--lifecycle] --ros-args ...``: run the live ROS 2 localisation node (``docs/node.md``).

Everything from ``--ros-args`` on is handed to ``rclpy.init`` untouched (``--params-file``, ``-p name:=value``,
``-r`` remappings, ``--log-level``), as ``ros2 run localisation node`` would. rclpy and the node are imported
only when the command runs.
"""

from __future__ import annotations

import argparse
from typing import Any

from . import COMMANDS, CommandError


def _keep_ros_args(parser: argparse.ArgumentParser) -> None:
    """Make ``parser`` stop at ``--ros-args`` and hand the rest over as ``ros_args`` (argparse would reject
    ``--params-file`` and friends as unknown options)."""
    parse_known = parser.parse_known_args

    def parse_known_args(args: Any = None, namespace: Any = None) -> Any:
        args = list(args or [])
        ros = args.index("--ros-args") if "--ros-args" in args else len(args)
        ns, extra = parse_known(args[:ros], namespace)
        ns.ros_args = args[ros:]
        return ns, extra

    parser.parse_known_args = parse_known_args  # type: ignore[method-assign]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "node",
        help=COMMANDS["node"][1],
        description="Run the ROS 2 localisation node: the ESKF over odometry and landmark readings, publishing "
        "~/pose, ~/odometry, the landmark map and /diagnostics. Parameters come from ROS arguments, e.g. "
        "'localisation node --ros-args --params-file config/localisation.yaml -p use_sim_time:=true' "
        "(every parameter is listed in docs/node.md and config/localisation.yaml).",
        epilog="Exit status: 0 after Ctrl-C or SIGTERM (during start-up too), 2 for an invalid parameter, params "
        "file or ROS argument (one line naming it). Unknown parameters (typos, robot_localization's keys) are "
        "warned about and ignored.",
    )
    p.add_argument("--lifecycle", action="store_true",
                   help="run as a managed (lifecycle) node, like the parameter lifecycle:=true")
    _keep_ros_args(p)
    return p


def run(args: argparse.Namespace) -> int:
    ros_args = list(getattr(args, "ros_args", []) or [])
    if args.lifecycle:
        ros_args += ["--ros-args", "-p", "lifecycle:=true"]  # rcl reads every --ros-args block
    try:
        from localisation.node import main  # deferred: rclpy (and the node), only for the `node` command
    except ImportError as err:
        raise CommandError(
            f"the ROS 2 node needs rclpy and the ROS message packages ({err}); install requirements/runtime.txt "
            "or source a ROS 2 Jazzy installation"
        ) from None
    except KeyboardInterrupt:  # Ctrl-C while rclpy and numpy load: a plain exit, as once the node runs
        return 0
    return main(["localisation node", *ros_args])
