"""The Gauss-Markov sensor-pose offset state (lie_estimation.filter.sensor_offset) and its replay parameters."""

import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3, Bundle, Rn
from lie_estimation.filter.factory import make_eskf
from lie_estimation.filter.process import BiasedTwistModel, BodyTwistModel
from lie_estimation.sensors.cartesian import CartesianLandmarkModel
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.filter.assembly import calibration_estimate, make_filter
from lie_estimation.pipelines.replay import ReplayParams
from lie_estimation.filter.sensor_offset import GaussMarkovOffsetProcess, augment_state
from lie_estimation.sensors.sensor_offset import SensorPoseOffsetModel
from lie_estimation.sensors.stereo import StereoCamera, StereoLandmarkModel

from lie_fixtures import model_jacobian

CAM = StereoCamera(480.0, 470.0, 320.0, 240.0, 0.24)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("kind", ["se2", "se3", "stereo"])
def test_H_matches_finite_differences_in_every_block(kind, seed):
    rng = np.random.default_rng(seed)
    if kind == "se2":
        G, inner, b = SE2, CartesianLandmarkModel(SE2.exp(np.array([0.2, 0.1, 0.3]))), rng.normal(size=2) * 3
    else:
        G = SE3
        S = SE3.exp(np.array([0.1, -0.05, 0.2, -1.2, 0.1, -1.5]))
        inner = StereoLandmarkModel(CAM, S) if kind == "stereo" else CartesianLandmarkModel(S)
    X = G.exp(rng.normal(size=G.DoF) * 0.3)
    # a bias block between pose and offset: the model must find its columns by the Bundle's offsets
    state = Bundle(X, Rn(rng.normal(size=2)), Rn(rng.normal(size=G.DoF) * 0.05))
    if kind != "se2":
        Y = X @ SE3.exp(state.elements[2].params) @ S
        b = Y.act(np.array([0.3, -0.2, 3.0]) + rng.normal(size=3) * 0.2)  # in front of the camera
    m = SensorPoseOffsetModel(inner, block=2)
    y, H = m.predict(state, b)
    assert H.shape == (y.shape[0], state.DoF)
    np.testing.assert_array_equal(H[:, G.DoF:G.DoF + 2], 0.0)
    np.testing.assert_allclose(H, model_jacobian(m, state, b), rtol=1e-6, atol=1e-6)
    # with a zero offset it is the inner model, and the offset's columns are the pose's (Jr(0) = Ad(I) = I)
    zero = Bundle(X, state.elements[1], Rn(np.zeros(G.DoF)))
    y0, H0 = m.predict(zero, b)
    yi, Hi = inner.predict(zero, b)
    np.testing.assert_allclose(y0, yi, rtol=1e-12)
    np.testing.assert_allclose(H0[:, -G.DoF:], Hi[:, :G.DoF], rtol=1e-12, atol=1e-12)
    assert getattr(m, "measurement_dim", None) == getattr(inner, "measurement_dim", None)


