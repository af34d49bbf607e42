"""Odometry coalescing (``timeline.coalesce_odometry``), what the live node does when it is behind its inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3
from lie_estimation.filter.factory import make_eskf
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent, Timeline, coalesce_odometry

MS = 1_000_000
C6 = np.diag([0.01, 0.02, 1e-4, 1e-4, 1e-4, 0.005])
LANDMARKS = LandmarkMap({i: (5 * math.cos(i), 5 * math.sin(i)) for i in range(8)})


def _odometry(twists, start=0, step=MS // 2, jitter=None):
    stamps = start + step * np.arange(1, len(twists) + 1)
    if jitter is not None:
        stamps = stamps + jitter
    return [OdometryEvent(int(t), np.asarray(w, dtype=float), C6) for t, w in zip(stamps, twists)]


def _run(group, events, noise):
    P0 = np.eye(group.DoF) * 0.01
    tl = Timeline(make_eskf(group.identity(), P0), LANDMARKS if group is SE2 else None, lag=10.0, noise=noise)
    tl.feed(events)
    return tl.eskf.X.params, tl.eskf.P


@pytest.mark.parametrize("group", [SE2, SE3])
@pytest.mark.parametrize("noise", ["sample", "density"])
def test_a_run_at_constant_twist_moves_the_filter_exactly_as_the_messages_one_by_one(group, noise):
    twist = [0.8, 0.1, 0.05, 0.02, -0.03, 0.6]
    rng = np.random.default_rng(1)
    events = [OdometryEvent(0, np.asarray(twist), C6)] + _odometry(
        [twist] * 400, jitter=rng.integers(-100_000, 100_000, size=400))
    merged, n = coalesce_odometry(events, None, noise)
    assert n == 399 and len(merged) == 2  # the clock's first message alone, then one prediction
    assert merged[-1].stamp_ns == events[-1].stamp_ns
    X1, P1 = _run(group, events, noise)
    X2, P2 = _run(group, merged, noise)
    np.testing.assert_allclose(X2, X1, atol=1e-12)
    # the covariance is the integrated displacement's, to first order in the 0.2 s span
    assert np.linalg.norm(P2 - P1) <= 0.01 * np.linalg.norm(P1)
    assert np.linalg.norm(P2 - P1) > 0  # (not the same computation: the check above can fail)


def test_the_merged_twist_is_the_time_weighted_mean_and_the_covariance_the_displacements():
    t_prev = 1_000
    a = OdometryEvent(t_prev + 1_000, np.array([1.0, 0, 0, 0, 0, 0]), np.eye(6) * 4.0)
    b = OdometryEvent(t_prev + 4_000, np.array([3.0, 0, 0, 0, 0, 0]), np.eye(6) * 8.0)
    (m,), n = coalesce_odometry([a, b], t_prev, "sample")
    assert n == 1 and m.stamp_ns == b.stamp_ns
    np.testing.assert_allclose(m.twist[0], 0.25 * 1.0 + 0.75 * 3.0)
    np.testing.assert_allclose(np.diag(m.covariance), 0.25**2 * 4.0 + 0.75**2 * 8.0)
    (m,), _ = coalesce_odometry([a, b], t_prev, "density")
    np.testing.assert_allclose(np.diag(m.covariance), 0.25 * 4.0 + 0.75 * 8.0)


def test_landmark_readings_are_never_merged_or_dropped_and_runs_stop_at_them():
    odo = _odometry([[1.0, 0, 0, 0, 0, 0.1]] * 30, start=10 * MS)
    readings = [LandmarkEvent(odo[i].stamp_ns, [1], [[1.0, 0.0]], 0.1) for i in (9, 19)]
    events = sorted(odo + readings, key=lambda e: (e.stamp_ns, isinstance(e, LandmarkEvent)))
    out, n = coalesce_odometry(events, 10 * MS, "sample")
    assert [e for e in out if isinstance(e, LandmarkEvent)] == readings
    kinds = ["L" if isinstance(e, LandmarkEvent) else "O" for e in out]
    assert kinds == ["O", "L", "O", "L", "O"]
    # each merged prediction ends at the reading's stamp, so the reading is applied where it was taken
    assert out[0].stamp_ns == readings[0].stamp_ns and out[2].stamp_ns == readings[1].stamp_ns
    assert out[-1].stamp_ns == odo[-1].stamp_ns
    assert n == 30 - 3


def test_odometry_out_of_order_is_left_alone():
    odo = _odometry([[1.0, 0, 0, 0, 0, 0]] * 5, start=10 * MS)
    late = OdometryEvent(10 * MS - 5, np.zeros(6), C6)  # older than the Timeline's last odometry
    out, n = coalesce_odometry([late] + odo, 10 * MS, "sample")
    assert out[0] is late and len(out) == 2 and n == 4
    out, n = coalesce_odometry(odo[:1], 10 * MS, "sample")
    assert out == odo[:1] and n == 0
