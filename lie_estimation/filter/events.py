"""The events a :class:`~lie_estimation.filter.timeline.Timeline` takes (odometry, landmark readings), and the
merging of odometry runs for a consumer that cannot keep up. ``lie_estimation.filter.timeline`` re-exports them."""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional, Union

import numpy as np

__all__ = ["OdometryEvent", "LandmarkEvent", "Event", "coalesce_odometry", "odometry_ok"]


class OdometryEvent(NamedTuple):
    """A body twist stamped ``stamp_ns``, the motion since the previous odometry: (DoF,) or ROS (6,) with its
    covariance ((DoF, DoF), ROS 6x6 or 36 entries)."""

    stamp_ns: int
    twist: Any
    covariance: Any


class LandmarkEvent(NamedTuple):
    """One landmark reading: ids (k,), points (k, dim) in the body (or sensor) frame, covariances as accepted by
    :meth:`ESKF.correct_landmarks <lie_estimation.filter.eskf.ESKF.correct_landmarks>`."""

    stamp_ns: int
    ids: Any
    points: Any
    covariances: Any


Event = Union[OdometryEvent, LandmarkEvent]


def coalesce_odometry(events: list, t_prev: Optional[int], noise: str = "density") -> tuple[list, int]:
    """Merge each run of consecutive odometry events (no landmark reading between them) into one; for a
    consumer that cannot keep up (the live node sheds odometry this way, never landmark readings).

    ``events`` are in stamp order; ``t_prev`` is the stamp of the last odometry already given to the Timeline
    (None: the first odometry of the run only sets the clock and is kept alone). A run t_prev < t_1 < ... < t_n
    with twists ξ_k over (t_{k-1}, t_k] becomes one event at t_n over (t_prev, t_n], Δt = t_n - t_prev, with the
    time-weighted mean twist ξ̄ = Σ w_k ξ_k, w_k = (t_k - t_{k-1}) / Δt. The motion is exact when the twist is
    constant over the run (Exp(ξ a)·Exp(ξ b) = Exp(ξ (a + b))), first order otherwise. The covariance keeps
    the integrated displacement's: Σ̄ = Σ w_k² Σ_k for ``"sample"`` noise (W = Σ·dt·interval) and
    Σ̄ = Σ w_k Σ_k for ``"density"`` (W = Σ·dt). Odometry out of order is left as it is.

    Returns (the new event list, the number of odometry events merged away).
    """
    out: list = []
    merged = 0
    run: list = []

    def close() -> None:
        nonlocal merged, t_prev
        if not run:
            return
        if t_prev is None:  # the clock's first odometry: no interval to merge into
            out.append(run.pop(0))
            t_prev = out[-1].stamp_ns
        if len(run) == 1:
            out.append(run[0])
        elif run:
            span = run[-1].stamp_ns - t_prev
            twist = 0.0
            cov = 0.0
            t0 = t_prev
            shape = np.shape(run[0].covariance)
            for e in run:
                w = (e.stamp_ns - t0) / span
                t0 = e.stamp_ns
                twist = twist + w * np.asarray(e.twist, dtype=np.float64)
                cov = cov + (w * w if noise == "sample" else w) * np.asarray(e.covariance, dtype=np.float64).reshape(shape)
            out.append(OdometryEvent(run[-1].stamp_ns, twist, cov))
            merged += len(run) - 1
        t_prev = run[-1].stamp_ns if run else t_prev
        run.clear()

    for e in events:
        if isinstance(e, OdometryEvent):
            last = run[-1].stamp_ns if run else t_prev
            if last is not None and e.stamp_ns <= last:  # out of order: not part of a run
                close()
                out.append(e)
                continue
            run.append(e)
        else:
            close()
            out.append(e)
    close()
    return out, merged


def odometry_ok(event: OdometryEvent, n: int) -> bool:
    """Whether an odometry event is usable by a filter of ``n`` DoF: its shapes are checked (ValueError: a twist of 6
    or n entries, a covariance of 36 or n²); a non-finite value makes it invalid (False)."""
    t, c = event.twist, event.covariance
    t = (t if type(t) is np.ndarray else np.asarray(t, dtype=np.float64)).ravel().tolist()
    c = (c if type(c) is np.ndarray else np.asarray(c, dtype=np.float64)).ravel().tolist()
    if len(t) not in (6, n) or len(c) not in (36, n * n):
        raise ValueError(
            f"odometry needs a twist of 6 (ROS) or {n} entries and a covariance of 36 or {n * n}, got "
            f"{len(t)} and {len(c)}"
        )
    # NaN or Inf anywhere makes the sum non-finite (so would values near 1e308, equally unusable)
    return math.isfinite(sum(t)) and math.isfinite(sum(c))
