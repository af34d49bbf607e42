"""Factor residuals and Jacobians (against central finite differences on the manifold), losses, whitening."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE2, SE3, Rn
from lie_estimation.smoothing import (BetweenFactors, BiasedMotionFactors, Cauchy, Graph, Huber, LandmarkFactors,
                                      MotionFactors, PolarLandmarkFactors, PriorFactors, sqrt_information)

GROUPS = [SE2, SE3]
F = 5  # factors per batch: checks that batching keeps the factors apart


def _numeric(batch, args, a, eps=1e-6):
    """∂r/∂X_a by central differences of X_a ⊕ (±ε e_k), per factor."""
    X = args[a]
    d = X.DoF
    J = np.zeros((len(batch), batch.dof, d))
    for k in range(d):
        e = np.zeros(d)
        e[k] = eps
        plus = list(args)
        minus = list(args)
        plus[a] = X.rplus(np.broadcast_to(e, X.shape + (d,)))
        minus[a] = X.rplus(np.broadcast_to(-e, X.shape + (d,)))
        J[:, :, k] = (batch.evaluate(plus) - batch.evaluate(minus)) / (2 * eps)
    return J


def _batches(G, rng):
    keys = list(range(F))
    L = Rn.of(G.dim)
    C = Rn.of(2)
    mean = G.random(rng, (F,))
    Z = G.random(rng, (F,))
    u = 0.3 * rng.standard_normal((F, G.DoF))
    y = rng.standard_normal((F, G.dim))
    B = rng.standard_normal((F, G.DoF, 2))
    return [
        (PriorFactors(G, keys, mean, sigma=0.1), [G.random(rng, (F,))]),
        (BetweenFactors(G, keys, keys, Z, sigma=0.1), [G.random(rng, (F,)), G.random(rng, (F,))]),
        (MotionFactors(G, keys, keys, u, sigma=0.1), [G.random(rng, (F,)), G.random(rng, (F,))]),
        (BiasedMotionFactors(G, keys, keys, keys, u, B, sigma=0.1),
         [G.random(rng, (F,)), G.random(rng, (F,)), C(rng.standard_normal((F, 2)))]),
        (LandmarkFactors(G, keys, keys, y, sigma=0.1), [G.random(rng, (F,)), L(3 * rng.standard_normal((F, G.dim)))]),
        (LandmarkFactors(G, keys, keys, y, sigma=0.1, extrinsic=G.random(rng)),
         [G.random(rng, (F,)), L(3 * rng.standard_normal((F, G.dim)))]),
        _polar(G, rng, None),
        _polar(G, rng, G.random(rng)),
    ]


def _polar(G, rng, S):
    """A polar batch whose readings are near the prediction (so that no bearing residual sits at the ±π cut)."""
    from lie_estimation.sensors.polar import cartesian_to_polar

    keys = list(range(F))
    X, b = G.random(rng, (F,)), Rn.of(G.dim)(3 * rng.standard_normal((F, G.dim)))
    p = X.inverse().act(b.params) if S is None else S.inverse().act(X.inverse().act(b.params))
    y = cartesian_to_polar(p)[0] + 0.05 * rng.standard_normal((F, G.dim))
    return PolarLandmarkFactors(G, keys, keys, y, sigma=0.1, extrinsic=S), [X, b]


@pytest.mark.parametrize("G", GROUPS, ids=lambda g: g.__name__)
def test_jacobians_match_finite_differences(G):
    rng = np.random.default_rng(7)
    for batch, args in _batches(G, rng):
        r, Js = batch.evaluate(args, jacobians=True)
        assert r.shape == (F, batch.dof)
        np.testing.assert_allclose(r, batch.evaluate(args), atol=1e-12)
        assert len(Js) == len(args)
        for a, J in enumerate(Js):
            np.testing.assert_allclose(J, _numeric(batch, args, a), atol=1e-6, rtol=1e-5,
                                       err_msg=f"{type(batch).__name__} argument {a} ({G.__name__})")


@pytest.mark.parametrize("G", GROUPS, ids=lambda g: g.__name__)
def test_residuals_vanish_at_consistent_values(G):
    rng = np.random.default_rng(3)
    Xi = G.random(rng, (F,))
    Xj = G.random(rng, (F,))
    keys = list(range(F))
    Z = Xi.between(Xj)
    assert np.allclose(BetweenFactors(G, keys, keys, Z, sigma=1).evaluate([Xi, Xj]), 0, atol=1e-9)
    u = Z.log()
    assert np.allclose(MotionFactors(G, keys, keys, u, sigma=1).evaluate([Xi, Xj]), 0, atol=1e-9)
    # a biased increment ũ = u + B·c is explained by the bias c
    c = rng.standard_normal((F, 2))
    B = rng.standard_normal((G.DoF, 2))
    f = BiasedMotionFactors(G, keys, keys, keys, u + c @ B.T, B, sigma=1)
    assert np.allclose(f.evaluate([Xi, Xj, Rn.of(2)(c)]), 0, atol=1e-9)
    b = rng.standard_normal((F, G.dim))
    y = Xi.inverse().act(b)
    assert np.allclose(LandmarkFactors(G, keys, keys, y, sigma=1).evaluate([Xi, Rn.of(G.dim)(b)]), 0, atol=1e-9)
    # and not at inconsistent ones
    assert np.abs(BetweenFactors(G, keys, keys, Z, sigma=1).evaluate([Xj, Xi])).max() > 1e-3


def test_sqrt_information_whitens():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((4, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + np.eye(3)
    L = sqrt_information(covariance=cov, count=4, m=3)
    assert np.allclose(np.tril(L, -1), 0)
    np.testing.assert_allclose(np.swapaxes(L, 1, 2) @ L, np.linalg.inv(cov), rtol=1e-10, atol=1e-12)
    L2 = sqrt_information(information=np.linalg.inv(cov), count=4, m=3)
    np.testing.assert_allclose(L, L2, rtol=1e-9, atol=1e-12)
    Ls = sqrt_information(sigma=[1.0, 2.0, 4.0], count=2, m=3)
    np.testing.assert_allclose(Ls[1], np.diag([1.0, 0.5, 0.25]))
    with pytest.raises(ValueError):
        sqrt_information(information=-np.eye(3), count=1, m=3)
    with pytest.raises(ValueError):
        sqrt_information(count=1, m=3)


def test_losses():
    s = np.array([0.0, 0.5, 4.0, 100.0])
    h = Huber(1.0)
    np.testing.assert_allclose(h.rho(s[:2]), s[:2])
    np.testing.assert_allclose(h.rho(np.array([4.0])), [2 * 2 - 1])
    # ρ' from differences of ρ
    for loss in (Huber(1.0), Cauchy(0.7)):
        ds = 1e-6
        x = np.array([0.3, 2.5, 50.0])
        np.testing.assert_allclose(loss.weight(x), (loss.rho(x + ds) - loss.rho(x - ds)) / (2 * ds), rtol=1e-5)
    assert Cauchy(1.0).weight(np.array([100.0]))[0] < 0.01
    with pytest.raises(ValueError):
        Huber(0.0)


def test_graph_checks_keys_and_groups():
    g = Graph()
    g.add_variables([0, 1], SE2.random(0, (2,)))
    g.add_variable("b", Rn.of(2)([1.0, 2.0]))
    with pytest.raises(ValueError, match="duplicate"):
        g.add_variable(0, SE2.identity())
    with pytest.raises(KeyError, match="no variable 7"):
        g.add(MotionFactors(SE2, [0], [7], np.zeros((1, 3)), sigma=1))
    with pytest.raises(TypeError):
        g.add(MotionFactors(SE3, [0], [1], np.zeros((1, 6)), sigma=1))
    with pytest.raises(TypeError):
        g.add(MotionFactors(SE2, [0], ["b"], np.zeros((1, 3)), sigma=1))


@pytest.mark.parametrize("G", GROUPS, ids=lambda g: g.__name__)
def test_polar_factor_predicts_like_the_filter_model(G):
    # the smoother's polar residual and the ESKF's polar model (written separately, on landmarks.observe) must
    # predict the same (range, bearing[, elevation]) for a sensor offset from the body
    from lie_estimation.sensors.polar import PolarLandmarkModel

    rng = np.random.default_rng(9)
    S = G.random(rng)
    X = G.random(rng, (F,))
    b = 3 * rng.standard_normal((F, G.dim))
    y = np.tile([1.0] + [0.0] * (G.dim - 1), (F, 1))
    r = PolarLandmarkFactors(G, list(range(F)), list(range(F)), y, sigma=0.1, extrinsic=S).evaluate(
        [X, Rn.of(G.dim)(b)])
    model = PolarLandmarkModel(S)
    for f in range(F):
        pred, _ = model.predict(X[f], b[f])
        d = r[f] + y[f] - pred
        d[1] = (d[1] + np.pi) % (2 * np.pi) - np.pi  # bearings agree modulo 2π (each wraps to its own interval)
        np.testing.assert_allclose(d, 0.0, atol=1e-12)


def test_polar_bearing_residual_is_wrapped_and_bad_input_rejected():
    X = SE2.identity((1,))
    b = Rn.of(2)([[-2.0, 1e-3]])  # just left of straight behind: bearing ≈ +π
    y = [[2.0, -np.pi + 1e-3]]  # read just right of straight behind: −π + 0.001
    r = PolarLandmarkFactors(SE2, [0], [0], y, sigma=0.1).evaluate([X, b])
    assert abs(r[0, 1]) < 1e-2  # not 2π
    with pytest.raises(ValueError, match="range"):
        PolarLandmarkFactors(SE2, [0], [0], [[0.0, 0.1]], sigma=0.1)
    with pytest.raises(TypeError, match="extrinsic"):
        PolarLandmarkFactors(SE2, [0], [0], [[1.0, 0.1]], sigma=0.1, extrinsic=SE3.identity())
    with pytest.raises(TypeError, match="extrinsic"):
        LandmarkFactors(SE2, [0], [0], [[1.0, 0.1]], sigma=0.1, extrinsic=[0.2, 0.0, 0.0])
