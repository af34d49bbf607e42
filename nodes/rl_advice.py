"""robot_localization's parameters as this node reads them: for each of its keys the equivalent here, or why there
is none (:func:`robot_localization_advice`, used by ``params.unknown_parameters`` to warn about a key the node was given
and does not have). The migration guide in ``docs/node.md`` lists the same keys (a test keeps them in step)."""

from __future__ import annotations

import re
from typing import Optional

__all__ = ["RL_KEYS", "RL_SENSOR_SUFFIXES", "robot_localization_advice"]

_RL_SENSOR = re.compile(r"(odom|twist|imu|pose)(\d+)(_.+)?")

RL_KEYS = {
    # robot_localization's ekf/ukf node parameters (its doc/state_estimation_nodes.rst and params/ekf.yaml)
    "frequency": "use publish_rate (Hz; 0, the default, publishes on every update)",
    "sensor_timeout": "not supported: the filter predicts with every odometry message, and publish_rate > 0 "
                      "with max_extrapolation predicts between them",
    "two_d_mode": "use mode (two_d_mode: true -> mode: se2, a true SE(2) filter; false -> mode: se3)",
    "transform_time_offset": "not supported: TF map->odom is stamped with the estimate's own stamp",
    "transform_timeout": "not needed: odom->base_link is read from the odometry messages, not looked up in TF",
    "print_diagnostics": "use diagnostics_period (seconds; 0 switches /diagnostics off)",
    "debug": "not supported: use --ros-args --log-level debug and /diagnostics",
    "debug_out_file": "not supported: use --ros-args --log-level debug and /diagnostics",
    "permit_corrected_publication": "use publish_revisions",
    "publish_acceleration": "not supported: the state has no acceleration",
    "smooth_lagged_data": "always on: late data within lag seconds is re-applied in stamp order",
    "history_length": "use lag (seconds)",
    "reset_on_time_jump": "always on: a backwards time jump resets the filter (time_jump_resets in /diagnostics)",
    "predict_to_current_time": "use publish_rate > 0 (each pose is predicted to the current ROS time)",
    "process_noise_covariance": "not supported: the odometry twist covariance is the process noise "
                                "(twist_covariance fills in a missing one, twist_variance_floor bounds it)",
    "dynamic_process_noise_covariance": "not supported: the odometry twist covariance is the process noise",
    "initial_estimate_covariance": "use initial_sigma (standard deviations in tangent order, not variances)",
    "initial_state": "use initial_pose ([x, y, theta] in mode se2, [x, y, z, qx, qy, qz, qw] in mode se3)",
    "disabled_at_startup": "use enabled: false (and the ~/enable service)",
    "use_control": "not supported: no control input; the odometry twist drives the prediction",
    "stamped_control": "not supported: no control input",
    "control_timeout": "not supported: no control input",
    "control_config": "not supported: no control input",
    "acceleration_limits": "not supported: no control input",
    "deceleration_limits": "not supported: no control input",
    "acceleration_gains": "not supported: no control input",
    "deceleration_gains": "not supported: no control input",
    "gravitational_acceleration": "use imu_gravity (m/s^2 along -z of map_frame; with imu_model)",
    "tf_prefix": "not supported: give the full frame ids (map_frame, odom_frame, base_link_frame)",
    "base_link_frame_output": "not supported: ~/odometry's child_frame_id is base_link_frame",
    "alpha": "not applicable: this node is an error-state Kalman filter, not robot_localization's UKF",
    "beta": "not applicable: this node is an error-state Kalman filter, not robot_localization's UKF",
    "kappa": "not applicable: this node is an error-state Kalman filter, not robot_localization's UKF",
}

RL_SENSOR_SUFFIXES = {
    "_config": "not needed: the whole body twist is used (mode se2: vx, vy, wz); the pose is never fused",
    "_differential": "not supported: only the odometry twist is fused (its pose is used for TF only)",
    "_relative": "not supported: only the odometry twist is fused (its pose is used for TF only)",
    "_queue_size": "use input_queue_depth",
    "_nodelay": "not applicable in ROS 2 (QoS: input_qos)",
    "_rejection_threshold": "use gate_probability (a chi-square probability for the landmark updates, not a "
                            "Mahalanobis distance)",
    "_pose_rejection_threshold": "use gate_probability (a chi-square probability for the landmark updates, not a "
                                 "Mahalanobis distance)",
    "_twist_rejection_threshold": "not supported: odometry twists are not gated",
    "_angular_velocity_rejection_threshold": "use imu_gyro_limit (a saturation limit in rad/s, not a Mahalanobis "
                                             "distance)",
    "_linear_acceleration_rejection_threshold": "use imu_accel_limit (a saturation limit in m/s^2, not a "
                                                "Mahalanobis distance)",
    "_remove_gravitational_acceleration": "not needed: the IMU model takes the specific force, gravity "
                                          "included (imu_gravity)",
    "_pose_use_child_frame": "not supported: the odometry pose is used for TF only",
}


def robot_localization_advice(name: str) -> Optional[str]:
    """What to use instead of robot_localization's parameter ``name`` (or that it is not supported); None for a
    name robot_localization does not have."""
    if name in RL_KEYS:
        return RL_KEYS[name]
    m = _RL_SENSOR.fullmatch(name)
    if m is None:
        return None
    kind, index, suffix = m.groups()
    if suffix is not None:
        return RL_SENSOR_SUFFIXES.get(suffix)
    if kind == "odom":
        return ("use odom_topic (one odometry input: its twist is fused, its pose used for TF only)" if index == "0"
                else "not supported: one odometry input (odom_topic)")
    if kind == "twist":
        return ("use odom_topic with odom_type: geometry_msgs/msg/TwistWithCovarianceStamped" if index == "0"
                else "not supported: one odometry input (odom_topic)")
    if kind == "imu":
        return ("use imu_topic (one IMU input, read with imu_model: imu in mode se3, gyro_odometry in se2)"
                if index == "0" else "not supported: one IMU input (imu_topic)")
    return ("not supported yet: no absolute pose input; landmark readings (landmarks_topic) correct the "
            "estimate, ~/set_pose and initialpose_topic re-initialise it")
