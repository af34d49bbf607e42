"""Conversions between the ROS 2 messages of the bag schema and lie_estimation values.

The schema is written out in ``docs/bag_schema.md``. Every reader here is duck-typed: it only reads attributes,
so it works on the dataclasses of a rosbags typestore and on rclpy's generated messages alike (rosbags gives numpy
arrays for ``float64[36]`` and ``uint8[]``, rclpy gives numpy arrays, ``array.array`` or lists; both are handled).
Builders need to know which classes to instantiate: pass ``types=MessageTypes.rclpy()`` in a node, anything else
defaults to the rosbags ROS 2 Jazzy typestore.

Inputs that violate the schema raise :class:`MessageError`, a ``ValueError`` whose ``reason`` is a short code
(see :data:`REASONS`) meant for counting rejections; no malformed message makes these functions raise anything
else.

This module needs numpy only; rosbags and rclpy are imported when their message classes are first asked for.
"""

from __future__ import annotations

import array
import importlib
import math
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from ..lie.covariance import from_ros_covariance, to_ros_covariance
from ..lie.se2 import SE2
from ..lie.se3 import SE3

__all__ = [
    "MAP_FRAME",
    "ODOM_FRAME",
    "BASE_FRAME",
    "REASONS",
    "MessageError",
    "MessageTypes",
    "TwistReading",
    "PoseReading",
    "LandmarkReading",
    "stamp_to_ns",
    "time_message",
    "header_message",
    "twist_from_message",
    "planar_twist",
    "check_twist_covariance",
    "pose_to_element",
    "pose_from_message",
    "pose_message",
    "pose_stamped",
    "pose_with_covariance_stamped",
    "odometry_message",
    "twist_with_covariance_stamped",
    "twist_stamped",
    "landmarks_from_cloud",
    "landmark_cloud",
    "landmark_map_cloud",
    "MAP_CLOUD_FIELDS",
    "MAX_CLOUD_POINTS",
    "STEREO_FIELDS",
    "STEREO_VARIANCE_FIELDS",
    "is_stereo_cloud",
    "stereo_landmarks_from_cloud",
    "stereo_landmark_cloud",
]

MAP_FRAME = "map"
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"

REASONS: dict[str, str] = {
    "nonfinite_twist": "twist contains NaN or Inf",
    "bad_covariance": "covariance not 6x6/36, non-finite, negative on the diagonal or not symmetric",
    "nonfinite_pose": "pose position contains NaN or Inf",
    "bad_quaternion": "orientation quaternion NaN/Inf or its norm is not 1 (tolerance QUATERNION_TOLERANCE)",
    "bad_stamp": "header stamp out of range",
    "big_endian": "PointCloud2 is_bigendian is set",
    "too_many_points": "width*height exceeds the max_points limit",
    "duplicate_field": "two PointFields with the same name",
    "missing_field": "a field the schema requires is absent",
    "bad_datatype": "a field has a datatype the schema does not allow",
    "bad_count": "a field has PointField.count != 1",
    "field_overlap": "two used fields overlap in the point layout",
    "point_step": "a field extends beyond point_step",
    "row_step": "row_step != width * point_step",
    "data_length": "len(data) != height * row_step",
    "nonfinite_point": "a landmark position is NaN or Inf",
    "bad_variance": "a variance or sigma is zero, negative, NaN or Inf",
    "not_psd": "a landmark covariance is not positive definite",
    "bad_cdr": "raw CDR bytes truncated or with an unsupported encapsulation",
    "malformed": "the message lacks the attributes of its type",
}
"""Reason codes carried by :class:`MessageError`, with their meaning."""

QUATERNION_TOLERANCE = 1e-3
"""Largest accepted | ‖q‖ − 1 | of an input quaternion; drivers publish float32-rounded ones, so 1e-6 is too tight."""

MAX_CLOUD_POINTS = 65536
"""Default bound on the points of one landmark cloud (a reading, not a lidar scan)."""


