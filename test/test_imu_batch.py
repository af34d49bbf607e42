"""Batched IMU predictions (filter/imu_batch.py, ``FastImuESKF.predict_batch``) against the lean step one reading at
a time, and the Timeline's ``batch`` option (held odometry, one ``predict_batch`` per run) against ``batch=0``:
the same numbers to 1e-12 relative, the same estimates in the same order, the same counters; the cases the batch
hands back to the step one by one; the replay that uses it. Its speed is measured by ``bench/bench_imu.py``."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE3
from lie_estimation.filter.factory import make_eskf
from lie_estimation.filter.fast_imu import MIN_BATCH, FastImuESKF
from lie_estimation.filter.imu import ImuModel, imu_state
from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent, Timeline
from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_imu_3d
from lie_estimation.sensors.landmarks import LandmarkMap

RTOL = 1e-12


def _run(duration: float = 4.0, seed: int = 5, landmark_rate: float = 10.0):
    run = simulate_imu_3d(ImuSimConfig(duration=duration, imu_rate=100.0, landmark_rate=landmark_rate, seed=seed))
    cfg = run.config
    model = ImuModel(cfg.gyro_noise_density, cfg.accel_noise_density, cfg.gyro_bias_density, cfg.accel_bias_density)
    P0 = np.diag(np.r_[np.full(6, 0.01), np.full(3, 4e-4), np.full(3, 2.5e-5), np.full(3, 2.5e-3)])
    X0, _ = imu_state(run.truth[0], P0[:9, :9], 5e-3, 5e-2)
    return run, model, X0, P0


def _same(a, b) -> None:
    """States (16 parameters) and covariances of two snapshots' estimates to RTOL."""
    Xa, Pa = a
    Xb, Pb = b
    assert np.max(np.abs(Xa.rminus(Xb))) <= RTOL * (1.0 + np.max(np.abs(Xb.params)))
    d = np.sqrt(np.diag(Pb))
    assert np.max(np.abs(Pa - Pb) / np.outer(d, d)) <= RTOL


@pytest.mark.parametrize("noise,with_cov", [("density", False), ("density", True), ("sample", True)])
def test_batch_is_the_lean_step_reading_by_reading(noise, with_cov) -> None:
    run, model, X0, P0 = _run()
    readings = list(run.readings[:300])
    rng = np.random.default_rng(1)
    dts = list(0.01 * (1.0 + 0.05 * rng.standard_normal(len(readings))))  # stamps jitter
    cov = np.diag([4e-2, 4e-2, 4e-2, 4e-4, 4e-4, 4e-4]) if with_cov else None
    covs = [None if cov is None else cov.copy() for _ in readings]  # equal bytes, distinct arrays
    one = make_eskf(X0, P0, process_model=model)
    many = make_eskf(X0, P0, process_model=model)
    assert type(many) is FastImuESKF and many.batch_predictions
    steps = []
    for r, c, dt in zip(readings, covs, dts):
        assert one.predict_twist(r, c, dt, noise=noise)
        steps.append(one.save_state())
    states = many.predict_batch(readings, covs, dts, noise=noise)
    assert len(states) == len(steps)
    for s, t in zip(states, steps):
        _same(many.state_estimate(s), one.state_estimate(t))
        assert s.stats == t.stats
    _same((many.X, many.P), (one.X, one.P))
    assert not many.P.flags.writeable and many.stats == one.stats
    # the filter goes on from the batch exactly as from the steps: a landmark update, then the lean step
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    k = next(k for k in sorted(run.observations) if len(run.observations[k][0]))
    ids, pts = run.observations[k]
    for f in (one, many):
        f.correct_landmarks(ids, pts, run.config.landmark_sigma, lmap)
        f.predict_twist(readings[0], covs[0], dts[0], noise=noise)
    _same((many.X, many.P), (one.X, one.P))


def test_what_the_batch_hands_back_to_the_step() -> None:
    """Mixed covariances, too few readings, a non-finite reading, an IMU extrinsic: one by one, bit for bit the lean
    step (and its rejections counted alike)."""
    run, model, X0, P0 = _run(1.5)
    n = MIN_BATCH + 10
    readings = [np.array(r) for r in run.readings[:n]]
    cases = {
        "mixed covariances": (readings, [None] * 10 + [np.eye(6) * 1e-3] * (n - 10), ImuModel()),
        "too few": (readings[:MIN_BATCH - 1], [None] * (MIN_BATCH - 1), ImuModel()),
        "non-finite": (readings[:5] + [np.full(6, np.nan)] + readings[6:], [None] * n, ImuModel()),
        "extrinsic": (readings, [None] * n, ImuModel(extrinsic=SE3.exp([0.1, 0.0, 0.0, 0.0, 0.0, 0.2]))),
    }
    for name, (rs, cs, m) in cases.items():
        one, many = make_eskf(X0, P0, process_model=m), make_eskf(X0, P0, process_model=m)
        steps = []
        for r, c in zip(rs, cs):
            one.predict_twist(r, c, 0.01)
            steps.append(one.save_state())
        states = many.predict_batch(rs, cs, [0.01] * len(rs))
        for s, t in zip(states, steps):
            assert s.x == t.x and s.stats == t.stats, name
            np.testing.assert_array_equal(many.state_estimate(s)[1], one.state_estimate(t)[1])
        assert many.stats == one.stats, name
    assert many.stats.invalid_predictions == 0 and one.stats.predictions == n


