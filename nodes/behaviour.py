"""The node's behaviour, on any rclpy node (plain or lifecycle): :class:`Localisation`.

The filter is ``lie_estimation.filter.assembly.make_filter`` (an ESKF inside a Timeline, the objects
``localisation replay`` uses) fed with the same events built by the same functions as ``replay.read_bag``, so the
live estimates equal the offline ones on the same bag. This class holds the state and its life cycle
(configure, activate, deactivate, cleanup); its parts are rooms of their own: inputs (:mod:`localisation.inputs`,
with the early readings of :mod:`localisation.early`), outputs and TF (:mod:`localisation.publishing`), the map
(:mod:`localisation.markers`), diagnostics (:mod:`localisation.diagnostics`) and the controls
(:mod:`localisation.services`) and live mapping (:mod:`localisation.mapping`).
"""

from __future__ import annotations

import collections
import logging
import time
from typing import Any, Callable, Optional

import numpy as np
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TwistStamped, TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, PointCloud2
from std_srvs.srv import SetBool, Trigger
from diagnostic_msgs.msg import DiagnosticArray
from visualization_msgs.msg import MarkerArray

from lie_estimation.filter.assembly import make_filter
from lie_estimation.filter.auto_start import AutoStartTimeline, make_auto_filter
from lie_estimation.filter.eskf import gate_threshold, measurement_dim
from lie_estimation.filter.timeline import Estimate, Timeline
from lie_estimation.io.cdr import TwistDecoder
from lie_estimation.io.messages import MessageTypes
from lie_estimation.sensors.base import landmark_model_class

from . import params as params_module
from .diagnostics import Diagnostics
from .early import EarlyReadings
from .global_start import GlobalStart
from .imu import ImuInput
from .inputs import HELD_LIMIT, InputHandling
from .mapping import LiveMapping
from .markers import MapPublishing
from .params import NodeConfig, ParameterError
from .paths import resolve_file
from .publishing import Publishing, RosCdrWriter
from .services import Control

__all__ = ["Localisation"]

_ODOM_CLASSES = {
    "nav_msgs/msg/Odometry": Odometry,
    "geometry_msgs/msg/TwistWithCovarianceStamped": TwistWithCovarianceStamped,
    "geometry_msgs/msg/TwistStamped": TwistStamped,
}


POSE_COMMAND_DEPTH = 100  # keep-last depth of initialpose_topic and ~/set_pose


