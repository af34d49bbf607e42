"""The replay's IMU input: sensor_msgs/Imu messages of ``imu_topic`` as prediction events for the IMU process
models (``imu_model``, docs/eskf.md "IMU").

* ``imu``: each reading (a, ω) is a prediction event over the interval since the previous reading (the
  timeline's rule for odometry: the input at t_k holds over (t_{k−1}, t_k]); the odometry is not used.
* ``gyro_odometry``: each reading's ω_z with the latest wheel speed (v_x, v_y) of the odometry at or before its
  stamp is one event (v_x, v_y, 0, 0, 0, ω_z) with that odometry's covariance; before the first odometry, nothing.

The message's conventions are respected: a covariance with −1 in element 0 ("not provided") or all zero
("unknown") leaves the noise to the model's densities (``imu_*_noise_density``). The orientation is used only with
``imu_orientation_reference: roll_pitch`` (its roll and pitch, an absolute reference applied at the message's stamp:
:mod:`lie_estimation.filter.imu_orientation`); never silently otherwise: messages that carry one are counted
(``imu_orientation_ignored``) and a note says so. With the option, each message's orientation is counted by what
became of it (:data:`ORIENTATION_COUNTS`). Rejected and counted: malformed or non-finite messages
(``malformed_imu``), readings out of order (stamp not after the previous one: ``imu_out_of_order``) and saturated
ones (a component at or beyond ``imu_gyro_limit`` / ``imu_accel_limit``: ``imu_saturated``). A gap longer than
``imu_max_gap`` is counted (``imu_gaps``) and predicted over with the reading's covariance inflated by
(gap / imu_max_gap)². An IMU whose first stamp is more than :data:`CLOCK_OFFSET_LIMIT` from the other topics' first
is reported as stamped in another clock (``imu_clock_offset_s``; :func:`imu_notes`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..filter.imu import ImuModel, StaticAlignment, static_alignment
from ..filter.imu_orientation import ImuTwist, orientation_model
from ..filter.timeline import LandmarkEvent, OdometryEvent
from ..io import bagio
from ..io.imu_cdr import IMU, ImuReading, decode_imu_cdr
from ..io.messages import MessageError
from ..lie.se3 import SE3

__all__ = ["read_imu", "reading_covariance", "imu_events", "IMU_COUNTS", "alignment_of", "imu_notes",
           "CLOCK_OFFSET_LIMIT", "ORIENTATION_COUNTS"]

IMU_COUNTS = ("imu", "malformed_imu", "imu_out_of_order", "imu_saturated", "imu_gaps")

ORIENTATION_COUNTS = ("imu_orientation_used", "imu_orientation_ignored", "imu_orientation_not_provided",
                      "imu_orientation_no_covariance", "imu_orientation_invalid", "imu_orientation_near_vertical")
"""What became of the messages' orientations: used as roll/pitch measurements; ignored (present, but
``imu_orientation_reference`` is none); and with roll_pitch, not used: not provided (covariance[0] = −1), an
all-zero covariance without ``imu_orientation_sigma``, invalid, pitch too near ±90° (sensors/imu_orientation.py)."""

CLOCK_OFFSET_LIMIT = 1.0
"""Seconds between the first IMU stamp and the first stamp of the other topics beyond which the IMU is reported as
stamped in another clock (:func:`imu_notes`)."""


def imu_notes(counts: dict) -> list:
    """The replay's warnings about the IMU input: a clock offset at start-up, rejected readings, gaps."""
    out = []
    offset = counts.get("imu_clock_offset_s", 0.0)
    if offset:
        out.append(f"warning: the first IMU stamp is {offset:+.3f} s from the other topics' first: the IMU is "
                   "probably stamped in another clock (a constant offset); its readings will not line up")
    bad = {k: counts.get(k, 0) for k in ("malformed_imu", "imu_out_of_order", "imu_saturated", "imu_gaps")}
    if any(bad.values()):
        out.append("IMU: " + ", ".join(f"{v} {k}" for k, v in bad.items() if v))
    if counts.get("imu_orientation_ignored"):
        out.append(f"IMU orientation: {counts['imu_orientation_ignored']} messages carry one, not used "
                   "(imu_orientation_reference none; roll_pitch uses it as a roll/pitch reference)")
    unused = {k: counts.get(k, 0) for k in ORIENTATION_COUNTS[2:]}
    if "imu_orientation_used" in counts:  # roll_pitch on: say what became of the orientations
        out.append(f"IMU orientation (roll_pitch): {counts['imu_orientation_used']} used"
                   + "".join(f", {v} {k.removeprefix('imu_orientation_')}" for k, v in unused.items() if v))
    return out


def reading_covariance(r: ImuReading) -> Optional[np.ndarray]:
    """The 6x6 covariance of a reading in its order (a, ω), None when the message gives none ("not provided", −1,
    or "unknown", all zero: the model's densities apply)."""
    g, a = r.angular_velocity_covariance, r.linear_acceleration_covariance
    if g is None or a is None or not np.any(g) or not np.any(a):
        return None
    cov = np.zeros((6, 6))
    cov[:3, :3], cov[3:, 3:] = a, g
    return cov