def _events(run, late: bool = False) -> list:
    t_ns = np.round(run.t * 1e9).astype(np.int64)
    zero = np.zeros((6, 6))  # "no covariance": the model's densities, one read-only array as the replay passes it
    zero.setflags(write=False)
    events = []
    for k, reading in enumerate(run.readings):
        obs = run.observations.get(k + 1)
        if obs is not None and len(obs[0]):
            # stamped between two IMU stamps, as real sensors stamp them: it waits for the reading that covers it
            events.append(LandmarkEvent(int(t_ns[k + 1]) - 3_000_000, obs[0], obs[1], run.config.landmark_sigma))
        events.append(OdometryEvent(int(t_ns[k + 1]), np.array(reading), zero))
    if late:  # an IMU message 0.2 s late and a landmark message 0.1 s late: both rewind
        events.insert(250, events.pop(230))
        i = next(i for i, e in enumerate(events) if isinstance(e, LandmarkEvent) and i > 300)
        events.insert(i + 10, events.pop(i))
    return events


@pytest.mark.parametrize("late", [False, True], ids=["in order", "late events"])
def test_timeline_batch_gives_the_estimates_of_one_by_one(late) -> None:
    run, model, X0, P0 = _run(12.0, landmark_rate=0.8)  # runs of 125 readings: batched (MIN_BATCH 100)
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    events = _events(run, late)
    out = {}
    for batch in (0, 110, 256):  # 110: runs cut at 110, the rest of each (15) one by one
        seen = []
        tl = Timeline(make_eskf(X0, P0, process_model=model, gate_probability=0.999), lmap, lag=0.5,
                      batch=batch, callback=seen.append)
        est = tl.feed(events)
        if batch:
            assert tl.pending == 0 and tl.history > tl._done  # odometry held, none of it counted as pending readings
        est += tl.flush()
        assert [id(e) for e in est] == [id(e) for e in seen]
        out[batch] = (est, tl.stats.as_dict(), tl.eskf.stats.as_dict())
    ref, ref_tl, ref_f = out[0]
    assert ref_f["accepted"] > 40 and (ref_tl["rewinds"] > 0) == late
    for batch in (110, 256):
        est, tl_stats, f_stats = out[batch]
        if not late:
            assert tl_stats == ref_tl and f_stats == ref_f
            assert [(e.stamp_ns, e.kind, e.revised) for e in est] == [(e.stamp_ns, e.kind, e.revised) for e in ref]
        else:  # a late event among held messages needs no rewind: fewer revised estimates, the same final ones
            assert tl_stats["rewinds"] <= ref_tl["rewinds"]
            assert {**tl_stats, "rewinds": 0} == {**ref_tl, "rewinds": 0}
            assert {k: v for k, v in f_stats.items() if k != "predictions"} == \
                {k: v for k, v in ref_f.items() if k != "predictions"}
        final, final_ref = ({e.event_key: e for e in x} for x in (est, ref))  # the last estimate of each event
        assert sorted(final) == sorted(final_ref)
        pairs = [(final[k], final_ref[k]) for k in sorted(final)]
        for a, b in pairs[::17] + pairs[-3:]:
            _same((a.X, a.P), (b.X, b.P))
        assert [[c.reason for c in a.corrections] for a, _ in pairs] == [[c.reason for c in b.corrections]
                                                                         for _, b in pairs]


def test_timeline_batch_option_is_checked() -> None:
    run, model, X0, P0 = _run(0.5)
    for bad in (-1, 1.5, True, "8"):
        with pytest.raises(ValueError, match="batch"):
            Timeline(make_eskf(X0, P0, process_model=model), batch=bad)


def test_replay_batches_the_imu_and_gets_the_same_trajectory(tmp_path, monkeypatch) -> None:
    from lie_estimation.pipelines import replay as replay_module
    from lie_estimation.pipelines.imu_bag import write_imu_bag
    from lie_estimation.pipelines.params import ReplayParams

    cfg = ImuSimConfig(duration=3.0, imu_rate=200.0, landmark_rate=1.0, seed=2)  # runs of 200 readings
    run = simulate_imu_3d(cfg)
    write_imu_bag(run, tmp_path / "a.mcap")
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    params = ReplayParams(imu_model="imu", imu_gyro_noise_density=cfg.gyro_noise_density,
                          imu_accel_noise_density=cfg.accel_noise_density, imu_velocity_sigma=3.0,
                          initial_sigma=[0.1, 0.1, 0.1, 0.02, 0.02, 0.02])
    calls = []
    batch = FastImuESKF.predict_batch

    def spy(self, twists, *args, **kwargs):
        calls.append(len(twists))
        return batch(self, twists, *args, **kwargs)

    monkeypatch.setattr(FastImuESKF, "predict_batch", spy)
    held = replay_module.replay(tmp_path / "a.mcap", lmap, params)
    assert sum(calls) == 599 and max(calls) >= 199  # the readings between two landmark messages, together
    monkeypatch.setattr(replay_module, "REPLAY_BATCH", 0)
    calls.clear()
    one = replay_module.replay(tmp_path / "a.mcap", lmap, params)
    assert not calls
    a, b = held.run.estimates, one.run.estimates
    np.testing.assert_array_equal(a.stamps, b.stamps)
    assert np.max(np.abs(a.poses.rminus(b.poses))) < 1e-9
    assert np.max(np.abs(a.covariances - b.covariances)) < 1e-9 * np.max(np.abs(b.covariances))
    assert held.run.counters == {**one.run.counters}
