"""The error-state Kalman filter: manif's localisation examples, the Kalman algebra, noise conventions, robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3, Bundle, Rn
from lie_estimation.filter.eskf import ESKF, Correction, gate_threshold
from lie_estimation.filter.factory import make_eskf
from lie_estimation.filter.process import BiasedTwistModel, BodyTwistModel, twist_to_tangent
from lie_estimation.sensors.cartesian import CartesianLandmarkModel, observe
from lie_estimation.sensors.landmarks import LandmarkMap

chi2 = pytest.importorskip("scipy.stats").chi2

SE2_LANDMARKS = LandmarkMap({0: (2.0, 0.0), 1: (2.0, 1.0), 2: (2.0, -1.0)})
SE3_LANDMARKS = LandmarkMap(
    {0: (2.0, 0.0, 0.0), 1: (3.0, -1.0, -1.0), 2: (2.0, -1.0, 1.0), 3: (2.0, 1.0, 1.0), 4: (2.0, 1.0, -1.0)}
)


# --- manif's se2_localization / se3_localization examples ---------------------------------------------------------
def _manif_example(G, u_nom, landmarks: LandmarkMap, seed: int, fast: bool = True):
    """As manif's examples: truth moves by u_nom; the filter and dead reckoning get u_nom + σ_u·U(-1, 1) per
    component (Eigen's Random()), the landmarks are seen with σ_y·U(-1, 1), and the filter assumes variances
    σ_u², σ_y² (so it is conservative, as there: its consistency is the subject of test_consistency.py)."""
    rng = np.random.default_rng(seed)
    sigma_u, sigma_y = 0.1, 0.01
    U = sigma_u**2 * np.eye(G.DoF)
    X_true = G.identity()
    f = make_eskf(G.identity(), np.zeros((G.DoF, G.DoF)), fast=fast)
    X_dr = G.identity()
    ids = landmarks.ids
    for _ in range(10):
        X_true = X_true + u_nom
        y = X_true.inverse().act(landmarks.positions) + sigma_y * rng.uniform(-1, 1, landmarks.positions.shape)
        u = u_nom + sigma_u * rng.uniform(-1, 1, G.DoF)
        assert f.predict(u, U)
        results = f.correct_landmarks(ids, y, sigma_y, landmarks)
        assert all(r.accepted for r in results)
        X_dr = X_dr + u
    return X_true, f, X_dr


@pytest.mark.parametrize(
    "G, u_nom, landmarks, truth_log",
    [
        (SE2, np.array([0.1, 0.0, 0.05]), SE2_LANDMARKS, [1.0, 0.0, 0.5]),
        (SE3, np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.05]), SE3_LANDMARKS, [1.0, 0.0, 0.0, 0.0, 0.0, 0.5]),
    ],
)
@pytest.mark.parametrize("fast", [True, False])
def test_manif_localization_example(G, u_nom, landmarks, truth_log, fast: bool) -> None:
    for seed in range(5):
        X_true, f, X_dr = _manif_example(G, u_nom, landmarks, seed=seed, fast=fast)
        np.testing.assert_allclose(X_true.log(), truth_log, atol=1e-12)
        e = X_true - f.X
        sd = np.sqrt(np.diag(f.P))
        assert np.all(np.abs(e) <= 3 * sd), (e, sd)
        e_dr = X_true - X_dr
        assert np.linalg.norm(e_dr) > 5 * np.linalg.norm(e)
        assert f.stats.accepted == 10 * len(landmarks) and f.stats.predictions == 10


# --- the prediction --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [SE2, SE3, Bundle.of(SE2, Rn.of(3))])
@pytest.mark.parametrize("fast", [True, False])
def test_predict_is_eq_99_100_with_library_jacobians(G, fast: bool) -> None:
    rng = np.random.default_rng(1)
    X0 = G.random(rng)
    A = rng.normal(size=(G.DoF, G.DoF))
    P0 = A @ A.T * 0.01
    B = rng.normal(size=(G.DoF, G.DoF))
    W = B @ B.T * 0.001
    u = rng.normal(size=G.DoF) * 0.3
    f = make_eskf(X0, P0, fast=fast)
    assert f.predict(u, W)
    Xn, F, Gu = X0.rplus(u, jacobians=True)
    np.testing.assert_allclose(F, X0.__class__.exp(u).inverse().adjoint(), atol=1e-12)
    np.testing.assert_allclose(Gu, G.jr(u), atol=1e-12)
    np.testing.assert_allclose(f.X.params, Xn.params, atol=1e-14)
    np.testing.assert_allclose(f.P, F @ P0 @ F.T + Gu @ W @ Gu.T, atol=1e-14)
    np.testing.assert_array_equal(f.P, f.P.T)


def test_ros_twist_uses_x_y_and_yaw_rate_for_se2() -> None:
    ros = np.array([0.7, -0.1, 9.0, 9.0, 9.0, 0.4])
    C6 = np.diag([0.01, 0.02, 5.0, 5.0, 5.0, 0.03])
    C6[0, 5] = C6[5, 0] = 0.001
    C6[2, 0] = C6[0, 2] = 0.5  # z-row entries must not leak into SE2
    v, S = twist_to_tangent(SE2, ros, C6)
    np.testing.assert_array_equal(v, [0.7, -0.1, 0.4])
    np.testing.assert_array_equal(S, [[0.01, 0, 0.001], [0, 0.02, 0], [0.001, 0, 0.03]])
    for fast in (True, False):
        a = make_eskf(SE2.identity(), np.eye(3) * 1e-3, fast=fast)
        b = make_eskf(SE2.identity(), np.eye(3) * 1e-3, fast=fast)
        a.predict_twist(ros, C6, 0.1)
        b.predict_twist(v, S, 0.1)
        c = make_eskf(SE2.identity(), np.eye(3) * 1e-3, fast=fast)
        c.predict_twist(ros, C6.ravel(), 0.1)  # 36 row-major entries, as in the message
        d = make_eskf(SE2.identity(), np.eye(3) * 1e-3, fast=fast)
        d.predict_twist(ros, S, 0.1)  # mixed: ROS twist, tangent covariance
        np.testing.assert_array_equal(a.X.params, b.X.params)
        for other in (b, c, d):
            np.testing.assert_allclose(a.P, other.P, atol=1e-18)
        with pytest.raises(ValueError, match="twist"):
            a.predict_twist([1.0, 2.0], S, 0.1)
        with pytest.raises(ValueError, match="covariance"):
            a.predict_twist(v, np.eye(2), 0.1)
    # SE3 takes the ROS order (linear, angular) unchanged: it is the paper's (ρ, θ)
    v3, S3 = twist_to_tangent(SE3, ros, C6)
    np.testing.assert_array_equal(v3, ros)
    np.testing.assert_array_equal(S3, C6)


@pytest.mark.parametrize("noise", ["density", "sample"])
@pytest.mark.parametrize("fast", [True, False])
def test_noise_scaling_without_motion(noise: str, fast: bool) -> None:
    """With zero twist F = G = I: W must be Σ·dt (density) or Σ·dt·interval (sample), pieces adding up."""
    S = np.diag([0.04, 0.01, 0.02])
    S[0, 1] = S[1, 0] = 0.005
    P0 = np.eye(3) * 1e-3
    dt = 0.2
    whole = make_eskf(SE2.identity(), P0, fast=fast)
    whole.predict_twist(np.zeros(3), S, dt, noise=noise)
    expected = P0 + S * (dt if noise == "density" else dt * dt)
    np.testing.assert_allclose(whole.P, expected, rtol=1e-14)
    halves = make_eskf(SE2.identity(), P0, fast=fast)
    halves.predict_twist(np.zeros(3), S, dt / 2, noise=noise, interval=dt)
    halves.predict_twist(np.zeros(3), S, dt / 2, noise=noise, interval=dt)
    np.testing.assert_allclose(halves.P, expected, rtol=1e-14)
    with pytest.raises(ValueError, match="noise"):
        whole.predict_twist(np.zeros(3), S, dt, noise="white")
    with pytest.raises(ValueError, match="dt"):
        whole.predict_twist(np.zeros(3), S, -0.1)


def _whitened_covariance(e: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    L = np.linalg.cholesky(P)
    w = np.linalg.solve(L, e.T).T
    return w.mean(axis=0), np.cov(w.T)


@pytest.mark.parametrize("G, twist, S", [
    (SE2, np.array([1.0, 0.2, 0.5]), np.diag([0.04, 0.01, 0.02])),
    (SE3, np.array([1.0, 0.1, -0.2, 0.1, -0.2, 0.5]), np.diag([0.04, 0.01, 0.01, 0.004, 0.004, 0.02])),
])
@pytest.mark.parametrize("noise", ["density", "sample"])
def test_twist_noise_convention_matches_monte_carlo(G, twist, S, noise: str) -> None:
    """The predicted P matches the spread of X_true ⊖ X̂ over 20000 simulated trajectories.

    density: the twist carries white noise of PSD Σ, simulated by 20 sub-steps per step, each with N(0, Σ·dt/20);
    sample: one noisy twist N(twist, Σ) per step of dt. The other convention's W is off by a factor dt = 0.1, which
    the check must notice.
    """
    rng = np.random.default_rng(7 if noise == "density" else 8)
    n_mc, steps, dt, sub = 20000, 20, 0.1, 20
    X0 = G.random(rng)
    X_true = X0.rplus(np.zeros((n_mc, G.DoF)))  # n_mc copies of X0
    chol = np.linalg.cholesky(S)
    f = make_eskf(X0, np.zeros((G.DoF, G.DoF)))
    other = make_eskf(X0, np.zeros((G.DoF, G.DoF)))
    for _ in range(steps):
        if noise == "density":
            for _ in range(sub):
                w = rng.standard_normal((n_mc, G.DoF)) @ chol.T * math.sqrt(dt / sub)
                X_true = X_true.rplus(twist * dt / sub + w)
        else:
            n = rng.standard_normal((n_mc, G.DoF)) @ chol.T
            X_true = X_true.rplus((twist + n) * dt)
        f.predict_twist(twist, S, dt, noise=noise)
        other.predict_twist(twist, S, dt, noise="sample" if noise == "density" else "density")
    e = X_true.rminus(f.X)
    mean, C = _whitened_covariance(e, f.P)
    tol = 5 * math.sqrt(2 / n_mc)  # 5 standard errors of a unit-variance sample variance
    assert np.all(np.abs(mean) < 0.05), mean
    assert np.all(np.abs(C - np.eye(G.DoF)) < tol), C
    _, C_other = _whitened_covariance(e, other.P)
    assert np.max(np.abs(C_other - np.eye(G.DoF))) > 0.5  # the check discriminates the conventions


# --- the correction --------------------------------------------------------------------------------------------------
def test_correct_on_rn_is_the_textbook_kalman_filter() -> None:
    """On (R^n, +) the ESKF is the linear KF: compare against the standard formulas, written independently."""
    rng = np.random.default_rng(3)
    n, m = 4, 2
    x = rng.normal(size=n)
    A = rng.normal(size=(n, n))
    P = A @ A.T
    f = make_eskf(Rn(x), P, gate_probability=None)
    for _ in range(20):
        H = rng.normal(size=(m, n))
        Rm = np.diag(rng.uniform(0.1, 1.0, m))
        y = rng.normal(size=m) * 3
        r = f.correct(y, H @ x, H, Rm)
        assert r.accepted and r.dof == m
        S = H @ P @ H.T + Rm
        K = np.linalg.solve(S, H @ P).T
        innov = y - H @ x
        assert r.d2 == pytest.approx(innov @ np.linalg.solve(S, innov), rel=1e-10)
        x = x + K @ innov
        P = P - K @ S @ K.T
        np.testing.assert_allclose(f.X.params, x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(f.P, P, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("G, landmarks", [(SE2, SE2_LANDMARKS), (SE3, SE3_LANDMARKS)])
@pytest.mark.parametrize("fast", [True, False])
def test_landmark_update_equals_generic_correct_with_chain_rule_H(G, landmarks, fast: bool) -> None:
    rng = np.random.default_rng(9)
    X0 = G.random(rng)
    P0 = np.diag(rng.uniform(0.01, 0.05, G.DoF))
    f = make_eskf(X0, P0, fast=fast)
    ref = make_eskf(X0, P0, fast=False)
    b = landmarks.positions[1]
    y_true, _ = observe(X0.rplus(rng.normal(size=G.DoF) * 0.05), b)
    Rm = np.eye(G.dim) * 1e-3
    r = f.correct_landmarks([landmarks.ids[1]], y_true[None], Rm, landmarks)[0]
    y_pred, H = observe(X0, b)
    r_ref = ref.correct(y_true, y_pred, H, Rm)
    assert r.accepted and r_ref.accepted and r.id == landmarks.ids[1]
    assert r.d2 == pytest.approx(r_ref.d2, rel=1e-12)
    np.testing.assert_allclose(f.X.params, ref.X.params, atol=1e-13)
    np.testing.assert_allclose(f.P, ref.P, atol=1e-15)


def _mixed_reading(rng: np.random.Generator, step: int, pts: np.ndarray) -> object:
    """The covariances of a reading (k, d) in each form in turn (one σ, σ per landmark, a full covariance per
    landmark, one shared covariance); now and then an outlier and a NaN point, put into ``pts``."""
    k, d = pts.shape
    kind = step % 4
    if kind == 0:
        covs = 0.02
    elif kind == 1:
        covs = np.full(k, 0.02)
    elif kind == 2:
        A = rng.normal(size=(k, d, d)) * 0.02
        covs = A @ np.swapaxes(A, 1, 2) + 1e-5 * np.eye(d)
    else:
        covs = np.diag([4e-4, 9e-4, 1e-3][:d])
    if step % 25 == 3:
        pts[0] += 5.0  # outlier
    if step % 40 == 7:
        pts[1, 0] = np.nan
    return covs


def test_scalar_se2_path_agrees_with_generic_path() -> None:
    """A long mixed run: predictions, readings with all covariance forms, extrinsic, outliers, unknown ids, NaNs."""
    rng = np.random.default_rng(21)
    X0 = SE2.from_xytheta(0.3, -0.2, 0.4)
    P0 = np.diag([0.02, 0.03, 0.01])
    S = SE2.from_xytheta(0.2, 0.05, 0.1)
    lm = LandmarkMap({i: rng.uniform(-5, 5, 2) for i in range(8)})
    fa = make_eskf(X0, P0, landmark_model=CartesianLandmarkModel(extrinsic=S))
    ge = make_eskf(X0, P0, landmark_model=CartesianLandmarkModel(extrinsic=S), fast=False)
    assert fa.fast and not ge.fast
    X_true = X0
    C6 = np.diag([0.02, 0.01, 1e3, 1e3, 1e3, 0.02])
    for step in range(300):
        twist = np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.3 * math.sin(step / 20)])
        X_true = X_true.rplus(twist[[0, 1, 5]] * 0.05 + rng.normal(size=3) * 0.01)
        for f in (fa, ge):
            f.predict_twist(twist, C6, 0.05, noise="density" if step % 2 else "sample", interval=0.1)
        ids = rng.choice(10, size=4, replace=False)  # 8, 9 are unknown
        pts = np.array([observe(X_true, lm.get(i) or (0.0, 0.0), S)[0] for i in ids]) + rng.normal(size=(4, 2)) * 0.02
        covs = _mixed_reading(rng, step, pts)
        ra = fa.correct_landmarks(ids, pts, covs, lm)
        rg = ge.correct_landmarks(ids, pts, covs, lm)
        assert [r.reason for r in ra] == [r.reason for r in rg]
        np.testing.assert_allclose([r.d2 for r in ra], [r.d2 for r in rg], rtol=1e-9)
        np.testing.assert_allclose(fa.X.params, ge.X.params, atol=1e-12)
        np.testing.assert_allclose(fa.P, ge.P, atol=1e-14, rtol=1e-10)
    assert fa.stats == ge.stats
    s = fa.stats.as_dict()
    assert s["gated"] > 0 and s["unknown_id"] > 0 and s["invalid"] > 0 and s["accepted"] > 500


def test_lean_se3_path_is_the_generic_path_bit_for_bit() -> None:
    """A long mixed SE3 run (a cached read-only odometry covariance, fresh ones, a non-PSD one, a NaN twist; every
    covariance form of a reading, outliers, unknown ids, NaNs; snapshots restored): the same numbers, not just close."""
    rng = np.random.default_rng(23)
    X0 = SE3.random(rng)
    P0 = np.diag(rng.uniform(0.01, 0.05, 6))
    lm = LandmarkMap({i: rng.uniform(-5, 5, 3) for i in range(8)})
    fa, ge = make_eskf(X0, P0), make_eskf(X0, P0, fast=False)
    assert fa.fast and type(fa) is not ESKF and not ge.fast
    C6 = np.diag([0.02, 0.01, 0.03, 0.002, 0.003, 0.02])
    C6[0, 5] = C6[5, 0] = 0.001
    C6.setflags(write=False)  # what the bag decoder hands out: reused while the bytes do not change
    X_true, saved = X0, None
    for step in range(300):
        twist = np.array([1.0, 0.1, 0.05, 0.02, -0.01, 0.3 * math.sin(step / 20)])
        X_true = X_true.rplus(twist * 0.05 + rng.normal(size=6) * 0.01)
        cov = C6 if step % 3 else C6 + np.diag(rng.uniform(0, 1e-3, 6))
        if step % 50 == 11:
            cov = -C6  # not PSD: an invalid prediction
        if step % 70 == 13:
            twist = twist.copy()
            twist[2] = np.nan
        for f in (fa, ge):
            f.predict_twist(twist, cov, 0.05 + 1e-3 * (step % 5), noise="density" if step % 2 else "sample",
                            interval=0.1)
        ids = rng.choice(10, size=4, replace=False)  # 8, 9 are unknown
        pts = np.array([observe(X_true, lm.get(i) or (0.0, 0.0, 0.0))[0] for i in ids]) + rng.normal(size=(4, 3)) * 0.02
        covs = _mixed_reading(rng, step, pts)
        ra = fa.correct_landmarks(ids, pts, covs, lm)
        rg = ge.correct_landmarks(ids, pts, covs, lm)
        assert ra == rg
        assert np.array_equal(fa.X.params, ge.X.params) and np.array_equal(fa.P, ge.P)
        if step % 60 == 20:  # the timeline's rewind: back three steps, truth included
            saved = (fa.save_state(), ge.save_state(), X_true)
        if step % 60 == 23:
            fa.restore_state(saved[0])
            ge.restore_state(saved[1])
            X_true = saved[2]
            assert np.array_equal(fa.X.params, ge.X.params) and np.array_equal(fa.P, ge.P)
    assert fa.stats == ge.stats
    s = fa.stats.as_dict()
    assert s["gated"] > 0 and s["unknown_id"] > 0 and s["invalid"] > 0 and s["invalid_predictions"] >= 8
    assert s["accepted"] > 800  # most readings taken: the run tracks its truth through the rewinds


def test_lean_se3_path_falls_back_to_the_generic_one_for_other_models() -> None:
    """Another process model, a model with an extrinsic: the generic implementation, on the same state."""
    X0, P0 = SE3.exp(np.array([0.3, -0.2, 0.1, 0.1, 0.2, -0.3])), np.diag([0.02, 0.03, 0.01, 0.01, 0.02, 0.01])
    S = SE3.exp(np.array([0.2, 0.05, 0.1, 0.0, 0.0, 0.4]))

    class Custom(BodyTwistModel):
        pass

    fa = make_eskf(X0, P0, process_model=Custom(), landmark_model=CartesianLandmarkModel(extrinsic=S))
    ge = make_eskf(X0, P0, process_model=Custom(), landmark_model=CartesianLandmarkModel(extrinsic=S), fast=False)
    for f in (fa, ge):
        assert f.predict_twist([0.5, 0.0, 0.1, 0.0, 0.0, 0.1], np.eye(6) * 1e-3, 0.1)
        y = observe(X0, SE3_LANDMARKS.get(1), S)[0]
        assert f.correct_landmarks([1], y[None], 1e-3 * np.eye(3), SE3_LANDMARKS)[0].accepted
    np.testing.assert_array_equal(fa.X.params, ge.X.params)
    np.testing.assert_array_equal(fa.P, ge.P)


def test_extrinsic_is_applied() -> None:
    """A sensor mounted 0.5 m ahead, turned 90°: the reading in its frame must be interpreted through S."""
    S = SE2.from_xytheta(0.5, 0.0, math.pi / 2)
    for fast in (True, False):
        f = make_eskf(SE2.identity(), np.diag([0.1, 0.1, 0.01]), fast=fast,
                 landmark_model=CartesianLandmarkModel(extrinsic=S))
        # landmark 0 at (2, 0) is 1.5 m ahead of the sensor, i.e. at -x... in the sensor's rotated frame: (0, -1.5)
        r = f.correct_landmarks([0], [[0.0, -1.5]], 0.01, SE2_LANDMARKS)[0]
        assert r.accepted and r.d2 < 1e-20
        np.testing.assert_allclose(f.X.log(), 0.0, atol=1e-14)


@pytest.mark.parametrize("G, landmarks", [(SE2, SE2_LANDMARKS), (SE3, SE3_LANDMARKS)])
@pytest.mark.parametrize("fast", [True, False])
def test_joseph_form_keeps_P_symmetric_psd(G, landmarks, fast: bool) -> None:
    """Thousands of updates, many with a nearly exact sensor (R = 1e-12 I), from a poorly scaled P."""
    rng = np.random.default_rng(5)
    P0 = np.diag([1e2, 1e-4, 1e-2, 1.0, 1e-3, 10.0][: G.DoF])
    f = make_eskf(SE2.identity() if G is SE2 else SE3.identity(), P0, gate_probability=None, fast=fast)
    X_true = f.X
    W = np.eye(G.DoF) * 1e-6
    n_updates = 0
    for step in range(600 if G is SE2 else 250):
        u = rng.normal(size=G.DoF) * 0.05
        X_true = X_true.rplus(u)
        f.predict(u, W)
        pts = X_true.inverse().act(landmarks.positions)
        sigma = 1e-6 if step % 3 else 0.05
        f.correct_landmarks(landmarks.ids, pts + sigma * rng.standard_normal(pts.shape), sigma, landmarks)
        n_updates += len(landmarks)
        P = f.P
        np.testing.assert_array_equal(P, P.T)
        ev = np.linalg.eigvalsh(P)
        assert ev[0] >= -1e-15 * ev[-1], ev
        assert np.isfinite(P).all()
    assert n_updates >= 1200
    assert f.stats.accepted == n_updates
    # and the estimate is still right
    assert np.linalg.norm(X_true - f.X) < 1e-3


# --- gating and rejections ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("fast", [True, False])
def test_gate_rejects_a_ten_sigma_outlier(fast: bool) -> None:
    X0 = SE2.from_xytheta(0.2, 0.1, 0.3)
    P0 = np.diag([0.01, 0.01, 0.005])
    f = make_eskf(X0, P0, fast=fast)
    b = SE2_LANDMARKS.positions[0]
    y_pred, H = observe(X0, b)
    Rm = np.eye(2) * 1e-4
    Z = H @ P0 @ H.T + Rm
    w, V = np.linalg.eigh(Z)
    outlier = y_pred + 10 * math.sqrt(w[0]) * V[:, 0]  # exactly 10σ along Z's principal axis: d² = 100
    before = f.save_state()
    r = f.correct_landmarks([0], outlier[None], Rm, SE2_LANDMARKS)[0]
    assert r == Correction(False, "gated", pytest.approx(100.0, rel=1e-9), 2, 0)
    assert f.stats.gated == 1 and f.stats.accepted == 0
    assert f.save_state()[:2] == before[:2]
    # just inside the 0.999 gate (χ²₂ quantile 13.8): accepted
    g = gate_threshold(0.999, 2)
    assert g == pytest.approx(chi2.ppf(0.999, 2))
    inside = y_pred + 0.99 * math.sqrt(g * w[0]) * V[:, 0]
    assert f.correct_landmarks([0], inside[None], Rm, SE2_LANDMARKS)[0].accepted
    # gating off: the outlier is taken
    f2 = make_eskf(X0, P0, gate_probability=None, fast=fast)
    assert f2.correct_landmarks([0], outlier[None], Rm, SE2_LANDMARKS)[0].accepted
    # a gate probability changed on a filter that has gated before applies from the next update on
    f.restore_state(before)
    assert not f.correct_landmarks([0], outlier[None], Rm, SE2_LANDMARKS)[0].accepted
    f.gate_probability = None
    assert f.correct_landmarks([0], outlier[None], Rm, SE2_LANDMARKS)[0].accepted
    with pytest.raises(ValueError, match="gate_probability"):
        f.gate_probability = 0.0


@pytest.mark.parametrize("fast", [True, False])
def test_unknown_ids_are_counted_and_skipped(fast: bool) -> None:
    f = make_eskf(SE2.identity(), np.eye(3) * 0.01, fast=fast)
    before = f.save_state()
    res = f.correct_landmarks([7, 8], [[1.0, 1.0], [2.0, 2.0]], 0.1, SE2_LANDMARKS)
    assert [r.reason for r in res] == ["unknown_id", "unknown_id"] and [r.id for r in res] == [7, 8]
    assert f.stats.unknown_id == 2 and f.save_state()[:2] == before[:2]
    res = f.correct_landmarks([7, 1], [[1.0, 1.0], [2.0, 1.0]], 0.1, SE2_LANDMARKS)
    assert [r.reason for r in res] == ["unknown_id", "accepted"]


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize(
    "point, cov",
    [
        ([np.nan, 0.0], 0.1),
        ([np.inf, 0.0], 0.1),
        ([2.0, 0.0], np.nan),
        ([2.0, 0.0], -0.1),
        ([2.0, 0.0], np.array([[1e-2, 0.0], [0.0, -1e-2]])),  # not PSD
        ([2.0, 0.0], np.array([[1e-2, 2e-2], [2e-2, 1e-2]])),  # symmetric, indefinite
        ([2.0, 0.0], np.array([[1e-2, 1e-3], [0.0, 1e-2]])),  # not symmetric
        ([2.0, 0.0], np.array([[np.inf, 0.0], [0.0, 1e-2]])),
    ],
)
def test_invalid_measurements_are_counted_and_leave_the_state(fast: bool, point, cov) -> None:
    f = make_eskf(SE2.from_xytheta(0.1, 0.0, 0.0), np.eye(3) * 0.01, fast=fast)
    before = f.save_state()
    X_before, P_before = f.X.params.copy(), f.P.copy()
    r = f.correct_landmarks([0], [point], cov, SE2_LANDMARKS)[0]
    assert r.reason == "invalid" and not r.accepted and math.isnan(r.d2)
    assert f.stats.invalid == 1 and f.stats.accepted == 0
    np.testing.assert_array_equal(f.X.params, X_before)
    np.testing.assert_array_equal(f.P, P_before)
    assert f.save_state()[:2] == before[:2]


def test_singular_innovation_covariance_is_invalid() -> None:
    for fast in (True, False):
        f = make_eskf(SE2.identity(), np.zeros((3, 3)), fast=fast)
        r = f.correct_landmarks([0], [[2.0, 0.0]], 0.0, SE2_LANDMARKS)[0]  # Z = 0
        assert r.reason == "invalid" and f.stats.invalid == 1
        np.testing.assert_array_equal(f.P, 0.0)


def test_generic_correct_rejects_bad_input() -> None:
    f = make_eskf(SE3.identity(), np.eye(6) * 0.01)
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    assert f.correct([np.nan, 0, 0], np.zeros(3), H, np.eye(3)).reason == "invalid"
    H_inf = H.copy()
    H_inf[0, 0] = np.inf
    assert f.correct(np.zeros(3), np.zeros(3), H_inf, np.eye(3)).reason == "invalid"
    assert f.correct(np.zeros(3), np.zeros(3), H, -np.eye(3)).reason == "invalid"
    assert f.stats.invalid == 3
    np.testing.assert_array_equal(f.P, np.eye(6) * 0.01)
    with pytest.raises(ValueError, match="H"):
        f.correct(np.zeros(3), np.zeros(3), np.eye(3), np.eye(3))


@pytest.mark.parametrize("fast", [True, False])
def test_invalid_prediction_is_counted_and_leaves_the_state(fast: bool) -> None:
    f = make_eskf(SE2.identity(), np.eye(3) * 0.01, fast=fast)
    before = f.save_state()
    assert not f.predict([np.nan, 0, 0], np.eye(3))
    assert not f.predict([0.1, 0, 0], -np.eye(3))
    assert not f.predict_twist([0.1, 0, np.inf], np.eye(3), 0.1)
    assert not f.predict_twist([0.1, 0, 0], np.diag([1.0, np.nan, 1.0]), 0.1)
    asym = np.eye(3)
    asym[0, 1] = 0.5
    assert not f.predict_twist([0.1, 0, 0], asym, 0.1)
    assert f.stats.invalid_predictions == 5 and f.stats.predictions == 0
    assert f.save_state()[:2] == before[:2]


# --- state handling --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fast", [True, False])
def test_save_restore_and_reset_are_exact(fast: bool) -> None:
    X0, P0 = SE2.from_xytheta(1.0, 2.0, 0.5), np.diag([0.1, 0.2, 0.05])
    f = make_eskf(X0, P0, fast=fast)
    f.predict_twist([0.5, 0.0, 0.2], np.eye(3) * 0.01, 0.1)
    s = f.save_state()
    X1, P1 = f.X.params.copy(), f.P.copy()
    y = observe(f.X.rplus([0.05, -0.05, 0.02]), SE2_LANDMARKS.positions[:2])[0]
    assert all(r.accepted for r in f.correct_landmarks([0, 1], y, 0.05, SE2_LANDMARKS))
    assert not np.array_equal(f.X.params, X1)
    f.restore_state(s)
    np.testing.assert_array_equal(f.X.params, X1)
    np.testing.assert_array_equal(f.P, P1)
    assert f.stats.accepted == 0 and f.stats.predictions == 1
    f.correct_landmarks([0, 1], y, 0.05, SE2_LANDMARKS)
    f.reset()
    np.testing.assert_array_equal(f.X.params, X0.params)
    np.testing.assert_array_equal(f.P, P0)
    assert f.stats.predictions == 1  # counters are kept ...
    f.reset(clear_stats=True)
    assert f.stats.predictions == 0  # ... unless asked
    with pytest.raises(ValueError):
        f.P[0, 0] = 1.0  # P is read-only: nobody can corrupt the filter through it


def test_constructor_checks() -> None:
    with pytest.raises(ValueError, match="shape"):
        make_eskf(SE2.identity(), np.eye(2))
    with pytest.raises(ValueError, match="semi-definite"):
        make_eskf(SE2.identity(), -np.eye(3))
    with pytest.raises(TypeError, match="single"):
        make_eskf(SE2.identity((2,)), np.eye(3))
    with pytest.raises(ValueError, match="gate_probability"):
        make_eskf(SE2.identity(), np.eye(3), gate_probability=1.5)
    assert not make_eskf(SE2.identity(), np.eye(3), fast=False).fast
    assert not make_eskf(SE3.identity(), np.eye(6), fast=False).fast and make_eskf(SE3.identity(), np.eye(6)).fast


def test_an_se2_state_gets_the_scalar_subclass_which_copies_and_falls_back() -> None:
    import copy

    from lie_estimation.filter.scalar_se2 import ScalarSE2ESKF

    f = make_eskf(SE2.from_xytheta(0.2, 0.1, 0.3), np.diag([0.01, 0.01, 0.005]))
    assert type(f) is ScalarSE2ESKF and isinstance(f, ESKF) and f.fast
    assert type(make_eskf(SE2.identity(), np.eye(3), fast=False)) is ESKF
    assert type(make_eskf(SE3.identity(), np.eye(6), fast=False)) is ESKF
    f.predict_twist([0.5, 0.0, 0.1], np.eye(3) * 1e-3, 0.1)
    g = copy.deepcopy(f)
    assert type(g) is ScalarSE2ESKF and g.save_state() == f.save_state()
    # any other process model (even a subclass) goes to the generic implementation, which works on the same state
    class Custom(BodyTwistModel):
        pass

    generic = make_eskf(f.X, f.P, fast=False)
    for h in (f, generic):
        h.process_model = Custom()
        assert h.predict_twist([0.5, 0.0, 0.1], np.eye(3) * 1e-3, 0.1)
    np.testing.assert_array_equal(f.X.params, generic.X.params)
    np.testing.assert_array_equal(f.P, generic.P)
    assert g.save_state() != f.save_state()


# --- a bias-augmented variant through Bundle, same filter ----------------------------------------------------------
@pytest.mark.parametrize("noise", ["sample", "density"])
def test_bundle_state_recovers_a_constant_odometry_bias(noise: str) -> None:
    rng = np.random.default_rng(17)
    B = Bundle.of(SE2, Rn.of(3))
    bias = np.array([0.15, -0.08, 0.05])
    dt, steps = 0.05, 400
    # the same noise per step in both conventions: a sample covariance S, or the density S·dt
    S = np.diag([0.02, 0.02, 0.01]) * (1.0 if noise == "sample" else dt)
    model = BiasedTwistModel(bias_density=1e-8)
    P0 = np.diag([1e-4, 1e-4, 1e-4, 0.1, 0.1, 0.1])
    f = make_eskf(B(SE2.identity(), Rn(np.zeros(3))), P0, process_model=model,
             landmark_model=CartesianLandmarkModel(pose_block=0))
    plain = make_eskf(SE2.identity(), P0[:3, :3])  # the same data, ignoring the bias
    lm = LandmarkMap({i: (4 * math.cos(i), 4 * math.sin(i)) for i in range(6)})
    X_true = SE2.identity()
    chol = np.linalg.cholesky(S)
    sq_err = [0.0, 0.0]  # pose errors over the second half: with and without the bias state
    for k in range(steps):
        v = np.array([0.8, 0.0, 0.4 * math.sin(k * dt)])
        if noise == "sample":
            n = chol @ rng.standard_normal(3)
            X_true = X_true.rplus((v + n) * dt)
        else:
            n = (chol @ rng.standard_normal((3, 10))).T * math.sqrt(dt / 10)
            for j in range(10):
                X_true = X_true.rplus(v * dt / 10 + n[j])
        measured = v + bias
        assert f.predict_twist(measured, S, dt, noise=noise)
        plain.predict_twist(measured, S, dt, noise=noise)
        if k >= steps // 2:
            sq_err[0] += np.sum((X_true - f.X.elements[0]) ** 2)
            sq_err[1] += np.sum((X_true - plain.X) ** 2)
        if k % 5 == 4:
            pts = X_true.inverse().act(lm.positions) + 0.02 * rng.standard_normal((6, 2))
            f.correct_landmarks(lm.ids, pts, 0.02, lm)
            plain.correct_landmarks(lm.ids, pts, 0.02, lm)
    pose, b_hat = f.X.elements
    sd = np.sqrt(np.diag(f.P)[3:])
    err = b_hat.params - bias
    assert np.all(np.abs(err) <= 3 * sd), (err, sd)
    assert np.linalg.norm(err) < 0.2 * np.linalg.norm(bias)
    assert np.all(sd < 0.05 * np.sqrt(P0[3, 3]))  # the data taught the filter the bias
    assert sq_err[0] < 0.5 * sq_err[1]
    assert f.stats.gated <= plain.stats.gated


def test_biased_model_jacobian_matches_finite_differences() -> None:
    """F = Ad⁻¹ + Jr·∂u/∂x: check the predicted mean's sensitivity to a bias error numerically."""
    B = Bundle.of(SE2, Rn.of(3))
    X = B(SE2.from_xytheta(0.3, 0.1, 0.2), Rn(np.array([0.1, -0.1, 0.05])))
    model = BiasedTwistModel()
    twist, S, dt = np.array([1.0, 0.2, 0.7]), np.eye(3) * 1e-2, 0.3
    inc = model.increment(X, twist, S, dt)
    Xn, Fx, Gu = X.rplus(inc.u, jacobians=True)
    F = Fx + Gu @ inc.du_dx

    def step(Z):
        return Z.rplus(model.increment(Z, twist, S, dt).u)

    eps = 1e-6
    for i in range(6):
        e = np.zeros(6)
        e[i] = eps
        col = (step(X.rplus(e)) - step(X.rplus(-e))) / (2 * eps)
        np.testing.assert_allclose(col, F[:, i], atol=1e-7)
    with pytest.raises(TypeError):
        model.increment(SE2.identity(), twist, S, dt)
    with pytest.raises(ValueError, match="bias block"):
        model.increment(Bundle(SE2.identity(), Rn(np.zeros(2))), twist, S, dt)


def test_default_model_on_a_bundle_moves_only_the_pose() -> None:
    X = Bundle(SE2.identity(), Rn(np.array([1.0, 2.0, 3.0])))
    inc = BodyTwistModel().increment(X, [1.0, 0.0, 0.5], np.eye(3), 0.1)
    np.testing.assert_array_equal(inc.u, [0.1, 0.0, 0.05, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(inc.W[3:], 0.0)
    assert inc.du_dx is None


# --- the scalar SE2 path's shortcuts ---------------------------------------------------------------------------------
def _angles() -> list:
    return [0.0, 1e-9, -1e-5, 0.03, -0.7, 2.5, math.pi, -math.pi + 1e-12]


def test_se2_jacobian_blocks_have_last_row_0_0_1() -> None:
    """The scalar path skips the products with the last row of Ad (eq. 159) and Jr (eq. 163): it must be (0, 0, 1)
    for every input the library's kernels can get, or the shortcut would be wrong."""
    from lie_estimation.lie import se2 as se2_kernels
    from lie_estimation.lie.kernels import SCALAR

    rng = np.random.default_rng(5)
    for th in _angles():
        for _ in range(5):
            x, y = rng.normal(size=2) * 3.0
            X = SE2.from_xytheta(x, y, rng.uniform(-math.pi, math.pi))
            u = (*(rng.normal(size=2) * 2.0), th)
            r = se2_kernels._rplus_jacobians(SCALAR, *X.params.tolist(), *u)
            assert r[10:13] == (0.0, 0.0, 1.0) and r[19:22] == (0.0, 0.0, 1.0), r
            assert se2_kernels._adjoint(SCALAR, *X.params.tolist())[6:] == (0.0, 0.0, 1.0)


def _full_sandwich(F: np.ndarray, P: np.ndarray, G: np.ndarray, W: np.ndarray) -> np.ndarray:
    """F P Fᵀ + G W Gᵀ with every 3x3 product written out left to right, zeros and ones included."""
    F, P, G, W = (m.tolist() for m in (F, P, G, W))

    def mul(A: list, B: list) -> list:
        return [[A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j] for j in range(3)] for i in range(3)]

    def t(A: list) -> list:
        return [list(r) for r in zip(*A)]

    FP, GW = mul(F, P), mul(G, W)
    return np.array([[sum((FP[i][k] * F[j][k] for k in range(3)), 0.0) + GW[i][0] * G[j][0] + GW[i][1] * G[j][1]
                      + GW[i][2] * G[j][2] for j in range(3)] for i in range(3)])


def test_scalar_prediction_is_the_full_sandwich_bit_for_bit() -> None:
    rng = np.random.default_rng(8)
    for th in _angles():
        X0 = SE2.from_xytheta(*rng.normal(size=2), rng.uniform(-3, 3))
        A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        P0, W = A @ A.T * 0.01, B @ B.T * 0.02
        u = np.array([*rng.normal(size=2), th])
        f = make_eskf(X0, P0)
        assert f.predict(u, W)
        _, F, G = X0.rplus(u, jacobians=True)
        ref = _full_sandwich(F, 0.5 * (P0 + P0.T), G, 0.5 * (W + W.T))
        # the reference's lower triangle is its own rounding of the same sums; the filter stores the upper one
        iu = np.triu_indices(3)
        np.testing.assert_array_equal(f.P[iu], ref[iu])
        np.testing.assert_array_equal(f.P, f.P.T)


def test_cached_twist_covariance_follows_dt_and_keeps_rejecting() -> None:
    """A read-only covariance is converted once; a new dt must rescale it, and a bad one must fail every time."""
    cov = np.diag([0.04, 0.04, 1e-6, 1e-6, 1e-6, 0.01])
    cov[0, 5] = cov[5, 0] = 0.005
    frozen = cov.copy()
    frozen.setflags(write=False)
    twist = np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.3])
    a, b = make_eskf(SE2.identity(), np.eye(3) * 0.01), make_eskf(SE2.identity(), np.eye(3) * 0.01)
    for dt, noise, interval in [(0.01, "sample", None), (0.01, "sample", None), (0.02, "sample", None),
                                (0.02, "density", None), (0.02, "sample", 0.1), (0.0, "density", None)]:
        assert a.predict_twist(twist, frozen, dt, noise=noise, interval=interval)
        assert b.predict_twist(twist, cov.copy(), dt, noise=noise, interval=interval)  # a fresh array each time
        np.testing.assert_array_equal(a.P, b.P)
        np.testing.assert_array_equal(a.X.params, b.X.params)
    bad = np.diag([0.04, -0.04, 1e-6, 1e-6, 1e-6, 0.01])
    bad.setflags(write=False)
    before = a.save_state()
    for dt in (0.01, 0.01, 0.02):
        assert not a.predict_twist(twist, bad, dt)
    assert not a.predict_twist(twist, frozen, 0.01, noise="sample", interval=-1.0)  # W = Σ·dt·(-1): not PSD
    assert a.stats.invalid_predictions == 4
    assert a.save_state()[:2] == before[:2]
    with pytest.raises(ValueError, match="noise"):
        a.predict_twist(twist, frozen, 0.01, noise="psd")


