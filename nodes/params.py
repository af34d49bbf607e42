"""Every parameter of the ``localisation`` node: declaration (with descriptors) and validation.

The table is :data:`PARAMETERS` (``param_specs.py``): each parameter once, with its default, type, range and
description; the filter's parameters are the library's own fields (:class:`lie_estimation.filter.params.
FilterParams`), so a value the node refuses, ``localisation replay --params`` refuses with the same words.
:func:`declare` declares them all on a node and :func:`read` turns the values into a validated
:class:`NodeConfig` or raises :class:`ParameterError` naming the parameter and what is wrong with it.
``docs/node.md`` and ``config/localisation.yaml`` document the same list (a test keeps them in step).

Parameters are declared with ``dynamic_typing`` so that a YAML ``lag: 1`` (an integer) is accepted for a double
instead of failing with rclpy's type error; the types are checked here instead, with a message a user can act on.
All parameters are read-only: the filter is built once from them (use the services to reset or re-enable it).

What a user can get wrong before a value is read is checked too: :func:`check_ros_arguments`
(``params_files.py``) reads every ``--params-file`` and ``-p`` value before rcl parses them, and :func:`declare`
warns about every parameter given to the node that it does not have: a typo (with the nearest name), a
robot_localization key (with this node's equivalent, or that it is not supported), a params file none of whose
sections applies to the node.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import time
from typing import Any, Optional, Sequence

import numpy as np

from lie_estimation.filter.params import ParameterValueError, check_field, initial_state, pose_value
from lie_estimation.lie import GROUPS
from lie_estimation.pipelines.params import ReplayParams
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.sensors.stereo import CAMERA_KEYS, StereoCamera

from .map_params import MAPPING_KEYS, landmark_map as map_of, map_output_path, mapping_start
from .param_specs import ADAPTATION_KEYS, IMU_FILTER_KEYS, ODOM_TYPES, PARAMETERS, SPECS, Spec
from .rl_advice import RL_KEYS, robot_localization_advice
from .params_files import ArgumentError, ParamsFile, check_ros_arguments, read_params_file
from .start import node_start

__all__ = ["Spec", "PARAMETERS", "SPECS", "ODOM_TYPES", "ParameterError", "ArgumentError", "NodeConfig", "declare",
           "read", "validate", "defaults", "descriptor", "ParamsFile", "check_ros_arguments", "read_params_file",
           "unknown_parameters", "robot_localization_advice", "rclpy_parameter_error"]


class ParameterError(ValueError):
    """A parameter with a bad value; ``name`` is the parameter, the message says what is wrong."""

    def __init__(self, name: str, problem: str) -> None:
        self.name = name
        self.problem = problem
        super().__init__(f"parameter '{name}': {problem}")


def defaults() -> dict:
    """The default value of every parameter, by name."""
    return {s.name: s.default for s in PARAMETERS}


def descriptor(spec: Spec) -> Any:
    """The rclpy ParameterDescriptor of ``spec`` (read-only, dynamically typed, with its range)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

    types = {
        "string": ParameterType.PARAMETER_STRING,
        "bool": ParameterType.PARAMETER_BOOL,
        "int": ParameterType.PARAMETER_INTEGER,
        "double": ParameterType.PARAMETER_DOUBLE,
        "int_array": ParameterType.PARAMETER_INTEGER_ARRAY,
        "double_array": ParameterType.PARAMETER_DOUBLE_ARRAY,
    }
    constraints = f"type {spec.kind}"
    if spec.choices:
        constraints += "; one of " + ", ".join(spec.choices)
    if spec.low is not None:
        constraints += f"; range [{spec.low:g}, {spec.high:g}]"
    d = ParameterDescriptor(
        name=spec.name,
        type=types[spec.kind],
        description=spec.description,
        additional_constraints=constraints,
        read_only=True,
        # an integer in a YAML file for a double parameter is accepted (and converted) rather than refused
        dynamic_typing=True,
    )
    # rclpy applies a range to values of the range's own type only; ints given for doubles are checked in read()
    if spec.kind == "double" and spec.low is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high))]
    elif spec.kind == "int" and spec.low is not None:
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    return d


_descriptor = descriptor  # its former name, which nodes/node.py still uses


