"""The parameters of a replay or smoothing run: :class:`ReplayParams` = the filter's (:class:`FilterParams`) + the
bag's topics + the evaluation, flat (the ``--params`` YAML keys are the field names, all in one mapping).

The filter fields, their defaults, rules and doc lines are :mod:`lie_estimation.filter.params`' table; this module
adds the fields only a run over a bag has, in the same form.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Optional

from ..eval.metrics import ALIGNMENTS
from ..filter.params import FilterParams, ParameterValueError, bad, param_field, scalar
from ..io import bagio
from ..sensors.imu_orientation import ORIENTATION_REFERENCES

__all__ = ["ReplayParams", "ParameterValueError", "InputMismatchError"]


class InputMismatchError(ValueError):
    """Inputs that do not belong together (a map of another dimension than the bag's clouds, say): a usage error."""


def _topic(name: str, value: Any, mode: Optional[str]) -> None:
    if not isinstance(value, str) or not value.strip() or value.strip() != value:
        raise bad(name, "a topic name", value)


@dataclasses.dataclass(frozen=True)
class ReplayParams(FilterParams):
    """Filter and evaluation parameters of a replay (YAML keys are the field names).

    The filter's fields are :class:`~lie_estimation.filter.params.FilterParams`' (see there); every field is
    checked on construction, by the same rules as the node's parameters of the same name, and a bad value raises
    :class:`ParameterValueError` naming the key. :meth:`from_yaml` reads the file with
    :mod:`lie_estimation.io.yamlio` (YAML 1.2 numbers such as ``1e-4``).

    odom_topic, landmarks_topic, ground_truth_topic, imu_topic: the schema's topics (``docs/bag_schema.md``; the
    IMU topic is read only with ``imu_model``).
    imu_orientation_reference: with ``imu_model: imu``, ``none`` (default: a message's orientation is not used;
        the messages that carry one are counted and a note says so) or ``roll_pitch`` (its roll and pitch are
        absolute measurements, applied at the message's stamp; yaw is not used; docs/eskf.md "IMU").
    imu_orientation_sigma: with ``roll_pitch``, σ (rad) of roll and pitch for a message whose orientation
        covariance is all zero ("unknown"); ``null``: such a message's orientation is not used (counted).
    max_dt, rpe_distance, alignment: evaluation, see ``docs/metrics.md``.
    """

    odom_topic: str = param_field(bagio.ODOM_TOPIC, _topic, "odometry topic of the bag")
    landmarks_topic: str = param_field(bagio.LANDMARKS_TOPIC, _topic, "landmark readings topic of the bag")
    ground_truth_topic: str = param_field(bagio.GROUND_TRUTH_TOPIC, _topic, "ground-truth poses topic of the bag")
    imu_topic: str = param_field("/imu", _topic, "sensor_msgs/Imu topic of the bag (read with imu_model)")
    imu_orientation_reference: str = param_field(  # issue 17: pipelines/imu_inputs.py, filter/imu_orientation.py
        "none", None, "imu: none (a message's orientation is not used, counted) or roll_pitch (its roll and pitch "
        "are absolute measurements at its stamp)", choices=ORIENTATION_REFERENCES)
    imu_orientation_sigma: Optional[float] = param_field(
        None, lambda n, v, m: scalar(n, v, "an angle > 0 [rad]", 0.0, open_low=True, optional=True),
        "roll_pitch: sigma (rad) of roll and pitch for a message whose orientation covariance is all zero; null: "
        "such a message's orientation is not used (counted)")
    max_dt: float = param_field(0.2, lambda n, v, m: scalar(n, v, "a number of seconds > 0", 0.0, open_low=True),
                           "evaluation: longest gap (s) between an estimate and its ground-truth pose")
    rpe_distance: float = param_field(1.0, lambda n, v, m: scalar(n, v, "a distance > 0 [m]", 0.0, open_low=True),
                                 "evaluation: distance (m) of the relative pose error pairs")
    alignment: str = param_field("none", None, "evaluation: alignment of the estimate to the ground truth before the "
                                 "errors", choices=ALIGNMENTS)

    CHECK_ORDER: ClassVar[tuple] = (
        "mode", "odom_topic", "landmarks_topic", "ground_truth_topic", "noise", "twist_covariance",
        "twist_variance_floor", "gate_probability", "lag", "initial_pose", "initial_sigma", "sensor_extrinsic",
        "max_dt", "rpe_distance", "alignment", "odometry_calibration", "odometry_calibration_density",
        "sensor_offset_sigma", "sensor_delay_sigma", "range_bias_sigma", "twist_bias_sigma", "twist_bias_density",
        "sensor_pose_sigma", "sensor_pose_tau", "stereo_camera",
        "imu_topic", "imu_orientation_reference", "imu_orientation_sigma",
        "imu_model", "imu_gyro_noise_density", "imu_accel_noise_density", "imu_gyro_bias_density",
        "imu_accel_bias_density", "imu_gyro_bias_sigma", "imu_accel_bias_sigma", "imu_velocity_sigma", "imu_gravity",
        "imu_extrinsic", "imu_max_gap", "imu_gyro_limit", "imu_accel_limit", "imu_static_alignment",
        "mapping", "max_landmarks", "mapping_min_separation",
        "noise_adaptation", "noise_adaptation_window", "odometry_noise_scale", "landmark_noise_scale")
    """The order the fields were always checked in (the first bad one is reported)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.imu_orientation_reference != "none" and self.imu_model != "imu":
            raise ParameterValueError("imu_orientation_reference", "roll_pitch needs imu_model imu")

    def filter_params(self) -> FilterParams:
        """The filter's part alone."""
        return FilterParams(**{f.name: getattr(self, f.name) for f in dataclasses.fields(FilterParams)})
