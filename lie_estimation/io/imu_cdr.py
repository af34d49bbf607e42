"""sensor_msgs/msg/Imu as CDR bytes, both ways, with the message's conventions (the layouts of :mod:`.cdr`).

After the header (stamp, frame_id) come 37 doubles, 8-byte aligned: orientation (x, y, z, w), its covariance (9),
angular_velocity (3), its covariance (9), linear_acceleration (3), its covariance (9). REP-145 / the message
definition: a covariance whose element 0 is −1 means "this quantity is not provided" (orientation: the IMU gives
no orientation); an all-zero covariance means "unknown". :class:`ImuReading` keeps both apart
(``*_covariance`` None for −1; ``*_known`` False for all-zero), so that the filter uses its own noise densities
then, never a zero variance.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple, Optional, Sequence

import numpy as np

from .cdr import LITTLE_ENDIAN_HEADER
from .messages import MessageError

__all__ = ["IMU", "ImuReading", "decode_imu_cdr", "ImuWriter"]

IMU = "sensor_msgs/msg/Imu"
"""The message type name."""

_HEAD = {True: struct.Struct("<iII"), False: struct.Struct(">iII")}
_DOUBLES = {True: struct.Struct("<37d"), False: struct.Struct(">37d")}


class ImuReading(NamedTuple):
    """One decoded IMU message. ``orientation`` (x, y, z, w) is None when not provided (covariance[0] = −1);
    the covariances are (3, 3), None when not provided, zeros when unknown."""

    stamp_ns: int
    frame_id: str
    orientation: Optional[np.ndarray]
    orientation_covariance: Optional[np.ndarray]
    angular_velocity: np.ndarray
    angular_velocity_covariance: Optional[np.ndarray]
    linear_acceleration: np.ndarray
    linear_acceleration_covariance: Optional[np.ndarray]

    @property
    def reading(self) -> np.ndarray:
        """(a_x, a_y, a_z, ω_x, ω_y, ω_z): the process model's input order (linear first, as a ROS twist)."""
        return np.concatenate([self.linear_acceleration, self.angular_velocity])


def _cov(values: Sequence[float]) -> Optional[np.ndarray]:
    c = np.array(values, dtype=np.float64).reshape(3, 3)
    return None if c[0, 0] == -1.0 else c


def decode_imu_cdr(data: bytes | memoryview) -> ImuReading:
    """Decode CDR bytes of a sensor_msgs/Imu (either byte order); MessageError("bad_cdr") if malformed,
    ("nonfinite_imu") if the rates or accelerations are not finite."""
    n = len(data)
    if n < 16 or data[0] != 0 or data[1] > 1:
        raise MessageError("bad_cdr", "not plain CDR (encapsulation header)")
    little = data[1] == 1
    sec, nanosec, flen = _HEAD[little].unpack_from(data, 4)
    end = 16 + flen
    pos = ((end - 4 + 7) & ~7) + 4
    if flen < 1 or pos + 37 * 8 > n:
        raise MessageError("bad_cdr", "truncated")
    d = _DOUBLES[little].unpack_from(data, pos)
    w, a = d[13:16], d[25:28]
    if not all(map(math.isfinite, w + a)):
        raise MessageError("nonfinite_imu", "angular velocity or linear acceleration not finite")
    oc = _cov(d[4:13])
    frame = bytes(data[16:end - 1]).decode("utf-8", "replace")
    return ImuReading(sec * 1_000_000_000 + nanosec, frame, None if oc is None else np.array(d[0:4]), oc,
                      np.array(w), _cov(d[16:25]), np.array(a), _cov(d[28:37]))


class ImuWriter:
    """Little-endian CDR bytes of sensor_msgs/Imu with a fixed frame id, refilled per message (padding zero)."""

    def __init__(self, frame_id: str = "imu_link") -> None:
        raw = frame_id.encode() + b"\0"
        body = bytearray(8) + struct.pack("<I", len(raw)) + raw
        self._at = 4 + ((len(body) + 7) & ~7)
        self._buf = bytearray(LITTLE_ENDIAN_HEADER) + body
        self._buf += bytes(self._at - len(self._buf) + 37 * 8)

    def message(self, stamp_ns: int, angular_velocity: Sequence[float], linear_acceleration: Sequence[float],
                gyro_covariance: Optional[Sequence[float]] = None, accel_covariance: Optional[Sequence[float]] = None,
                orientation: Optional[Sequence[float]] = None,
                orientation_covariance: Optional[Sequence[float]] = None) -> bytes:
        """The bytes for one reading. A covariance None is written as all zeros ("unknown"); an ``orientation``
        None as (0, 0, 0, 1) with covariance element 0 = −1 ("not provided")."""
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        buf = self._buf
        struct.pack_into("<iI", buf, 4, sec, nanosec)
        if orientation is None:
            q, oc = (0.0, 0.0, 0.0, 1.0), [-1.0] + [0.0] * 8
        else:
            q = tuple(float(x) for x in orientation)
            oc = [0.0] * 9 if orientation_covariance is None else np.asarray(orientation_covariance).ravel().tolist()
        gc = [0.0] * 9 if gyro_covariance is None else np.asarray(gyro_covariance, float).ravel().tolist()
        ac = [0.0] * 9 if accel_covariance is None else np.asarray(accel_covariance, float).ravel().tolist()
        values = (list(q) + oc + [float(x) for x in angular_velocity] + gc
                  + [float(x) for x in linear_acceleration] + ac)
        _DOUBLES[True].pack_into(buf, self._at, *values)
        return bytes(buf)
