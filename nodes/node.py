"""The live ``localisation`` node: the SE(2)/SE(3) ESKF of ``lie_estimation`` behind ROS 2 topics and services.

This module is the rclpy shell: the plain and the lifecycle node, :func:`create_node`, the executor, the check
for another node of the same name, and :func:`main`. The behaviour is :class:`localisation.behaviour.Localisation`
(and its parts: inputs, publishing, markers, diagnostics, services). Everything a user sees is documented in
``docs/node.md``; the parameters are declared and validated in :mod:`localisation.params`.

Run it with ``localisation node --ros-args --params-file config/localisation.yaml``,
``python -m localisation.node ...`` or, after ``colcon build``, ``ros2 run localisation node ...``.
"""

from __future__ import annotations

import signal
import sys


def _exit_quietly(signum: int, frame: object) -> None:
    sys.exit(0)


if __name__ == "__main__":
    # `python -m localisation.node`: the imports below take a second or more on a loaded machine; a Ctrl-C meanwhile
    # ends the process quietly (status 0, as once running) instead of a KeyboardInterrupt traceback. main() puts
    # Python's handler back before rclpy installs its own.
    signal.signal(signal.SIGINT, _exit_quietly)

import ctypes
import re
from typing import Any, Optional, Sequence

import rclpy
from rclpy.executors import Executor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node

from lie_estimation.io.cdr import odometry_pose_cdr

from . import params as params_module
from .behaviour import Localisation
from .inputs import HELD_LIMIT, TAKE_LIMIT
from .markers import landmark_markers
from .params import ParameterError
from .publishing import RosCdrWriter, map_to_odom

__all__ = [
    "NODE_NAME",
    "Localisation",
    "LocalisationNode",
    "LocalisationLifecycleNode",
    "ParameterError",
    "create_node",
    "warn_if_name_taken",
    "map_to_odom",
    "main",
    # re-exported from the node's rooms (their homes: localisation.inputs, .markers, .publishing, lie_estimation.io.cdr)
    "HELD_LIMIT",
    "TAKE_LIMIT",
    "RosCdrWriter",
    "landmark_markers",
    "odometry_pose_cdr",
]

NODE_NAME = "localisation"


class LocalisationNode(Node):
    """The plain (unmanaged) node: configured and active from construction; raises ParameterError."""

    def __init__(self, params_files: Sequence[params_module.ParamsFile] = (), **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            params_module.declare(self, params_files)
            self.localisation = Localisation(self)
            self.localisation.configure()
            self.localisation.activate()
        except BaseException:
            self.destroy_node()
            raise

    def destroy_node(self) -> None:
        loc = getattr(self, "localisation", None)
        if loc is not None:
            loc.cleanup()
        super().destroy_node()


class LocalisationLifecycleNode(LifecycleNode):
    """The managed node (``lifecycle: true``): starts unconfigured; configure validates the parameters and
    builds the filter, activate starts processing and publishing, deactivate pauses them (state kept),
    cleanup destroys everything."""

    def __init__(self, params_files: Sequence[params_module.ParamsFile] = (), **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        params_module.declare(self, params_files)
        self.localisation = Localisation(self)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.localisation.configure()
        except ParameterError as err:
            self.get_logger().error(str(err))
            self.localisation.cleanup()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.localisation.activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.localisation.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.localisation.cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.localisation.cleanup()
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self) -> None:
        self.localisation.cleanup()
        super().destroy_node()


def _lifecycle_requested(kwargs: dict) -> bool:
    """Read the ``lifecycle`` parameter (params file, -p, overrides) with a short-lived probe node, because the
    node's class depends on it."""
    probe = Node(NODE_NAME, context=kwargs.get("context"), start_parameter_services=False, enable_rosout=False,
                 parameter_overrides=kwargs.get("parameter_overrides"),
                 cli_args=kwargs.get("cli_args"))
    try:
        spec = params_module.SPECS["lifecycle"]
        value = probe.declare_parameter(spec.name, spec.default, params_module.descriptor(spec)).value
    finally:
        probe.destroy_node()
    if not isinstance(value, bool):
        raise ParameterError("lifecycle", f"must be true or false, got {value!r}")
    return value


def create_node(lifecycle: Optional[bool] = None, params_files: Sequence[params_module.ParamsFile] = (),
                **kwargs: Any) -> Node:
    """The localisation node, plain or managed as the ``lifecycle`` parameter says (or as given here).

    ``kwargs`` go to rclpy's Node (``context``, ``parameter_overrides``, ``cli_args``, ...); ``params_files``
    (from :func:`localisation.params.check_ros_arguments`) only serve the warnings about files that do not apply
    to the node. Raises :class:`ParameterError` for an invalid parameter (the plain node validates at
    construction, the managed one on configure), rclpy's own (``use_sim_time``) included. The node warns once
    when another node of its name runs on the domain (:func:`warn_if_name_taken`).
    """
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    try:
        if lifecycle is None:
            lifecycle = _lifecycle_requested(kwargs)
        node = (LocalisationLifecycleNode if lifecycle else LocalisationNode)(params_files=params_files, **kwargs)
    except (InvalidParameterTypeException, InvalidParameterValueException) as err:
        raise params_module.rclpy_parameter_error(err) from None
    warn_if_name_taken(node)
    return node


NAME_CHECK_PERIOD = 2.0
"""Seconds (steady clock) between the checks for another node of the same name on the domain."""


def warn_if_name_taken(node: Node, period: Optional[float] = None) -> Any:
    """Warn (once) when the ROS graph shows another node with ``node``'s name and namespace: two localisation
    nodes on one domain both publish ``/localisation/pose`` and both broadcast map->odom.

    Discovery takes a moment, and a second node may start later, so the graph (a local cache: the check is
    cheap) is read every ``period`` s (default :data:`NAME_CHECK_PERIOD`) of the steady clock (not ROS time,
    which waits for /clock under use_sim_time) until the warning has been given. Returns the timer.
    """
    from rclpy.clock import Clock, ClockType

    period = NAME_CHECK_PERIOD if period is None else period

    def check() -> None:
        try:
            mine = (node.get_name(), node.get_namespace())
            n = sum(1 for entry in node.get_node_names_and_namespaces() if tuple(entry) == mine)
        except Exception:  # shutting down
            return
        if n > 1:
            timer.cancel()
            node.get_logger().warning(
                f"{n} nodes named {node.get_fully_qualified_name()} run on ROS domain {node.context.get_domain_id()}: "
                f"they publish the same topics ({node.get_fully_qualified_name()}/pose, ...) and TF. Give each its "
                "own name or namespace (--ros-args -r __node:=NAME or -r __ns:=/NAMESPACE) or domain "
                "(ROS_DOMAIN_ID)")

    timer = node.create_timer(period, check, clock=Clock(clock_type=ClockType.STEADY_TIME))
    return timer


def _make_executor(node: Node) -> Any:
    """The executor the ``executor`` parameter names. rclpy's EventsExecutor (C++, experimental in Jazzy) dispatches
    each message without rebuilding a Python wait set, which raises the message rate the node keeps up with; it is
    the default, with the SingleThreadedExecutor as the fallback when an rclpy lacks it."""
    from rclpy.executors import SingleThreadedExecutor

    kind = node.get_parameter("executor").value
    if kind not in params_module.SPECS["executor"].choices:
        raise ParameterError("executor", f"must be one of events, single_threaded, got {kind!r}")
    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            node.get_logger().warning("executor: rclpy has no EventsExecutor here; using single_threaded")
        else:
            return EventsExecutor(context=node.context)
    return SingleThreadedExecutor(context=node.context)


def _retire(executor: Any, node: Node) -> None:
    """Shut ``executor`` down; rclpy's C++ EventsExecutor is then kept alive until the process ends.

    Why kept: its destructor runs its shutdown once more, and in Jazzy (rclpy 7.1, experimental there) that
    aborted the node after a Ctrl-C (SIGABRT, exit -6 instead of 0; twice in CI: once when it was left to the
    interpreter's exit, once when dropped right after its shutdown). Never deallocating it (one reference that
    is never released) skips that destructor; the process's end returns its memory. A shutdown error is logged,
    not swallowed.
    """
    try:
        executor.shutdown()
    except Exception as err:  # noqa: BLE001 - shutting down: report it, go on with the node and the context
        node.get_logger().warning(f"executor shutdown: {type(err).__name__}: {err}")
    if not isinstance(executor, Executor):  # the C++ EventsExecutor (the Python executors are safe to drop)
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(executor))