class MessageError(ValueError):
    """A message that violates the bag schema. ``reason`` is a code of :data:`REASONS`, ``detail`` free text."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


# ---------------------------------------------------------------------------------------------------------------
# Message classes
# ---------------------------------------------------------------------------------------------------------------
class MessageTypes:
    """The message classes builders instantiate, from a rosbags typestore or from rclpy's generated modules.

    ``types["nav_msgs/msg/Odometry"]`` returns the class. Both kinds accept every field as a keyword argument;
    they differ in what a ``uint8[]`` field takes, which :meth:`uint8_sequence` hides.
    """

    def __init__(self, resolve: Callable[[str], type], uint8_sequence: Callable[[np.ndarray], Any], kind: str) -> None:
        self._resolve = resolve
        self._cache: dict[str, type] = {}
        self.uint8_sequence = uint8_sequence
        self.kind = kind

    def __getitem__(self, msgtype: str) -> type:
        cls = self._cache.get(msgtype)
        if cls is None:
            cls = self._cache[msgtype] = self._resolve(msgtype)
        return cls

    def __repr__(self) -> str:
        return f"MessageTypes({self.kind})"

    @classmethod
    def rosbags(cls, typestore: Any = None) -> "MessageTypes":
        """Classes of a rosbags typestore (default: the shared ROS 2 Jazzy store)."""
        if typestore is None:
            typestore = _jazzy_typestore()
        return cls(typestore.types.__getitem__, _contiguous_uint8, "rosbags")

    @classmethod
    def rclpy(cls) -> "MessageTypes":
        """Classes of the installed ROS 2 Python message packages (``nav_msgs.msg.Odometry`` etc.)."""

        def resolve(msgtype: str) -> type:
            package, _, name = msgtype.split("/")
            return getattr(importlib.import_module(f"{package}.msg"), name)

        # rclpy copies a numpy array element by element; array.array from bytes is taken as is.
        return cls(resolve, lambda a: array.array("B", np.ascontiguousarray(a, dtype=np.uint8).tobytes()), "rclpy")


def _contiguous_uint8(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.uint8)


_JAZZY: list[Any] = []


def _jazzy_typestore() -> Any:
    if not _JAZZY:
        from rosbags.typesys import Stores, get_typestore

        _JAZZY.append(get_typestore(Stores.ROS2_JAZZY))
    return _JAZZY[0]


_DEFAULT_TYPES: list[MessageTypes] = []


def _as_types(types: Any) -> MessageTypes:
    if isinstance(types, MessageTypes):
        return types
    if types is None:
        if not _DEFAULT_TYPES:
            _DEFAULT_TYPES.append(MessageTypes.rosbags())
        return _DEFAULT_TYPES[0]
    if hasattr(types, "types") and hasattr(types, "serialize_cdr"):  # a rosbags Typestore
        return MessageTypes.rosbags(types)
    raise TypeError(f"types must be a MessageTypes, a rosbags Typestore or None, got {type(types).__name__}")


# ---------------------------------------------------------------------------------------------------------------
# Time and header
# ---------------------------------------------------------------------------------------------------------------
_NS = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def time_message(stamp_ns: int, types: Any = None) -> Any:
    """Integer nanoseconds -> builtin_interfaces/Time (``sec`` floors, so ``nanosec`` is in [0, 1e9))."""
    sec, nanosec = divmod(int(stamp_ns), _NS)
    if not -(2**31) <= sec < 2**31:
        raise MessageError("bad_stamp", f"{stamp_ns} ns does not fit builtin_interfaces/Time")
    return _as_types(types)["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def header_message(stamp_ns: int, frame_id: str, types: Any = None) -> Any:
    """std_msgs/Header with the given stamp and frame."""
    t = _as_types(types)
    return t["std_msgs/msg/Header"](stamp=time_message(stamp_ns, t), frame_id=frame_id)


# ---------------------------------------------------------------------------------------------------------------
# Twists
# ---------------------------------------------------------------------------------------------------------------
class TwistReading(NamedTuple):
    """A body twist: ``twist`` (vx, vy, vz, wx, wy, wz) and its 6x6 ``covariance`` (same order) or None."""

    stamp_ns: int
    frame_id: str
    """Frame the twist is expressed in: Odometry's child_frame_id, else header.frame_id."""
    twist: np.ndarray
    covariance: np.ndarray | None


def check_twist_covariance(c: Any, default: np.ndarray | None = None) -> np.ndarray | None:
    """Validate a 36-entry (or 6x6) twist covariance; returns a new 6x6 array, or ``default`` if it is unknown.

    "Unknown" follows ROS usage: element 0 equal to -1, or all zeros (drivers that do not fill it in).
    """
    # Written for the per-message hot path: a handful of whole-array numpy calls, no Python loop.
    flat = np.array(c, dtype=np.float64).reshape(-1)
    if flat.size != 36:
        raise MessageError("bad_covariance", f"expected 36 entries, got {flat.size}")
    if flat[0] == -1.0 or not flat.any():
        return default
    if not math.isfinite(flat.sum()):  # any NaN or Inf (or absurd 1e308 entries) makes the sum non-finite
        raise MessageError("bad_covariance", "NaN or Inf entries")
    if min(flat[::7].tolist()) < 0.0:
        raise MessageError("bad_covariance", "negative variance on the diagonal")
    m = flat.reshape(6, 6)
    if m.tobytes() != m.T.tobytes() and np.abs(m - m.T).max() > 1e-9 * max(1.0, max(flat[::7].tolist())):
        raise MessageError("bad_covariance", "not symmetric")
    return m


def _default_covariance(default: Any) -> np.ndarray | None:
    if default is None:
        return None
    d = np.asarray(default, dtype=np.float64)
    if d.shape == (6,):
        d = np.diag(d)
    if d.shape != (6, 6):
        raise ValueError(f"default twist covariance must be 6x6 or 6 variances, got shape {d.shape}")
    return d


