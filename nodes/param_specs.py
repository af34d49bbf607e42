"""The table of the ``localisation`` node's parameters: one :class:`Spec` per parameter, in declaration order.

The filter's parameters are :class:`~lie_estimation.filter.params.FilterParams` fields, taken from that table
(:func:`filter_spec`: the same doc line, default, choices and range as ``--params``); the node's own ones
(frames, topics, QoS, TF, diagnostics, ...) are written here in the same form. ``docs/node.md`` and
``config/localisation.yaml`` list the same parameters (tests keep them in step).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

from lie_estimation.filter.adaptation import ADAPTATION_KEYS
from lie_estimation.filter.params import FilterParams, schema
from lie_estimation.sensors.base import field_set_model_names
from lie_estimation.sensors.imu_orientation import ORIENTATION_REFERENCES

__all__ = ["ADAPTATION_KEYS", "Spec", "PARAMETERS", "SPECS", "ODOM_TYPES", "NOT_NODE_PARAMETERS", "IMU_FILTER_KEYS",
           "filter_spec", "node_form"]

ODOM_TYPES = {
    "nav_msgs/msg/Odometry": "nav_msgs/msg/Odometry",
    "Odometry": "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/TwistWithCovarianceStamped": "geometry_msgs/msg/TwistWithCovarianceStamped",
    "TwistWithCovarianceStamped": "geometry_msgs/msg/TwistWithCovarianceStamped",
    "geometry_msgs/msg/TwistStamped": "geometry_msgs/msg/TwistStamped",
    "TwistStamped": "geometry_msgs/msg/TwistStamped",
}
"""Accepted values of ``odom_type`` (full ROS names and short ones) -> the full message type name."""


@dataclasses.dataclass(frozen=True)
class Spec:
    """One parameter: ``kind`` is string, bool, int, double, int_array or double_array; ``low``/``high`` give
    the advertised range of a number (checked here too), ``choices`` the accepted strings. ``shared``: a field of
    :class:`~lie_estimation.filter.params.FilterParams` (:func:`filter_spec`), whose value the field's own rule
    checks (:func:`lie_estimation.filter.params.check_field`) once it is in the library's form."""

    name: str
    default: Any
    kind: str
    description: str
    low: Optional[float] = None
    high: Optional[float] = None
    choices: tuple = ()
    shared: bool = False


_SAME = object()


def node_form(value: Any) -> Any:
    """A FilterParams value as a ROS parameter holds it: None (off) is an empty array, a tuple a list."""
    if value is None:
        return []
    return list(value) if isinstance(value, tuple) else value


def filter_spec(name: str, kind: str, default: Any = _SAME) -> Spec:
    """The node parameter of the FilterParams field ``name``: its doc line, choices and range, and its default in
    the node's form (``default`` only where the node has no equivalent of the library's: ``mode`` None, "from
    the map", is se2)."""
    field = schema(FilterParams)[name]
    low, high = field.bounds if field.bounds is not None else (None, None)
    return Spec(name, node_form(field.default) if default is _SAME else default, kind, field.doc, low=low, high=high,
                choices=field.choices, shared=True)