def _one_line(text: str) -> str:
    """rcl's error text without its source locations (``, at /project/src/parse.c:782``), on one line."""
    return " ".join(re.sub(r",? at /\S+:\d+", "", text).split())


def main(args: Optional[Sequence[str]] = None) -> int:
    """Run the node until shutdown; the exit status is 0 after SIGINT (Ctrl-C) or SIGTERM, at any moment of
    start-up too, and 2, with one line on stderr, for an invalid parameter, params file or ROS argument."""
    from rclpy.executors import ExternalShutdownException
    from rclpy.utilities import remove_ros_args

    if signal.getsignal(signal.SIGINT) is _exit_quietly:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        argv = list(sys.argv if args is None else args)
        try:
            params_files = params_module.check_ros_arguments(argv)
            if {"-h", "--help"} & set(remove_ros_args(argv)[1:]):
                print("usage: localisation node [--ros-args --params-file FILE -p NAME:=VALUE ...]\n\n"
                      "The live ROS 2 localisation node. Parameters, topics and services: docs/node.md; every "
                      "parameter with its default: config/localisation.yaml.")
                return 0
            rclpy.init(args=argv)
        except params_module.ArgumentError as err:
            print(f"localisation node: error: {err}", file=sys.stderr)
            return 2
        except RuntimeError as err:  # rcl's RCLError: an argument it cannot parse
            print(f"localisation node: error: invalid ROS arguments: {_one_line(str(err))}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:
        rclpy.try_shutdown()
        return 0
    node = executor = None
    try:
        try:
            node = create_node(params_files=params_files)
            executor = _make_executor(node)
        except ParameterError as err:
            print(f"localisation node: error: {err}", file=sys.stderr)
            return 2
        except Exception:
            if not rclpy.ok():  # Ctrl-C or SIGTERM while starting up invalidates the context: a plain exit
                return 0
            raise
        executor.add_node(node)
        log = node.get_logger()
        while rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.5)
            except (KeyboardInterrupt, ExternalShutdownException):
                raise
            except Exception as err:  # e.g. an undecodable service request: log it, keep serving
                log.error(f"executor: {type(err).__name__}: {err}", throttle_duration_sec=5.0)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # The executor first, then the node, then the context, each while the next is alive.
        if executor is not None:
            _retire(executor, node)
        if node is not None:
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
