"""The IMU process models (filter/imu.py), the IMU simulator (pipelines/simulate_imu.py) and short filter runs.

The Monte Carlo figures of issue 17 (50 runs each) come from ``scripts/imu_study.py``; here a few short runs
check the same properties at loose bounds, and the transition and noise are checked exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SE23, SO3, Bundle, Rn
from lie_estimation.filter.eskf import ESKF
from lie_estimation.filter.imu import (GyroOdometryModel, ImuModel, gyro_odometry_state, imu_state,
                                       imu_transition)
from lie_estimation.filter.process import process_model_class, process_model_names
from lie_estimation.pipelines.imu_runs import run_course_2d, run_imu_3d
from lie_estimation.pipelines.simulate_imu import (ImuSimConfig, simulate_course_2d, simulate_imu_3d,
                                                   simulate_manif_scenario)

R3 = Rn.of(3)


def _state(rng: np.random.Generator) -> Bundle:
    E = SE23.from_parts(SO3.random(rng), rng.normal(size=3), rng.normal(size=3))
    return imu_state(E, np.eye(9), 0.01, 0.1, 0.01 * rng.normal(size=3), 0.1 * rng.normal(size=3))[0]


def _eskf_F(model, X, reading, cov, dt):
    inc = model.increment(X, reading, cov, dt)
    Xn, F, G = X.rplus(inc.u, jacobians=True)
    return Xn, F + G @ inc.du_dx, G @ inc.W @ G.T


def _numerical_F(model, X, reading, cov, dt, h=1e-6):
    def step(Y):
        return Y.rplus(model.increment(Y, reading, cov, dt).u)

    cols = []
    for i in range(X.DoF):
        e = np.zeros(X.DoF)
        e[i] = h
        cols.append(step(X.rplus(e)).rminus(step(X.rplus(-e))) / (2 * h))
    return np.stack(cols, -1)


@pytest.mark.parametrize("extrinsic", [None, SE3.exp([0.1, -0.2, 0.05, 0.1, 0.2, -0.3])], ids=["base", "lever"])
def test_imu_transition_is_the_derivative_of_the_step(extrinsic) -> None:
    rng = np.random.default_rng(3)
    model = ImuModel(extrinsic=extrinsic)
    for _ in range(3):
        X = _state(rng)
        reading = np.concatenate([rng.normal(size=3) + [0.0, 0.0, 9.8], rng.normal(size=3)])
        Xn, F, _ = _eskf_F(model, X, reading, None, 0.01)
        np.testing.assert_allclose(F, _numerical_F(model, X, reading, None, 0.01), atol=1e-8)


def test_imu_mean_step_is_the_strapdown_equations() -> None:
    rng = np.random.default_rng(4)
    model = ImuModel(gravity=9.8)
    X = _state(rng)
    E, bg, ba = X.elements
    reading = np.array([0.3, -0.2, 9.5, 0.4, -0.1, 0.7])
    dt = 0.02
    Xn = X.rplus(model.increment(X, reading, None, dt).u)
    w, a = reading[3:] - bg.params, reading[:3] - ba.params
    R = E.rotation.matrix()
    g = np.array([0.0, 0.0, -9.8])
    En = Xn.elements[0]
    np.testing.assert_allclose(En.rotation.matrix(), R @ SO3.exp(w * dt).matrix(), atol=1e-13)
    np.testing.assert_allclose(En.velocity, E.velocity + R @ a * dt + g * dt, atol=1e-13)
    np.testing.assert_allclose(En.translation, E.translation + E.velocity * dt + 0.5 * dt * dt * (R @ a + g),
                               atol=1e-13)
    np.testing.assert_array_equal(Xn.elements[1].params, bg.params)  # biases are random walks: mean unchanged


def test_imu_noise_matches_sampled_readings() -> None:
    """The step's covariance is that of X⁺ ⊖ X̂⁺ over readings drawn with the model's densities (and bias walks)."""
    rng = np.random.default_rng(5)
    model = ImuModel(gyro_noise_density=0.05, accel_noise_density=0.3, gyro_bias_density=0.02,
                     accel_bias_density=0.1)
    X = _state(rng)
    reading = np.array([0.5, 0.1, 9.9, 0.3, -0.4, 0.8])
    dt = 0.05
    Xn, _, Q = _eskf_F(model, X, reading, None, dt)
    E, bg, ba = X.elements
    n = 600
    noise = rng.standard_normal((n, 6)) * np.r_[np.full(3, 0.3), np.full(3, 0.05)] / np.sqrt(dt)
    walk = rng.standard_normal((n, 6)) * np.r_[np.full(3, 0.02), np.full(3, 0.1)] * np.sqrt(dt)
    errs = []
    for k in range(n):
        w = reading[3:] - bg.params - noise[k, 3:]
        a = reading[:3] - ba.params - noise[k, :3]
        En = imu_transition(E, w, a, dt, model.gravity)[0]
        Y = Bundle(En, R3(bg.params + walk[k, :3]), R3(ba.params + walk[k, 3:]))
        errs.append(Y.rminus(Xn))
    C = np.cov(np.array(errs).T)
    # Q is singular (ρ and ν share the accelerometer's noise): compare entry by entry, each within 4.5 standard
    # errors of a sample covariance of n Gaussian draws, sqrt((Q_ii Q_jj + Q_ij²)/n)
    d = np.diag(Q)
    se = np.sqrt((np.outer(d, d) + Q ** 2) / n) + 1e-18
    assert np.max(np.abs(C - Q) / se) < 4.5, np.max(np.abs(C - Q) / se)


def test_imu_at_rest_stays_put_with_the_true_biases() -> None:
    bg, ba = np.array([0.01, -0.02, 0.005]), np.array([0.1, 0.05, -0.2])
    R = SO3.from_rpy(0.1, -0.2, 0.3)
    X, P = imu_state(SE23.from_parts(R, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]), np.eye(9) * 1e-4, 0.01, 0.1, bg, ba)
    f = ESKF(X, P, process_model=ImuModel())
    reading = np.concatenate([R.matrix().T @ np.array([0.0, 0.0, 9.80665]) + ba, bg])
    for _ in range(200):
        assert f.predict_twist(reading, None, 0.005)
    E = f.X.elements[0]
    np.testing.assert_allclose(E.translation, [1.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(E.velocity, 0.0, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(f.P) > -1e-12)


def test_imu_model_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="gyro_noise_density"):
        ImuModel(gyro_noise_density=-1.0)
    with pytest.raises(ValueError, match="gravity"):
        ImuModel(gravity=[0.0, 1.0])
    with pytest.raises(TypeError, match="extrinsic"):
        ImuModel(extrinsic=SE2.identity())
    X = _state(np.random.default_rng(1))
    with pytest.raises(ValueError, match="6 numbers"):
        ImuModel().increment(X, [1.0, 2.0], None, 0.01)
    with pytest.raises(TypeError, match="Bundle"):
        ImuModel().increment(SE23.identity(), np.zeros(6), None, 0.01)
    with pytest.raises(TypeError, match="Bundle"):
        GyroOdometryModel().increment(SE2.identity(), np.zeros(3), np.eye(3), 0.01)


def test_the_models_are_registered() -> None:
    assert {"imu", "gyro_odometry"} <= set(process_model_names())
    assert process_model_class("imu") is ImuModel
    assert process_model_class("gyro_odometry") is GyroOdometryModel


def test_gyro_odometry_transition_and_noise() -> None:
    X, P = gyro_odometry_state(SE2.from_xytheta(1.0, -2.0, 0.7), np.eye(3) * 0.01, 0.01, 0.02)
    model = GyroOdometryModel(gyro_noise_density=0.003, gyro_bias_density=1e-4)
    twist, cov, dt = np.array([1.2, 0.1, 0.35]), np.diag([0.04, 0.01, 9.0]), 0.02
    Xn, F, Q = _eskf_F(model, X, twist, cov, dt)
    np.testing.assert_allclose(F, _numerical_F(model, X, twist, cov, dt), atol=1e-8)
    assert Xn.elements[0].rminus(X.elements[0])[2] == pytest.approx((0.35 - 0.02) * dt)
    inc = model.increment(X, twist, cov, dt)
    assert inc.W[2, 2] == pytest.approx(0.003 ** 2 * dt)  # the gyro's density, not the odometry's yaw variance
    assert inc.W[3, 3] == pytest.approx(1e-8 * dt)


def test_simulators_are_deterministic_and_follow_the_model() -> None:
    cfg = ImuSimConfig(duration=2.0, imu_rate=100.0, seed=7)
    a, b = simulate_imu_3d(cfg), simulate_imu_3d(cfg)
    np.testing.assert_array_equal(a.readings, b.readings)
    np.testing.assert_array_equal(a.truth.params, b.truth.params)
    # noise-free readings minus the true biases drive the model's step onto the truth
    quiet = simulate_imu_3d(ImuSimConfig(duration=2.0, imu_rate=100.0, seed=7, gyro_noise_density=0.0,
                                         accel_noise_density=0.0))
    model = ImuModel()
    for k in (0, 57, 199):
        X = Bundle(quiet.truth[k], R3(quiet.bias[k, :3]), R3(quiet.bias[k, 3:]))
        Xn = X.rplus(model.increment(X, quiet.readings[k], None, 0.01).u)
        assert np.max(np.abs(Xn.elements[0].rminus(quiet.truth[k + 1]))) < 1e-9
    # real accelerations: the figure-eight's specific force is not gravity alone (world acceleration R a + g)
    f = quiet.readings[:, :3] - quiet.bias[:-1, 3:]
    acc = np.einsum("kij,kj->ki", quiet.truth[:-1].rotation.matrix(), f) + [0.0, 0.0, -9.80665]
    assert np.max(np.linalg.norm(acc, axis=1)) > 0.2
    c = simulate_course_2d(ImuSimConfig(duration=30.0, imu_rate=50.0, seed=3))
    assert c.slipping.any() and not c.slipping.all()
    assert np.ptp(c.gyro) > 0.5  # turns
    with pytest.raises(ValueError, match="imu_rate"):
        ImuSimConfig(imu_rate=5.0, landmark_rate=10.0)


def test_imu_filter_is_consistent_on_short_runs() -> None:
    nees, within = [], []
    for seed in range(3):
        run = simulate_imu_3d(ImuSimConfig(duration=4.0, imu_rate=100.0, seed=100 + seed))
        r = run_imu_3d(run, seed)
        assert r.stats["accepted"] > 0 and r.stats["invalid_predictions"] == 0
        nees.append(r.nees.mean())
        within.append(np.abs(r.final_error) <= 3.0 * r.final_sigma)
    # 3 runs x 40 epochs of a 15-dim NEES: far from the inconsistent regimes (>> 15 or << 15)
    assert 8.0 < np.mean(nees) < 25.0, nees
    assert np.mean(within) > 0.9


def test_gyro_aided_odometry_beats_wheel_only_under_slip() -> None:
    run = simulate_course_2d(ImuSimConfig(duration=40.0, imu_rate=50.0, landmark_rate=1.0, max_landmarks=2, seed=11))
    wheel, gyro = run_course_2d(run, "wheel", 11), run_course_2d(run, "gyro", 11)
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    assert rms(gyro.heading_error) < rms(wheel.heading_error)
    assert rms(gyro.position_error) < rms(wheel.position_error)
    assert abs(gyro.final_error[3]) <= 3.0 * gyro.final_sigma[3]


def test_the_manif_example_scenario_is_tracked() -> None:
    run = simulate_manif_scenario(0, duration=3.0)
    assert len(run.readings) == 300 and all(len(ids) == 5 for ids, _ in run.observations.values())
    P0 = np.diag(np.concatenate([np.full(3, 1e-3), np.full(3, 1e-3), np.full(3, 1e-2), np.full(6, 1e-18)]))
    r = run_imu_3d(run, 0, P0)
    assert np.sqrt(np.mean(r.position_error ** 2)) < 0.02
    assert 4.0 < r.nees_pose.mean() < 16.0
