"""The live ``localisation`` node: the SE(2)/SE(3) ESKF of ``lie_estimation`` behind ROS 2 topics and services.

This module is plumbing only. The filter is ``lie_estimation.pipelines.replay.make_filter`` (an ESKF inside a Timeline, the
objects ``localisation replay`` uses) fed with the same events built by the same functions as ``replay.read_bag``,
so the live estimates equal the offline ones on the same bag. Everything a user sees is documented in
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

import bisect
import collections
import logging
import math
import re
import struct
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (
    Point,
    PoseStamped,
    PoseWithCovarianceStamped,
    TransformStamped,
    TwistStamped,
    TwistWithCovarianceStamped,
)
from nav_msgs.msg import Odometry
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import ColorRGBA
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker, MarkerArray

from lie_estimation.io.bagio import TwistDecoder
from lie_estimation.lie.covariance import to_ros_covariance
from lie_estimation.filter.eskf import ESKF, gate_threshold
from lie_estimation.io.clouds import landmark_map_cloud, landmarks_from_cloud
from lie_estimation.io.polar_clouds import is_polar_cloud, polar_landmarks_from_cloud
from lie_estimation.io.stereo_clouds import is_stereo_cloud, stereo_landmarks_from_cloud
from lie_estimation.io.messages import MessageError, MessageTypes, header_message, pose_from_message, time_message
from lie_estimation.filter.assembly import make_filter
from lie_estimation.filter.factory import make_eskf
from lie_estimation.lie.se2 import SE2
from lie_estimation.lie.se3 import SE3
from lie_estimation.filter.timeline import Estimate, LandmarkEvent, OdometryEvent, Timeline, coalesce_odometry

from . import params as params_module
from .params import NodeConfig, ParameterError
from .paths import resolve_file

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
]

NODE_NAME = "localisation"

HELD_LIMIT = 100_000
"""Inputs held while waiting for ``initial_pose_from_topic`` (beyond it the oldest are dropped and counted)."""

TAKE_LIMIT = 10_000
"""Most messages taken from one input subscription per drain (see ``Localisation._on_input``)."""

_ODOM_CLASSES = {
    "nav_msgs/msg/Odometry": Odometry,
    "geometry_msgs/msg/TwistWithCovarianceStamped": TwistWithCovarianceStamped,
    "geometry_msgs/msg/TwistStamped": TwistStamped,
}

_log = logging.getLogger(__name__)


def _qos(reliable: bool, depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _se3_of(X: Any) -> SE3:
    """The estimate as an SE3 (an SE2 pose lies in the plane z = 0)."""
    return X if isinstance(X, SE3) else SE3(np.array(_pose7(X)))


def _deserialize(data: bytes, cls: type) -> Any:
    """CDR bytes -> message; the subscriptions take raw bytes so that undecodable data is counted here instead
    of raising inside the executor (which would stop the node)."""
    try:
        return deserialize_message(data, cls)
    except Exception as err:
        raise MessageError("bad_cdr", f"cannot deserialise {cls.__name__}: {type(err).__name__}: {err}") from None


_LE = {True: "<", False: ">"}


def odometry_pose_cdr(data: bytes) -> tuple:
    """(x, y, z, qx, qy, qz, qw) of a CDR nav_msgs/Odometry's pose, read in place (the layout
    bagio.TwistDecoder also reads: header stamp, frame_id, child_frame_id, then the pose's doubles)."""
    if len(data) < 16 or data[0] != 0 or data[1] > 1:
        raise MessageError("bad_cdr", "not plain CDR")
    e = _LE[data[1] == 1]
    (flen,) = struct.unpack_from(e + "I", data, 12)
    pos = ((16 + flen - 4 + 3) & ~3) + 4
    if pos + 4 > len(data):
        raise MessageError("bad_cdr", "truncated")
    (clen,) = struct.unpack_from(e + "I", data, pos)
    start = ((pos + 4 + clen - 4 + 7) & ~7) + 4
    if start + 56 > len(data):
        raise MessageError("bad_cdr", "truncated")
    return struct.unpack_from(e + "7d", data, start)


class _CdrWriter:
    """Little-endian CDR bytes of a PoseWithCovarianceStamped or an Odometry with fixed frame ids, refilled per
    message: stamp, pose (7 doubles) and covariance (36) in place, and for Odometry the twist (6 + 36).

    The offsets follow XCDR1 (4-byte encapsulation header, alignment relative to the payload) and are checked at
    construction against rclpy's own serialisation of a filled message, so that the bytes are exactly what
    ``publish(message)`` would send (up to the padding, which is zero here).
    """

    def __init__(self, cls: type, frame_id: str, child_frame_id: Optional[str] = None) -> None:
        from rclpy.serialization import serialize_message

        def text(value: str) -> bytes:  # a CDR string: uint32 length counting the NUL, then the bytes
            raw = value.encode() + b"\0"
            return struct.pack("<I", len(raw)) + raw

        body = bytearray(8) + text(frame_id)  # stamp, header.frame_id
        if cls is Odometry:
            body += bytes(-len(body) % 4) + text(child_frame_id or "")
        self._pose_at = 4 + ((len(body) + 7) & ~7)
        n_doubles = 43 + (42 if cls is Odometry else 0)
        self._buf = bytearray(b"\x00\x01\x00\x00") + body
        self._buf += bytes(self._pose_at - len(self._buf) + 8 * n_doubles)
        # check against rclpy with distinct values everywhere
        msg = cls()
        msg.header.frame_id = frame_id
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1234, 5678
        if cls is Odometry:
            msg.child_frame_id = child_frame_id or ""
            msg.twist.twist.linear.x, msg.twist.twist.angular.z = 0.5, -0.25
            msg.twist.covariance = np.arange(36, dtype=np.float64) + 100.0
            self.set_twist(np.array([0.5, 0.0, 0.0, 0.0, 0.0, -0.25]), np.arange(36.0) + 100.0)
        p = msg.pose.pose
        p.position.x, p.position.y, p.position.z = 1.0, 2.0, 3.0
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = 0.1, 0.2, 0.3, 0.9
        msg.pose.covariance = np.arange(36, dtype=np.float64)
        mine = self.pose(1234 * 1_000_000_000 + 5678, (1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.9), np.arange(36.0))
        # (the serialiser leaves padding bytes uninitialised, so equal messages, not equal bytes, are required)
        if len(mine) != len(serialize_message(msg)) or deserialize_message(mine, cls) != msg:  # pragma: no cover
            raise RuntimeError(f"the CDR layout of {cls.__name__} is not the expected one")

    def set_twist(self, twist: Any, covariance: Any) -> None:
        """Odometry only: the twist (6,) and its covariance (36 entries or 6x6)."""
        at = self._pose_at + 8 * 43
        struct.pack_into("<6d", self._buf, at, *np.asarray(twist, dtype=np.float64).tolist())
        c = np.zeros(36) if covariance is None else np.asarray(covariance, dtype="<f8").reshape(36)
        self._buf[at + 48: at + 48 + 288] = c.tobytes()

    def pose(self, stamp_ns: int, pose7: Sequence[float], covariance: np.ndarray) -> bytes:
        """The message bytes for this stamp, pose and ROS covariance (36 float64)."""
        buf = self._buf
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        struct.pack_into("<iI", buf, 4, sec, nanosec)
        at = self._pose_at
        struct.pack_into("<7d", buf, at, *pose7)
        buf[at + 56: at + 344] = np.asarray(covariance, dtype="<f8").tobytes()
        return bytes(buf)


