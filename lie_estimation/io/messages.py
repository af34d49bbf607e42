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
from typing import Any, Callable, NamedTuple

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
    "as_types",
    "jazzy_typestore",
    "default_twist_covariance",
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
    "MAX_CLOUD_POINTS",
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
            typestore = jazzy_typestore()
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


def jazzy_typestore() -> Any:
    """The rosbags typestore of ROS 2 Jazzy, made once (rosbags is imported on first use only)."""
    if not _JAZZY:
        from rosbags.typesys import Stores, get_typestore

        _JAZZY.append(get_typestore(Stores.ROS2_JAZZY))
    return _JAZZY[0]


_DEFAULT_TYPES: list[MessageTypes] = []


def as_types(types: Any) -> MessageTypes:
    """``types`` as :class:`MessageTypes`: itself, a rosbags Typestore's classes, or (None) the Jazzy store's."""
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
    return as_types(types)["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def header_message(stamp_ns: int, frame_id: str, types: Any = None) -> Any:
    """std_msgs/Header with the given stamp and frame."""
    t = as_types(types)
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


def default_twist_covariance(default: Any) -> np.ndarray | None:
    """A twist covariance to use when a message has none: 6 variances (a diagonal) or a 6x6 (shape checked); None: none."""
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
    default = default_twist_covariance(default_covariance)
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
    t = as_types(types)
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
    t = as_types(types)
    return t["geometry_msgs/msg/PoseStamped"](header=header_message(stamp_ns, frame_id, t), pose=pose_message(X, t))


def pose_with_covariance_stamped(
    X: SE2 | SE3, P: Any, stamp_ns: int, frame_id: str = MAP_FRAME, types: Any = None, planar_variance: float = 0.0
) -> Any:
    """SE2/SE3 with local tangent covariance P -> geometry_msgs/PoseWithCovarianceStamped.

    ``planar_variance`` fills z, rot_x, rot_y of an SE2 estimate (see ``covariance.to_ros_covariance``).
    """
    t = as_types(types)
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
    t = as_types(types)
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
    t = as_types(types)
    tw, tc = _twist_parts(twist, covariance)
    return t["geometry_msgs/msg/TwistWithCovarianceStamped"](
        header=header_message(stamp_ns, frame_id, t),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(tw, t), covariance=tc),
    )


def twist_stamped(stamp_ns: int, twist: Any, frame_id: str = BASE_FRAME, types: Any = None) -> Any:
    """geometry_msgs/TwistStamped from a 6-vector twist."""
    t = as_types(types)
    tw, _ = _twist_parts(twist, None)
    return t["geometry_msgs/msg/TwistStamped"](header=header_message(stamp_ns, frame_id, t), twist=_twist(tw, t))


# ---------------------------------------------------------------------------------------------------------------
# Landmark clouds
# ---------------------------------------------------------------------------------------------------------------