def twist_from_message(msg: Any, default_covariance: Any = None) -> TwistReading:
    """nav_msgs/Odometry, geometry_msgs/TwistWithCovarianceStamped or TwistStamped -> :class:`TwistReading`.

    ``default_covariance`` (6x6, or 6 variances) is returned when the message has no covariance (TwistStamped)
    or an unknown one (see :func:`check_twist_covariance`); with no default the reading's covariance is None.
    """
    try:
        twc = msg.twist
        if hasattr(twc, "covariance"):
            tw, cov = twc.twist, twc.covariance
        else:
            tw, cov = twc, None
        lin, ang = tw.linear, tw.angular
        values = (float(lin.x), float(lin.y), float(lin.z), float(ang.x), float(ang.y), float(ang.z))
        frame = msg.child_frame_id if hasattr(msg, "child_frame_id") else msg.header.frame_id
        stamp = stamp_to_ns(msg.header.stamp)
    except (AttributeError, TypeError, ValueError) as err:
        raise MessageError("malformed", str(err)) from None
    if not all(map(math.isfinite, values)):
        raise MessageError("nonfinite_twist")
    twist = np.array(values)
    default = _default_covariance(default_covariance)
    C = default if cov is None else check_twist_covariance(cov, default)
    return TwistReading(stamp, str(frame), twist, C)


_PLANAR = np.array([0, 1, 5])


def planar_twist(twist: Any, covariance: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
    """6-vector twist (and 6x6 covariance) -> SE2's (vx, vy, wz) (and its 3x3 block)."""
    t = np.asarray(twist, dtype=np.float64)[..., _PLANAR]
    if covariance is None:
        return t, None
    C = np.asarray(covariance, dtype=np.float64)
    return t, C[..., _PLANAR[:, None], _PLANAR[None, :]]


# ---------------------------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------------------------
class PoseReading(NamedTuple):
    """A stamped pose as a group element, with the covariance of its local tangent perturbation (or None)."""

    stamp_ns: int
    frame_id: str
    pose: SE2 | SE3
    covariance: np.ndarray | None


def pose_to_element(pose: Any, group: type = SE3) -> SE2 | SE3:
    """geometry_msgs/Pose -> SE3, or SE2 (x, y and the yaw of the orientation; z, roll, pitch dropped)."""
    try:
        p, q = pose.position, pose.orientation
        xyz = (float(p.x), float(p.y), float(p.z))
        quat = (float(q.x), float(q.y), float(q.z), float(q.w))
    except (AttributeError, TypeError, ValueError) as err:
        raise MessageError("malformed", str(err)) from None
    if not all(math.isfinite(v) for v in xyz):
        raise MessageError("nonfinite_pose")
    if not all(math.isfinite(v) for v in quat):
        raise MessageError("bad_quaternion", "NaN or Inf")
    n = math.sqrt(sum(v * v for v in quat))
    if abs(n - 1.0) > QUATERNION_TOLERANCE:
        raise MessageError("bad_quaternion", f"norm {n:.6g}")
    x, y, z, w = (v / n for v in quat)
    if group is SE2:
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return SE2(np.array([xyz[0], xyz[1], math.cos(yaw), math.sin(yaw)]))
    if group is SE3:
        return SE3(np.array([*xyz, x, y, z, w]))
    raise TypeError(f"group must be SE2 or SE3, got {group!r}")


def _pose_covariance(X: SE2 | SE3, cov: Any) -> np.ndarray | None:
    c = np.asarray(cov, dtype=np.float64)
    if c.size != 36:
        raise MessageError("bad_covariance", f"expected 36 entries, got {c.size}")
    if c.flat[0] == -1.0 or not c.any():
        return None
    if not np.isfinite(c).all():
        raise MessageError("bad_covariance", "NaN or Inf entries")
    return from_ros_covariance(X, c.reshape(36))


def pose_from_message(msg: Any, group: type = SE3) -> PoseReading:
    """PoseStamped, PoseWithCovarianceStamped or Odometry (its pose part) -> :class:`PoseReading`.

    The ROS covariance (parent-frame errors) is converted to the local tangent covariance of the element with
    :func:`lie_estimation.lie.covariance.from_ros_covariance`; an unknown one (all zeros, or -1 first) gives None.
    """
    try:
        pose = msg.pose
        cov = None
        if hasattr(pose, "covariance"):
            pose, cov = pose.pose, pose.covariance
        stamp = stamp_to_ns(msg.header.stamp)
        frame = str(msg.header.frame_id)
    except (AttributeError, TypeError, ValueError) as err:
        raise MessageError("malformed", str(err)) from None
    X = pose_to_element(pose, group)
    P = None if cov is None else _pose_covariance(X, cov)
    return PoseReading(stamp, frame, X, P)


def _pose_params(X: SE2 | SE3) -> tuple[float, ...]:
    if X.shape:
        raise ValueError(f"expected a single element, got batch shape {X.shape}")
    p = X.params
    if isinstance(X, SE2):
        half = 0.5 * math.atan2(p[3], p[2])
        return float(p[0]), float(p[1]), 0.0, 0.0, 0.0, math.sin(half), math.cos(half)
    if isinstance(X, SE3):
        return tuple(float(v) for v in p)
    raise TypeError(f"poses are SE2 or SE3, got {type(X).__name__}")


def pose_message(X: SE2 | SE3, types: Any = None) -> Any:
    """SE2/SE3 -> geometry_msgs/Pose (an SE2 becomes z = 0 and a yaw-only quaternion)."""
    t = _as_types(types)
    x, y, z, qx, qy, qz, qw = _pose_params(X)
    return t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
        orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


def _ros_covariance_36(X: SE2 | SE3, P: Any, planar_variance: float) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (X.DoF, X.DoF):
        raise ValueError(f"covariance of a {type(X).__name__} must be {X.DoF}x{X.DoF}, got shape {P.shape}")
    return np.ascontiguousarray(to_ros_covariance(X, P, planar_variance).reshape(36))


def pose_stamped(X: SE2 | SE3, stamp_ns: int, frame_id: str = MAP_FRAME, types: Any = None) -> Any:
    """SE2/SE3 -> geometry_msgs/PoseStamped."""
    t = _as_types(types)
    return t["geometry_msgs/msg/PoseStamped"](header=header_message(stamp_ns, frame_id, t), pose=pose_message(X, t))


def pose_with_covariance_stamped(
    X: SE2 | SE3, P: Any, stamp_ns: int, frame_id: str = MAP_FRAME, types: Any = None, planar_variance: float = 0.0
) -> Any:
    """SE2/SE3 with local tangent covariance P -> geometry_msgs/PoseWithCovarianceStamped.

    ``planar_variance`` fills z, rot_x, rot_y of an SE2 estimate (see ``covariance.to_ros_covariance``).
    """
    t = _as_types(types)
    return t["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=header_message(stamp_ns, frame_id, t),
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose_message(X, t), covariance=_ros_covariance_36(X, P, planar_variance)
        ),
    )