def _pose7(X: Any) -> tuple:
    """(x, y, z, qx, qy, qz, qw) of an SE2 (in the plane z = 0, yaw-only quaternion) or SE3 estimate."""
    if isinstance(X, SE2):
        x, y, c, s = X.params.tolist()
        half = 0.5 * math.atan2(s, c)
        return x, y, 0.0, 0.0, 0.0, math.sin(half), math.cos(half)
    return tuple(X.params.tolist())


def map_to_odom(map_T_base: Any, odom_T_base: SE3) -> SE3:
    """REP-105's map->odom transform: X̂_map_base · (odom_T_base)⁻¹, both poses at the same stamp."""
    return _se3_of(map_T_base) @ odom_T_base.inverse()


def _tf_broadcaster_class(cfg: NodeConfig) -> tuple[Optional[type], Optional[str]]:
    """(tf2_ros.TransformBroadcaster, None) when ``publish_tf`` can be honoured, else (None, why not); (None, None)
    when it is off."""
    if not cfg.publish_tf:
        return None, None
    if cfg.odom_type != "nav_msgs/msg/Odometry":
        return None, (f"odom_type is {cfg.odom_type}: TF map->odom needs the pose of nav_msgs/msg/Odometry inputs, "
                      "so it is NOT broadcast (set publish_tf: false if that is intended)")
    try:
        from tf2_ros import TransformBroadcaster
    except ImportError as err:
        return None, (f"tf2_ros cannot be imported ({err}): TF map->odom is NOT broadcast, so Nav2 and RViz get "
                      "no map frame. Install ROS 2 package tf2_ros_py (apt ros-jazzy-tf2-ros-py) or set "
                      "publish_tf: false")
    return TransformBroadcaster, None


class _ForwardToRos(logging.Handler):
    """Sends the library's warnings (e.g. the Timeline's time-jump reset) to the node's ROS logger, throttled per
    message template like the node's own warnings (hostile input must not flood the log)."""

    def __init__(self, warn: Callable[[str, str], None]) -> None:
        super().__init__(logging.WARNING)
        self._warn = warn

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self._warn(f"{record.name}:{record.msg}", record.getMessage())
        except Exception:  # a logging failure must never reach the filter
            pass


