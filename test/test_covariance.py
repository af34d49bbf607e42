"""Covariance frames, propagation, sampling and the ROS 6x6 mapping, checked against Monte Carlo and both ways."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SO3
from lie_estimation.lie import covariance as cov
from lie_estimation.lie.jacobians import right_to_crossed, right_to_left

GROUPS = [SE2, SE3]


def random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


def empirical(samples: np.ndarray) -> np.ndarray:
    return samples.T @ samples / len(samples)


def assert_cov_close(C_emp: np.ndarray, C: np.ndarray, n: int, k: float = 6.0) -> None:
    """Entries of a sample covariance of n zero-mean draws lie within k standard errors of the truth."""
    d = np.sqrt(np.diag(C))
    se = np.sqrt((C * C + np.outer(d * d, d * d)) / n)
    assert np.all(np.abs(C_emp - C) <= k * se + 1e-15), np.max(np.abs(C_emp - C) / se)


@pytest.mark.parametrize("G", GROUPS)
def test_local_global_round_trip(G):
    rng = np.random.default_rng(1)
    X = G.random(rng, (4,))
    P = np.stack([random_spd(rng, G.DoF, 1.0) for _ in range(4)])
    np.testing.assert_allclose(cov.global_to_local(X, cov.local_to_global(X, P)), P, atol=1e-12)


@pytest.mark.parametrize("G", GROUPS)
def test_local_to_global_matches_left_perturbations(G):
    # X = X̄ Exp(τ) = Exp(Ad τ) X̄ exactly, so the left perturbation X ⊖_left X̄ has covariance Ad P Adᵀ, eq. (54).
    rng = np.random.default_rng(2)
    Xb = G.random(rng)
    P = random_spd(rng, G.DoF, 0.05)
    X = cov.sample(Xb, P, rng, n=20000)
    C_emp = empirical(X.lminus(G.identity((1,)).compose(Xb)))
    assert_cov_close(C_emp, cov.local_to_global(Xb, P), 20000)


@pytest.mark.parametrize("G", GROUPS)
def test_sample_has_the_requested_local_covariance(G):
    rng = np.random.default_rng(3)
    Xb = G.random(rng)
    P = random_spd(rng, G.DoF, 0.2)
    X = cov.sample(Xb, P, rng, n=20000)
    assert X.shape == (20000,)
    tau = X.rminus(G.identity((1,)).compose(Xb))
    assert np.abs(tau.mean(axis=0)).max() < 6 * np.sqrt(np.diag(P).max() / 20000)
    assert_cov_close(empirical(tau), P, 20000)
    assert cov.sample(Xb, P, rng).shape == ()


@pytest.mark.parametrize("G", GROUPS)
def test_propagate_through_compose_matches_monte_carlo(G):
    # Y = X̄·Z with Z fixed: Σ_Y = J Σ_X Jᵀ with J = Ad_Z⁻¹, eq. (55, 65); exact for compose since Y⊖Ȳ = Ad_Z⁻¹ τ.
    rng = np.random.default_rng(4)
    Xb, Z = G.random(rng), G.random(rng)
    P = random_spd(rng, G.DoF, 0.01)
    Yb, J, _ = Xb.compose(Z, jacobians=True)
    X = cov.sample(Xb, P, rng, n=20000)
    tau_y = (X @ Z).rminus(G.identity((1,)).compose(Yb))
    assert_cov_close(empirical(tau_y), cov.propagate(J, P), 20000)


def test_propagate_broadcasts():
    rng = np.random.default_rng(5)
    J = rng.standard_normal((7, 3, 3))
    P = random_spd(rng, 3, 1.0)
    out = cov.propagate(J, P)
    assert out.shape == (7, 3, 3)
    np.testing.assert_allclose(out[3], J[3] @ P @ J[3].T)


def _ros_errors(G, X, Xb):
    """Errors in the ROS convention: position in the parent frame, rotation about the parent's fixed axes."""
    dp = X.translation - Xb.translation
    if G is SE3:
        dphi = X.rotation.lminus(SO3.identity((1,)).compose(Xb.rotation))
        return np.concatenate([dp, dphi], axis=-1)
    dyaw = np.angle(np.exp(1j * (X.angle - Xb.angle)))
    return np.concatenate([dp, dyaw[:, None]], axis=-1)