def test_scalar_corrections_are_correction_records() -> None:
    """The fast path builds its records without the NamedTuple constructor: they must be the same records."""
    X0 = SE2.from_xytheta(0.1, -0.1, 0.2)
    lm = LandmarkMap({0: (2.0, 0.0), 1: (2.0, 1.0)})
    ids, pts = [0, 1, 7], observe(X0, lm.lookup([0, 1, 0])[0])[0]
    pts[1] += 3.0
    out = {}
    for fast in (True, False):
        f = make_eskf(X0, np.eye(3) * 1e-3, fast=fast)
        out[fast] = f.correct_landmarks(ids, pts, np.array([[1e-4, 0.0], [0.0, 1e-4]]), lm)
    for r, g in zip(out[True], out[False]):
        assert type(r) is Correction and r._fields == g._fields
        assert (r.accepted, r.reason, r.dof, r.id) == (g.accepted, g.reason, g.dof, g.id)
        assert r.nis == r.d2 or (math.isnan(r.d2) and math.isnan(g.d2))
    assert [r.reason for r in out[True]] == ["accepted", "gated", "unknown_id"]


@pytest.mark.parametrize(
    "cov, valid",
    [
        ([[1e-2, 1e-3], [1e-3 * (1 + 1e-12), 1e-2]], True),  # asymmetric only by rounding
        ([[1e-2, 1e-3], [1.1e-3, 1e-2]], False),
        ([[1e-2, 1e-3], [np.nan, 1e-2]], False),
        ([[1e-2, np.inf], [np.inf, 1e-2]], False),
        ([[0.0, 0.0], [0.0, 0.0]], True),  # zero noise is PSD
        ([[1e-2, 1.1e-2], [1.1e-2, 1e-2]], False),
    ],
)
def test_per_landmark_covariances_are_checked_like_the_generic_path(cov, valid: bool) -> None:
    X0 = SE2.from_xytheta(0.1, 0.0, 0.0)
    y = observe(X0, np.array([2.0, 1.0]))[0]
    covs = np.array([cov, [[1e-4, 0.0], [0.0, 1e-4]]])  # (k, 2, 2): the first one is under test
    reasons = {}
    for fast in (True, False):
        f = make_eskf(X0, np.eye(3) * 1e-3, fast=fast)
        reasons[fast] = [r.reason for r in f.correct_landmarks([1, 1], [y, y], covs, SE2_LANDMARKS)]
    assert reasons[True] == reasons[False]
    assert reasons[True][0] == ("accepted" if valid else "invalid") and reasons[True][1] == "accepted"
