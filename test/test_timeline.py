"""The time-ordered event processor: interval semantics, late data, rewinds, resets, determinism."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3
from lie_estimation.filter.factory import make_eskf
from lie_estimation.sensors.cartesian import observe
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.filter.timeline import Estimate, LandmarkEvent, OdometryEvent, Timeline, stack_estimates

MS = 1_000_000
LANDMARKS = LandmarkMap({i: (5 * math.cos(i), 5 * math.sin(i)) for i in range(8)})
C6 = np.diag([0.01, 0.01, 1e6, 1e6, 1e6, 0.005])
P0 = np.diag([0.01, 0.01, 0.005])


def _scenario(seed: int = 0, seconds: float = 3.0) -> list:
    """Odometry at ~50 Hz with jittered stamps, landmark readings at ~10 Hz between odometry stamps, in order."""
    rng = np.random.default_rng(seed)
    events = []
    X = SE2.identity()
    t = 0
    k = 0
    while t < seconds * 1e9:
        twist = np.array([1.0, 0.05, 0.0, 0.0, 0.0, 0.4 * math.sin(t * 1e-9)])
        if k % 5 == 2:  # a reading 7 ms before this odometry's stamp
            tm = t - 7 * MS
            ids = rng.choice(10, size=4, replace=False)  # 8 and 9 are unknown
            pts = np.array([observe(X, LANDMARKS.get(i) or (0.0, 0.0))[0] for i in ids])
            pts += 0.03 * rng.standard_normal(pts.shape)
            events.append(LandmarkEvent(tm, ids, pts, 0.03))
        events.append(OdometryEvent(t, twist + rng.normal(size=6) * 0.02, C6))
        X = X.rplus(twist[[0, 1, 5]] * 0.02)
        t += 20 * MS + int(rng.integers(-2 * MS, 2 * MS))
        k += 1
    events.sort(key=lambda e: e.stamp_ns)
    return events


def _timeline(lag: float = 0.5, **kw) -> Timeline:
    return Timeline(make_eskf(SE2.identity(), P0), LANDMARKS, lag=lag, **kw)


def _same(a: Estimate, b: Estimate) -> bool:
    return (
        a.stamp_ns == b.stamp_ns and a.kind == b.kind
        and np.array_equal(a.X.params, b.X.params) and np.array_equal(a.P, b.P)
        and [c.reason for c in a.corrections] == [c.reason for c in b.corrections]
    )


def _final(tl: Timeline) -> tuple:
    return tl.eskf.X.params.copy(), tl.eskf.P.copy()


def _delay(events: list, index: int, by: int) -> list:
    """Move events[index] ``by`` places later in the arrival order."""
    out = list(events)
    e = out.pop(index)
    out.insert(index + by, e)
    return out


def _latest_per_event(out: list) -> dict:
    """The last estimate emitted for each (stamp, kind): what a consumer keeping revisions ends up with."""
    return {(e.stamp_ns, e.kind): e for e in out}


# --- semantics ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("noise", ["density", "sample"])
def test_in_order_processing_is_the_documented_interval_arithmetic(noise: str) -> None:
    """Replay the rules by hand on a bare ESKF: the twist of t_k covers (t_{k-1}, t_k], readings split it."""
    events = _scenario(1)
    tl = _timeline(noise=noise)
    out = tl.feed(events)
    f = make_eskf(SE2.identity(), P0)
    ref = []
    t = t_odom = None
    odometry = [e for e in events if isinstance(e, OdometryEvent)]
    for e in events:
        if isinstance(e, OdometryEvent):
            if t_odom is not None:
                f.predict_twist(e.twist, e.covariance, (e.stamp_ns - t) * 1e-9, noise=noise,
                                interval=(e.stamp_ns - t_odom) * 1e-9)
            t = t_odom = e.stamp_ns
            ref.append((e.stamp_ns, f.X.params.copy(), f.P.copy()))
        else:
            cover = next(o for o in odometry if o.stamp_ns > e.stamp_ns)
            if t_odom is not None:
                f.predict_twist(cover.twist, cover.covariance, (e.stamp_ns - t) * 1e-9, noise=noise,
                                interval=(cover.stamp_ns - t_odom) * 1e-9)
            t = e.stamp_ns
            f.correct_landmarks(e.ids, e.points, e.covariances, LANDMARKS)
            ref.append((e.stamp_ns, f.X.params.copy(), f.P.copy()))
    assert len(out) == len(events) == len(ref)
    for est, (stamp, X, P) in zip(out, ref):
        assert est.stamp_ns == stamp and not est.revised
        np.testing.assert_array_equal(est.X.params, X)
        np.testing.assert_array_equal(est.P, P)
    assert tl.eskf.stats == f.stats
    assert tl.stats.rewinds == 0 and tl.pending == 0
    assert tl.eskf.stats.accepted > 0 and tl.eskf.stats.unknown_id > 0


def test_reading_waits_for_the_odometry_that_covers_it() -> None:
    tl = _timeline()
    assert tl.add_odometry(0, [1, 0, 0, 0, 0, 0], C6)[0].kind == "odometry"
    assert tl.add_landmarks(10 * MS, [0], [[4.0, 0.0]], 0.05) == []
    assert tl.pending == 1
    out = tl.add_odometry(20 * MS, [1, 0, 0, 0, 0, 0], C6)
    assert [(e.stamp_ns, e.kind) for e in out] == [(10 * MS, "landmarks"), (20 * MS, "odometry")]
    assert tl.pending == 0 and tl.time_ns == 20 * MS


def test_same_stamp_odometry_first() -> None:
    tl = _timeline()
    tl.add_odometry(0, [1, 0, 0, 0, 0, 0], C6)
    out = tl.add_landmarks(20 * MS, [0], [[4.98, 0.0]], 0.05)  # waits: odometry at 20 ms not yet there
    assert out == [] and tl.pending == 1
    out = tl.add_odometry(20 * MS, [1, 0, 0, 0, 0, 0], C6)
    assert [e.kind for e in out] == ["odometry", "landmarks"]
    # a second reading at the filter's time needs no odometry
    assert [e.kind for e in tl.add_landmarks(20 * MS, [1], [[1.0, 4.2]], 0.05)] == ["landmarks"]


def test_readings_before_the_first_odometry_are_applied_at_rest() -> None:
    tl = _timeline()
    X0 = tl.eskf.X
    y = observe(X0.rplus([0.05, -0.03, 0.01]), LANDMARKS.positions[:3])[0]
    out = tl.add_landmarks(-50 * MS, [0, 1, 2], y, 0.02)
    assert len(out) == 1 and out[0].stamp_ns == -50 * MS
    f = make_eskf(SE2.identity(), P0)
    f.correct_landmarks([0, 1, 2], y, 0.02, LANDMARKS)
    np.testing.assert_array_equal(tl.eskf.X.params, f.X.params)
    # the first odometry sets the clock without moving: its interval starts before the data
    est = tl.add_odometry(0, [1, 0, 0, 0, 0, 0.3], C6)[0]
    np.testing.assert_array_equal(est.X.params, f.X.params)
    est = tl.add_odometry(100 * MS, [1, 0, 0, 0, 0, 0.3], C6)[0]
    f.predict_twist([1, 0, 0, 0, 0, 0.3], C6, 0.1)
    np.testing.assert_array_equal(est.X.params, f.X.params)


def test_flush_extrapolates_the_last_twist() -> None:
    tl = _timeline()
    tl.add_odometry(0, [1, 0, 0, 0, 0, 0], C6)
    tl.add_odometry(20 * MS, [1, 0, 0, 0, 0, 0.2], C6)
    assert tl.add_landmarks(30 * MS, [0], [[4.9, 0.0]], 0.05) == []
    out = tl.flush()
    assert len(out) == 1 and out[0].stamp_ns == 30 * MS and tl.stats.extrapolated == 1
    f = make_eskf(SE2.identity(), P0)
    f.predict_twist([1, 0, 0, 0, 0, 0.2], C6, 0.02)
    f.predict_twist([1, 0, 0, 0, 0, 0.2], C6, 0.01)
    f.correct_landmarks([0], [[4.9, 0.0]], 0.05, LANDMARKS)
    np.testing.assert_array_equal(out[0].X.params, f.X.params)
    np.testing.assert_array_equal(out[0].P, f.P)


def test_stale_pending_reading_is_extrapolated_and_revised_when_its_odometry_comes() -> None:
    """Odometry stalls: a reading older than the lag is applied with the held twist; when the covering odometry
    then arrives (within the lag of its own stamp) the reading is re-applied with it, as in order."""
    lag = 0.1
    late = _timeline(lag=lag)
    late.add_odometry(0, [1, 0, 0, 0, 0, 0.1], C6)
    late.add_landmarks(50 * MS, [0], [[4.9, 0.1]], 0.05)
    out = late.add_landmarks(160 * MS, [1], [[0.0, 4.0]], 0.5)  # newest - lag > 50 ms: the first is forced
    assert [e.stamp_ns for e in out] == [50 * MS] and late.stats.extrapolated == 1
    late.add_odometry(170 * MS, [1, 0, 0, 0, 0, 0.3], C6)
    assert late.stats.rewinds == 1
    ordered = _timeline(lag=lag)
    ordered.feed([
        OdometryEvent(0, [1, 0, 0, 0, 0, 0.1], C6),
        LandmarkEvent(50 * MS, [0], [[4.9, 0.1]], 0.05),
        LandmarkEvent(160 * MS, [1], [[0.0, 4.0]], 0.5),
        OdometryEvent(170 * MS, [1, 0, 0, 0, 0, 0.3], C6),
    ])
    for a, b in zip(_final(late), _final(ordered)):
        np.testing.assert_array_equal(a, b)


# --- late data --------------------------------------------------------------------------------------------------------
def test_late_landmark_within_lag_gives_the_in_order_result_bit_for_bit() -> None:
    events = _scenario(2)
    ordered = _timeline()
    ref = ordered.feed(events)
    i = next(k for k, e in enumerate(events) if isinstance(e, LandmarkEvent) and k > 40)
    late = _delay(events, i, 12)  # ~12 events, ~0.2 s late, within the 0.5 s lag
    tl = _timeline()
    out = tl.feed(late)
    for a, b in zip(_final(tl), _final(ordered)):
        np.testing.assert_array_equal(a, b)
    assert tl.eskf.stats == ordered.eskf.stats  # counters reflect the events as re-applied, not twice
    assert tl.stats.rewinds == 1 and tl.stats.too_late == 0
    revised = [e for e in out if e.revised]
    assert 9 <= len(revised) <= 13
    final_ref = _latest_per_event(ref)
    final_out = _latest_per_event(out)
    assert final_ref.keys() == final_out.keys()
    assert all(_same(final_out[k], final_ref[k]) for k in final_ref)


def test_late_odometry_within_lag_gives_the_in_order_result() -> None:
    events = _scenario(3)
    ordered = _timeline()
    ordered.feed(events)
    i = next(k for k, e in enumerate(events) if isinstance(e, OdometryEvent) and k > 30
             and isinstance(events[k - 1], LandmarkEvent))  # it covers a reading: the split moves
    tl = _timeline()
    out = tl.feed(_delay(events, i, 6))
    for a, b in zip(_final(tl), _final(ordered)):
        np.testing.assert_array_equal(a, b)
    assert tl.stats.rewinds >= 1 and tl.stats.resets == 0
    assert any(e.revised for e in out)


def test_too_late_landmark_is_counted_and_dropped() -> None:
    events = _scenario(4)
    i = next(k for k, e in enumerate(events) if isinstance(e, LandmarkEvent) and k > 20)
    tl = _timeline(lag=0.2)
    tl.feed(_delay(events, i, 30))  # ~0.5 s late
    assert tl.stats.too_late == 1 and tl.stats.rewinds == 0
    without = _timeline(lag=0.2)
    without.feed(events[:i] + events[i + 1:])
    for a, b in zip(_final(tl), _final(without)):
        np.testing.assert_array_equal(a, b)


def test_too_late_odometry_resets_or_is_dropped() -> None:
    events = _scenario(5)
    i = next(k for k, e in enumerate(events) if isinstance(e, OdometryEvent) and k > 20)
    tl = _timeline(lag=0.2, reset_on_jump=False)
    tl.feed(_delay(events, i, 40))
    assert tl.stats.too_late == 1 and tl.stats.resets == 0
    tl = _timeline(lag=0.2)
    tl.feed(_delay(events, i, 40))
    assert tl.stats.resets == 1


def test_backwards_jump_resets_and_replays_like_the_first_pass(caplog) -> None:
    """A bag played twice in a loop: the second pass starts from the initial state and repeats the first."""
    events = _scenario(6, seconds=1.5)
    tl = _timeline(lag=0.3)
    first = tl.feed(events)
    with caplog.at_level(logging.WARNING, logger="lie_estimation.filter.timeline"):
        second = tl.feed(events)
    assert tl.stats.resets == 1
    assert any("time jumped back" in r.getMessage() and "resetting" in r.getMessage() for r in caplog.records)
    # the landmark readings before the first odometry of the second pass are too late (the clock has not jumped
    # yet when they arrive); from the first odometry on, the second pass repeats the first exactly
    j = next(k for k, e in enumerate(events) if isinstance(e, OdometryEvent))
    assert tl.stats.too_late == sum(isinstance(e, LandmarkEvent) for e in events[:j])
    assert len(second) == len(first) - j
    assert all(_same(a, b) for a, b in zip(second, first[j:]))
    assert tl.eskf.stats.accepted == 2 * sum(1 for e in first for c in e.corrections if c.accepted)


def test_explicit_reset_logs_the_reason(caplog) -> None:
    tl = _timeline()
    tl.feed(_scenario(7, seconds=0.5))
    with caplog.at_level(logging.WARNING, logger="lie_estimation.filter.timeline"):
        tl.reset("operator asked")
    assert "operator asked" in caplog.text and tl.stats.resets == 1
    np.testing.assert_array_equal(tl.eskf.X.params, SE2.identity().params)
    np.testing.assert_array_equal(tl.eskf.P, P0)
    assert tl.time_ns is None and tl.history == 0


# --- determinism, bounds, input checks -------------------------------------------------------------------------------
def test_one_by_one_and_batch_feeding_are_identical() -> None:
    events = _delay(_delay(_scenario(8), 50, 7), 90, 4)  # with some late data, so that rewinds happen
    seen = []
    a = _timeline(callback=seen.append)
    out_a = a.feed(events)
    b = _timeline()
    out_b = []
    for e in events:
        out_b += b.add(e)
    assert len(out_a) == len(out_b) == len(seen) > len(events)
    assert all(_same(x, y) and x.revised == y.revised for x, y in zip(out_a, out_b))
    assert all(x is y for x, y in zip(out_a, seen))
    c = _timeline()
    out_c = c.feed(events)  # and again: no hidden state between runs
    assert all(_same(x, y) for x, y in zip(out_a, out_c))


def test_history_stays_within_the_lag() -> None:
    lag = 0.2
    tl = _timeline(lag=lag)
    longest = 0
    for e in _scenario(9, seconds=5.0):
        tl.add(e)
        longest = max(longest, tl.history)
    # ~50 odometry + 10 readings per second; the window is lag plus one odometry interval
    assert longest <= (lag + 0.05) * 60 + 3


def test_invalid_odometry_is_dropped_as_if_absent() -> None:
    events = _scenario(10, seconds=1.0)
    i = next(k for k, e in enumerate(events) if isinstance(e, OdometryEvent) and k > 10)
    bad = list(events)
    bad.insert(i, OdometryEvent(events[i].stamp_ns - MS, np.full(6, np.nan), C6))
    tl = _timeline()
    tl.feed(bad)
    assert tl.stats.invalid_odometry == 1
    ref = _timeline()
    ref.feed(events)
    for a, b in zip(_final(tl), _final(ref)):
        np.testing.assert_array_equal(a, b)


def test_input_checks() -> None:
    tl = _timeline()
    with pytest.raises(TypeError, match="integer"):
        tl.add_odometry(0.5, [1, 0, 0], np.eye(3))
    with pytest.raises(ValueError, match="twist"):
        tl.add_odometry(0, [1, 0], np.eye(2))
    with pytest.raises(ValueError, match="points"):
        tl.add_landmarks(0, [1, 2], [[1.0, 2.0]], 0.1)
    with pytest.raises(ValueError, match="covariances"):
        tl.add_landmarks(0, [1], [[1.0, 2.0]], np.eye(3))
    with pytest.raises(TypeError):
        tl.add(("odometry", 0))
    with pytest.raises(ValueError, match="landmark_map"):
        Timeline(make_eskf(SE2.identity(), P0)).add_landmarks(0, [1], [[1.0, 2.0]], 0.1)
    with pytest.raises(ValueError, match="lag"):
        Timeline(make_eskf(SE2.identity(), P0), lag=-1)
    assert tl.history == 0  # nothing malformed got in


def test_se3_timeline() -> None:
    lm = LandmarkMap({i: (3 * math.cos(i), 3 * math.sin(i), 0.5 * (i % 3 - 1)) for i in range(6)})
    tl = Timeline(make_eskf(SE3.identity(), np.eye(6) * 1e-3), lm, lag=0.3)
    X = SE3.identity()
    twist = np.array([0.5, 0.0, 0.05, 0.0, 0.02, 0.3])
    C = np.eye(6) * 1e-3
    for k in range(100):
        X = X.rplus(twist * 0.02)
        tl.add_odometry(k * 20 * MS, twist, C)
        if k % 5 == 0:
            tl.add_landmarks(k * 20 * MS + 5 * MS, lm.ids, observe(X, lm.positions)[0], 0.01)
    tl.flush()
    assert tl.eskf.stats.accepted == 20 * 6
    assert np.linalg.norm(X - tl.eskf.X) < 0.05


def _se3_events() -> tuple[LandmarkMap, list]:
    lm = LandmarkMap({i: (3 * math.cos(i), 3 * math.sin(i), 0.5 * (i % 3 - 1)) for i in range(6)})
    X, twist, events = SE3.identity(), np.array([0.5, 0.0, 0.05, 0.0, 0.02, 0.3]), []
    for k in range(60):
        X = X.rplus(twist * 0.02)
        events.append(OdometryEvent(k * 20 * MS, twist, np.eye(6) * 1e-3))
        if k % 5 == 0:
            events.append(LandmarkEvent(k * 20 * MS + 5 * MS, lm.ids, observe(X, lm.positions)[0], 0.01))
    return lm, events


@pytest.mark.parametrize("group", [SE2, SE3])
@pytest.mark.parametrize("kw", [{}, {"fast": False}, {"adaptation": {"method": "auto", "window": 500, "q0": 1.0, "s0": 1.0}}], ids=["lean", "generic", "auto"])
def test_stacked_estimates_are_each_estimates_numbers(group, kw) -> None:
    """stack_estimates (what replay reports) gives every estimate's X and P, bit for bit, on each filter class."""
    if group is SE2:
        lm, events, X0, P = LANDMARKS, _scenario(), SE2.identity(), P0
    else:
        (lm, events), X0, P = _se3_events(), SE3.identity(), np.eye(6) * 1e-3
    tl = Timeline(make_eskf(X0, P, **kw), lm, lag=0.3)
    out = [e for ev in events for e in tl.add(ev)] + tl.flush()
    assert len(out) == len(events) and tl.eskf.stats.accepted > 0
    fresh = [Estimate(e.stamp_ns, e.kind, e._state, e._eskf, e.revised) for e in out]  # nothing built yet
    params, covs = stack_estimates(fresh)
    assert np.array_equal(params, np.stack([e.X.params for e in out]))
    assert np.array_equal(covs, np.stack([e.P for e in out]))
    # a list that mixes filters (the auto start hands over to a new one) takes the one-by-one path, same numbers
    other = Timeline(make_eskf(X0, P, **kw), lm, lag=0.3)
    mixed = out[:3] + [e for e in other.add(events[0])]
    p2, c2 = stack_estimates(mixed)
    assert np.array_equal(p2, np.stack([e.X.params for e in mixed])) and np.array_equal(c2, np.stack([e.P for e in mixed]))
    with pytest.raises(ValueError, match="at least one"):
        stack_estimates([])
    with pytest.raises(ValueError, match="at least one"):
        tl.eskf.stack_states([])