def _twist_parts(twist: Any, covariance: Any) -> tuple[np.ndarray, np.ndarray]:
    tw = np.asarray(twist, dtype=np.float64)
    if tw.shape != (6,):
        raise ValueError(f"twist must be (vx, vy, vz, wx, wy, wz), got shape {tw.shape}")
    c = np.zeros(36) if covariance is None else np.asarray(covariance, dtype=np.float64)
    if c.size != 36:
        raise ValueError(f"twist covariance must be 6x6 or 36 entries, got shape {c.shape}")
    return tw, np.ascontiguousarray(c.reshape(36))


def _twist(tw: np.ndarray, t: MessageTypes) -> Any:
    V = t["geometry_msgs/msg/Vector3"]
    return t["geometry_msgs/msg/Twist"](
        linear=V(x=float(tw[0]), y=float(tw[1]), z=float(tw[2])),
        angular=V(x=float(tw[3]), y=float(tw[4]), z=float(tw[5])),
    )


def odometry_message(
    stamp_ns: int,
    twist: Any,
    twist_covariance: Any = None,
    pose: SE2 | SE3 | None = None,
    pose_covariance: Any = None,
    frame_id: str = ODOM_FRAME,
    child_frame_id: str = BASE_FRAME,
    types: Any = None,
    planar_variance: float = 0.0,
) -> Any:
    """nav_msgs/Odometry: body ``twist`` (6,) with 6x6 ``twist_covariance`` and an optional pose (dead reckoning).

    Without a pose the identity is written; without covariances zeros (ROS for "not filled in").
    """
    t = _as_types(types)
    tw, tc = _twist_parts(twist, twist_covariance)
    X = SE3.identity() if pose is None else pose
    pc = np.zeros(36) if pose_covariance is None else _ros_covariance_36(X, pose_covariance, planar_variance)
    return t["nav_msgs/msg/Odometry"](
        header=header_message(stamp_ns, frame_id, t),
        child_frame_id=child_frame_id,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose_message(X, t), covariance=pc),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(tw, t), covariance=tc),
    )


def twist_with_covariance_stamped(
    stamp_ns: int, twist: Any, covariance: Any = None, frame_id: str = BASE_FRAME, types: Any = None
) -> Any:
    """geometry_msgs/TwistWithCovarianceStamped from a 6-vector twist and its covariance."""
    t = _as_types(types)
    tw, tc = _twist_parts(twist, covariance)
    return t["geometry_msgs/msg/TwistWithCovarianceStamped"](
        header=header_message(stamp_ns, frame_id, t),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(tw, t), covariance=tc),
    )


def twist_stamped(stamp_ns: int, twist: Any, frame_id: str = BASE_FRAME, types: Any = None) -> Any:
    """geometry_msgs/TwistStamped from a 6-vector twist."""
    t = _as_types(types)
    tw, _ = _twist_parts(twist, None)
    return t["geometry_msgs/msg/TwistStamped"](header=header_message(stamp_ns, frame_id, t), twist=_twist(tw, t))


# ---------------------------------------------------------------------------------------------------------------
# Landmark clouds
# ---------------------------------------------------------------------------------------------------------------
class LandmarkReading(NamedTuple):
    """One landmark sensor reading: ``ids`` (k,) uint32, ``points`` (k, dim), ``covariances`` (k, dim, dim)."""

    stamp_ns: int
    frame_id: str
    ids: np.ndarray
    points: np.ndarray
    covariances: np.ndarray


