"""The filter assembly: an ESKF inside its Timeline, built from filter parameters and a landmark-model *name*.

The replay (:mod:`lie_estimation.pipelines.replay`), the smoother's initial run and the live node build their filter
here, so that all three run the same one. The parameters are read as attributes (``params.noise``,
``params.gate_probability``, ``params.sensor_extrinsic``, ...: the fields of
:class:`~lie_estimation.filter.params.FilterParams`), never by their class. Two names choose the models:

* the landmark model: the name the caller passes, the model registered for the readings' PointCloud2 field set
  (:func:`lie_estimation.sensors.base.model_for_field_set`: ``cartesian``, ``polar``, ``stereo`` or a plug-in's),
  built by its ``from_params``;
* the process model: :func:`process_name` of the parameters, as before: ``odometry_calibration`` with any
  self-calibration key (``params.calibrated``), ``biased_twist`` with ``twist_bias_sigma``, else ``twist``; the
  IMU models ``imu`` / ``gyro_odometry`` with ``imu_model`` (:func:`~lie_estimation.filter.imu.imu_filter_parts`);
  and the
  ``sensor_pose_offset`` wrapper of both models with ``sensor_pose_sigma``.

The state grows with the augmentations: Bundle(pose, calibration blocks...) or Bundle(pose, twist bias), and the
sensor-pose offset block last; the pose is always block 0.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import numpy as np

from ..lie.bundle import Bundle
from ..lie.rn import Rn
from ..sensors.base import landmark_model_class
from ..sensors.calibrated import CalibratedPolarLandmarkModel
from ..sensors.cartesian import CartesianLandmarkModel
from ..sensors.polar import BiasedPolarLandmarkModel
from ..sensors.sensor_offset import SensorPoseOffsetModel
from .adaptation import adaptation_options
from .calibration import CALIBRATION_NAMES, OdometryCalibrationModel
from .factory import make_eskf
from .imu import imu_filter_parts
from .imu_orientation import orientation_model, orientation_timeline
from .mapping import mapping_filter
from .params import IMU_MODELS, pose_element
from .process import BiasedTwistModel, BodyTwistModel, process_model_class
from .sensor_offset import GaussMarkovOffsetProcess, augment_state
from .timeline import Estimate, Timeline

__all__ = ["make_filter", "process_name", "sensor_pose_parts", "twist_bias_parts",
           "calibrated_filter_parts", "calibration_estimate"]


def process_name(params: Any) -> str:
    """The registered name of the process model the parameters ask for (module docstring)."""
    if getattr(params, "imu_model", None) is not None:  # the IMU models (filter/imu.py)
        return params.imu_model
    if params.calibrated:
        return "odometry_calibration"
    return "biased_twist" if params.twist_bias_sigma is not None else "twist"


def make_filter(group: type, params: Any, landmark_map: Any, X0: Any, P0: np.ndarray,
                callback: Optional[Callable[[Estimate], None]] = None, *, model: str = "cartesian",
                imu_alignment: Any = None, monitor: bool = False) -> Timeline:
    """The ESKF inside its Timeline, configured from the parameters; the live node builds the same.

    ``model`` is the registered name of the landmark model (:mod:`lie_estimation.sensors.base`), the one for the
    landmark clouds' field set: ``cartesian`` (the default), ``polar`` (native range-bearing(-elevation)),
    ``stereo`` (pixel quadruples; ``params.stereo_camera`` required, 4 numbers per landmark) or a plug-in's. With
    any self-calibration parameter set (``params.calibrated``) the state is ``Bundle(pose, calibration
    blocks...)`` (:func:`calibrated_filter_parts`); the pose is block 0. ``sensor_pose_sigma`` appends the
    Gauss-Markov sensor-pose block last, to any of these states (:mod:`lie_estimation.filter.sensor_offset`).
    ``imu_alignment``: a :class:`~lie_estimation.filter.imu.StaticAlignment` for ``imu_model: imu``.
    ``noise_adaptation`` and the noise scales (:mod:`lie_estimation.filter.adaptation`), or ``monitor`` (the
    innovation whiteness monitor of replay and node), make the filter the adaptive subclass.
    """
    extrinsic = pose_element(group, params.sensor_extrinsic, "sensor_extrinsic")
    landmark_model = landmark_model_class(model).from_params(group, params, landmark_map, extrinsic)
    if getattr(params, "mapping", False):  # live mapping: the state grows with the landmarks (filter/mapping.py)
        return Timeline(mapping_filter(params, X0, P0, landmark_model, landmark_map), landmark_map,
                        lag=params.lag, noise=params.noise, callback=callback)
    process: Any = None
    name = process_name(params)
    if name == "odometry_calibration":
        X0, P0, process, landmark_model = calibrated_filter_parts(group, params, landmark_map, X0, P0, extrinsic,
                                                                  landmark_model)
    elif name == "biased_twist":
        X0, P0, process = twist_bias_parts(group, params, X0, P0)
    elif name in IMU_MODELS:
        X0, P0, process = imu_filter_parts(group, params, X0, P0, imu_alignment)
    if params.sensor_pose_sigma is not None:
        X0, P0, process, landmark_model = sensor_pose_parts(group, params, X0, P0, process, landmark_model)
    eskf = make_eskf(X0, P0, gate_probability=params.gate_probability, landmark_model=landmark_model,
                     process_model=process, adaptation=adaptation_options(params), whiteness=monitor)
    timeline = Timeline(eskf, landmark_map, lag=params.lag, noise=params.noise, callback=callback)
    reference = orientation_model(params)  # imu_orientation_reference: roll_pitch (filter/imu_orientation.py)
    return timeline if reference is None else orientation_timeline(timeline, reference)


def sensor_pose_parts(group: type, params: Any, X0: Any, P0: np.ndarray, process: Any, model: Any) -> tuple:
    """The state, covariance and models with the Gauss-Markov sensor-pose offset block appended (the pose stays
    block 0; :mod:`lie_estimation.filter.sensor_offset`)."""
    sigma = np.asarray(params.sensor_pose_sigma, dtype=np.float64).reshape(-1)
    if sigma.size not in (1, group.DoF):
        raise ValueError(f"sensor_pose_sigma must be 1 or {group.DoF} numbers for {group.__name__} (tangent order)")
    X0, P0, block = augment_state(X0, P0, sigma)
    process = process_model_class("sensor_pose_offset")(
        BodyTwistModel() if process is None else process, np.broadcast_to(sigma, (group.DoF,)),
        float(params.sensor_pose_tau), block=block)
    model = SensorPoseOffsetModel(CartesianLandmarkModel() if model is None else model, block=block)
    return X0, P0, process, model


def twist_bias_parts(group: type, params: Any, X0: Any, P0: np.ndarray) -> tuple:
    """(Bundle(pose, Rn.of(DoF) twist bias), P0, BiasedTwistModel) from ``twist_bias_sigma`` / ``_density``."""
    k = group.DoF
    sig = np.asarray(params.twist_bias_sigma, dtype=np.float64).reshape(-1)
    dens = np.asarray(params.twist_bias_density, dtype=np.float64).reshape(-1)
    for name, v in (("twist_bias_sigma", sig), ("twist_bias_density", dens)):
        if v.size not in (1, k):
            raise ValueError(f"{name} must be 1 or {k} numbers for {group.__name__}")
    P = np.zeros((2 * k, 2 * k))
    P[:k, :k] = P0
    P[k:, k:] = np.diag(np.broadcast_to(sig, (k,)) ** 2)  # a zero σ keeps that axis at 0 (and its P row at 0)
    process = process_model_class("biased_twist")(np.broadcast_to(dens, (k,)).copy())
    return Bundle(X0, Rn(np.zeros(k))), P, process


def calibrated_filter_parts(group: type, params: Any, landmark_map: Any, X0: Any, P0: np.ndarray,
                            extrinsic: Any, base_model: Any) -> tuple:
    """(X0, P0, process model, landmark model) of the self-calibrating filter (``docs/eskf.md``).

    ``base_model`` is the landmark model of the readings' field set (:func:`make_filter`): its field set selects the
    calibrated model's measurement function, the polar one for ``polar``, the stereo projection
    (:meth:`~lie_estimation.sensors.stereo.StereoLandmarkModel.project`) for ``stereo``, the point itself for
    ``cartesian``; other models have no calibrated form (ValueError).

    The state is Bundle(pose, Rn.of(5) odometry calibration[, Rn.of(dim) sensor offset][, Rn.of(1) sensor
    delay, Rn.of(pose DoF) twist error of the current odometry interval][, Rn.of(m) range biases]), with
    block-diagonal prior covariance from the parameters. The odometry block
    is always there (zero prior and zero density when ``odometry_calibration`` is null: the plain body-twist model)
    because the delay needs the motion model's twist.
    """
    field_set = base_model.field_set
    if field_set not in ("cartesian", "polar", "stereo"):
        raise ValueError(f"self-calibration supports the cartesian, polar and stereo landmark models, not "
                         f"{base_model.name!r}")
    polar = field_set == "polar"
    stereo_model = base_model if field_set == "stereo" else None
    nc = len(CALIBRATION_NAMES)
    if (not polar or stereo_model is not None) and params.range_bias_sigma is not None:
        raise ValueError("range_bias_sigma needs polar landmark clouds (range, bearing fields: docs/bag_schema.md)")
    cal_sigma = np.zeros(nc) if params.odometry_calibration is None else params.odometry_calibration
    density = 0.0 if params.odometry_calibration is None else params.odometry_calibration_density
    blocks: list = [X0, Rn(np.zeros(nc))]
    sigmas: list = [np.asarray(cal_sigma, dtype=np.float64).reshape(-1)]
    dim = landmark_map.dim
    offset_block = delay_block = bias_block = None
    if params.sensor_offset_sigma is not None:
        offset_block = len(blocks)
        blocks.append(Rn(np.zeros(dim)))
        s = np.asarray(params.sensor_offset_sigma, dtype=np.float64).reshape(-1)
        if s.size not in (1, dim):
            raise ValueError(f"sensor_offset_sigma must be 1 or {dim} numbers for a {dim}D map")
        sigmas.append(np.broadcast_to(s, (dim,)))
    if params.sensor_delay_sigma is not None:
        delay_block = len(blocks)
        blocks.append(Rn(np.zeros(1)))
        sigmas.append(np.full(1, float(params.sensor_delay_sigma)))
    noise_block = None
    if params.sensor_delay_sigma is not None:
        # the twist error of the current odometry interval, so that the delayed pose's dependence on it is
        # modelled (docs/eskf.md, "Self-calibration"); its covariance is set at every new interval
        noise_block = len(blocks)
        blocks.append(Rn(np.zeros(group.DoF)))
        sigmas.append(np.zeros(group.DoF))
    if params.range_bias_sigma is not None:
        bias_block = len(blocks)
        blocks.append(Rn(np.zeros(len(landmark_map))))
        sigmas.append(np.full(len(landmark_map), float(params.range_bias_sigma)))
    P0 = np.asarray(P0, dtype=np.float64)
    k = P0.shape[0]
    extra = np.concatenate(sigmas) ** 2
    P = np.zeros((k + extra.size, k + extra.size))
    P[:k, :k] = P0
    P[k:, k:] = np.diag(extra)
    process = process_model_class("odometry_calibration")(density, noise_block=noise_block)
    if polar or stereo_model is not None or offset_block is not None or delay_block is not None:
        index = BiasedPolarLandmarkModel.index_from_map(landmark_map) if bias_block is not None else None
        model: Any = CalibratedPolarLandmarkModel(
            extrinsic, offset_block=offset_block, delay_block=delay_block, motion=process,
            range_bias_block=bias_block, index=index, polar=polar,
            projection=None if stereo_model is None else stereo_model.project,
            measurement_dim=None if stereo_model is None else stereo_model.measurement_dim)
    else:
        model = CartesianLandmarkModel(extrinsic)
    return Bundle(*blocks), P, process, model


def calibration_estimate(timeline: Timeline) -> Optional[dict]:
    """The self-calibration states' final estimates and standard deviations (None for a plain pose state)."""
    eskf = timeline.eskf
    X, P = eskf.X, eskf.P
    if not isinstance(X, Bundle):
        return None
    process, model = eskf.process_model, eskf.landmark_model
    names: dict = {}
    if isinstance(process, GaussMarkovOffsetProcess):
        names[process.block] = "sensor_pose"
        process = process.inner
    if isinstance(model, SensorPoseOffsetModel):
        model = model.inner
    if isinstance(process, BiasedTwistModel):
        names[process.bias_block] = "twist_bias"
    elif isinstance(process, OdometryCalibrationModel):
        names[process.calibration_block] = "odometry"
        for attr, name in (("offset_block", "sensor_offset"), ("delay_block", "sensor_delay"),
                           ("range_bias_block", "range_bias")):
            b = getattr(model, attr, None)
            if b is not None:
                names[b] = name
    types = type(X).types
    offsets = np.cumsum([0] + [t.DoF for t in types])
    out = {}
    for b, name in sorted(names.items()):
        o, n = int(offsets[b]), types[b].DoF
        value = X.elements[b].params.tolist()
        sd = np.sqrt(np.maximum(np.diag(P)[o:o + n], 0.0)).tolist()
        if name == "odometry":
            out[name] = {c: (v, s) for c, v, s in zip(CALIBRATION_NAMES, value, sd)}
        else:
            out[name] = {"value": value, "sigma": sd}
    return out
