"""The filter's parameters, as one table: :class:`FilterParams` (each field with its default, its rule and its doc
line) and the initial state they give.

Every consumer reads the same table: ``localisation replay`` / ``smooth`` (``--params``, through
:class:`lie_estimation.pipelines.params.ReplayParams`, which adds the topics and the evaluation), the study and
experiment scripts, and the live node (``nodes/param_specs.py`` declares each field the node has as a ROS parameter
from :func:`schema`, with the field's doc line as its description, and checks its values with :func:`check_field`).
A field's rule is written once, here, so a bad value is refused with the same message by all of them.

The rules check types, shapes, finiteness and ranges; a bad value raises :class:`ParameterValueError` naming the
field. Values are kept as given (lists stay lists): the filter assembly reads them with ``np.asarray``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable, ClassVar, Optional, Sequence

import numpy as np

from ..io.yamlio import YAMLInputError, load_yaml
from ..lie import GROUPS
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..sensors.stereo import StereoCamera
from .adaptation import ADAPTATION_DOCS as _AD, ADAPTATION_METHODS, SCALE, WINDOW
from .calibration import CALIBRATION_NAMES
from .imu import STANDARD_GRAVITY

__all__ = ["FilterParams", "ParameterValueError", "FieldRule", "param_field", "schema", "check_field", "validate",
           "bad", "numbers", "scalar", "choice", "pose_value", "pose_element", "initial_state", "IMU_MODELS"]

Rule = Callable[[str, Any, Optional[str]], None]
"""A field's check: ``rule(name, value, mode)`` raises :class:`ParameterValueError`; ``mode`` (se2, se3 or None:
either) constrains the pose and tangent sizes."""


class ParameterValueError(ValueError):
    """A parameter with a bad value: ``name`` is the key, ``problem`` what is wrong with it."""

    def __init__(self, name: Optional[str], problem: str) -> None:
        self.name, self.problem = name, problem
        super().__init__(f"{name}: {problem}" if name else problem)


# ----------------------------------------------------------------------------------------------------------------
# Rules: the building blocks of every field's check
# ----------------------------------------------------------------------------------------------------------------
def bad(name: str, want: str, value: Any) -> ParameterValueError:
    """The error for ``value`` that is not ``want``: ``NAME: must be WANT, got VALUE``."""
    return ParameterValueError(name, f"must be {want}, got {value!r}")


def numbers(name: str, value: Any, sizes: tuple, want: str, low: float = -math.inf,
            strict: bool = False) -> np.ndarray:
    """``value`` as a flat float array of one of ``sizes``, every entry finite and >= low (> low if strict)."""
    items = value if isinstance(value, (list, tuple, np.ndarray)) else [value]
    try:
        obj = np.asarray(items, dtype=object)
    except ValueError:
        raise bad(name, want, value) from None
    flat = obj.reshape(-1)
    if obj.ndim != 1 or not all(isinstance(x, (int, float, np.integer, np.floating))
                                and not isinstance(x, (bool, np.bool_)) for x in flat):
        raise bad(name, want, value)
    a = flat.astype(np.float64)
    if a.size not in sizes or not np.all(np.isfinite(a)) or np.any(a <= low if strict else a < low):
        raise bad(name, want, value)
    return a


def scalar(name: str, value: Any, want: str, low: float, high: float = math.inf, open_low: bool = False,
           optional: bool = False) -> None:
    """A finite number in [low, high] ((low, high] if ``open_low``); None too if ``optional``."""
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise bad(name, want, value)
    v = float(value)
    if not (math.isfinite(v) and (v > low if open_low else v >= low) and v <= high):
        raise bad(name, want, value)


def choice(name: str, value: Any, options: tuple, optional: bool = False) -> None:
    """One of the strings ``options`` (None too if ``optional``)."""
    if not (value is None and optional) and (not isinstance(value, str) or value not in options):
        raise ParameterValueError(name, f"must be one of {', '.join(options)}; got {value!r}")


def pose_value(name: str, value: Any, mode: Optional[str], words: tuple = ()) -> None:
    """A pose: one of ``words``, or [x, y, theta] (SE2) / [x, y, z, qx, qy, qz, qw] (SE3), finite."""
    if isinstance(value, str) and value in words:
        return
    forms = {"se2": (3,), "se3": (7,)}.get(mode or "", (3, 7))
    want = " or ".join([repr(w) for w in words]
                       + [f for n, f in ((3, "[x, y, theta]"), (7, "[x, y, z, qx, qy, qz, qw]")) if n in forms])
    if mode:
        want += f" (mode {mode})"
    a = numbers(name, value, forms, want + ", finite numbers")
    try:
        (SE2.from_xytheta(*a) if a.size == 3 else SE3(a))
    except ValueError as err:
        raise ParameterValueError(name, f"not a valid pose: {err}") from None


def _sizes_rule(sizes: tuple, optional: bool, extra: str = "") -> Rule:
    """Numbers >= 0, one of ``sizes`` many (the self-calibration and bias keys)."""
    what = f"{' or '.join(str(n) for n in sizes)} number(s) >= 0{extra}"

    def rule(name: str, value: Any, mode: Optional[str]) -> None:
        if not (value is None and optional):
            numbers(name, value, sizes, what, low=0.0)
    return rule


def _variances(name: str, value: Any, mode: Optional[str]) -> None:
    if value is not None:
        numbers(name, value, (6,), "6 variances >= 0 (vx vy vz wx wy wz)", low=0.0)


def _initial_sigma(name: str, value: Any, mode: Optional[str]) -> None:
    sizes = {"se2": (1, 3), "se3": (1, 3, 6)}.get(mode or "", (1, 3, 6))
    numbers(name, value, sizes, f"{' or '.join(map(str, sizes))} standard deviation(s) > 0 (tangent order)",
            low=0.0, strict=True)


def _stereo_camera(name: str, value: Any, mode: Optional[str]) -> None:
    if value is not None:
        try:
            StereoCamera.from_mapping(value)
        except (AttributeError, TypeError, ValueError) as err:
            raise ParameterValueError(name, str(err).removeprefix("stereo_camera: ")) from None


IMU_MODELS = ("imu", "gyro_odometry")
"""The values of ``imu_model`` (:mod:`lie_estimation.filter.imu`)."""


def _imu_model(name: str, value: Any, mode: Optional[str]) -> None:
    choice(name, value, IMU_MODELS, optional=True)
    need = {"imu": "se3", "gyro_odometry": "se2"}.get(value)
    if need is not None and mode is not None and mode != need:
        raise ParameterValueError(name, f"{value} needs mode {need}, got mode {mode}")


def _flag(name: str, value: Any) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise bad(name, "true or false", value)


def _count(name: str, value: Any, bounds: tuple) -> None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not (
            bounds[0] <= value <= bounds[1]):
        raise bad(name, f"an integer in [{bounds[0]}, {bounds[1]}]", value)


_MAX_LANDMARKS = (0, 100_000)


def _nonneg(unit: str) -> Rule:
    def rule(name: str, value: Any, mode: Optional[str]) -> None:
        scalar(name, value, f"a number >= 0 [{unit}]", 0.0)
    return rule


_NC = len(CALIBRATION_NAMES)
_GATE = (0.0, 1.0)
_LAG = (0.0, 3600.0)
_CALIBRATION_ORDER = f" ({', '.join(CALIBRATION_NAMES)})"


@dataclasses.dataclass(frozen=True)
class FieldRule:
    """One field of the table: its name, default (the ``--params`` form), rule and one-line doc."""

    name: str
    default: Any
    rule: Rule
    doc: str
    choices: tuple = ()
    bounds: Optional[tuple] = None


def param_field(default: Any, rule: Optional[Rule], doc: str, *, choices: tuple = (),
                bounds: Optional[tuple] = None) -> Any:
    """A dataclass field carrying its rule and doc line (:func:`schema` reads them back). ``choices``: the accepted
    strings (the rule is then :func:`choice` among them unless given); ``bounds``: the (low, high) range of a
    number, which the rule checks (the node advertises it in its parameter descriptor)."""
    if rule is None:
        def rule(name: str, value: Any, mode: Optional[str]) -> None:
            choice(name, value, choices)
    return dataclasses.field(default=default, metadata={"rule": rule, "doc": doc, "choices": choices,
                                                        "bounds": bounds})


# ----------------------------------------------------------------------------------------------------------------
# The table
# ----------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FilterParams:
    """What the filter is built from (``--params`` keys and node parameters are the field names).

    Every field is checked on construction by its rule (:func:`schema`); a bad value raises
    :class:`ParameterValueError` naming the field. The fields, beyond their doc lines (``docs/eskf.md`` and
    ``docs/node.md`` explain them at length):

    mode: ``se2`` or ``se3``; None (``--params`` only): from the map's dimension.
    noise: how the odometry twist covariance scales with the interval: ``sample`` (the covariance of the
        averaged twist reported per message, as the simulator writes it) or ``density`` (a white-noise PSD).
    twist_covariance: diagonal (6 numbers, ROS order vx vy vz wx wy wz) used when a message has none
        (TwistStamped, or an all-zero covariance).
    twist_variance_floor: lower bounds (6 numbers, ROS order) for the diagonal of every odometry twist covariance:
        motion the odometry cannot see but the robot makes (wheel slip sideways, a drive axis a few degrees off)
        is modelled as noise on those axes instead of being declared impossible by a zero variance.
    gate_probability: χ² gate of the landmark updates (1 or ``null`` disables it).
    lag: seconds a message may arrive late and still be applied in order.
    initial_pose: ``ground_truth`` (the first ground-truth pose; identity when there is none), ``identity``,
        ``auto`` (found from the landmark readings by :mod:`lie_estimation.filter.global_init`: nothing is estimated
        before the commit, and the filter re-initialises when it is lost, :mod:`lie_estimation.filter.auto_start`),
        a pose ([x, y, θ] SE2, [x, y, z, qx, qy, qz, qw] SE3); default ``null``, auto where possible (resolve_start).
    initial_sigma: standard deviations of the initial error, in tangent order ((ρ, θ): 3 numbers for SE2, 6 for
        SE3), or one number for all.
    sensor_extrinsic: base_link -> sensor pose for landmark clouds not in ``base_link`` (same form as
        initial_pose), or ``null`` when the clouds are in the body frame.

    Self-calibration (``docs/eskf.md``, "Self-calibration"; all off by default). Each one adds states to the filter
    (a ``Bundle`` state, paper section V-C), estimated online from the odometry and landmark readings alone.

    odometry_calibration: prior standard deviations of the odometry calibration (c_s, c_α, c_ω, e_x, e_y): speed
        scale error, crab angle [rad] (drive axis off body x), turn-rate scale error, and the body frame's
        position [m] relative to the centre of rotation (:mod:`lie_estimation.filter.calibration`); 0 fixes an
        entry at 0. ``null``: off.
    odometry_calibration_density: random-walk PSD of those five (one number or five; 0: constant).
    sensor_offset_sigma: prior σ [m] of the error of the sensor's position in ``sensor_extrinsic`` (one number
        or one per axis): the position is estimated.
    sensor_delay_sigma: prior σ [s] of the landmark sensor's delay (the reading stamped t was taken at t − τ).
    range_bias_sigma: prior σ [m] of a constant range bias per landmark, estimated. Needs polar clouds.
    twist_bias_sigma: prior standard deviations of a constant additive bias of the odometry twist (one number or
        6, ROS order; 3 for SE2: vx vy wz), estimated with the pose
        (:class:`lie_estimation.filter.eskf.BiasedTwistModel`); 0 fixes an axis. ``null``: off. Not with the
        self-calibration keys above.
    twist_bias_density: random-walk PSD of that bias (one number or one per axis; 0: constant).
    sensor_pose_sigma: stationary standard deviations of a time-correlated error of the landmark sensor's pose
        relative to the body (one number or one per axis of the pose tangent; 0 switches an axis off), a
        first-order Gauss-Markov state of time constant ``sensor_pose_tau``
        (:mod:`lie_estimation.filter.sensor_offset`). ``null``: off. Combines with every other key.
    sensor_pose_tau: that error's time constant [s] (> 0; the correlation over a lag Δ is exp(−Δ/τ)).
    stereo_camera: the intrinsics ``{fu, fv, cu, cv, baseline}`` of a rectified pair for landmark clouds in the
        stereo pixel field set (``docs/bag_schema.md``), read by
        :class:`lie_estimation.sensors.stereo.StereoLandmarkModel`; ``sensor_extrinsic`` is then the left camera's
        optical frame. Required for such clouds, ignored otherwise.

    IMU (``docs/eskf.md``, "IMU"; off by default, replay only: the node does not read an IMU yet).

    imu_model: ``imu`` (mode se3: state Bundle(SE23, gyro bias, accel bias), the IMU drives the prediction and the
        odometry is not used) or ``gyro_odometry`` (mode se2: wheel speed from the odometry, yaw rate from the
        IMU's gyro, with a gyro bias state); ``null``: off (:mod:`lie_estimation.filter.imu`).
    imu_gyro_noise_density, imu_accel_noise_density: white-noise densities (rad/s/√Hz, m/s²/√Hz), used when the
        message gives no covariance (−1 in element 0, or all zero).
    imu_gyro_bias_density, imu_accel_bias_density: bias random-walk densities (rad/s²/√Hz, m/s³/√Hz).
    imu_gyro_bias_sigma, imu_accel_bias_sigma: prior σ of the biases (rad/s, m/s²); imu_velocity_sigma: prior σ of
        the velocity (m/s, starting at rest).
    imu_gravity: magnitude of gravity along −z of ``map`` (m/s²).
    imu_extrinsic: base_link -> imu_link pose [x, y, z, qx, qy, qz, qw]; ``null``: the IMU is at base_link.
    imu_max_gap: longest gap (s) between IMU readings bridged by one prediction; a longer gap is counted and
        predicted over with the covariance inflated by the gap's length.
    imu_gyro_limit, imu_accel_limit: a reading with a component at or beyond these magnitudes (rad/s, m/s²) is
        saturated and rejected (counted).
    imu_static_alignment: with ``imu``, take roll, pitch and the gyro bias from the first second of readings when
        it is detected stationary (:func:`lie_estimation.filter.imu.static_alignment`; yaw stays the initial
        pose's); otherwise, or when not stationary (a note says so), the priors.
    """

    mode: Optional[str] = param_field(
        None, lambda n, v, m: choice(n, v, tuple(GROUPS), optional=True),
        "filter group: se2 (planar x, y, theta) or se3 (6-DoF); must match the map", choices=tuple(GROUPS))
    noise: str = param_field(
        "sample", None, "odometry covariance convention: sample (per message) or density (PSD)",
        choices=("sample", "density"))
    twist_covariance: Optional[Sequence[float]] = param_field(
        None, _variances,
        "6 variances (vx vy vz wx wy wz) used when a message has no covariance; required for TwistStamped")
    twist_variance_floor: Optional[Sequence[float]] = param_field(
        None, _variances,
        "6 lower bounds (vx vy vz wx wy wz) for the diagonal of every odometry twist covariance; empty for none")
    gate_probability: Optional[float] = param_field(
        0.999, lambda n, v, m: scalar(n, v, "a probability in (0, 1] (1 disables the gate)", *_GATE,
                                      open_low=True, optional=True),
        "chi-square gate of the landmark updates; 1 disables it", bounds=_GATE)
    lag: float = param_field(
        0.5, lambda n, v, m: scalar(n, v, "a number of seconds in [0, 3600]", *_LAG),
        "seconds a message may arrive late and still be applied in order", bounds=_LAG)
    initial_pose: Any = param_field(
        None, lambda n, v, m: None if v is None else pose_value(n, v, m, ("ground_truth", "identity", "auto")),
        "initial pose [x, y, theta] (se2) or [x, y, z, qx, qy, qz, qw] (se3), ground_truth, identity or auto "
        "(found from the landmark readings); null/empty (default): auto where possible, else the old start")
    initial_sigma: Any = param_field(
        (0.05, 0.05, 0.02), _initial_sigma,
        "standard deviations of the initial error in tangent order: 1 number, 3 (se2; for se3 spread as "
        "rho, rho, theta) or 6 (se3)")
    sensor_extrinsic: Any = param_field(
        None, lambda n, v, m: None if v is None else pose_value(n, v, m),
        "base_link->sensor pose of the landmark clouds, same form as initial_pose; empty when they are in "
        "base_link")
    odometry_calibration: Optional[Sequence[float]] = param_field(
        None, _sizes_rule((_NC,), True, _CALIBRATION_ORDER),
        "prior standard deviations of the odometry calibration (c_s, c_alpha, c_omega, e_x, e_y); null: off")
    odometry_calibration_density: Any = param_field(
        0.0, _sizes_rule((1, _NC), False, _CALIBRATION_ORDER),
        "random-walk PSD of the odometry calibration (one number or five; 0: constant)")
    sensor_offset_sigma: Any = param_field(
        None, _sizes_rule((1, 2, 3), True),
        "prior sigma (m) of the sensor position error in sensor_extrinsic (one number or one per axis); null: off")
    sensor_delay_sigma: Optional[float] = param_field(
        None, _sizes_rule((1,), True), "prior sigma (s) of the landmark sensor's delay; null: off")
    range_bias_sigma: Optional[float] = param_field(
        None, _sizes_rule((1,), True), "prior sigma (m) of a constant range bias per landmark (polar clouds)")
    twist_bias_sigma: Any = param_field(
        None, _sizes_rule((1, 3, 6), True),
        "prior standard deviations of a constant odometry twist bias (1, 3 (se2) or 6 numbers); null: off")
    twist_bias_density: Any = param_field(
        0.0, _sizes_rule((1, 3, 6), False), "random-walk PSD of the twist bias (one number or one per axis)")
    sensor_pose_sigma: Any = param_field(
        None, _sizes_rule((1, 3, 6), True),
        "stationary standard deviations of a time-correlated sensor pose error (1, 3 or 6 numbers); null: off")
    sensor_pose_tau: float = param_field(
        1.0, lambda n, v, m: scalar(n, v, "a time constant > 0 [s]", 0.0, open_low=True),
        "time constant (s) of the sensor pose error")
    stereo_camera: Any = param_field(
        None, _stereo_camera,
        "fu fv cu cv baseline of the rectified stereo pair (px px px px m) for landmark_model stereo; "
        "sensor_extrinsic is then the left camera's optical frame")
    # live mapping (lie_estimation.filter.mapping, docs/mapping.md)
    mapping: bool = param_field(
        False, lambda n, v, m: _flag(n, v),
        "live mapping: readings of ids not in the map add the landmark to the state (EKF-SLAM); false: unknown "
        "ids are skipped")
    max_landmarks: int = param_field(
        500, lambda n, v, m: _count(n, v, _MAX_LANDMARKS),
        "live mapping: most landmarks in the state; readings of new ids beyond it are refused (counted map_full)",
        bounds=_MAX_LANDMARKS)
    mapping_min_separation: float = param_field(
        0.0, lambda n, v, m: scalar(n, v, "a distance >= 0 [m]", 0.0),
        "live mapping: a new landmark closer than this (m) to another id's is counted too_close (still added); "
        "0: off")

    # --- IMU (docs/eskf.md, "IMU") ---------------------------------------------------------------------------
    imu_model: Optional[str] = param_field(
        None, lambda n, v, m: _imu_model(n, v, m),
        "IMU process model: imu (se3, the IMU drives the prediction) or gyro_odometry (se2, wheel speed + gyro "
        "yaw rate); null: off", choices=IMU_MODELS)
    imu_gyro_noise_density: float = param_field(
        1e-3, _nonneg("rad/s/sqrt(Hz)"), "gyro white-noise density (rad/s/sqrt(Hz)) when a message has none")
    imu_accel_noise_density: float = param_field(
        1e-2, _nonneg("m/s^2/sqrt(Hz)"), "accelerometer white-noise density (m/s^2/sqrt(Hz)) when a message has none")
    imu_gyro_bias_density: float = param_field(
        1e-5, _nonneg("rad/s^2/sqrt(Hz)"), "gyro bias random-walk density (rad/s^2/sqrt(Hz))")
    imu_accel_bias_density: float = param_field(
        1e-4, _nonneg("m/s^3/sqrt(Hz)"), "accelerometer bias random-walk density (m/s^3/sqrt(Hz))")
    imu_gyro_bias_sigma: float = param_field(1e-2, _nonneg("rad/s"), "prior sigma of the gyro bias (rad/s)")
    imu_accel_bias_sigma: float = param_field(1e-1, _nonneg("m/s^2"), "prior sigma of the accelerometer bias (m/s^2)")
    imu_velocity_sigma: float = param_field(0.1, _nonneg("m/s"), "prior sigma of the initial velocity (m/s; imu)")
    imu_gravity: float = param_field(
        STANDARD_GRAVITY, lambda n, v, m: scalar(n, v, "a magnitude > 0 [m/s^2]", 0.0, open_low=True),
        "gravity (m/s^2) along -z of map")
    imu_extrinsic: Any = param_field(
        None, lambda n, v, m: None if v is None else pose_value(n, v, "se3"),
        "base_link->imu_link pose [x, y, z, qx, qy, qz, qw]; null: the IMU is at base_link")
    imu_max_gap: float = param_field(
        0.1, lambda n, v, m: scalar(n, v, "a number of seconds > 0", 0.0, open_low=True),
        "longest IMU gap (s) bridged as usual; longer gaps are counted and their covariance inflated")
    imu_gyro_limit: float = param_field(
        35.0, lambda n, v, m: scalar(n, v, "a rate > 0 [rad/s]", 0.0, open_low=True),
        "gyro saturation (rad/s): a reading at or beyond it is rejected")
    imu_accel_limit: float = param_field(
        160.0, lambda n, v, m: scalar(n, v, "an acceleration > 0 [m/s^2]", 0.0, open_low=True),
        "accelerometer saturation (m/s^2): a reading at or beyond it is rejected")
    imu_static_alignment: bool = param_field(
        False, lambda n, v, m: _flag(n, v),
        "imu: roll, pitch and gyro bias from the first second if stationary (detected); false: the priors")

    noise_adaptation: str = param_field("none", None, _AD[0], choices=ADAPTATION_METHODS)  # issue 19: adaptation.py
    noise_adaptation_window: int = param_field(500, lambda n, v, m: _count(n, v, WINDOW), _AD[1], bounds=WINDOW)
    odometry_noise_scale: float = param_field(1.0, lambda n, v, m: scalar(n, v, _AD[4], *SCALE, True), _AD[2])
    landmark_noise_scale: float = param_field(1.0, lambda n, v, m: scalar(n, v, _AD[4], *SCALE, True), _AD[3])
    CHECK_ORDER: ClassVar[tuple] = ()
    """The order in which the fields are checked (the first bad one is reported); empty: declaration order."""

    def __post_init__(self) -> None:
        validate(self)

    @property
    def calibrated(self) -> bool:
        """Whether any self-calibration state is switched on (the filter's state is then a Bundle)."""
        return any(v is not None for v in (self.odometry_calibration, self.sensor_offset_sigma,
                                           self.sensor_delay_sigma, self.range_bias_sigma))

    @classmethod
    def from_yaml(cls, path: str | Path) -> Any:
        """Read parameters from a YAML mapping (:mod:`lie_estimation.io.yamlio`: safe, YAML 1.2 numbers such as
        ``1e-4``); every error is one line naming the file, the line and the key (unknown keys included)."""
        path = Path(path)
        data, lines = load_yaml(path, "parameter file")
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise YAMLInputError(path, "expected a mapping of parameter names to values")
        try:
            return cls.from_dict(data, source=None)
        except ParameterValueError as e:
            raise YAMLInputError(path, e.problem if e.name else str(e), lines.get(e.name), e.name) from None

    @classmethod
    def from_dict(cls, data: dict, source: Optional[str] = "parameters") -> Any:
        """From a mapping of field names; raises :class:`ParameterValueError` (a ValueError) naming the key."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted((k for k in data if k not in known), key=str)
        prefix = "" if source is None else f"{source}: "
        if unknown:
            err = ParameterValueError(
                str(unknown[0]),
                f"unknown parameter(s) {', '.join(map(str, unknown))}; known: {', '.join(sorted(known))}")
            err.args = (prefix + err.problem,)
            raise err
        try:
            return cls(**data)
        except ParameterValueError as e:
            e.args = (prefix + str(e),)
            raise
        except (TypeError, ValueError) as e:
            raise ValueError(f"{prefix}{e}") from None


def schema(cls: type = FilterParams) -> dict[str, FieldRule]:
    """The table of a params dataclass (:class:`FilterParams` or a subclass): every field's rule, by name, in
    declaration order."""
    return {f.name: FieldRule(f.name, f.default, f.metadata["rule"], f.metadata["doc"], f.metadata["choices"],
                              f.metadata["bounds"]) for f in dataclasses.fields(cls)}


def check_field(name: str, value: Any, mode: Optional[str], cls: type = FilterParams) -> None:
    """Check one field's value by its rule (what the node does per parameter); raises ParameterValueError."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    field.metadata["rule"](name, value, mode)


def validate(p: FilterParams) -> None:
    """Every field of ``p`` by its rule (in ``CHECK_ORDER``), then the rules that join fields; raises
    :class:`ParameterValueError` naming the first bad one."""
    rules = {f.name: f.metadata["rule"] for f in dataclasses.fields(p)}
    for name in type(p).CHECK_ORDER or tuple(rules):
        rules[name](name, getattr(p, name), p.mode)
    if p.twist_bias_sigma is not None and p.calibrated:
        raise ParameterValueError("twist_bias_sigma", "cannot be combined with the self-calibration keys")
    if p.imu_model is not None and (p.calibrated or p.twist_bias_sigma is not None or p.sensor_pose_sigma is not None):
        raise ParameterValueError("imu_model", "cannot be combined with the self-calibration, twist bias or sensor "
                                  "pose keys")


# ----------------------------------------------------------------------------------------------------------------
# Values as group elements
# ----------------------------------------------------------------------------------------------------------------
def pose_element(group: type, value: Any, what: str) -> Any:
    """A pose parameter ([x, y, θ] for SE2, the group's parameters otherwise) as an element of ``group``; None
    stays None. ``what`` names the parameter in the error."""
    if value is None:
        return None
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if group is SE2 and v.shape == (3,):
        return SE2.from_xytheta(*v)
    if v.shape == (group._nparams,):
        return group(v)
    form = "[x, y, θ]" if group is SE2 else "[x, y, z, qx, qy, qz, qw]"
    raise ValueError(f"{what} for {group.__name__} must be {form}")


def initial_state(group: type, params: FilterParams, ground_truth: Any) -> tuple:
    """X0 and P0 from the parameters (``initial_pose``, ``initial_sigma``); ``ground_truth`` is a
    :class:`~lie_estimation.eval.trajectory.Trajectory` (its first pose is ``initial_pose: ground_truth``) or
    None."""
    if params.initial_pose is None or isinstance(params.initial_pose, str):
        if params.initial_pose in (None, "ground_truth"):  # None: resolve_start's fallback where auto is not run
            X0 = ground_truth.poses[0] if ground_truth is not None and len(ground_truth) else group.identity()
        elif params.initial_pose in ("identity", "auto"):  # auto: the identity is a placeholder until the commit
            X0 = group.identity()
        else:
            raise ValueError(f"initial_pose must be 'ground_truth', 'identity', 'auto' or a pose, "
                             f"got {params.initial_pose!r}")
    else:
        X0 = pose_element(group, params.initial_pose, "initial_pose")
    sigma = np.asarray(params.initial_sigma, dtype=np.float64).reshape(-1)
    if sigma.size == 1:
        sigma = np.full(group.DoF, sigma[0])
    elif group is SE3 and sigma.size == 3:  # (position, position, angle) given for SE2 use: spread to SE3
        sigma = np.array([sigma[0], sigma[1], sigma[0], sigma[2], sigma[2], sigma[2]])
    if sigma.shape != (group.DoF,) or not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
        raise ValueError(f"initial_sigma must hold {group.DoF} positive numbers for {group.__name__}")
    return X0, np.diag(sigma**2)