def declare(node: Any, params_files: Sequence["ParamsFile"] = ()) -> None:
    """Declare every parameter of :data:`PARAMETERS` on ``node`` (taking the overrides of its params file), then
    warn, one line each, about what the node was given and does not use (:func:`unknown_parameters`).

    ``params_files`` are the node's ``--params-file`` files as :func:`check_ros_arguments` read them; a file
    none of whose sections applies to the node (e.g. robot_localization's ``ekf_filter_node:``) is warned about.
    """
    from rclpy.exceptions import (
        InvalidParameterTypeException,
        InvalidParameterValueException,
        ParameterAlreadyDeclaredException,
    )

    for spec in PARAMETERS:
        if node.has_parameter(spec.name):
            continue
        try:
            node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except InvalidParameterValueException as err:  # outside the advertised range
            raise ParameterError(spec.name, f"out of range [{spec.low:g}, {spec.high:g}] ({err})") from None
        except InvalidParameterTypeException as err:  # pragma: no cover - dynamic_typing accepts every type
            raise rclpy_parameter_error(err) from None
        except ParameterAlreadyDeclaredException:  # pragma: no cover - has_parameter above
            pass
    log = node.get_logger()
    fqn = node.get_fully_qualified_name()
    for f in params_files:
        if f.sections and not f.sections_for(fqn):
            log.warning(f"params file {f.path}: no section applies to this node ({fqn}; the file has "
                        f"{', '.join(sorted(f.sections))}), so none of its parameters is used: name the section "
                        f"{fqn.rsplit('/', 1)[-1]} (or /**)")
    for text in unknown_parameters(node):
        log.warning(text)


# ----------------------------------------------------------------------------------------------------------------
# Parameters the node does not have
# ----------------------------------------------------------------------------------------------------------------
# (robot_localization's keys: rl_advice.py)
_RL_KEYS = RL_KEYS  # the name the migration-guide test reads


def unknown_parameters(node: Any) -> list[str]:
    """One warning per parameter given to ``node`` (params file, ``-p``, ``parameter_overrides``) that it has
    not declared, in name order: robot_localization's keys with their equivalent, others with the nearest
    parameter name when one is close (a typo)."""
    overrides = getattr(node, "_parameter_overrides", None)  # rclpy keeps them here; there is no public accessor
    if not overrides:
        return []
    known = sorted(node._parameters) if hasattr(node, "_parameters") else [s.name for s in PARAMETERS]
    out = []
    for name in sorted(n for n in overrides if not node.has_parameter(n)):
        advice = robot_localization_advice(name)
        if advice is not None:
            out.append(f"parameter '{name}' is robot_localization's, ignored here: {advice}")
            continue
        close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        hint = f" (did you mean '{close[0]}'?)" if close else " (docs/node.md lists the parameters)"
        out.append(f"unknown parameter '{name}' ignored{hint}")
    return out


def rclpy_parameter_error(err: Exception) -> "ParameterError":
    """rclpy's InvalidParameterTypeException (e.g. ``use_sim_time: 1``, a parameter rclpy itself declares) as a
    ParameterError naming the parameter and the types."""
    m = re.match(r"Trying to set parameter '(.+?)' to '(.*)' of type '(\w+)', expecting type '(?:Type\.)?(\w+)'",
                 str(err), re.S)
    if m is None:
        text = " ".join(str(err).split())
        name = text.rsplit(": ", 1)[-1] if ": " in text else "?"
        return ParameterError(name, text)
    name, value, got, want = m.groups()
    return ParameterError(name, f"must be of type {want.lower()}, got {value} ({got.lower()})")