# sensor_msgs/PointField datatype -> numpy little-endian format
_FORMATS = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}
_FLOAT32, _FLOAT64, _UINT32 = 7, 8, 6
_AXES = ("x", "y", "z")
_COV_FIELDS = {
    2: ("cov_xx", "cov_xy", "cov_yy"),
    3: ("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz"),
}
# (row, col) of each covariance field, upper triangle
_COV_INDEX = {
    2: ((0, 0), (0, 1), (1, 1)),
    3: ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)),
}


def _buffer(data: Any) -> memoryview:
    try:
        view = memoryview(data)
    except TypeError:  # a list of ints (rclpy accepts those)
        return memoryview(np.asarray(data, dtype=np.uint8))
    if view.ndim != 1 or view.itemsize != 1:
        view = view.cast("B")
    return view


_MAX_VARIANCE = 1e100  # beyond this a product of two variances could overflow; no sensor reports such values


def _check_definite(C: np.ndarray) -> None:
    """Raise unless each (k, n, n) symmetric matrix is positive definite (leading minors, Sylvester's criterion)."""
    flat = C.reshape(len(C), -1)
    d = flat[:, :: C.shape[-1] + 1]
    if not math.isfinite(flat.sum()) or d.min() <= 0.0 or np.abs(flat).max() > _MAX_VARIANCE:
        raise MessageError("bad_variance", "zero, negative, huge or non-finite variance")
    a, b, e = flat[:, 0], flat[:, 1], flat[:, C.shape[-1] + 1]
    m2 = a * e - b * b
    ok = m2 > 0.0
    if C.shape[-1] == 3:
        c, f, i = flat[:, 2], flat[:, 5], flat[:, 8]
        ok &= a * (e * i - f * f) - b * (b * i - f * c) + c * (b * f - e * c) > 0.0
    if not ok.all():
        raise MessageError("not_psd", f"point {int(np.argmin(ok))} has a covariance that is not positive definite")