def read_imu(path: str | Path, params: Any) -> tuple[list, dict]:
    """The accepted readings of ``params.imu_topic`` as (stamp_ns, reading (6,), covariance 6x6 or None), in log
    order, and the counts of :data:`IMU_COUNTS`."""
    counts = {k: 0 for k in IMU_COUNTS}
    model = orientation_model(params)
    if model is not None:  # roll_pitch: every outcome counted (off: imu_orientation_ignored, once there is one)
        counts.update({k: 0 for k in ORIENTATION_COUNTS if k != "imu_orientation_ignored"})
    out: list = []
    last = None
    with bagio.open_bag(path) as bag:
        info = bag.topics.get(params.imu_topic)
        if info is None:
            raise ValueError(f"{path}: imu_model {params.imu_model} needs the IMU topic {params.imu_topic}, not in the "
                             f"bag")
        if info.msgtype != IMU:
            raise ValueError(f"{path}: {params.imu_topic} has type {info.msgtype}, not {IMU}")
        for raw in bag.raw([params.imu_topic]):
            try:
                r = decode_imu_cdr(raw.data)
            except MessageError:
                counts["malformed_imu"] += 1
                continue
            if last is not None and r.stamp_ns <= last:
                counts["imu_out_of_order"] += 1
                continue
            if (np.max(np.abs(r.angular_velocity)) >= params.imu_gyro_limit
                    or np.max(np.abs(r.linear_acceleration)) >= params.imu_accel_limit):
                counts["imu_saturated"] += 1
                continue
            last = r.stamp_ns
            cov = reading_covariance(r)
            reading = r.reading
            if model is None:
                if r.orientation is not None:
                    counts["imu_orientation_ignored"] = counts.get("imu_orientation_ignored", 0) + 1
            else:  # the roll/pitch reference (sensors/imu_orientation.py), carried by the reading to its event
                m, why = model.measurement(r.orientation, r.orientation_covariance)
                counts["imu_orientation_" + why] += 1
                if m is not None:
                    reading = ImuTwist(reading, r.stamp_ns, m)
            out.append((r.stamp_ns, reading, cov))
            counts["imu"] += 1
    return out, counts


def _inflate(readings: list, max_gap_ns: float, counts: dict, density_cov: np.ndarray) -> list:
    """The readings with a gap before them longer than ``max_gap_ns`` given the inflated covariance."""
    out = []
    for i, (stamp, reading, cov) in enumerate(readings):
        if i and stamp - readings[i - 1][0] > max_gap_ns:
            counts["imu_gaps"] += 1
            base = density_cov if cov is None else cov
            cov = base * ((stamp - readings[i - 1][0]) / max_gap_ns) ** 2
        out.append((stamp, reading, cov))
    return out


def imu_events(path: str | Path, params: Any, events: list) -> tuple[list, dict]:
    """The replay's events with the IMU's predictions in place of the odometry's (module docstring): ``events``
    are :func:`~lie_estimation.pipelines.replay.read_bag`'s; returns (events in stamp order, counts)."""
    readings, counts = read_imu(path, params)
    others = [e.stamp_ns for e in events]
    if readings and others:  # a constant offset between the IMU's clock and the others' (docs/bag_schema.md)
        offset = 1e-9 * (readings[0][0] - min(others))
        counts["imu_clock_offset_s"] = offset if abs(offset) > CLOCK_OFFSET_LIMIT else 0.0
    if len(readings) > 1:
        dt = float(np.median(np.diff([r[0] for r in readings]))) * 1e-9
    else:
        dt = 0.01
    # the per-reading covariance white noise of the model's densities has at the IMU's rate
    dens = np.zeros((6, 6))
    dens[:3, :3] = np.eye(3) * params.imu_accel_noise_density ** 2 / dt
    dens[3:, 3:] = np.eye(3) * params.imu_gyro_noise_density ** 2 / dt
    readings = _inflate(readings, params.imu_max_gap * 1e9, counts, dens)
    landmarks = [e for e in events if isinstance(e, LandmarkEvent)]
    zero = np.zeros((6, 6))  # "no covariance": the model's densities
    zero.setflags(write=False)  # shared by every event: read-only, so that nothing can change it behind them
    if params.imu_model == "imu":
        new = [OdometryEvent(s, r, zero if c is None else c) for s, r, c in readings]
    else:
        odom = sorted((e for e in events if isinstance(e, OdometryEvent)), key=lambda e: e.stamp_ns)
        stamps = np.array([e.stamp_ns for e in odom], dtype=np.int64)
        new = []
        for s, r, c in readings:
            j = int(np.searchsorted(stamps, s, side="right")) - 1
            if j < 0:
                continue
            o = odom[j]
            tw = np.asarray(o.twist, dtype=np.float64).reshape(-1)
            if tw.size == 3:
                tw = np.array([tw[0], tw[1], 0.0, 0.0, 0.0, tw[2]])
            twist = np.array([tw[0], tw[1], 0.0, 0.0, 0.0, r[5]])
            cov = np.asarray(o.covariance, dtype=np.float64).reshape(-1)
            cov = cov.reshape(6, 6) if cov.size == 36 else np.pad(cov.reshape(3, 3), ((0, 3), (0, 3)))
            new.append(OdometryEvent(s, twist, cov))
    merged = sorted(new + landmarks, key=lambda e: (e.stamp_ns, isinstance(e, LandmarkEvent)))
    return merged, counts


def alignment_of(events: list, params: Any) -> Optional[StaticAlignment]:
    """The static alignment of the first second of IMU events (``imu_static_alignment``), None if not stationary."""
    imu = [e for e in events if isinstance(e, OdometryEvent)][:2000]
    if not imu:
        return None
    extrinsic = None if params.imu_extrinsic is None else SE3(np.asarray(params.imu_extrinsic, dtype=np.float64))
    model = ImuModel(params.imu_gyro_noise_density, params.imu_accel_noise_density, gravity=params.imu_gravity,
                     extrinsic=extrinsic)
    return static_alignment(np.array([e.stamp_ns for e in imu]), np.stack([np.asarray(e.twist) for e in imu]),
                            model, accel_bias_sigma=params.imu_accel_bias_sigma)