def _qos(reliable: bool, depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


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


class Localisation(InputHandling, Publishing, MapPublishing, LiveMapping, Diagnostics, Control, GlobalStart,
                   ImuInput):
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

    def _build_filter(self, X0: Any, P0: Any, start_auto: bool = False) -> None:
        """A new filter at (X0, P0); with ``global_localisation`` the self-starting one, initialising
        (``start_auto``) or tracking from (X0, P0) at once (a pose set from outside), its lost detection kept."""
        cfg = self.config
        if self._auto and not start_auto and isinstance(self.timeline, AutoStartTimeline):
            self.timeline.set_pose(0, X0, P0)  # the search stops; counters carry over inside
        else:
            old = self.timeline
            if self.timeline is not None:
                self._counter_base.update(self.timeline.eskf.stats.as_dict())
                self._counter_base.update({f"timeline_{k}": v for k, v in self.timeline.stats.as_dict().items()})
            if self._auto and start_auto:
                self.timeline = make_auto_filter(cfg.group, cfg.replay_params, cfg.landmark_map, cfg.landmark_model)
            else:
                X0, P0, full = self._imu_split(X0, P0, start_auto)  # an IMU state: the pose, the rest kept
                self.timeline = make_filter(cfg.group, cfg.replay_params, cfg.landmark_map, X0, P0,
                                            model=cfg.landmark_model, imu_alignment=self._imu_alignment, monitor=True)
                if full is not None:
                    self.timeline = self._imu_restart(self.timeline, full)
                self._keep_map(old, X0, P0, fresh=start_auto)  # live mapping: ~/reset drops the mapped landmarks
        self._auto_status = self.auto_status
        self._latest = None
        self._last_published = None
        self._last_odom_stamp: Optional[int] = None  # newest odometry given to this Timeline
        self._early = EarlyReadings(HELD_LIMIT)  # landmark readings newer than it (see InputHandling._process)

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
        self._pose_writer = RosCdrWriter(PoseWithCovarianceStamped, cfg.map_frame)
        self._odom_writer = RosCdrWriter(Odometry, cfg.map_frame, cfg.base_link_frame)
        self._odom_twist_source: Any = None
        self._cov_buffer = np.zeros(36)
        self.enabled = bool(cfg.enabled)
        self._period = float(cfg.log_throttle_period)
        self._max_future_ns = int(round(cfg.max_future_stamp * 1e9))
        self._newest_stamp_ns = self._clock_seen_ns = 0  # the future-stamp check's references (inputs.py)
        clock = self.node.get_clock()
        handle = getattr(clock, "handle", None)
        # rclpy's Clock.now() builds a Time object (~6 µs); the handle's reading is the same number, 4x cheaper
        self._now_ns: Callable[[], int] = (
            (lambda: handle.get_now().nanoseconds) if handle is not None and hasattr(handle, "get_now")
            else (lambda: clock.now().nanoseconds))
        self._dim = cfg.landmark_map.dim
        # the field set the configured model reads: clouds of any other set are rejected (wrong_cloud_kind)
        self._cloud_kind = landmark_model_class(cfg.landmark_model).field_set
        floor = cfg.replay_params.twist_variance_floor
        self._floor = None if floor is None else np.asarray(floor, dtype=np.float64)
        self._floored: tuple = (None, None)
        # without an extrinsic, clouds must be in the body frame (as `localisation replay` requires)
        self._body_frames = None if cfg.sensor_extrinsic else {"", cfg.base_link_frame}
        self._auto = cfg.replay_params.initial_pose == "auto"
        self.timeline = None
        self._configure_imu(cfg)  # localisation.imu: before the filter, whose state it shapes
        self._build_filter(cfg.X0, cfg.P0, start_auto=True)
        # The gate's χ² quantile imports scipy on first use (~1 s): pay it now, not on the first landmark reading
        # while the odometry queue overflows behind it.
        gate_threshold(cfg.replay_params.gate_probability,
                       measurement_dim(self.timeline.eskf.landmark_model, cfg.landmark_map))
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
        # Every subscription takes the raw CDR bytes (see inputs.deserialize). Odometry is decoded by the same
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
        if self._imu_model is not None:  # the third sensor input (localisation.imu), drained by _on_input too
            self._coalesce_after = 0  # IMU readings are never merged: each one is a prediction of its own
            self._imu_sub = subscribe(Imu, cfg.imu_topic, "imu", None,
                                      _qos(cfg.input_qos == "reliable", cfg.imu_queue_depth), warn_qos=True)
        # Pose commands are rare but each one matters, and they wait behind the sensor inputs (which _on_input
        # drains first): a shallow history would overwrite commands sent in a burst while the node is busy.
        pose_qos = _qos(True, POSE_COMMAND_DEPTH)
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
        self._configure_mapping()  # ~/save_map, and with mapping the throttled map updates (localisation.mapping)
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
            + (f", waiting for the initial pose on {cfg.initial_pose_from_topic}" if self._waiting else "")
            + (", global localisation (initialising)" if self._auto else "")
            + (f", live mapping (max_landmarks {cfg.replay_params.max_landmarks})"
               if cfg.replay_params.mapping else "")
            + (f", IMU {cfg.imu_topic} (imu_model {self._imu_model})" if self._imu_model is not None else ""))
        if cfg.start_note:
            node.get_logger().warning(cfg.start_note)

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