def landmarks_from_cloud(msg: Any, dim: int, max_points: int = MAX_CLOUD_POINTS) -> LandmarkReading:
    """sensor_msgs/PointCloud2 of the landmark schema -> :class:`LandmarkReading` with points of size ``dim``.

    Fields: ``x, y`` (and ``z`` when dim is 3) FLOAT64 or FLOAT32, ``id`` UINT32, and either the upper-triangle
    covariance fields (``cov_xx, cov_xy, cov_yy``; for dim 3 ``cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz``)
    FLOAT64, or ``sigma`` (FLOAT64/FLOAT32, isotropic standard deviation). A cloud carrying the 3D covariance
    fields is also a valid 2D cloud (its xy block is used). Anything else raises :class:`MessageError`.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    try:
        return _decode_cloud(msg, dim, max_points)
    except MessageError:
        raise
    except (AttributeError, TypeError, ValueError, OverflowError, IndexError, KeyError) as err:
        raise MessageError("malformed", str(err)) from None


class _Layout(NamedTuple):
    dtype: np.dtype
    full: bool  # cov_* fields, else sigma


# A bag uses one or two layouts; validating and building the dtype once per layout halves the decoding time.
_LAYOUTS: dict[tuple, _Layout] = {}


def cloud_fields(key_fields: tuple) -> dict[str, tuple[int, int, int]]:
    """PointCloud2 fields as ``{name: (offset, datatype, count)}``; a name given twice is a MessageError."""
    fields: dict[str, tuple[int, int, int]] = {}
    for name, offset, datatype, count in key_fields:
        name = str(name)
        if name in fields:
            raise MessageError("duplicate_field", name)
        fields[name] = (int(offset), int(datatype), int(count))
    return fields


def records_dtype(fields: dict, wanted: Sequence[str], point_step: int, datatypes: Callable[[str], tuple]) -> np.dtype:
    """The numpy record type reading ``wanted`` fields from points of ``point_step`` bytes, after the checks every
    landmark field set shares: each field present, of a datatype in ``datatypes(name)``, scalar, inside the point,
    and no two overlapping. Raises MessageError naming the field."""
    layout = []
    for name in wanted:
        if name not in fields:
            raise MessageError("missing_field", name)
        offset, datatype, count = fields[name]
        if datatype not in datatypes(name):
            raise MessageError("bad_datatype", f"{name} has datatype {datatype}")
        if count != 1:
            raise MessageError("bad_count", f"{name} has count {count}")
        size = int(_FORMATS[datatype][-1])
        if offset < 0 or offset + size > point_step:
            raise MessageError("point_step", f"{name} at offset {offset} does not fit point_step {point_step}")
        layout.append((offset, size, name, _FORMATS[datatype]))
    layout.sort()
    for (o1, s1, n1, _), (o2, _, n2, _) in zip(layout, layout[1:]):
        if o1 + s1 > o2:
            raise MessageError("field_overlap", f"{n1} and {n2}")
    return np.dtype(
        {
            "names": [n for _, _, n, _ in layout],
            "formats": [f for _, _, _, f in layout],
            "offsets": [o for o, _, _, _ in layout],
            "itemsize": point_step,
        }
    )


def _layout(dim: int, point_step: int, key_fields: tuple) -> _Layout:
    fields = cloud_fields(key_fields)
    wanted = list(_AXES[:dim]) + ["id"]
    cov_names = _COV_FIELDS[dim]
    full = all(n in fields for n in cov_names)
    if full:
        wanted += cov_names
    elif "sigma" in fields:
        wanted.append("sigma")
    else:
        missing = [n for n in cov_names if n not in fields]
        raise MessageError("missing_field", f"{', '.join(missing)} (or sigma)")
    allowed = {"id": (_UINT32,), "sigma": (_FLOAT64, _FLOAT32)}

    def datatypes(name: str) -> tuple:
        return allowed.get(name, (_FLOAT64, _FLOAT32) if name in _AXES else (_FLOAT64,))

    return _Layout(records_dtype(fields, wanted, point_step, datatypes), full)


def cloud_records(msg: Any, dim: int, max_points: int, layout_of: Callable, cache: dict) -> tuple:
    """The checks every landmark field set shares: endianness, counts, row_step, data length.

    ``layout_of(dim, point_step, fields)`` builds the numpy record layout of a field set (raising MessageError for
    missing or mistyped fields); layouts are kept in ``cache`` by (dim, point_step, fields). Returns (stamp_ns,
    frame_id, records, layout).
    """
    stamp = stamp_to_ns(msg.header.stamp)
    frame = str(msg.header.frame_id)
    if msg.is_bigendian:
        raise MessageError("big_endian")
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    k = height * width
    if k > max_points:
        raise MessageError("too_many_points", f"{width}x{height} > {max_points}")
    key = (dim, point_step, tuple((f.name, f.offset, f.datatype, f.count) for f in msg.fields))
    layout = cache.get(key)
    if layout is None:
        layout = layout_of(dim, point_step, key[2])
        if len(cache) < 256:
            cache[key] = layout
    if row_step != width * point_step:
        raise MessageError("row_step", f"row_step {row_step} != width {width} * point_step {point_step}")
    buf = _buffer(msg.data)
    if buf.nbytes != height * row_step:
        raise MessageError("data_length", f"{buf.nbytes} bytes, expected {height} * {row_step}")
    return stamp, frame, np.frombuffer(buf, dtype=layout.dtype, count=k), layout


def _decode_cloud(msg: Any, dim: int, max_points: int) -> LandmarkReading:
    stamp, frame, rec, layout = cloud_records(msg, dim, max_points, _layout, _LAYOUTS)
    k = len(rec)
    points = np.empty((k, dim))
    for i, axis in enumerate(_AXES[:dim]):
        points[:, i] = rec[axis]
    if not math.isfinite(points.sum()):
        raise MessageError("nonfinite_point")
    ids = rec["id"].astype(np.uint32)
    if layout.full:
        C = np.empty((k, dim, dim))
        for name, (r, c) in zip(_COV_FIELDS[dim], _COV_INDEX[dim]):
            C[:, r, c] = C[:, c, r] = rec[name]
        if k:
            _check_definite(C)
    else:
        sigma = rec["sigma"].astype(np.float64)
        if not (np.isfinite(sigma) & (sigma > 0.0)).all():
            raise MessageError("bad_variance", "sigma must be finite and positive")
        C = (sigma * sigma)[:, None, None] * np.eye(dim)
    return LandmarkReading(stamp, frame, ids, points, C)


def landmark_cloud(
    ids: Any,
    points: Any,
    covariances: Any = None,
    *,
    sigma: Any = None,
    stamp_ns: int,
    frame_id: str = BASE_FRAME,
    types: Any = None,
    point_datatype: str = "float64",
    validate: bool = True,
) -> Any:
    """Build a landmark sensor_msgs/PointCloud2 (one row, little-endian, dense).

    ``points`` (k, 2) or (k, 3) (z = 0 for 2D), ``ids`` (k,), and either ``covariances`` (k, dim, dim), written as
    the upper-triangle ``cov_*`` fields, or ``sigma`` (scalar or (k,)), written as the ``sigma`` field.
    ``point_datatype`` 'float32' writes x, y, z as FLOAT32 (sigma too). ``validate=False`` skips the value
    checks so tests can build malformed clouds; shapes are always checked.
    """
    t = _as_types(types)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (k, 2) or (k, 3), got {pts.shape}")
    k, dim = pts.shape
    ids = np.asarray(ids)
    if ids.shape != (k,):
        raise ValueError(f"ids must have shape ({k},), got {ids.shape}")
    if validate and ((ids < 0).any() or (ids > np.iinfo(np.uint32).max).any()):
        raise ValueError("ids must fit uint32")
    if (covariances is None) == (sigma is None):
        raise ValueError("give exactly one of covariances and sigma")
    if point_datatype not in ("float64", "float32"):
        raise ValueError(f"point_datatype must be 'float64' or 'float32', got {point_datatype!r}")
    fsize, fcode, ffmt = (8, _FLOAT64, "<f8") if point_datatype == "float64" else (4, _FLOAT32, "<f4")

    names, formats, offsets, codes = [], [], [], []

    def add(name: str, fmt: str, code: int, size: int, at: int) -> int:
        names.append(name)
        formats.append(fmt)
        offsets.append(at)
        codes.append(code)
        return at + size

    off = 0
    for axis in _AXES:
        off = add(axis, ffmt, fcode, fsize, off)
    off = (off + 7) // 8 * 8
    if covariances is not None:
        C = np.asarray(covariances, dtype=np.float64)
        if C.shape != (k, dim, dim):
            raise ValueError(f"covariances must have shape ({k}, {dim}, {dim}), got {C.shape}")
        if validate and k:
            _check_definite(C)
        for name in _COV_FIELDS[dim]:
            off = add(name, "<f8", _FLOAT64, 8, off)
    else:
        s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (k,))
        if validate and not (np.isfinite(s) & (s > 0.0)).all():
            raise ValueError("sigma must be finite and positive")
        off = add("sigma", ffmt, fcode, fsize, off)
    off = add("id", "<u4", _UINT32, 4, off)
    point_step = (off + 7) // 8 * 8
    if validate and not np.isfinite(pts).all():
        raise ValueError("points must be finite")

    rec = np.zeros(k, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}))
    for i in range(dim):
        rec[_AXES[i]] = pts[:, i]
    rec["id"] = ids
    if covariances is not None:
        for name, (r, c) in zip(_COV_FIELDS[dim], _COV_INDEX[dim]):
            rec[name] = C[:, r, c]
    else:
        rec["sigma"] = s
    return cloud_message(rec, names, offsets, codes, stamp_ns, frame_id, t)


MAP_CLOUD_FIELDS = (("x", 0, _FLOAT32), ("y", 4, _FLOAT32), ("z", 8, _FLOAT32), ("id", 12, _UINT32),
                    ("x64", 16, _FLOAT64), ("y64", 24, _FLOAT64), ("z64", 32, _FLOAT64))
"""(name, offset, PointField datatype) of :func:`landmark_map_cloud`'s points (point_step 40)."""