@pytest.mark.parametrize("G", GROUPS)
def test_ros_covariance_matches_the_ros_error_definition(G):
    rng = np.random.default_rng(6)
    Xb = G.random(rng)
    P = random_spd(rng, G.DoF, 1e-4)  # first-order mapping: small errors
    X = cov.sample(Xb, P, rng, n=20000)
    C = cov.to_ros_covariance(Xb, P)
    assert C.shape == (6, 6)
    idx = list(range(6)) if G is SE3 else [0, 1, 5]
    C_g = C[np.ix_(idx, idx)]
    assert_cov_close(empirical(_ros_errors(G, X, Xb)), C_g, 20000)


@pytest.mark.parametrize("G", GROUPS)
def test_ros_covariance_round_trip_both_ways(G):
    rng = np.random.default_rng(7)
    X = G.random(rng, (5,))
    P = np.stack([random_spd(rng, G.DoF, 0.3) for _ in range(5)])
    C = cov.to_ros_covariance(X, P)
    np.testing.assert_allclose(cov.from_ros_covariance(X, C), P, atol=1e-14)
    # and from a ROS message's flat 36 entries
    flat = C.reshape(5, 36)
    np.testing.assert_allclose(cov.from_ros_covariance(X, flat), P, atol=1e-14)
    # ROS -> tangent -> ROS recovers the ROS covariance (for SE2 on its x, y, rot_z rows)
    C_ros = np.stack([random_spd(rng, 6, 0.3) for _ in range(5)])
    back = cov.to_ros_covariance(X, cov.from_ros_covariance(X, C_ros))
    idx = list(range(6)) if G is SE3 else [0, 1, 5]
    np.testing.assert_allclose(back[:, idx][:, :, idx], C_ros[:, idx][:, :, idx], atol=1e-14)


def test_se2_planar_entries():
    X = SE2.from_xytheta(1.0, 2.0, 0.3)
    C = cov.to_ros_covariance(X, np.eye(3), planar_variance=1e6)
    assert C[2, 2] == C[3, 3] == C[4, 4] == 1e6
    assert np.all(C[[2, 3, 4]][:, [0, 1, 5]] == 0)
    # heading variance is frame independent; the position block is rotated into the parent frame
    P = np.diag([4.0, 1.0, 0.5])
    C = cov.to_ros_covariance(SE2.from_xytheta(0, 0, np.pi / 2), P)
    np.testing.assert_allclose(C[np.ix_([0, 1, 5], [0, 1, 5])], np.diag([1.0, 4.0, 0.5]), atol=1e-15)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="shape"):
        cov.to_ros_covariance(SE2.identity(), np.eye(6))
    with pytest.raises(ValueError, match="36"):
        cov.from_ros_covariance(SE3.identity(), np.zeros(35))
    with pytest.raises(TypeError, match="SE2 and SE3"):
        cov.to_ros_covariance(SO3.identity(), np.eye(3))
    with pytest.raises(ValueError, match="single"):
        cov.sample(SE2.identity((2,)), np.eye(3))


def _numeric(f, X, plus, minus, h=1e-6):
    """Central-difference Jacobian with input perturbation `plus` and output difference `minus`."""
    n = X.DoF
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        cols.append(minus(f(plus(X, e)), f(plus(X, -e))) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("G", GROUPS)
def test_left_and_crossed_jacobians_against_finite_differences(G):
    rng = np.random.default_rng(8)
    X, Z = G.random(rng), G.random(rng)
    f = lambda A: A.inverse() @ Z  # noqa: E731  a composite map with a nontrivial Jacobian
    Y, J_inv = X.inverse(jacobians=True)
    _, J_c, _ = Y.compose(Z, jacobians=True)
    J = J_c @ J_inv
    Yf = f(X)
    rp, lp = (lambda A, e: A.rplus(e)), (lambda A, e: A.lplus(e))
    rm, lm = (lambda A, B: A.rminus(B)), (lambda A, B: A.lminus(B))
    np.testing.assert_allclose(_numeric(f, X, rp, rm), J, atol=1e-8)
    np.testing.assert_allclose(_numeric(f, X, lp, lm), right_to_left(J, X, Yf), atol=1e-8)
    np.testing.assert_allclose(_numeric(f, X, rp, lm), right_to_crossed(J, Y=Yf), atol=1e-8)
    np.testing.assert_allclose(_numeric(f, X, lp, rm), right_to_crossed(J, X=X), atol=1e-8)
    # adjoint matrices are accepted in place of the elements
    np.testing.assert_allclose(right_to_left(J, X.adjoint(), Yf.adjoint()), right_to_left(J, X, Yf))
    with pytest.raises(ValueError, match="exactly one"):
        right_to_crossed(J, X=X, Y=Yf)
