"""The lean IMU filter (filter/fast_imu.py) against the generic ESKF driven by ImuModel.increment: the same numbers
to 1e-12 relative over long simulated runs with landmarks, the same rejections, snapshots, and the factory's choice.
Its speed against rosbags' Imu deserialisation is measured by ``bench/bench_imu.py``, not here."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SE23, SO3
from lie_estimation.filter.eskf import ESKF
from lie_estimation.filter.factory import make_eskf
from lie_estimation.filter.fast_imu import FastGyroOdometryESKF, FastImuESKF
from lie_estimation.filter.imu import GyroOdometryModel, ImuModel, gyro_odometry_state, imu_state
from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_imu_3d
from lie_estimation.sensors.landmarks import LandmarkMap

RTOL = 1e-12


def _pair(X, P, model, **kw):
    lean = make_eskf(X, P, process_model=model, gate_probability=None, **kw)
    generic = make_eskf(X, P, process_model=model, gate_probability=None, fast=False, **kw)
    assert type(lean) is FastImuESKF and type(generic) is ESKF
    return lean, generic


def _assert_same(lean, generic) -> None:
    """X to 1e-12 relative (the error X_lean ⊖ X_generic against the state's scale), P entry by entry against
    √(P_ii P_jj)."""
    e = lean.X.rminus(generic.X)
    scale = 1.0 + np.max(np.abs(generic.X.params))
    assert np.max(np.abs(e)) <= RTOL * scale, np.max(np.abs(e))
    Pg, Pl = generic.P, lean.P
    d = np.sqrt(np.diag(Pg))
    assert np.max(np.abs(Pl - Pg) / (np.outer(d, d) + 1e-300)) <= RTOL
    np.testing.assert_array_equal(Pl, Pl.T)
    assert not Pl.flags.writeable


@pytest.mark.parametrize("extrinsic", [None, SE3.exp([0.1, -0.2, 0.05, 0.1, 0.2, -0.3]),
                                       SE3.exp([0.0, 0.0, 0.0, 0.1, 0.2, -0.3])], ids=["base", "lever", "rotated"])
def test_lean_step_is_the_generic_step_over_a_long_run(extrinsic) -> None:
    """The figure-eight with landmarks at 10 Hz: predictions and updates alternate in lockstep on both filters."""
    duration = 10.0 if extrinsic is None else 2.0
    run = simulate_imu_3d(ImuSimConfig(duration=duration, imu_rate=100.0, seed=5))
    cfg = run.config
    model = ImuModel(cfg.gyro_noise_density, cfg.accel_noise_density, cfg.gyro_bias_density, cfg.accel_bias_density,
                     extrinsic=extrinsic)
    P0 = np.diag(np.r_[np.full(6, 0.01), np.full(3, 4e-4), np.full(3, 2.5e-5), np.full(3, 2.5e-3)])
    X0, _ = imu_state(run.truth[0], P0[:9, :9], 5e-3, 5e-2)
    lean, generic = _pair(X0, P0, model)
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    dt = float(run.t[1] - run.t[0])
    cov = np.diag([4e-2, 4e-2, 4e-2, 4e-4, 4e-4, 4e-4]) * 100.0
    cov.setflags(write=False)
    updates = 0
    for k, reading in enumerate(run.readings):
        c = cov if k % 7 == 3 else None  # now and then the message's covariance instead of the densities
        noise = "sample" if k % 11 == 5 else "density"
        dtk = dt * (1.0 + 0.05 * np.sin(k)) if k % 3 else dt  # stamps jitter: dt changes from one reading to the next
        assert lean.predict_twist(reading, c, dtk, noise=noise) == generic.predict_twist(reading, c, dtk, noise=noise)
        obs = run.observations.get(k + 1)
        if obs is not None and len(obs[0]):
            a = lean.correct_landmarks(obs[0], obs[1], cfg.landmark_sigma, lmap)
            b = generic.correct_landmarks(obs[0], obs[1], cfg.landmark_sigma, lmap)
            assert [c_.reason for c_ in a] == [c_.reason for c_ in b]
            updates += sum(c_.accepted for c_ in a)
            _assert_same(lean, generic)
    _assert_same(lean, generic)
    assert updates > 10 and lean.stats == generic.stats


def test_rejections_snapshots_and_choice() -> None:
    rng = np.random.default_rng(2)
    E = SE23.from_parts(SO3.random(rng), rng.normal(size=3), rng.normal(size=3))
    X, P = imu_state(E, np.eye(9) * 1e-2, 1e-2, 1e-1, 0.01 * rng.normal(size=3), 0.1 * rng.normal(size=3))
    lean, generic = _pair(X, P, ImuModel())
    reading = np.array([0.1, 0.2, 9.8, 0.01, 0.02, 0.3])
    # rejected and counted alike, the state untouched: a covariance that is not PSD (twice: the check is cached)
    bad_cov = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1.0])
    for _ in range(2):
        s = lean.save_state()
        assert not lean.predict_twist(reading, bad_cov, 0.01) and not generic.predict_twist(reading, bad_cov, 0.01)
        assert tuple(lean.X.params.tolist()) == s.x and lean.stats.invalid_predictions == generic.stats.invalid_predictions
    # a non-finite reading: counted as an invalid prediction (ESKF.predict's rule; the generic path raises in Exp)
    assert not lean.predict_twist(reading * np.nan, None, 0.01) and lean.stats.invalid_predictions == 3
    with pytest.raises(ValueError):
        generic.predict_twist(reading * np.nan, None, 0.01)
    with pytest.raises(ValueError, match="6 numbers"):
        lean.predict_twist([1.0, 2.0], None, 0.01)
    with pytest.raises(ValueError, match="dt"):
        lean.predict_twist(reading, None, -1.0)
    assert lean.predict_twist(reading, None, 0.0) and generic.predict_twist(reading, None, 0.0)  # dt 0: generic path
    # a covariance array refilled in place with other numbers is seen (the noise block's key is its bytes)
    cov = np.diag([0.04, 0.04, 0.04, 1e-4, 1e-4, 1e-4])
    for scale in (1.0, 4.0):
        cov[np.diag_indices(6)] *= scale
        lean.predict_twist(reading, cov, 0.01)
        generic.predict_twist(reading, cov, 0.01)
    _assert_same(lean, generic)
    # snapshots: back bit for bit, and the snapshot's estimate is the estimate then
    s = lean.save_state()
    X_then, P_then = lean.X, lean.P
    lean.predict_twist(reading, None, 0.01)
    Xs, Ps = lean.state_estimate(s)
    np.testing.assert_array_equal(Xs.params, X_then.params)
    np.testing.assert_array_equal(Ps, P_then)
    s2 = lean.save_state()
    P2 = lean.state_estimate(s2)[1]
    lean.restore_state(s)
    np.testing.assert_array_equal(lean.P, P_then)
    lean.restore_state(s2)
    np.testing.assert_array_equal(lean.P, P2)
    # reading P (a node publishing) changes nothing later: the predictions go on from the product, not from P
    a, b = _pair(X, P, ImuModel())[0], _pair(X, P, ImuModel())[0]
    for k in range(20):
        for f in (a, b):
            f.predict_twist(reading + 0.01 * k, None, 0.01)
        assert a.P.flags.writeable is False
    np.testing.assert_array_equal(a.state_estimate(a.save_state())[1], b.P)
    # the factory: the lean filter only for the imu model on its state
    assert type(make_eskf(X, P, process_model=ImuModel(), fast=False)) is ESKF
    assert type(make_eskf(X, P)) is ESKF
    adaptive = make_eskf(X, P, process_model=ImuModel(), adaptation={"method": "none", "q0": 2.0, "s0": 1.0,
                                                                     "window": 100})
    assert isinstance(adaptive, FastImuESKF)


def test_lean_gyro_odometry_step_is_the_generic_one_bit_for_bit() -> None:
    """The gyro-aided odometry's lean step: the same numbers as the generic one, bit for bit, over ROS and
    tangent-form twists, both noise models, and landmark updates in between; the same rejections."""
    X, P = gyro_odometry_state(SE2.from_xytheta(1.0, 2.0, 0.3), np.eye(3) * 0.01, 0.01)
    model = GyroOdometryModel(3e-3, 1e-4)
    lean = make_eskf(X, P, process_model=model, gate_probability=None)
    generic = make_eskf(X, P, process_model=model, gate_probability=None, fast=False)
    assert type(lean) is FastGyroOdometryESKF and type(generic) is ESKF
    lmap = LandmarkMap.from_arrays(np.arange(3), np.array([[3.0, 1.0], [-2.0, 4.0], [5.0, -3.0]]))
    rng = np.random.default_rng(0)
    cov = np.diag([0.01, 0.02, 0.0, 0.0, 0.0, 0.04])
    cov[0, 1] = cov[1, 0] = 0.003
    cov.setflags(write=False)
    for k in range(600):
        tw = np.array([1.0 + rng.normal(), 0.1 * rng.normal(), 0.0, 0.0, 0.0, rng.normal()])
        args = (tw, cov) if k % 2 else (tw[[0, 1, 5]], np.diag([0.01, 0.01, 0.0]))
        noise = "sample" if k % 3 else "density"
        assert (lean.predict_twist(*args, 0.02, noise=noise, interval=0.04)
                == generic.predict_twist(*args, 0.02, noise=noise, interval=0.04))
        if k % 25 == 24:
            pts = (lmap.positions[:2] - lean.X.elements[0].translation) @ lean.X.elements[0].rotation.matrix()
            pts = pts + 0.01 * rng.normal(size=(2, 2))
            for f in (lean, generic):
                f.correct_landmarks([0, 1], pts, 0.05, lmap)
    np.testing.assert_array_equal(lean.X.params, generic.X.params)
    np.testing.assert_array_equal(lean.P, generic.P)
    bad = np.diag([1.0, -1.0, 0.0])
    assert not lean.predict_twist(np.array([1.0, 0.0, 0.2]), bad, 0.02)
    assert not generic.predict_twist(np.array([1.0, 0.0, 0.2]), bad, 0.02)
    assert lean.stats == generic.stats and lean.stats.accepted > 20