def landmark_map_cloud(ids: Any, positions: Any, stamp_ns: int, frame_id: str = MAP_FRAME,
                       types: Any = None) -> Any:
    """The landmark map as a PointCloud2 that RViz2 draws: ``x y z`` FLOAT32, ``id`` UINT32, and the exact
    coordinates as ``x64 y64 z64`` FLOAT64 (z = 0 for a 2-D map).

    RViz2's XYZ position transformer accepts FLOAT32 x/y/z only (rviz_default_plugins ``XYZPCTransformer``
    checks the x field's datatype); float32 keeps ~7 significant digits (0.1 mm at 1 km), so consumers that need
    the map itself read the FLOAT64 fields.
    """
    t = _as_types(types)
    pos = np.asarray(positions, dtype=np.float64)
    k = len(pos)
    if k and (pos.ndim != 2 or pos.shape[1] not in (2, 3)):
        raise ValueError(f"positions must have shape (k, 2) or (k, 3), got {pos.shape}")
    names = [n for n, _, _ in MAP_CLOUD_FIELDS]
    offsets = [o for _, o, _ in MAP_CLOUD_FIELDS]
    codes = [c for _, _, c in MAP_CLOUD_FIELDS]
    formats = ["<f4", "<f4", "<f4", "<u4", "<f8", "<f8", "<f8"]
    rec = np.zeros(k, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 40}))
    for i in range(pos.shape[1] if k else 0):
        rec[_AXES[i]] = pos[:, i]
        rec[_AXES[i] + "64"] = pos[:, i]
    rec["id"] = np.asarray(ids, dtype=np.uint32)
    return cloud_message(rec, names, offsets, codes, stamp_ns, frame_id, t)


def cloud_message(rec: np.ndarray, names: list, offsets: list, codes: list, stamp_ns: int, frame_id: str,
                  t: "MessageTypes") -> Any:
    """A one-row, little-endian, dense PointCloud2 holding the records ``rec`` (fields named, placed and typed by
    ``names``, ``offsets``, ``codes``), for every landmark field set."""
    k = len(rec)
    point_step = rec.dtype.itemsize
    PF = t["sensor_msgs/msg/PointField"]
    fields = [PF(name=n, offset=o, datatype=c, count=1) for n, o, c in zip(names, offsets, codes)]
    return t["sensor_msgs/msg/PointCloud2"](
        header=header_message(stamp_ns, frame_id, t),
        height=1,
        width=k,
        fields=fields,
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * k,
        data=t.uint8_sequence(rec.view(np.uint8).reshape(-1) if k else np.zeros(0, np.uint8)),
        is_dense=True,
    )


# ---------------------------------------------------------------------------------------------------------------
# Stereo pixel field set
# ---------------------------------------------------------------------------------------------------------------
STEREO_FIELDS = ("ul", "vl", "ur", "vr")
"""The pixel coordinates of a landmark in the left and right images of a rectified pair (``docs/bag_schema.md``)."""
STEREO_VARIANCE_FIELDS = ("var_ul", "var_vl", "var_ur", "var_vr")

_STEREO_DIM = 4
_STEREO_LAYOUTS: dict[tuple, Any] = {}


