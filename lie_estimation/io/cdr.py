"""Hand-written CDR layouts: the fast paths that read or write ROS 2 messages as bytes, without message objects.

Every layout here is XCDR1 as ROS 2 (rmw, rosbags) writes it:

- a 4-byte encapsulation header: ``00 01 00 00`` (little-endian plain CDR) or ``00 00 00 00`` (big-endian);
- then the payload, each primitive aligned to its own size *relative to the payload start* (byte 4 of the data);
- a string is a uint32 length counting the terminating NUL, then its bytes (NUL included);
- a ``std_msgs/Header`` is ``int32 sec, uint32 nanosec, string frame_id``.

So every message used here starts ``stamp (8 bytes), frame_id length (at byte 12), frame_id``, and the doubles that
follow are found by rounding the end of the strings up to a multiple of 8 (relative to byte 4):

================================================  ==========================================================
message                                           doubles after the header strings (8-byte aligned)
================================================  ==========================================================
geometry_msgs/PoseStamped                         pose: position (3), orientation quaternion (4)
geometry_msgs/PoseWithCovarianceStamped           pose (7), covariance (36)
nav_msgs/Odometry (+ string child_frame_id)       pose (7), pose covariance (36), twist (6), covariance (36)
geometry_msgs/TwistWithCovarianceStamped          twist: linear (3), angular (3), covariance (36)
geometry_msgs/TwistStamped                        twist (6)
================================================  ==========================================================

This module is ROS-free (plain bytes and ``struct``): the bag tools, the replay and the live node all read and
write these messages through it. The node checks :class:`CdrWriter` against rclpy's own serialisation once per
writer (``localisation.publishing``).
"""

from __future__ import annotations

import math
import struct
from typing import Any, Optional, Sequence

import numpy as np

from .messages import MessageError, TwistReading, default_twist_covariance, check_twist_covariance

__all__ = [
    "LITTLE_ENDIAN_HEADER",
    "TWIST_OFFSETS",
    "odometry_pose_cdr",
    "pose_stamped_cdr",
    "TwistDecoder",
    "decode_twist_cdr",
    "CdrWriter",
]

LITTLE_ENDIAN_HEADER = b"\x00\x01\x00\x00"
"""The encapsulation header of little-endian plain CDR (what every writer here produces)."""

TWIST_OFFSETS = {
    "nav_msgs/msg/Odometry": 43,
    "geometry_msgs/msg/TwistWithCovarianceStamped": 0,
    "geometry_msgs/msg/TwistStamped": 0,
}
"""Doubles between the end of the header strings and the twist, per message type (Odometry: pose 7 + its
covariance 36). These are the types :class:`TwistDecoder` reads."""

_ODOMETRY = "nav_msgs/msg/Odometry"
_TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
_LE = {True: "<", False: ">"}
_HEAD = {True: struct.Struct("<iII"), False: struct.Struct(">iII")}
_LEN = {True: struct.Struct("<I"), False: struct.Struct(">I")}
_SIX = {True: struct.Struct("<6d"), False: struct.Struct(">6d")}
_POSE = struct.Struct("<7d")
_COV_BYTES = 36 * 8


# ---------------------------------------------------------------------------------------------------------------
# Reading poses
# ---------------------------------------------------------------------------------------------------------------
def odometry_pose_cdr(data: bytes) -> tuple:
    """(x, y, z, qx, qy, qz, qw) of a CDR nav_msgs/Odometry's pose, read in place (either byte order).

    Layout: header stamp, frame_id, child_frame_id (4-aligned), then the pose's doubles (8-aligned). Raises
    MessageError ``bad_cdr`` for data that is not plain CDR or is cut short.
    """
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


def pose_stamped_cdr(data: Any) -> tuple[int, tuple]:
    """(stamp_ns, (x, y, z, qx, qy, qz, qw)) of a little-endian CDR geometry_msgs/PoseStamped, without a message.

    Layout: 4-byte encapsulation, stamp (2 x uint32), frame_id (uint32 length + bytes), then 7 doubles aligned to
    8 relative to the payload start. Big-endian or truncated data raise MessageError (the caller falls back to the
    full deserialiser for anything unusual).
    """
    if len(data) < 16 or data[0] != 0 or data[1] != 1:
        raise MessageError("bad_cdr", "not little-endian plain CDR")
    sec, nsec, flen = struct.unpack_from("<IIL", data, 4)
    pos = ((16 + flen - 4 + 7) & ~7) + 4
    if pos + 56 > len(data):
        raise MessageError("bad_cdr", "truncated")
    return sec * 1_000_000_000 + nsec, _POSE.unpack_from(data, pos)