class Localisation:
    """The node's behaviour on a given rclpy node, plain or lifecycle: configure, activate, deactivate, cleanup.

    Estimation is the Timeline's (``self.timeline``); this class turns messages into its events, its estimates
    into messages, and counts everything it rejects (``self.rejections``, by reason) or ignores.
    """

    def __init__(self, node: Node) -> None:
        self.node = node
        self.config: Optional[NodeConfig] = None
        self.timeline: Optional[Timeline] = None
        self.active = False
        self.enabled = True
        self.rejections: collections.Counter = collections.Counter()
        self.ignored: collections.Counter = collections.Counter()
        self.received: collections.Counter = collections.Counter()
        self.published = 0
        self.tf_broadcaster: Any = None
        self.tf_problem: Optional[str] = None  # why publish_tf is not honoured (None when it is, or is off)
        self._entities: list[tuple[Callable, Any]] = []
        self._warned: dict[str, tuple[float, int]] = {}
        self._log_handler: Optional[logging.Handler] = None
        self._reset_state()

    # --- state ---------------------------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self._counter_base: collections.Counter = collections.Counter()
        self._latest: Optional[Estimate] = None
        self._last_published: Optional[int] = None
        self._last_twist: Optional[tuple] = None  # (twist (6,), covariance (6, 6)) of the newest odometry
        self._last_twist_stamp: Optional[int] = None
        self._odom_poses: list[tuple[int, tuple]] = []  # (stamp, (x y z qx qy qz qw)) of Odometry inputs
        self._odom_pose_stamps: list[int] = []
        self._waiting = False
        self._held: collections.deque = collections.deque()
        self._nis = [0.0, 0, 0]  # sum of d2, count, sum of dof: accepted landmark updates
        self._window = collections.Counter()
        self._window_start: Optional[int] = None

    @property
    def counters(self) -> dict:
        """Filter and timeline counters since configuration (summed over every rebuild of the filter)."""
        total = collections.Counter(self._counter_base)
        if self.timeline is not None:
            total.update(self.timeline.eskf.stats.as_dict())
            total.update({f"timeline_{k}": v for k, v in self.timeline.stats.as_dict().items()})
        return dict(total)

    @property
    def waiting_for_initial_pose(self) -> bool:
        """True while inputs are held for the first message of ``initial_pose_from_topic``."""
        return self._waiting

    def _build_filter(self, X0: Any, P0: Any) -> None:
        if self.timeline is not None:
            self._counter_base.update(self.timeline.eskf.stats.as_dict())
            self._counter_base.update({f"timeline_{k}": v for k, v in self.timeline.stats.as_dict().items()})
        cfg = self.config
        self.timeline = make_filter(cfg.group, cfg.replay_params, cfg.landmark_map, X0, P0, model=cfg.landmark_model)
        self._latest = None
        self._last_published = None
        self._last_odom_stamp: Optional[int] = None  # newest odometry given to this Timeline
        self._early: list = []  # landmark readings newer than it (see _process)

    # --- lifecycle -----------------------------------------------------------------------------------------------
    def configure(self) -> None:
        """Read and validate the parameters, build the filter and create every topic, service and timer."""
        cfg = params_module.read(self.node)
        self.config = cfg
        self._reset_state()
        self.rejections.clear()
        self.ignored.clear()
        self.received.clear()
        self.published = 0
        self._types = MessageTypes.rclpy()
        self._pose_writer = _CdrWriter(PoseWithCovarianceStamped, cfg.map_frame)
        self._odom_writer = _CdrWriter(Odometry, cfg.map_frame, cfg.base_link_frame)
        self._odom_twist_source: Any = None
        self._cov_buffer = np.zeros(36)
        self.enabled = bool(cfg.enabled)
        self._period = float(cfg.log_throttle_period)
        self._max_future_ns = int(round(cfg.max_future_stamp * 1e9))
        clock = self.node.get_clock()
        handle = getattr(clock, "handle", None)
        # rclpy's Clock.now() builds a Time object (~6 µs); the handle's reading is the same number, 4x cheaper
        self._now_ns: Callable[[], int] = (
            (lambda: handle.get_now().nanoseconds) if handle is not None and hasattr(handle, "get_now")
            else (lambda: clock.now().nanoseconds))
        self._dim = cfg.landmark_map.dim
        self._cloud_kind = cfg.landmark_model
        floor = cfg.replay_params.twist_variance_floor
        self._floor = None if floor is None else np.asarray(floor, dtype=np.float64)
        self._floored: tuple = (None, None)
        # without an extrinsic, clouds must be in the body frame (as `localisation replay` requires)
        self._body_frames = None if cfg.sensor_extrinsic else {"", cfg.base_link_frame}
        self._build_filter(cfg.X0, cfg.P0)
        # The gate's χ² quantile imports scipy on first use (~1 s): pay it now, not on the first landmark reading
        # while the odometry queue overflows behind it.
        gate_threshold(cfg.replay_params.gate_probability, 4 if self._cloud_kind == "stereo" else self._dim)
        self._waiting = bool(cfg.initial_pose_from_topic)
        self._odom_keep_ns = int(round((cfg.replay_params.lag + 1.0) * 1e9))
        broadcaster_cls, self.tf_problem = _tf_broadcaster_class(cfg)
        if self.tf_problem is not None and cfg.require_tf:
            raise ParameterError("require_tf", self.tf_problem)
        self._no_covariance_warned = False
        self._map_messages: Optional[tuple] = None  # ~/landmark_map and ~/landmark_markers, built on first use
        self._last_pose_at: Optional[int] = None  # node clock of the last diagnostics window with a publication
        self._activated_at: Optional[int] = None
        self._counters_at_window: dict = {}

        if self._log_handler is None:
            self._log_handler = _ForwardToRos(self._warn)
            logging.getLogger("lie_estimation").addHandler(self._log_handler)

        node = self.node
        # Outputs get no QoS event handlers: each one is polled by the executor on every wake-up, and the node
        # must keep up with the input rate of a bare node (the inputs keep rclpy's incompatible-QoS warnings).
        quiet = PublisherEventCallbacks(use_default_callbacks=False)

        def publisher(cls: type, topic: str, qos: QoSProfile) -> Any:
            return self._add(node.destroy_publisher, node.create_publisher(cls, topic, qos, event_callbacks=quiet))

        out_qos = _qos(True, cfg.output_queue_depth)
        latched = _qos(True, 1, latched=True)
        in_qos = _qos(cfg.input_qos == "reliable", cfg.input_queue_depth)
        self._pub_pose = publisher(PoseWithCovarianceStamped, "~/pose", out_qos)
        self._pub_odom = publisher(Odometry, "~/odometry", out_qos)
        self._pub_map = publisher(PointCloud2, "~/landmark_map", latched)
        self._pub_markers = publisher(MarkerArray, "~/landmark_markers", latched)
        self._pub_diag = publisher(DiagnosticArray, "/diagnostics", _qos(True, 10))
        # Every subscription takes the raw CDR bytes (see _deserialize). Odometry is decoded by the same
        # bagio.TwistDecoder as `localisation replay`, unless its pose is needed for TF.
        self._odom_cls = _ODOM_CLASSES[cfg.odom_type]
        self._decode_twist = TwistDecoder(cfg.odom_type, cfg.default_twist_covariance)

        def subscribe(cls: type, topic: str, what: str, handler: Callable, qos: QoSProfile,
                      warn_qos: bool = False) -> Any:
            events = None if warn_qos else SubscriptionEventCallbacks(use_default_callbacks=False)
            if handler is None:  # a sensor input: also count what the middleware reports lost before the node
                events = SubscriptionEventCallbacks(message_lost=lambda info: self._on_lost(what, info))
            callback = ((lambda data: self._on_input(what, data)) if handler is None
                        else (lambda data: self._guard(what, handler, data)))
            return self._add(node.destroy_subscription, node.create_subscription(
                cls, topic, callback, qos, raw=True, event_callbacks=events))

        # Both sensor inputs go through _on_input, which takes every message waiting on both subscriptions
        # and processes them in stamp order: see there for why.
        self._coalesce_after = int(cfg.coalesce_odometry_after)
        self._noise = cfg.replay_params.noise
        self._batch: list = []
        self._draining = False
        self._odom_sub = subscribe(self._odom_cls, cfg.odom_topic, "odometry", None, in_qos, warn_qos=True)
        # the landmark readings get a deep history of their own: they are few, and each one is a correction
        landmark_qos = _qos(cfg.input_qos == "reliable", cfg.landmarks_queue_depth)
        self._landmark_sub = subscribe(PointCloud2, cfg.landmarks_topic, "landmarks", None, landmark_qos,
                                       warn_qos=True)
        pose_qos = _qos(True, 10)
        if cfg.initialpose_topic:
            subscribe(PoseWithCovarianceStamped, cfg.initialpose_topic, "initialpose", self._on_set_pose, pose_qos)
        subscribe(PoseWithCovarianceStamped, "~/set_pose", "set_pose", self._on_set_pose, pose_qos)
        self._initial_pose_sub = None
        self._subscribe_initial_pose = lambda: subscribe(
            PoseStamped, cfg.initial_pose_from_topic, "initial_pose_from_topic", self._on_initial_pose, in_qos,
            warn_qos=True)
        if self._waiting:
            self._initial_pose_sub = self._subscribe_initial_pose()
        self._add(node.destroy_service, node.create_service(Trigger, "~/reset", self._on_reset))
        self._add(node.destroy_service, node.create_service(SetBool, "~/enable", self._on_enable))
        if cfg.diagnostics_period > 0:
            self._add(node.destroy_timer, node.create_timer(cfg.diagnostics_period, self._on_diagnostics))
        if cfg.publish_rate > 0:
            self._add(node.destroy_timer, node.create_timer(1.0 / cfg.publish_rate, self._on_publish_timer))

        if cfg.map_republish_period > 0:
            self._add(node.destroy_timer, node.create_timer(cfg.map_republish_period, self._on_map_timer))

        self.tf_broadcaster = None
        if broadcaster_cls is not None:
            self.tf_broadcaster = broadcaster_cls(node)
        elif self.tf_problem is not None:
            # loud on purpose: without map->odom, Nav2 and RViz have no map frame although the node runs
            node.get_logger().warning(f"publish_tf is true but {self.tf_problem}")
        source = resolve_file(cfg.landmark_map_file) if cfg.landmark_map_file else "landmarks.ids/positions"
        node.get_logger().info(
            f"configured: mode {cfg.mode}, {len(cfg.landmark_map)} landmarks from {source}, odometry "
            f"{cfg.odom_topic} ({cfg.odom_type}), landmarks {cfg.landmarks_topic}, lag {cfg.replay_params.lag:g} s"
            + (f", waiting for the initial pose on {cfg.initial_pose_from_topic}" if self._waiting else ""))

    def _add(self, destroy: Callable, entity: Any) -> Any:
        self._entities.append((destroy, entity))
        return entity

    def activate(self) -> None:
        """Start processing inputs and publishing; sends the (latched) landmark map."""
        self.active = True
        self._activated_at = self.node.get_clock().now().nanoseconds
        self._last_pose_at = None
        self._publish_map()

    def deactivate(self) -> None:
        """Stop processing (inputs are counted as ignored) and publishing; the state is kept."""
        self.active = False

    def cleanup(self) -> None:
        """Destroy every topic, service and timer and forget the filter (back to unconfigured)."""
        self.active = False
        for destroy, entity in reversed(self._entities):
            try:
                destroy(entity)
            except Exception:  # already gone with the node
                pass
        self._entities.clear()
        if self._log_handler is not None:
            logging.getLogger("lie_estimation").removeHandler(self._log_handler)
            self._log_handler = None
        self.tf_broadcaster = None
        self.timeline = None
        self.config = None

    # --- errors --------------------------------------------------------------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        """A warning at most once per ``log_throttle_period`` per key, saying how many were suppressed."""
        now = time.monotonic()
        last = self._warned.get(key)
        if last is not None and now - last[0] < self._period:
            self._warned[key] = (last[0], last[1] + 1)
            return
        more = f" ({last[1]} more like it since the last report)" if last and last[1] else ""
        self._warned[key] = (now, 0)
        self.node.get_logger().warning(text + more)

    def _guard(self, what: str, handler: Callable, msg: Any) -> Any:
        """Run one callback and return its result (None on failure); a failure is counted by reason and logged
        (throttled), never raised: the node and its state survive any message."""
        try:
            self.received[what] += 1
            if not self.active:
                self.ignored["inactive"] += 1
                return None
            if not self.enabled and what in ("odometry", "landmarks"):
                self.ignored["disabled"] += 1
                return None
            self._window[what] += 1
            return handler(msg)
        except MessageError as err:
            self.rejections[err.reason] += 1
            self.rejections[f"{what}_total"] += 1
            self._window[("rejected", what, err.reason)] += 1
            if err.reason == "no_covariance":
                self._warn_no_covariance()
            else:
                self._warn(f"{what}:{err.reason}", f"rejected a {what} message: {err}")
        except Exception as err:  # a bug or an input nothing anticipated: keep running, keep the state
            self.rejections["exception"] += 1
            self.rejections[f"{what}_total"] += 1
            self._window[("rejected", what, "exception")] += 1
            self._warn(f"{what}:exception", f"error handling a {what} message: {type(err).__name__}: {err}")

    def _warn_no_covariance(self) -> None:
        """One warning per configuration: a driver that never fills in its covariance would otherwise repeat it
        forever; /diagnostics keeps reporting the rejections (rejected.no_covariance, and the status message)."""
        if self._no_covariance_warned:
            return
        self._no_covariance_warned = True
        self.node.get_logger().warning(
            f"odometry on {self.config.odom_topic} has no twist covariance (all zero, as many drivers send, or -1): "
            "every such message is rejected and no pose is published. Set the parameter twist_covariance to 6 "
            "variances (vx vy vz wx wy wz), e.g. twist_covariance: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]. "
            "(This warning is given once; /diagnostics counts rejected.no_covariance.)")

    def _check_stamp(self, stamp_ns: int) -> None:
        if stamp_ns <= 0:
            raise MessageError("bad_stamp", f"stamp {stamp_ns} ns is zero or negative")
        if self._max_future_ns:
            now = self._now_ns()
            if now > 0 and stamp_ns > now + self._max_future_ns:
                raise MessageError(
                    "future_stamp", f"stamped {(stamp_ns - now) * 1e-9:.3f} s after the node's clock")

    # --- inputs --------------------------------------------------------------------------------------------------
    def _on_input(self, what: str, data: bytes) -> None:
        """The callback of both sensor subscriptions: this message, then every message waiting on the odometry
        subscription and then on the landmark one, processed in stamp order (odometry first at equal stamps).

        Why: an executor hands over one message per "ready" event in the order the events came, and rclpy's
        EventsExecutor queues one event per message *received*, while each event takes the *oldest message
        still held*. Once the node is behind, the odometry history (keep-last) has dropped the messages whose
        events are still queued, so each odometry event takes a fresh message, whereas a landmark event, queued
        behind thousands of odometry events, takes its reading only when the newest odometry is already more than
        ``lag`` ahead: 73-80 % of the readings were dropped as too late at 2 kHz + 100 Hz. Taking everything
        that waits, odometry before landmarks, makes the order independent of the executor: a reading left in
        its queue was published after every odometry taken, so it can never be too late (for a publisher in
        stamp order). The queued events left behind then find nothing to take, which costs microseconds.

        When more than ``coalesce_odometry_after`` odometry messages waited (the node is behind), runs of
        consecutive odometry are merged into one prediction (:func:`coalesce_odometry`, counted as
        ``odometry_coalesced``): odometry is shed, never a landmark correction.
        """
        batch = self._batch
        if self._draining:  # not reached with rclpy's executors (a callback never runs inside another)
            batch.append((what, data))
            return
        self._draining = True
        try:
            batch.append((what, data))
            self._take_waiting(self._odom_sub, "odometry", batch)
            self._take_waiting(self._landmark_sub, "landmarks", batch)
            decode = {"odometry": self._on_odometry, "landmarks": self._on_landmarks}
            events = [e for e in (self._guard(w, decode[w], d) for w, d in batch) if e is not None]
            batch.clear()
            if len(events) > 1:
                events.sort(key=lambda e: (e.stamp_ns, type(e) is LandmarkEvent))  # stable: arrival order after
                n_odom = sum(1 for e in events if type(e) is OdometryEvent)
                if self._coalesce_after and n_odom > self._coalesce_after:
                    events, merged = coalesce_odometry(events, self._last_odom_stamp, self._noise)
                    if merged:
                        self.ignored["odometry_coalesced"] += merged
                        self._window["odometry_coalesced"] += merged
            for event in events:
                what = "odometry" if type(event) is OdometryEvent else "landmarks"
                try:
                    self._process(event)
                except Exception as err:  # as _guard: keep running, keep the state
                    self.rejections["exception"] += 1
                    self.rejections[f"{what}_total"] += 1
                    self._window[("rejected", what, "exception")] += 1
                    self._warn(f"{what}:exception", f"error handling a {what} message: {type(err).__name__}: {err}")
        finally:
            batch.clear()
            self._draining = False

    def _on_lost(self, what: str, info: Any) -> None:
        """The middleware's "message lost" event (samples that never reached the subscription's queue)."""
        try:
            n = int(info.total_count_change)
            self.ignored[f"{what}_lost"] += n
            self._warn(f"{what}:lost", f"{n} {what} message(s) lost before reaching the node (middleware)")
        except Exception:  # pragma: no cover - defensive
            pass

    @staticmethod
    def _take_waiting(sub: Any, what: str, out: list) -> None:
        """Append (what, raw bytes) of the messages waiting on ``sub`` (at most TAKE_LIMIT)."""
        try:
            with sub.handle:
                take, cls = sub.handle.take_message, sub.msg_type
                for _ in range(TAKE_LIMIT):
                    m = take(cls, True)
                    if m is None:
                        return
                    out.append((what, m[0]))
        except Exception:  # a subscription destroyed under us (cleanup): nothing more to take
            return

    def _on_odometry(self, data: bytes) -> OdometryEvent:
        r = self._decode_twist(data)
        cov = r.covariance
        if cov is None:
            raise MessageError("no_covariance", "odometry twist without covariance (set twist_covariance)")
        self._check_stamp(r.stamp_ns)
        if self._floor is not None:
            # as replay.read_bag: the decoder reuses one read-only array while the bytes repeat, floor it once
            if cov is not self._floored[0]:
                c = np.array(cov)
                c[np.diag_indices(6)] = np.maximum(np.diag(c), self._floor)
                c.setflags(write=False)
                self._floored = (cov, c)
            cov = self._floored[1]
        if self.tf_broadcaster is not None and self._odom_cls is Odometry:
            self._store_odom_pose(r.stamp_ns, odometry_pose_cdr(data))
        if self._last_twist_stamp is None or r.stamp_ns >= self._last_twist_stamp:
            self._last_twist = (r.twist, cov)
            self._last_twist_stamp = r.stamp_ns
        return OdometryEvent(r.stamp_ns, r.twist, cov)

    def _on_landmarks(self, data: bytes) -> LandmarkEvent:
        msg = _deserialize(data, PointCloud2)
        kind = "stereo" if is_stereo_cloud(msg) else "polar" if is_polar_cloud(msg) else "cartesian"
        if kind != self._cloud_kind:
            raise MessageError("wrong_cloud_kind", f"a {kind} cloud, but landmark_model is {self._cloud_kind}")
        if kind == "stereo":
            lm = stereo_landmarks_from_cloud(msg)
        else:
            lm = (polar_landmarks_from_cloud if kind == "polar" else landmarks_from_cloud)(msg, self._dim)
        if self._body_frames is not None and lm.frame_id not in self._body_frames:
            raise MessageError(
                "wrong_frame", f"cloud in frame {lm.frame_id!r}, not {self.config.base_link_frame!r}: set "
                "sensor_extrinsic (the base_link -> sensor pose)")
        self._check_stamp(lm.stamp_ns)
        return LandmarkEvent(lm.stamp_ns, lm.ids, lm.points, lm.covariances)

    def _process(self, event: Any) -> None:
        if self._waiting:
            if len(self._held) >= HELD_LIMIT:
                self._held.popleft()
                self.rejections["held_overflow"] += 1
            self._held.append(event)
            return
        # A landmark reading stamped after the newest odometry waits here for the odometry that covers it, and
        # goes to the Timeline just before that odometry: the order a bag's log has. Handing it over at once
        # would be equivalent for the filter, but would make its stamp the Timeline's newest, so that odometry
        # queued behind it (a busy executor serves the quiet landmark topic first) could look older than the
        # lag, i.e. like a backwards time jump, and reset the filter.
        stamp = event.stamp_ns
        last = self._last_odom_stamp
        if type(event) is LandmarkEvent:
            if last is not None and stamp > last:
                if len(self._early) >= HELD_LIMIT:
                    self._early.pop(0)
                    self.rejections["held_overflow"] += 1
                self._early.append(event)
                self._release_stale(stamp)
                return
            self._feed(event)
            return
        if self._early and (last is None or stamp > last):
            before = [e for e in self._early if e.stamp_ns < stamp]
            if before:
                self._early = [e for e in self._early if e.stamp_ns >= stamp]
                for e in sorted(before, key=lambda e: e.stamp_ns):
                    self._feed(e)
        if self._feed(event):
            self._last_odom_stamp = stamp
        elif last is None or stamp > last:
            self._last_odom_stamp = stamp
        if self._early:
            same = [e for e in self._early if e.stamp_ns == stamp]
            if same:
                self._early = [e for e in self._early if e.stamp_ns != stamp]
                for e in same:
                    self._feed(e)

    def _release_stale(self, newest: int) -> None:
        """Readings that waited longer than the lag for odometry: applied with the last twist held (as the
        Timeline does when odometry stops)."""
        cutoff = newest - self.timeline.lag_ns
        stale = [e for e in self._early if e.stamp_ns < cutoff]
        if stale:
            self._early = [e for e in self._early if e.stamp_ns >= cutoff]
            for e in stale:
                self._feed(e)
            out = self.timeline.flush()
            if out:
                self._emit(out)

    def _feed(self, event: Any) -> bool:
        """Give one event to the Timeline and publish what it produced; True if it reset the filter."""
        tl = self.timeline
        resets = tl.stats.resets
        out = tl.add(event)
        jumped = tl.stats.resets != resets
        if jumped:
            self._time_jumped(event.stamp_ns)
        if out:
            self._emit(out)
        return jumped

    def _time_jumped(self, stamp_ns: int) -> None:
        if self._early:  # readings from before the jump: their stamps are in the new timeline's future
            self.ignored["dropped_at_reset"] += len(self._early)
            self._early = []
        self._last_published = None
        self._last_twist_stamp = None
        keep = bisect.bisect_right(self._odom_pose_stamps, stamp_ns)
        del self._odom_poses[keep:]
        del self._odom_pose_stamps[keep:]
        # the Timeline has logged the jump (through _ForwardToRos) and counted it

    def _on_set_pose(self, data: bytes) -> None:
        cfg = self.config
        r = pose_from_message(_deserialize(data, PoseWithCovarianceStamped), cfg.group)
        if r.frame_id and r.frame_id != cfg.map_frame:
            raise MessageError("wrong_frame", f"pose in frame {r.frame_id!r}, expected {cfg.map_frame!r}")
        P = cfg.P0 if r.covariance is None else np.asarray(r.covariance)
        try:
            ESKF(r.pose, P)  # the filter's own check: finite, symmetric, positive semi-definite
        except ValueError as err:
            raise MessageError("bad_covariance", str(err)) from None
        self._build_filter(r.pose, P)
        self._waiting = False
        self._held.clear()
        self._drop_initial_pose_subscription()
        self.node.get_logger().info(f"pose set: {self._describe(r.pose)}")
        if self.enabled:
            stamp = r.stamp_ns if r.stamp_ns > 0 else self.node.get_clock().now().nanoseconds
            self._publish(stamp, r.pose, self.timeline.eskf.P)

    def _on_initial_pose(self, data: bytes) -> None:
        if not self._waiting:
            return
        r = pose_from_message(_deserialize(data, PoseStamped), self.config.group)
        if r.frame_id and r.frame_id != self.config.map_frame:
            raise MessageError("wrong_frame", f"pose in frame {r.frame_id!r}, expected {self.config.map_frame!r}")
        self._build_filter(r.pose, self.config.P0)
        self._waiting = False
        self._drop_initial_pose_subscription()
        held, self._held = self._held, collections.deque()
        self.node.get_logger().info(
            f"initial pose from {self.config.initial_pose_from_topic}: {self._describe(r.pose)}; "
            f"processing {len(held)} held message(s)")
        for event in held:
            try:
                self._process(event)
            except Exception as err:  # pragma: no cover - events were validated when received
                self.rejections["exception"] += 1
                self._warn("held", f"error applying a held message: {err}")

    def _drop_initial_pose_subscription(self) -> None:
        # a ground-truth topic keeps coming at the odometry rate: stop taking it once it has served
        sub, self._initial_pose_sub = self._initial_pose_sub, None
        if sub is not None:
            self._entities = [(d, e) for d, e in self._entities if e is not sub]
            self.node.destroy_subscription(sub)

    @staticmethod
    def _describe(X: Any) -> str:
        return "[" + ", ".join(f"{v:.4g}" for v in X.params.tolist()) + "]"

    # --- services ------------------------------------------------------------------------------------------------
    def reset(self, reason: str = "requested") -> None:
        """Back to the configured initial state (or waiting again for ``initial_pose_from_topic``)."""
        cfg = self.config
        self._build_filter(cfg.X0, cfg.P0)
        self.received["reset"] += 1
        self._last_twist = None
        self._last_twist_stamp = None
        self._odom_poses.clear()
        self._odom_pose_stamps.clear()
        self._held.clear()
        self._waiting = bool(cfg.initial_pose_from_topic)
        if self._waiting and self._initial_pose_sub is None:
            self._initial_pose_sub = self._subscribe_initial_pose()
        self.node.get_logger().warning(f"filter reset: {reason}")

    def _on_reset(self, request: Any, response: Any) -> Any:
        try:
            if self.config is None:
                response.success, response.message = False, "not configured"
                return response
            self.reset("~/reset service")
            response.success = True
            response.message = "filter reset to the initial state" + (
                f"; waiting for {self.config.initial_pose_from_topic}" if self._waiting else "")
        except Exception as err:  # pragma: no cover - defensive
            response.success, response.message = False, f"{type(err).__name__}: {err}"
        return response

    def set_enabled(self, enabled: bool) -> str:
        """Enable or disable processing; re-enabling restarts the clock from the current estimate (the odometry
        missed while disabled is not integrated)."""
        enabled = bool(enabled)
        if enabled == self.enabled:
            return f"already {'enabled' if enabled else 'disabled'}"
        if enabled and self.timeline is not None and not self._waiting:
            eskf = self.timeline.eskf
            self._build_filter(eskf.X, eskf.P)
            self._last_twist_stamp = None
        self.enabled = enabled
        self.node.get_logger().info("enabled" if enabled else "disabled: inputs are ignored until ~/enable")
        return "enabled" if enabled else "disabled"

    def _on_enable(self, request: Any, response: Any) -> Any:
        try:
            response.message = self.set_enabled(request.data)
            response.success = True
        except Exception as err:  # pragma: no cover - defensive
            response.success, response.message = False, f"{type(err).__name__}: {err}"
        return response

    # --- outputs -------------------------------------------------------------------------------------------------
    def _emit(self, out: list) -> None:
        nis = self._nis
        for e in out:
            if not e.revised:
                for c in e.corrections:
                    if c.accepted:
                        nis[0] += c.d2
                        nis[1] += 1
                        nis[2] += c.dof
        latest = out[-1]
        self._latest = latest
        if self.config.publish_rate > 0:
            return
        if self.config.publish_revisions:
            chosen = out
        else:
            last = self._last_published
            chosen = [e for e in out if not e.revised and (last is None or e.stamp_ns >= last)]
            if latest.revised and (not chosen or chosen[-1] is not latest):
                chosen.append(latest)
        for e in chosen:
            self._publish(e.stamp_ns, e.X, e.P)

    def _publish(self, stamp_ns: int, X: Any, P: Any, tf_stamp: Optional[int] = None) -> None:
        # Serialised straight into CDR templates (see _CdrWriter): building nested rclpy messages costs more than
        # the filter update itself, and the node must keep up with a bare node's message rate (make bench).
        # A topic nobody subscribes to is skipped (a volatile topic loses nothing by it).
        pose_wanted = self._pub_pose.get_subscription_count() > 0
        odom_wanted = self._pub_odom.get_subscription_count() > 0
        if pose_wanted or odom_wanted:
            pose7 = _pose7(X)
            cov = self._ros_covariance(X, P)
            if pose_wanted:
                self._pub_pose.publish(self._pose_writer.pose(stamp_ns, pose7, cov))
            if odom_wanted:
                if self._last_twist is not None and self._last_twist[0] is not self._odom_twist_source:
                    tw, tcov = self._last_twist
                    self._odom_twist_source = tw
                    self._odom_writer.set_twist(tw, tcov)
                self._pub_odom.publish(self._odom_writer.pose(stamp_ns, pose7, cov))
        self._last_published = stamp_ns
        self.published += 1
        self._window["published"] += 1
        if self.tf_broadcaster is not None:
            self._broadcast_tf(stamp_ns if tf_stamp is None else tf_stamp, X)

    def _ros_covariance(self, X: Any, P: Any) -> np.ndarray:
        """The ROS 36-entry covariance of (X, P) (``covariance.to_ros_covariance``; SE2 written out on floats)."""
        pv = self.config.planar_variance
        if not isinstance(X, SE2):
            return np.ascontiguousarray(to_ros_covariance(X, P, pv).reshape(36))
        _, _, c, s = X.params.tolist()
        (a, b, e), (_, d, f), (_, _, g) = np.asarray(P, dtype=np.float64).tolist()
        # C = J P Jᵀ with J = diag(R, 1) on rows/columns (x, y, rot_z); P rows (ρx, ρy, θ)
        xx = c * c * a - 2 * c * s * b + s * s * d
        yy = s * s * a + 2 * c * s * b + c * c * d
        xy = c * s * (a - d) + (c * c - s * s) * b
        xt = c * e - s * f
        yt = s * e + c * f
        out = self._cov_buffer
        out[0], out[1], out[5], out[6], out[7], out[11], out[30], out[31], out[35] = xx, xy, xt, xy, yy, yt, xt, yt, g
        out[14] = out[21] = out[28] = pv
        return out

    def _on_publish_timer(self) -> None:
        try:
            latest = self._latest
            if not (self.active and self.enabled) or latest is None or self._waiting:
                return
            now = self.node.get_clock().now().nanoseconds
            dt = (now - latest.stamp_ns) * 1e-9
            if dt > self.config.max_extrapolation:
                self.ignored["stale_estimate"] += 1
                self._warn("stale", f"no estimate for {dt:.2f} s (> max_extrapolation): not publishing")
                return
            X, P = latest.X, latest.P
            if dt > 0 and self._last_twist is not None:
                # A scratch filter: the prediction to now must not change the real one's state.
                scratch = make_eskf(X, P, gate_probability=None)
                scratch.predict_twist(self._last_twist[0], self._last_twist[1], dt,
                                      noise=self.config.noise, interval=dt)
                X, P = scratch.X, scratch.P
            self._publish(max(now, latest.stamp_ns), X, P, tf_stamp=latest.stamp_ns)
        except Exception as err:  # pragma: no cover - defensive
            self.rejections["exception"] += 1
            self._warn("timer", f"error in the publish timer: {type(err).__name__}: {err}")

    def _store_odom_pose(self, stamp_ns: int, pose7: tuple) -> None:
        entry = (stamp_ns, pose7)
        stamps = self._odom_pose_stamps
        if not stamps or stamp_ns > stamps[-1]:
            stamps.append(stamp_ns)
            self._odom_poses.append(entry)
        else:
            i = bisect.bisect_left(stamps, stamp_ns)
            if i < len(stamps) and stamps[i] == stamp_ns:
                self._odom_poses[i] = entry
            else:
                stamps.insert(i, stamp_ns)
                self._odom_poses.insert(i, entry)
        cutoff = stamps[-1] - self._odom_keep_ns
        if stamps[0] < cutoff:
            k = bisect.bisect_left(stamps, cutoff)
            del stamps[:k]
            del self._odom_poses[:k]

    def odom_pose_at(self, stamp_ns: int) -> Optional[SE3]:
        """odom_T_base at ``stamp_ns`` from the odometry messages' poses (interpolated between two), or None."""
        stamps = self._odom_pose_stamps
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return SE3(np.array(self._odom_poses[i][1]))
        if i == 0 or i == len(stamps):
            return None
        (t0, a), (t1, b) = self._odom_poses[i - 1], self._odom_poses[i]
        A, B = SE3(np.array(a)), SE3(np.array(b))
        return A.interpolate(B, (stamp_ns - t0) / (t1 - t0))

    def _broadcast_tf(self, stamp_ns: int, X: Any) -> None:
        try:
            odom_T_base = self.odom_pose_at(stamp_ns)
        except ValueError:  # the odometry message carried an invalid pose (its twist was fine)
            self.rejections["bad_odom_pose"] += 1
            return
        if odom_T_base is None:
            return
        T = map_to_odom(X, odom_T_base)
        x, y, z, qx, qy, qz, qw = T.params.tolist()
        msg = TransformStamped()
        msg.header = header_message(stamp_ns, self.config.map_frame, types=self._types)
        msg.child_frame_id = self.config.odom_frame
        msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = x, y, z
        r = msg.transform.rotation
        r.x, r.y, r.z, r.w = qx, qy, qz, qw
        self.tf_broadcaster.sendTransform(msg)

    def _publish_map(self) -> None:
        cfg = self.config
        stamp = self.node.get_clock().now().nanoseconds
        if self._map_messages is None:
            m = cfg.landmark_map
            self._map_messages = (
                landmark_map_cloud(m.ids, m.positions, stamp, cfg.map_frame, self._types),
                landmark_markers(m.ids, m.positions, stamp, cfg.map_frame, cfg.marker_scale, self._types))
        cloud, markers = self._map_messages
        # built once (the markers take milliseconds); a republication only restamps them
        now = time_message(stamp, self._types)
        cloud.header.stamp = now
        for marker in markers.markers:
            marker.header.stamp = now
        self._pub_map.publish(cloud)
        self._pub_markers.publish(markers)

    def _on_map_timer(self) -> None:
        # Transient local serves late TRANSIENT_LOCAL subscribers only; RViz2's displays subscribe VOLATILE by
        # default and would never see a map published once.
        try:
            if self.active:
                self._publish_map()
        except Exception as err:  # pragma: no cover - defensive
            self._warn("map", f"error republishing the map: {type(err).__name__}: {err}")

    # --- diagnostics ---------------------------------------------------------------------------------------------
    def diagnostics(self) -> DiagnosticStatus:
        """The node's state as one diagnostic_msgs/DiagnosticStatus (also sent on /diagnostics)."""
        now = self.node.get_clock().now().nanoseconds
        start, self._window_start = self._window_start, now
        span = (now - start) * 1e-9 if start is not None and now > start else None
        window, self._window = self._window, collections.Counter()

        def rate(key: str) -> float:
            return window[key] / span if span else 0.0

        c = self.counters
        values: list[tuple[str, Any]] = [
            ("enabled", self.enabled),
            ("active", self.active),
            ("waiting_for_initial_pose", self._waiting),
            ("odometry_rate_hz", rate("odometry")),
            ("landmarks_rate_hz", rate("landmarks")),
            ("publish_rate_hz", rate("published")),
            ("odometry_received", self.received["odometry"]),
            ("landmark_messages_received", self.received["landmarks"]),
            ("poses_published", self.published),
            ("landmarks_accepted", c.get("accepted", 0)),
            ("landmarks_gated", c.get("gated", 0)),
            ("landmarks_unknown_id", c.get("unknown_id", 0)),
            ("landmarks_invalid", c.get("invalid", 0)),
            ("late_reapplied", c.get("timeline_rewinds", 0)),
            ("dropped_too_late", c.get("timeline_too_late", 0)),
            ("odometry_coalesced", self.ignored["odometry_coalesced"]),
            ("odometry_lost", self.ignored["odometry_lost"]),
            ("landmark_messages_lost", self.ignored["landmarks_lost"]),
            ("extrapolated", c.get("timeline_extrapolated", 0)),
            ("invalid_odometry", c.get("timeline_invalid_odometry", 0)),
            ("invalid_predictions", c.get("invalid_predictions", 0)),
            ("time_jump_resets", c.get("timeline_resets", 0)),
            ("service_resets", self.received["reset"]),
            ("ignored_disabled", self.ignored["disabled"]),
            ("ignored_inactive", self.ignored["inactive"]),
            ("stale_not_published", self.ignored["stale_estimate"]),
            ("held_for_initial_pose", len(self._held)),
            ("waiting_for_odometry", len(self._early)),
            ("dropped_at_reset", self.ignored["dropped_at_reset"]),
            ("rejected_total", sum(v for k, v in self.rejections.items() if not k.endswith("_total"))),
        ]
        values += [(f"rejected.{k}", v) for k, v in sorted(self.rejections.items())]
        problems: list[tuple[int, str]] = []  # (level, text), all of them in the message, worst first
        cfg = self.config
        if self.timeline is not None:
            P = self.timeline.eskf.P
            X = self.timeline.eskf.X
            finite = bool(np.isfinite(P).all() and np.isfinite(X.params).all())
            sigma = math.sqrt(max(0.0, float(np.trace(P[:X.dim, :X.dim])))) if finite else float("nan")
            values += [
                ("covariance_trace", float(np.trace(P))),
                ("position_sigma_m", sigma),
                ("filter_time_s", (self.timeline.time_ns or 0) * 1e-9),
                ("pending", self.timeline.pending),
                ("history", self.timeline.history),
            ]
            if not finite:
                problems.append((DiagnosticStatus.ERROR, "the filter state or covariance is not finite"))
            elif cfg.max_position_sigma > 0 and sigma > cfg.max_position_sigma:
                problems.append((DiagnosticStatus.WARN, f"position sigma {sigma:.3g} m > max_position_sigma "
                                                        f"{cfg.max_position_sigma:g} m"))
        n = self._nis[1]
        values += [
            ("mean_nis", self._nis[0] / n if n else float("nan")),
            ("mean_nis_per_dof", self._nis[0] / self._nis[2] if n else float("nan")),
            ("nis_samples", n),
            ("tf_broadcast", self.tf_broadcaster is not None),
        ]
        period = f"{span:.3g} s" if span else "period"
        # Rejections in this window, by input and reason, with their rates: an input that arrives and is all
        # rejected is an ERROR (nothing is estimated from it), some rejected a WARN.
        rejected: dict[str, collections.Counter] = {}
        for key, count in window.items():
            if isinstance(key, tuple) and key[0] == "rejected":
                rejected.setdefault(key[1], collections.Counter())[key[2]] += count
        for what in sorted(rejected):
            reasons = rejected[what]
            total = sum(reasons.values())
            arrived = window[what]
            values += [(f"rejected_rate_hz.{what}.{r}", c / span if span else float("nan"))
                       for r, c in sorted(reasons.items())]
            detail = ", ".join(f"{r} {c / span:.3g}/s" if span else f"{r} {c}" for r, c in reasons.most_common())
            hint = " (no twist covariance: set twist_covariance)" if "no_covariance" in reasons else ""
            everything = total >= arrived and what in ("odometry", "landmarks")
            problems.append((DiagnosticStatus.ERROR if everything else DiagnosticStatus.WARN,
                             f"{'all ' if everything else ''}{total} of {arrived} {what} messages rejected "
                             f"in the last {period}: {detail}{hint}"))
        # Filter-side refusals in this window: readings all gated, unknown ids, data too late, bad odometry.
        delta = {k: v - self._counters_at_window.get(k, 0) for k, v in c.items()}
        self._counters_at_window = dict(c)
        for key, text in (("unknown_id", "landmark ids not in the map"), ("timeline_too_late", "dropped too late"),
                          ("timeline_invalid_odometry", "invalid odometry"), ("invalid", "invalid landmark readings")):
            if delta.get(key, 0) > 0:
                problems.append((DiagnosticStatus.WARN, f"{delta[key]} {text} in the last {period}"))
        if delta.get("gated", 0) > 0 and delta.get("accepted", 0) <= 0:
            problems.append((DiagnosticStatus.WARN,
                             f"every landmark update gated ({delta['gated']}) in the last {period}"))
        if not self.active:
            problems.append((DiagnosticStatus.WARN, "inactive"))
        elif not self.enabled:
            problems.append((DiagnosticStatus.WARN, "disabled"))
        elif self._waiting:
            problems.append((DiagnosticStatus.WARN, "waiting for the initial pose"))
        else:
            if span and window["odometry"] == 0:
                problems.append((DiagnosticStatus.WARN, "no odometry received"))
            if window["odometry_coalesced"]:
                problems.append((DiagnosticStatus.WARN, f"behind the inputs: {window['odometry_coalesced']} "
                                                        f"odometry messages merged into others in the last {period}"))
            # The last publication is known to the diagnostics period; sim time may jump back (a looping bag).
            if window["published"]:
                self._last_pose_at = now
            since = self._last_pose_at if self._last_pose_at is not None else self._activated_at
            if since is not None and now < since:
                self._last_pose_at = since = now
            silent = (now - since) * 1e-9 if since is not None and now > 0 else 0.0
            if cfg is not None and cfg.pose_timeout > 0 and silent > cfg.pose_timeout:
                problems.append((DiagnosticStatus.WARN, f"no pose published for {silent:.3g} s (pose_timeout "
                                                        f"{cfg.pose_timeout:g} s)"))
        if self.tf_problem is not None:
            problems.append((DiagnosticStatus.WARN, f"no TF map->odom: {self.tf_problem}"))
        problems.sort(key=lambda p: -_rank(p[0]))
        level = problems[0][0] if problems else DiagnosticStatus.OK
        summary = "; ".join(text for _, text in problems) if problems else "localising"
        status = DiagnosticStatus(level=level, name=f"{self.node.get_name()}: filter", message=summary,
                                  hardware_id=self.node.get_fully_qualified_name())
        status.values = [KeyValue(key=k, value=_format(v)) for k, v in values]
        return status

    def _on_diagnostics(self) -> None:
        try:
            msg = DiagnosticArray()
            msg.header = header_message(self.node.get_clock().now().nanoseconds, "", types=self._types)
            msg.status = [self.diagnostics()]
            self._pub_diag.publish(msg)
        except Exception as err:  # pragma: no cover - defensive
            self._warn("diagnostics", f"error in the diagnostics timer: {type(err).__name__}: {err}")