def is_stereo_cloud(msg: Any) -> bool:
    """Whether a PointCloud2 carries the stereo pixel field set (``ul`` and ``ur``)."""
    names = {str(f.name) for f in msg.fields}
    return "ul" in names and "ur" in names


def _stereo_datatypes(name: str) -> tuple:
    return (_UINT32,) if name == "id" else (_FLOAT64,) if name.startswith("var_") else (_FLOAT64, _FLOAT32)


def _stereo_layout(dim: int, point_step: int, key_fields: tuple) -> np.dtype:
    fields = cloud_fields(key_fields)
    wanted = list(STEREO_FIELDS) + ["id"] + list(STEREO_VARIANCE_FIELDS)
    missing = [n for n in wanted if n not in fields]
    if missing:  # all of them named at once
        raise MessageError("missing_field", ", ".join(missing))
    return records_dtype(fields, wanted, point_step, _stereo_datatypes)


class _StereoLayout(NamedTuple):
    dtype: np.dtype


def stereo_landmarks_from_cloud(msg: Any, max_points: int = MAX_CLOUD_POINTS) -> LandmarkReading:
    """A stereo pixel PointCloud2 -> :class:`LandmarkReading` with ``points`` (k, 4) = (ul, vl, ur, vr) [px] and
    ``covariances`` (k, 4, 4) the diagonal of the variances [px²].

    Fields: ``ul, vl, ur, vr`` FLOAT64 (FLOAT32 accepted), ``id`` UINT32, ``var_ul, var_vl, var_ur, var_vr``
    FLOAT64; the layout checks of the other field sets. A measured disparity ul − ur ≤ 0 is *not* an error (pixel
    noise makes it so for a far point; the model predicts from the state). Raises :class:`MessageError` with the
    reason codes of :func:`landmarks_from_cloud` (``nonfinite_point``, ``bad_variance``, ...).
    """
    try:
        stamp, frame, rec, _ = cloud_records(
            msg, _STEREO_DIM, max_points, lambda d, s, f: _StereoLayout(_stereo_layout(d, s, f)),
            _STEREO_LAYOUTS)
    except MessageError:
        raise
    except (AttributeError, TypeError, ValueError, OverflowError, IndexError, KeyError) as err:
        raise MessageError("malformed", str(err)) from None
    k = len(rec)
    points = np.empty((k, 4))
    var = np.empty((k, 4))
    for i, (name, vname) in enumerate(zip(STEREO_FIELDS, STEREO_VARIANCE_FIELDS)):
        points[:, i] = rec[name]
        var[:, i] = rec[vname]
    if not math.isfinite(points.sum()):
        raise MessageError("nonfinite_point", "a pixel coordinate is NaN or Inf")
    bad = ~((var > 0.0) & (var <= _MAX_VARIANCE)).all(axis=1)  # NaN fails both comparisons
    if bad.any():
        raise MessageError("bad_variance", f"point {int(np.argmax(bad))}: a pixel variance is zero, negative, huge "
                           "or not finite")
    return LandmarkReading(stamp, frame, rec["id"].astype(np.uint32), points, var[:, :, None] * np.eye(4))


def stereo_landmark_cloud(ids: Any, pixels: Any, variances: Any, *, stamp_ns: int, frame_id: str = BASE_FRAME,
                          types: Any = None, validate: bool = True) -> Any:
    """Build a stereo pixel PointCloud2 (one row, little-endian, dense, FLOAT64 values).

    ``pixels`` (k, 4) (ul, vl, ur, vr), ``ids`` (k,), ``variances`` (4,) for all points or (k, 4).
    ``validate=False`` skips the value checks so tests can build malformed clouds; shapes are always checked.
    """
    t = _as_types(types)
    m = np.asarray(pixels, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] != 4:
        raise ValueError(f"pixels must have shape (k, 4), got {m.shape}")
    k = len(m)
    ids = np.asarray(ids)
    if ids.shape != (k,):
        raise ValueError(f"ids must have shape ({k},), got {ids.shape}")
    var = np.broadcast_to(np.asarray(variances, dtype=np.float64), (k, 4))
    if validate:
        if k and ((ids < 0).any() or (ids > np.iinfo(np.uint32).max).any()):
            raise ValueError("ids must fit uint32")
        if not np.isfinite(m).all():
            raise ValueError("pixels must be finite")
        if k and not (np.isfinite(var).all() and (var > 0.0).all()):
            raise ValueError("variances must be finite and positive")
    names = list(STEREO_FIELDS) + list(STEREO_VARIANCE_FIELDS) + ["id"]
    offsets = [8 * i for i in range(len(names))]
    formats = ["<f8"] * 8 + ["<u4"]
    codes = [_FLOAT64] * 8 + [_UINT32]
    point_step = 8 * len(names)
    rec = np.zeros(k, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}))
    for i, (name, vname) in enumerate(zip(STEREO_FIELDS, STEREO_VARIANCE_FIELDS)):
        rec[name] = m[:, i]
        rec[vname] = var[:, i]
    rec["id"] = ids
    return cloud_message(rec, names, offsets, codes, stamp_ns, frame_id, t)
