"""The IMU's roll/pitch reference in the filter's time line (``imu_orientation_reference: roll_pitch``; the
measurement model is :mod:`lie_estimation.sensors.imu_orientation`).

An IMU message stamped t_k carries the reading over (t_{k−1}, t_k] and, from an AHRS, the orientation at t_k. The
replay turns such a message into an odometry event whose twist is an :class:`ImuTwist`: the reading with the
message's stamp and its :class:`~lie_estimation.sensors.imu_orientation.RollPitchMeasurement`. An
:class:`OrientationTimeline` is a :class:`~lie_estimation.filter.timeline.Timeline` that, when a prediction ends at
the stamp of the twist's own message, applies that roll/pitch update right after it: the correction is part of the
message's event, so the time line's ordering, rewinds for late data and snapshots hold for it unchanged (a rewind
applies it again, deterministically). A prediction with the same twist that ends earlier (a landmark reading inside
the interval) does not apply it.

:func:`~lie_estimation.filter.assembly.make_filter` builds an :class:`OrientationTimeline` when the parameters ask
for the reference (:func:`orientation_model`), so the replay, the smoother's initial run and the node apply it alike.

The update is the filter's Kalman update (``ESKF.correct``, gated with the filter's χ² gate at 2 dof) with the roll
difference wrapped. Its outcomes are the time line's counters ``orientation_accepted``, ``orientation_gated``,
``orientation_invalid`` (one per message, whatever the rewinds), not the landmark counters of ``eskf.stats``, and its
innovations are not fed to the landmark sensor's whiteness monitor or noise adaptation (they are not that sensor's).
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..lie.se3 import SE3
from ..sensors.imu_orientation import RollPitchMeasurement, RollPitchModel
from .eskf import ESKF, Correction
from .timeline import Timeline, TimelineStats

__all__ = ["ImuTwist", "OrientationTimeline", "orientation_timeline", "orientation_model", "correct_roll_pitch",
           "ORIENTATION_COUNTS"]

ORIENTATION_COUNTS = ("orientation_accepted", "orientation_gated", "orientation_invalid")


class ImuTwist(np.ndarray):
    """An IMU reading (a_x, a_y, a_z, ω_x, ω_y, ω_z) that also carries its message's stamp and roll/pitch
    measurement (``stamp_ns``, ``roll_pitch``); to everything else it is the (6,) array of the reading."""

    stamp_ns: Optional[int]
    roll_pitch: Optional[RollPitchMeasurement]

    def __new__(cls, reading: Any, stamp_ns: int, roll_pitch: RollPitchMeasurement) -> "ImuTwist":
        obj = np.array(reading, dtype=np.float64).reshape(6).view(cls)
        obj.stamp_ns, obj.roll_pitch = int(stamp_ns), roll_pitch
        obj.setflags(write=False)
        return obj

    def __array_finalize__(self, obj: Any) -> None:
        self.stamp_ns = getattr(obj, "stamp_ns", None)
        self.roll_pitch = getattr(obj, "roll_pitch", None)

    def __reduce__(self) -> tuple:  # pickled (a parallel experiment) as what it is
        return ImuTwist, (np.asarray(self), self.stamp_ns, self.roll_pitch)


def correct_roll_pitch(eskf: ESKF, m: RollPitchMeasurement, model: RollPitchModel) -> Correction:
    """One roll/pitch update of ``eskf`` (module docstring); the filter's counters are left as they were."""
    stats = eskf.stats.as_tuple()
    # the innovation hook feeds the landmark sensor's whiteness and noise-adaptation statistics (filter/
    # adaptation.py): this innovation is not that sensor's, so the hook is off for this update
    hook = eskf._innovation_hook
    eskf._innovation_hook = None
    try:
        y_pred, H = model.predict(eskf.X)
        return eskf.correct(model.innovation(m.y, y_pred), np.zeros(2), H, m.R)
    finally:
        eskf._innovation_hook = hook
        eskf.stats.load(stats)


class _OrientationStats(TimelineStats):
    # no __slots__ of its own: TimelineStats iterates __slots__ (its counters), ``outcomes`` lives in __dict__
    def __init__(self) -> None:
        super().__init__()
        self.outcomes: dict = {}  # stamp -> reason of its message's update (a rewind overwrites, not adds)

    def as_dict(self) -> dict:
        """The time line's counters and those of the roll/pitch updates (module docstring)."""
        out = super().as_dict()
        reasons = list(self.outcomes.values())
        out.update({name: reasons.count(name.removeprefix("orientation_")) for name in ORIENTATION_COUNTS})
        return out


class OrientationTimeline(Timeline):
    """A :class:`~lie_estimation.filter.timeline.Timeline` that applies the roll/pitch measurements of
    :class:`ImuTwist` events (module docstring); ``orientation_model`` is their measurement model."""

    def __init__(self, *args: Any, orientation_model: RollPitchModel, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.orientation_model = orientation_model
        self.stats = _OrientationStats()

    def _predict(self, twist: Any, cov: Any, t0: int, t1: int, interval_ns: int) -> None:
        super()._predict(twist, cov, t0, t1, interval_ns)
        m = getattr(twist, "roll_pitch", None)
        if m is not None and t1 == twist.stamp_ns:  # the prediction that reaches the message's own stamp
            c = correct_roll_pitch(self.eskf, m, self.orientation_model)
            self.stats.outcomes[t1] = c.reason if c.reason in ("accepted", "gated") else "invalid"


def orientation_timeline(timeline: Timeline, model: RollPitchModel) -> OrientationTimeline:
    """The :class:`OrientationTimeline` of a freshly built plain Timeline (same filter, map and options); a time
    line that has processed events, or another kind (the auto start's), is refused (ValueError)."""
    if type(timeline) is not Timeline or timeline.history or timeline.pending or timeline.time_ns is not None:
        raise ValueError("the roll/pitch reference needs a new plain Timeline (not the auto start's)")
    return OrientationTimeline(timeline.eskf, timeline.landmark_map, lag=timeline.lag_ns * 1e-9,
                               noise=timeline.noise, callback=timeline.callback, reset_on_jump=timeline.reset_on_jump,
                               landmark_model=timeline.landmark_model, orientation_model=model)


def orientation_model(params: Any) -> Optional[RollPitchModel]:
    """The roll/pitch measurement model of ``imu_orientation_reference: roll_pitch`` (the IMU's mounting rotation
    from ``imu_extrinsic``, ``imu_orientation_sigma``); None when the parameters do not ask for it."""
    if getattr(params, "imu_orientation_reference", "none") != "roll_pitch":
        return None
    extrinsic = params.imu_extrinsic
    R_bi = None if extrinsic is None else SE3(np.asarray(extrinsic, dtype=np.float64)).rotation.matrix()
    return RollPitchModel(6, R_bi, getattr(params, "imu_orientation_sigma", None))