def test_gauss_markov_block_keeps_its_stationary_variance_and_decays_its_mean():
    sigma = np.array([0.0, 0.02, 0.05])
    X0, P0, block = augment_state(SE2.identity(), np.eye(3) * 1e-4, sigma)
    assert block == 1 and P0.shape == (6, 6)
    proc = GaussMarkovOffsetProcess(BodyTwistModel(), sigma, 0.5, block=block)
    f = make_eskf(X0, P0, process_model=proc)
    f._put(Bundle(f.X.elements[0], Rn(np.array([0.0, 0.1, -0.1]))), f.P)
    dt = 0.05
    for _ in range(40):  # 2 s = 4 τ
        assert f.predict_twist(np.array([0.5, 0.0, 0.1]), np.eye(3) * 1e-4, dt, noise="density")
    a = math.exp(-40 * dt / 0.5)
    np.testing.assert_allclose(f.X.elements[1].params, [0.0, 0.1 * a, -0.1 * a], rtol=1e-12)
    np.testing.assert_allclose(np.diag(f.P)[3:], sigma**2, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(f.P[3:, :3], 0.0)  # no landmark yet ties the offset to the pose
    # the inner model's own states keep their dynamics (a twist bias next to the offset)
    X1, P1, b1 = augment_state(Bundle(SE2.identity(), Rn(np.zeros(3))), np.eye(6) * 1e-4, 0.01)
    proc1 = GaussMarkovOffsetProcess(BiasedTwistModel(1e-3), 0.01, 1.0, block=b1)
    inc = proc1.increment(X1, np.array([1.0, 0.0, 0.0]), np.eye(3) * 1e-4, 0.1, noise="density")
    np.testing.assert_allclose(inc.du_dx[:3, 3:6], -0.1 * np.eye(3))
    np.testing.assert_allclose(inc.W[3:6, 3:6], 1e-4 * np.eye(3))
    np.testing.assert_allclose(inc.du_dx[6:, 6:], (math.exp(-0.1) - 1) * np.eye(3))
    with pytest.raises(ValueError, match="tau"):
        GaussMarkovOffsetProcess(BodyTwistModel(), sigma, 0.0, block=1)
    with pytest.raises(ValueError, match="sigma"):
        augment_state(SE2.identity(), np.eye(3), [0.1, 0.2])
    with pytest.raises(ValueError, match="sigma"):
        GaussMarkovOffsetProcess(BodyTwistModel(), [0.1, -0.1, 0.1], 1.0, block=1)


def simulate_wobble(with_state, seed=0, K=600, dt=0.05, sigma=0.03, tau=1.0):
    """A robot circling 12 landmarks whose sensor's heading wobbles (Gauss-Markov, σ rad, τ s) about the body's.

    Returns the filter's mean NEES and position RMSE; the measurement noise is small (1 cm), so that the wobble
    dominates the landmark errors, as in dataset3."""
    rng = np.random.default_rng(seed)
    marks = {i: np.array([4 * math.cos(a), 4 * math.sin(a)]) for i, a in enumerate(np.linspace(0, 2 * math.pi, 12,
                                                                                                 endpoint=False))}
    lmap = LandmarkMap(marks)
    twist, Q = np.array([0.5, 0.0, 0.25]), np.diag([1e-3, 1e-3, 1e-3])  # density
    X = SE2.identity()
    R = np.eye(2) * 1e-4
    params = ReplayParams(mode="se2", noise="density", initial_sigma=[0.01, 0.01, 0.01],
                          sensor_pose_sigma=[0, 0, sigma] if with_state else None, sensor_pose_tau=tau)
    tl = make_filter(SE2, params, lmap, X, np.eye(3) * 1e-4)
    f = tl.eskf
    e = 0.0
    a = math.exp(-dt / tau)
    nees, err = [], []
    for _ in range(K):
        noisy = twist + rng.normal(size=3) * np.sqrt(np.diag(Q) / dt)
        X = X @ SE2.exp(twist * dt)
        f.predict_twist(noisy, Q, dt, noise="density")
        e = a * e + rng.normal() * sigma * math.sqrt(1 - a * a)
        Y = X @ SE2.exp(np.array([0.0, 0.0, e]))
        ids = list(marks)
        pts = Y.inverse().act(np.array([marks[i] for i in ids])) + rng.normal(size=(12, 2)) * 1e-2
        f.correct_landmarks(ids, pts, R, lmap)
        Xe = f.X.elements[0] if with_state else f.X
        d = X.rminus(Xe)
        nees.append(d @ np.linalg.solve(f.P[:3, :3], d))
        err.append(np.sum((X.translation - Xe.translation) ** 2))
    return float(np.mean(nees[50:])), float(np.sqrt(np.mean(err)))


def test_the_state_makes_a_wobbling_sensor_consistent():
    # white noise: 12 landmarks in view make the filter ~12 times too sure of a heading error it cannot remove
    plain = [simulate_wobble(False, seed) for seed in range(3)]
    aug = [simulate_wobble(True, seed) for seed in range(3)]
    assert all(n > 15 for n, _ in plain)
    assert all(1.5 < n < 5.0 for n, _ in aug)  # 3 DoF
    assert np.mean([r for _, r in aug]) < 1.2 * np.mean([r for _, r in plain])


def test_replay_parameters_and_estimate_report():
    with pytest.raises(ValueError, match="sensor_pose_sigma"):
        ReplayParams(sensor_pose_sigma=[0.1, 0.2])
    with pytest.raises(ValueError, match="sensor_pose_sigma"):
        ReplayParams(sensor_pose_sigma=[-0.1])
    for tau in (0.0, -1.0, math.inf, "1", True):
        with pytest.raises(ValueError, match="sensor_pose_tau"):
            ReplayParams(sensor_pose_sigma=0.01, sensor_pose_tau=tau)
    lmap = LandmarkMap({1: [1.0, 0.0]})
    with pytest.raises(ValueError, match="3 numbers for SE2"):
        make_filter(SE2, ReplayParams(sensor_pose_sigma=[0.1] * 6), lmap, SE2.identity(), np.eye(3))
    # with the twist-bias states: both reported, by name
    p = ReplayParams(twist_bias_sigma=0.01, sensor_pose_sigma=[0.0, 0.0, 0.02], sensor_pose_tau=2.0)
    tl = make_filter(SE2, p, lmap, SE2.identity(), np.eye(3) * 1e-4)
    assert type(tl.eskf.X).types == (SE2, Rn.of(3), Rn.of(3))
    est = calibration_estimate(tl)
    assert set(est) == {"twist_bias", "sensor_pose"}
    assert est["sensor_pose"]["sigma"] == pytest.approx([0.0, 0.0, 0.02])
    assert est["twist_bias"]["sigma"] == pytest.approx([0.01] * 3)
    # with the self-calibration states, in SE3
    lm3 = LandmarkMap({1: [1.0, 0.0, 0.0]})
    p3 = ReplayParams(mode="se3", sensor_offset_sigma=0.01, sensor_pose_sigma=0.005,
                      initial_sigma=[0.01] * 6)
    tl3 = make_filter(SE3, p3, lm3, SE3.identity(), np.eye(6) * 1e-4)
    assert set(calibration_estimate(tl3)) == {"odometry", "sensor_offset", "sensor_pose"}
    assert tl3.eskf.predict_twist(np.r_[0.1, 0, 0, 0, 0, 0.1], np.eye(6) * 1e-3, 0.1)
    r = tl3.eskf.correct_landmarks([1], [[0.99, 0.0, 0.0]], 1e-4, lm3)
    assert r[0].accepted