def _rank(level: Any) -> int:
    """A DiagnosticStatus level (a one-byte ``bytes`` in rclpy) as a number, OK < WARN < ERROR."""
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


def _format(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


# --------------------------------------------------------------------------------------------------------------
# The map as messages
# --------------------------------------------------------------------------------------------------------------
def landmark_markers(ids: Sequence[int], positions: np.ndarray, stamp_ns: int, frame_id: str, scale: float,
                     types: Optional[MessageTypes] = None) -> MarkerArray:
    """RViz/Foxglove markers: a DELETEALL (so a republished map replaces the old), one sphere list, one label
    per landmark."""
    types = types or MessageTypes.rclpy()
    header = header_message(stamp_ns, frame_id, types=types)
    pos = np.asarray(positions, dtype=np.float64)
    pts = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]) if len(p) > 2 else 0.0) for p in pos]
    clear = Marker(header=header, ns="landmarks", id=0, action=Marker.DELETEALL)
    spheres = Marker(header=header, ns="landmarks", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD, points=pts,
                     color=ColorRGBA(r=1.0, g=0.55, b=0.0, a=1.0))
    spheres.pose.orientation.w = 1.0
    spheres.scale.x = spheres.scale.y = spheres.scale.z = float(scale)
    markers = [clear, spheres]
    for lid, p in zip(np.asarray(ids).tolist(), pts):
        label = Marker(header=header, ns="landmark_ids", id=int(lid) % 2**31, type=Marker.TEXT_VIEW_FACING,
                       action=Marker.ADD, text=str(lid), color=ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0))
        label.pose.position = Point(x=p.x, y=p.y, z=p.z + float(scale))
        label.pose.orientation.w = 1.0
        label.scale.z = float(scale)
        markers.append(label)
    return MarkerArray(markers=markers)


# --------------------------------------------------------------------------------------------------------------
# Nodes
# --------------------------------------------------------------------------------------------------------------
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
        value = probe.declare_parameter(spec.name, spec.default, params_module._descriptor(spec)).value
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
    node = None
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
        if node is not None:
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