# ----------------------------------------------------------------------------------------------------------------
# Values
# ----------------------------------------------------------------------------------------------------------------
def _number(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ParameterError(name, f"must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ParameterError(name, f"must be finite, got {v!r}")
    return v


def _coerce(spec: Spec, v: Any) -> Any:
    name, kind = spec.name, spec.kind
    if kind == "string":
        if not isinstance(v, str):
            raise ParameterError(name, f"must be a string, got {v!r}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            raise ParameterError(name, f"must be true or false, got {v!r}")
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise ParameterError(name, f"must be an integer, got {v!r}")
        return v
    if kind == "double":
        return _number(name, v)
    # arrays: rclpy gives lists, array.array or, for an empty default, bytes; an empty override is None
    if v is None or (isinstance(v, (bytes, bytearray)) and len(v) == 0):
        return []
    if isinstance(v, (str, bytes, bool, int, float)):
        raise ParameterError(name, f"must be a list, got {v!r}")
    items = list(v)
    if kind == "int_array":
        for x in items:
            if isinstance(x, bool) or not isinstance(x, int):
                raise ParameterError(name, f"must be a list of integers, got {items!r}")
        return [int(x) for x in items]
    return [_number(name, x) for x in items]


def _get(node: Any, spec: Spec) -> Any:
    value = node.get_parameter(spec.name).value
    v = _coerce(spec, spec.default if value is None and spec.kind != "string" else value)
    if spec.shared:  # a FilterParams field: its own rule checks the value (validate), in the library's words
        return v
    if spec.choices and v not in spec.choices:
        raise ParameterError(spec.name, f"must be one of {', '.join(spec.choices)}; got {v!r}")
    if spec.low is not None and spec.kind in ("int", "double") and not spec.low <= v <= spec.high:
        raise ParameterError(spec.name, f"must be in [{spec.low:g}, {spec.high:g}], got {v!r}")
    return v


@dataclasses.dataclass(frozen=True)
class NodeConfig:
    """The validated parameters: ``values`` by name, plus what the filter is built from."""

    values: dict
    group: type
    replay_params: ReplayParams
    landmark_map: LandmarkMap
    X0: Any
    P0: np.ndarray
    odom_type: str
    default_twist_covariance: Optional[np.ndarray]
    start_note: Optional[str] = None  # why the default global localisation is not used: logged as a warning

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["values"][name]
        except KeyError:
            raise AttributeError(name) from None


def _frame(values: dict, name: str) -> None:
    v = values[name]
    if not v or v.strip() != v or v.startswith("/"):
        raise ParameterError(name, f"must be a non-empty frame id without spaces or a leading '/', got {v!r}")


def _topic(values: dict, name: str, required: bool) -> None:
    v = values[name]
    if not v:
        if required:
            raise ParameterError(name, "must name a topic")
        return
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_topic_name import validate_topic_name

    try:
        validate_topic_name(v)
    except InvalidTopicNameException as err:
        raise ParameterError(name, f"{v!r} is not a valid topic name ({' '.join(str(err).split())})") from None


def _check(name: str, value: Any, mode: str) -> None:
    """The FilterParams field ``name``'s own rule on ``value`` (the library's form), as a ParameterError."""
    try:
        check_field(name, value, mode)
    except ParameterValueError as err:
        raise ParameterError(name, err.problem) from None


def _stereo_camera(values: dict, landmark_map: LandmarkMap) -> Optional[dict]:
    """``stereo_camera`` as ReplayParams takes it, checked; None unless ``landmark_model`` is stereo."""
    if values["landmark_model"] != "stereo":
        return None
    cam = values["stereo_camera"]
    if len(cam) != len(CAMERA_KEYS):
        raise ParameterError("stereo_camera", f"landmark_model stereo needs {' '.join(CAMERA_KEYS)}, got {cam!r}")
    if landmark_map.dim != 3:
        raise ParameterError("landmark_model", "stereo needs a 3D landmark map (mode se3)")
    camera = dict(zip(CAMERA_KEYS, cam))
    _check("stereo_camera", camera, values["mode"])
    return StereoCamera.from_mapping(camera).to_dict()


def read(node: Any) -> NodeConfig:
    """The node's parameters, validated; raises :class:`ParameterError` for the first bad one."""
    values = {spec.name: _get(node, spec) for spec in PARAMETERS}
    given = set(getattr(node, "_parameter_overrides", None) or ())  # rclpy keeps them here; no public accessor
    path = values.get("landmark_map_file")
    if not path:
        return validate(values, given)
    # a large map takes a while: say so before and after (with the count and the time)
    node.get_logger().info(f"loading the landmark map {path} ...")
    t0 = time.perf_counter()
    cfg = validate(values, given)
    node.get_logger().info(
        f"landmark map: {len(cfg.landmark_map)} landmarks from {path} in {time.perf_counter() - t0:.2f} s")
    return cfg


def validate(values: dict, given: Any = ()) -> NodeConfig:
    """Validate a full set of parameter values (see :func:`read`), also without a node; ``given``: the names the
    user set (params file, ``-p``), which tell an explicit ``global_localisation`` (:func:`node_start`)."""
    values = dict(values)
    mode = values["mode"]
    _check("mode", mode, mode)
    group = GROUPS[mode]
    for name in ("map_frame", "odom_frame", "base_link_frame"):
        _frame(values, name)
    if values["world_frame"] and values["world_frame"] != values["map_frame"]:
        raise ParameterError(
            "world_frame",
            f"must be empty or equal to map_frame ({values['map_frame']!r}), got {values['world_frame']!r}: this "
            "node estimates the pose in the landmark map's frame and broadcasts map->odom",
        )
    if values["odom_frame"] == values["map_frame"] or values["odom_frame"] == values["base_link_frame"]:
        raise ParameterError("odom_frame", "must differ from map_frame and base_link_frame")
    for name, required in (("odom_topic", True), ("landmarks_topic", True), ("initialpose_topic", False),
                           ("initial_pose_from_topic", False)):
        _topic(values, name, required)
    odom_type = ODOM_TYPES[values["odom_type"]]
    tc, floor = values["twist_covariance"], values["twist_variance_floor"]
    # an empty array is the library's None (not given); the rules see the values as the user wrote them
    for name in ("noise", "lag", "twist_covariance", "twist_variance_floor"):
        _check(name, values[name] if values[name] != [] else None, mode)
    if odom_type == "geometry_msgs/msg/TwistStamped" and not tc:
        raise ParameterError("twist_covariance", "odom_type TwistStamped carries no covariance: set 6 variances")
    gate = values["gate_probability"]
    _check("gate_probability", gate, mode)
    if values["marker_scale"] <= 0.0:
        raise ParameterError("marker_scale", f"must be > 0, got {values['marker_scale']!r}")
    try:  # the map (empty with mapping), the live-mapping start and map_output_file (localisation.map_params)
        landmark_map = map_of(values, group)
        map_output_path(values)
        start = mapping_start(values, bool(values["initial_pose"]), given)
    except ParameterValueError as err:
        raise ParameterError(err.name, err.problem) from None
    camera = _stereo_camera(values, landmark_map)
    initial_pose = values["initial_pose"] or None
    if initial_pose is not None:  # the node's form has no ground_truth/identity words: [] is the identity
        try:
            pose_value("initial_pose", initial_pose, mode)
        except ParameterValueError as err:
            raise ParameterError("initial_pose", err.problem) from None
    try:
        auto, start_note = start or node_start(values, initial_pose is not None, landmark_map, group.dim, given)
    except ValueError as err:
        raise ParameterError("global_localisation", str(err)) from None
    extrinsic = values["sensor_extrinsic"] or None
    _check("sensor_extrinsic", extrinsic, mode)
    sigma = values["initial_sigma"]
    if not sigma:
        raise ParameterError("initial_sigma", "must list 1, 3 or 6 standard deviations")
    _check("initial_sigma", sigma, mode)
    # The IMU (localisation/imu.py, docs/node.md "IMU"): "" and [] are the library's null; its rules refuse what
    # replay refuses (imu with se2, ...); what the node cannot do yet is refused here.
    imu = {k: None if values[k] in ("", []) else values[k] for k in IMU_FILTER_KEYS}
    for name in IMU_FILTER_KEYS:
        _check(name, imu[name], mode)
    if imu["imu_model"] is not None:
        _topic(values, "imu_topic", True)
        if values["mapping"]:  # live mapping's filter is the pose-and-landmarks one (make_filter would drop the IMU)
            raise ParameterError("imu_model", "cannot be combined with mapping: true (live mapping runs the pose-only "
                                 "model)")
        if auto:
            why = f"imu_model {imu['imu_model']}: the state is not a pose alone, global localisation cannot start it"
            if "global_localisation" in given:
                raise ParameterError("global_localisation", f"{why}; give initial_pose")
            auto, start_note = False, f"{why}; starting at the identity (give initial_pose)"
    try:
        rp = ReplayParams(
            mode=values["mode"],
            odom_topic=values["odom_topic"],
            landmarks_topic=values["landmarks_topic"],
            noise=values["noise"],
            twist_covariance=tuple(tc) if tc else None,
            twist_variance_floor=tuple(floor) if floor else None,
            gate_probability=gate,
            lag=values["lag"],
            initial_pose="auto" if auto else list(initial_pose) if initial_pose is not None else "identity",
            initial_sigma=tuple(sigma),
            sensor_extrinsic=None if extrinsic is None else list(extrinsic),
            stereo_camera=camera,
            **{k: values[k] for k in ADAPTATION_KEYS + MAPPING_KEYS},  # checked by ReplayParams' rules
            imu_topic=values["imu_topic"], **imu, imu_orientation_reference=values["imu_orientation_reference"],
            imu_orientation_sigma=values["imu_orientation_sigma"] or None,  # 0: null
        )
    except ValueError as err:  # ReplayParams' own checks (e.g. initial_sigma > 0): the field it names
        name = getattr(err, "name", None)
        problem = getattr(err, "problem", None) or str(err)
        raise ParameterError(name if name in SPECS else "mode", problem) from None
    try:
        X0, P0 = initial_state(group, rp, None)
    except ValueError as err:
        name = "initial_sigma" if "initial_sigma" in str(err) else "initial_pose"
        raise ParameterError(name, str(err).removeprefix(f"{name} ")) from None
    default_cov = np.diag(tc) if tc else None
    return NodeConfig(values, group, rp, landmark_map, X0, P0, odom_type, default_cov, start_note)