# ---------------------------------------------------------------------------------------------------------------
# Reading twists
# ---------------------------------------------------------------------------------------------------------------
class TwistDecoder:
    """Decode the twist of one message type from CDR bytes; ``decoder(data)`` -> :class:`TwistReading`.

    Equivalent to ``messages.twist_from_message(deserialize(data), default_covariance)`` (the same checks, the
    same errors) without building the message: the doubles follow the header strings at a computed offset
    (:data:`TWIST_OFFSETS`). Odometry covariances rarely change between messages, so the last validated one is
    kept and reused when the next message carries the same bytes; the covariance returned is therefore a
    read-only array.
    """

    def __init__(self, msgtype: str = _ODOMETRY, default_covariance: Any = None) -> None:
        if msgtype not in TWIST_OFFSETS:
            raise ValueError(f"no fast decoder for {msgtype}; supported: {', '.join(TWIST_OFFSETS)}")
        self.msgtype = msgtype
        self._odometry = msgtype == _ODOMETRY
        self._has_cov = msgtype != _TWIST_STAMPED
        self._offset = 8 * TWIST_OFFSETS[msgtype]
        default = default_twist_covariance(default_covariance)
        if default is not None:
            default = default.copy()
            default.setflags(write=False)
        self._default = default
        self._cov_key: bytes | None = None
        self._cov: np.ndarray | None = None
        self._frame_key = b""
        self._frame = ""

    def __call__(self, data: bytes | memoryview) -> TwistReading:
        n = len(data)
        if n < 16 or data[0] != 0 or data[1] > 1:
            raise MessageError("bad_cdr", "not plain CDR (encapsulation header)")
        little = data[1] == 1
        sec, nanosec, flen = _HEAD[little].unpack_from(data, 4)
        end = 16 + flen  # absolute offsets from here on; alignment is relative to byte 4
        if self._odometry:
            pos = ((end - 4 + 3) & ~3) + 4
            if pos + 4 > n:
                raise MessageError("bad_cdr", "truncated")
            (clen,) = _LEN[little].unpack_from(data, pos)
            fstart, end = pos + 4, pos + 4 + clen
        else:
            fstart = 16
        pos = ((end - 4 + 7) & ~7) + 4 + self._offset
        tend = pos + 48
        if tend + (_COV_BYTES if self._has_cov else 0) > n or end > n:
            raise MessageError("bad_cdr", "truncated")
        tw = _SIX[little].unpack_from(data, pos)
        if not all(map(math.isfinite, tw)):
            raise MessageError("nonfinite_twist")
        if self._has_cov:
            key = bytes(data[tend : tend + _COV_BYTES])
            if key == self._cov_key:
                cov = self._cov
            else:
                cov = check_twist_covariance(np.frombuffer(key, dtype="<f8" if little else ">f8"), self._default)
                if cov is not None and cov is not self._default:
                    cov.setflags(write=False)
                self._cov_key, self._cov = key, cov
        else:
            cov = self._default
        fkey = bytes(data[fstart : end - 1])
        if fkey != self._frame_key:
            self._frame_key, self._frame = fkey, fkey.decode("utf-8", "replace")
        return TwistReading(sec * 1_000_000_000 + nanosec, self._frame, np.array(tw), cov)


_DECODERS: dict[str, TwistDecoder] = {}


def decode_twist_cdr(data: bytes | memoryview, msgtype: str = _ODOMETRY,
                     default_covariance: Any = None) -> TwistReading:
    """One-shot form of :class:`TwistDecoder` (a cached decoder per type when there is no default covariance)."""
    if default_covariance is not None:
        return TwistDecoder(msgtype, default_covariance)(data)
    dec = _DECODERS.get(msgtype)
    if dec is None:
        dec = _DECODERS[msgtype] = TwistDecoder(msgtype)
    return dec(data)


# ---------------------------------------------------------------------------------------------------------------
# Writing poses
# ---------------------------------------------------------------------------------------------------------------
def _cdr_string(value: str) -> bytes:
    """A CDR string: uint32 length counting the NUL, then the bytes."""
    raw = value.encode() + b"\0"
    return struct.pack("<I", len(raw)) + raw


class CdrWriter:
    """Little-endian CDR bytes of a geometry_msgs/PoseWithCovarianceStamped (``odometry`` False) or a
    nav_msgs/Odometry (True) with fixed frame ids, refilled per message: stamp, pose (7 doubles) and covariance
    (36) in place, and for Odometry the twist (6 + 36) (:meth:`set_twist`). Padding bytes are zero.
    """

    def __init__(self, odometry: bool, frame_id: str, child_frame_id: Optional[str] = None) -> None:
        self.odometry = bool(odometry)
        body = bytearray(8) + _cdr_string(frame_id)  # stamp, header.frame_id
        if self.odometry:
            body += bytes(-len(body) % 4) + _cdr_string(child_frame_id or "")
        self._pose_at = 4 + ((len(body) + 7) & ~7)
        n_doubles = 43 + (42 if self.odometry else 0)
        self._buf = bytearray(LITTLE_ENDIAN_HEADER) + body
        self._buf += bytes(self._pose_at - len(self._buf) + 8 * n_doubles)

    def set_twist(self, twist: Any, covariance: Any) -> None:
        """Odometry only: the twist (6,) and its covariance (36 entries or 6x6; None: zeros)."""
        at = self._pose_at + 8 * 43
        struct.pack_into("<6d", self._buf, at, *np.asarray(twist, dtype=np.float64).tolist())
        c = np.zeros(36) if covariance is None else np.asarray(covariance, dtype="<f8").reshape(36)
        self._buf[at + 48: at + 48 + 288] = c.tobytes()

    def pose(self, stamp_ns: int, pose7: Sequence[float], covariance: np.ndarray) -> bytes:
        """The message bytes for this stamp, pose (x y z qx qy qz qw) and ROS covariance (36 float64)."""
        buf = self._buf
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        struct.pack_into("<iI", buf, 4, sec, nanosec)
        at = self._pose_at
        struct.pack_into("<7d", buf, at, *pose7)
        buf[at + 56: at + 344] = np.asarray(covariance, dtype="<f8").tobytes()
        return bytes(buf)