PARAMETERS: tuple[Spec, ...] = (
    filter_spec("mode", "string", default="se2"),
    Spec("lifecycle", False, "bool", "run as a managed (lifecycle) node, starting unconfigured"),
    Spec("executor", "events", "string",
         "executor of `localisation node`: events (rclpy's C++ EventsExecutor: less Python per message) or "
         "single_threaded (rclpy's SingleThreadedExecutor)", choices=("events", "single_threaded")),
    Spec("enabled", True, "bool", "process inputs from the start (otherwise wait for ~/enable)"),
    Spec("map_frame", "map", "string", "frame of the landmark map, of the estimate and of every output"),
    Spec("odom_frame", "odom", "string", "odometry frame: TF map->odom is broadcast from map_frame to it"),
    Spec("base_link_frame", "base_link", "string", "body frame: child_frame_id of ~/odometry"),
    Spec("world_frame", "", "string", "robot_localization compatibility: empty or equal to map_frame"),
    Spec("odom_topic", "/odom", "string", "odometry input topic"),
    Spec("odom_type", "nav_msgs/msg/Odometry", "string",
         "odometry message type: nav_msgs/msg/Odometry, geometry_msgs/msg/TwistWithCovarianceStamped or "
         "geometry_msgs/msg/TwistStamped", choices=tuple(ODOM_TYPES)),
    Spec("landmarks_topic", "/landmarks", "string", "landmark readings (sensor_msgs/PointCloud2, docs/bag_schema.md)"),
    Spec("initialpose_topic", "/initialpose", "string",
         "geometry_msgs/PoseWithCovarianceStamped that re-initialises the filter (RViz 2D Pose Estimate); "
         "empty for none"),
    Spec("initial_pose_from_topic", "", "string",
         "geometry_msgs/PoseStamped topic whose first message is the initial pose (inputs are held until it "
         "arrives); empty for none"),
    Spec("global_localisation", True, "bool",
         "with no initial_pose and no initial_pose_from_topic: find the pose from the landmark readings (nothing is "
         "published until it is found; diagnostics initialising/tracking/lost) and relocalise when lost; by default "
         "a map too small for a fix starts at the identity with a warning, given true it is an error; false: start "
         "at the identity"),
    Spec("landmark_map_file", "", "string",
         "landmark map YAML: package://<pkg>/<path>, absolute, or relative (to the working directory, then to "
         "share/localisation); empty to use landmarks.ids/landmarks.positions"),
    Spec("landmarks.ids", [], "int_array", "inline landmark map: the ids"),
    Spec("landmarks.positions", [], "double_array",
         "inline landmark map: positions, flat, 2 (se2) or 3 (se3) numbers per id"),
    filter_spec("initial_pose", "double_array"),  # null, "auto where possible": []
    filter_spec("initial_sigma", "double_array"),
    filter_spec("noise", "string"),
    filter_spec("twist_covariance", "double_array"),
    filter_spec("twist_variance_floor", "double_array"),
    Spec("landmark_model", "cartesian", "string",
         "landmark clouds: cartesian (x, y, z fields), polar (range, bearing, elevation fields) or stereo "
         "(ul, vl, ur, vr pixel fields; needs stereo_camera and an SE3 map)",
         choices=field_set_model_names()),
    filter_spec("stereo_camera", "double_array"),
    filter_spec("gate_probability", "double"),
    filter_spec("lag", "double"),
    filter_spec("noise_adaptation", "string"),
    filter_spec("noise_adaptation_window", "int"),
    filter_spec("odometry_noise_scale", "double"),
    filter_spec("landmark_noise_scale", "double"),
    filter_spec("sensor_extrinsic", "double_array"),
    # live mapping (localisation.mapping, docs/node.md "Live mapping", docs/mapping.md)
    filter_spec("mapping", "bool"),
    filter_spec("max_landmarks", "int"),
    filter_spec("mapping_min_separation", "double"),
    Spec("map_output_file", "", "string",
         "where ~/save_map writes the map (known and mapped landmarks, YAML with covariance and readings), "
         "atomically; absolute or relative to the working directory; empty: ~/save_map refuses"),
    Spec("publish_rate", 0.0, "double",
         "0: publish every update; > 0: publish at this rate (Hz), predicted to the current ROS time",
         low=0.0, high=1000.0),
    Spec("max_extrapolation", 1.0, "double",
         "publish_rate > 0: longest prediction (s) past the last estimate; staler estimates are not published",
         low=0.0, high=3600.0),
    Spec("publish_revisions", False, "bool",
         "also publish estimates recomputed after a late message (stamps may then repeat or go back)"),
    Spec("publish_tf", True, "bool", "broadcast TF map->odom (needs tf2_ros and nav_msgs/Odometry input)"),
    Spec("require_tf", False, "bool",
         "with publish_tf: stop (exit 2 / failed configure) when TF map->odom cannot be broadcast, instead of "
         "running on with a warning and a WARN diagnostic"),
    Spec("map_republish_period", 2.0, "double",
         "seconds between republications of ~/landmark_map and ~/landmark_markers (for late VOLATILE "
         "subscribers such as RViz2's default displays); 0: only once, on activation (still transient local)",
         low=0.0, high=3600.0),
    Spec("planar_variance", 0.0, "double", "se2: variance of z, rot_x, rot_y in the published ROS covariances",
         low=0.0, high=1e12),
    Spec("input_qos", "sensor_data", "string", "QoS of the inputs: sensor_data (best effort) or reliable",
         choices=("sensor_data", "reliable")),
    Spec("input_queue_depth", 100, "int", "keep-last depth of the odometry and pose input subscriptions",
         low=1, high=100000),
    Spec("landmarks_queue_depth", 1000, "int",
         "keep-last depth of the landmark subscription: the readings that wait through a stall of the node "
         "(1000 = 10 s at 100 Hz)", low=1, high=100000),
    Spec("coalesce_odometry_after", 20, "int",
         "when more odometry messages than this wait at once (the node is behind), consecutive ones are merged "
         "into one prediction (odometry is shed, never landmark readings); 0 never merges", low=0, high=100000),
    Spec("output_queue_depth", 100, "int", "keep-last depth of the outputs (reliable)", low=1, high=100000),
    Spec("diagnostics_period", 1.0, "double", "seconds between /diagnostics messages; 0 for none",
         low=0.0, high=3600.0),
    Spec("pose_timeout", 2.0, "double",
         "diagnostics go WARN when no pose has been published for this many seconds while active; 0 disables",
         low=0.0, high=3600.0),
    Spec("max_position_sigma", 10.0, "double",
         "diagnostics go WARN when the position standard deviation exceeds this (m); 0 disables",
         low=0.0, high=1e9),
    Spec("max_future_stamp", 1.0, "double",
         "reject inputs stamped more than this many seconds after both the node's clock and the newest input "
         "(a sim clock lags the inputs of a fast bag); 0 disables the check",
         low=0.0, high=1e9),
    Spec("marker_scale", 0.3, "double", "diameter (m) of the landmark spheres in ~/landmark_markers",
         low=0.0, high=1000.0),
    Spec("log_throttle_period", 5.0, "double", "seconds between repeated warnings of one kind",
         low=0.0, high=3600.0),
    # --- the IMU input (issue 17; localisation/imu.py, docs/node.md "IMU") ---
    Spec("imu_topic", "/imu", "string", "sensor_msgs/Imu input topic (QoS input_qos); subscribed only with imu_model"),
    Spec("imu_queue_depth", 2000, "int", "keep-last depth of the IMU subscription (2000 = 2 s at 1 kHz)",
         low=1, high=100000),
    filter_spec("imu_model", "string", default=""),  # the library's null (off) is the node's empty string
    *(filter_spec(name, "double") for name in (
        "imu_gyro_noise_density", "imu_accel_noise_density", "imu_gyro_bias_density", "imu_accel_bias_density",
        "imu_gyro_bias_sigma", "imu_accel_bias_sigma", "imu_velocity_sigma", "imu_gravity")),
    filter_spec("imu_extrinsic", "double_array"),
    *(filter_spec(name, "double") for name in ("imu_max_gap", "imu_gyro_limit", "imu_accel_limit")),
    filter_spec("imu_static_alignment", "bool"),
    Spec("imu_orientation_reference", "none", "string",
         "imu: none (a message's orientation is not used, counted) or roll_pitch (its roll and pitch are absolute "
         "measurements at its stamp)", choices=ORIENTATION_REFERENCES),
    Spec("imu_orientation_sigma", 0.0, "double",
         "roll_pitch: sigma (rad) of roll and pitch for a message whose orientation covariance is all zero; 0: such "
         "a message's orientation is not used (counted)", low=0.0, high=10.0),
)


SPECS = {s.name: s for s in PARAMETERS}
"""The specs by name."""

IMU_FILTER_KEYS = tuple(s.name for s in PARAMETERS if s.shared and s.name.startswith("imu_"))
"""The FilterParams fields of the IMU (``imu_model`` and the ``imu_*`` keys): node parameters since issue 17."""

NOT_NODE_PARAMETERS = ("odometry_calibration", "odometry_calibration_density", "sensor_offset_sigma",
                       "sensor_delay_sigma", "range_bias_sigma", "twist_bias_sigma", "twist_bias_density",
                       "sensor_pose_sigma", "sensor_pose_tau",
                       )
"""The FilterParams fields the node does not have: it runs the plain model (its outputs, the publish-rate
prediction and ``~/set_pose`` assume the state is the pose alone; docs/eskf.md, docs/node.md)."""
