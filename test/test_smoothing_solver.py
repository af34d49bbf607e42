"""Gauss-Newton / Levenberg-Marquardt on manif's se2_sam / se3_sam scenario, self-calibration, marginals, losses."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE2, SE3, Rn
from lie_estimation.smoothing import (BiasedMotionFactors, Cauchy, Graph, LandmarkFactors, MotionFactors,
                                      PriorFactors, marginal_covariances, optimize)

PAIRS = {0: [0, 1, 3], 1: [0, 2, 4], 2: [1, 2, 4]}
LANDMARKS_2D = np.array([[3.0, 0.0], [2.0, -1.0], [2.0, 1.0], [3.0, -1.0], [3.0, 1.0]])
LANDMARKS_3D = np.array([[3.0, 0.0, 0.0], [2.0, -1.0, -1.0], [2.0, -1.0, 1.0], [2.0, 1.0, 1.0], [2.0, 1.0, -1.0]])
SIGMA_U, SIGMA_Y = 0.01, 0.001


def _scenario(G, rng, bias=None):
    """manif's sam scenario: 3 poses moved by u, 5 landmarks seen by the pairs above; returns graph and truth."""
    if G is SE2:
        u = np.array([0.1, 0.0, 0.05])
        b = LANDMARKS_2D
    else:
        u = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.05])
        b = LANDMARKS_3D
    X = [G.identity()]
    for _ in range(2):
        X.append(X[-1] + u)
    g = Graph()
    # initial guess: every pose at the origin, every landmark at its first observation seen from there
    g.add_variables([("x", i) for i in range(3)], G.identity((3,)))
    L = Rn.of(G.dim)
    first = {}
    obs_i, obs_k, obs_y = [], [], []
    for i, ks in PAIRS.items():
        for k in ks:
            y = X[i].inverse().act(b[k]) + SIGMA_Y * rng.standard_normal(G.dim)
            obs_i.append(("x", i)); obs_k.append(("b", k)); obs_y.append(y)
            first.setdefault(k, y)
    g.add_variables([("b", k) for k in range(5)], L(np.array([first[k] for k in range(5)])))
    g.add(PriorFactors(G, [("x", 0)], G.identity(), sigma=SIGMA_U))
    un = u + SIGMA_U * rng.standard_normal((2, G.DoF))
    if bias is None:
        g.add(MotionFactors(G, [("x", 0), ("x", 1)], [("x", 1), ("x", 2)], un, sigma=SIGMA_U))
    else:
        # eq. (111): ũ = u + (c_v, 0, c_ω); residual Log(X_i⁻¹X_j) − (ũ − B c)
        B = np.zeros((G.DoF, 2))
        B[0, 0] = 1.0
        B[G.DoF - 1, 1] = 1.0
        g.add_variable("c", Rn.of(2)(np.zeros(2)))
        g.add(BiasedMotionFactors(G, [("x", 0), ("x", 1)], [("x", 1), ("x", 2)], ["c", "c"], un + B @ bias, B,
                                  sigma=SIGMA_U))
    g.add(LandmarkFactors(G, obs_i, obs_k, np.array(obs_y), sigma=SIGMA_Y))
    return g, X, b


@pytest.mark.parametrize("G", [SE2, SE3], ids=lambda g: g.__name__)
def test_sam_scenario_gauss_newton_converges_to_truth(G):
    rng = np.random.default_rng(11)
    g, X, b = _scenario(G, rng)
    res = optimize(g, method="gn", max_iterations=20, step_tolerance=1e-6)
    assert res.converged and len(res.iterations) <= 20
    assert res.iterations[-1].step_norm < 1e-6
    assert res.chi2 < res.initial_chi2
    keys = [("x", i) for i in range(3)] + [("b", k) for k in range(5)]
    cov = marginal_covariances(g, keys)
    for i in range(3):
        e = g.value(("x", i)).rminus(X[i])
        S = cov[("x", i)]
        assert e @ np.linalg.solve(S, e) < 30.0, f"pose {i} off by {e}"  # χ²(6) far tail
        assert np.all(np.abs(e) < 5 * np.sqrt(np.diag(S)) + 1e-9)
    for k in range(5):
        e = g.value(("b", k)).params - b[k]
        assert np.all(np.abs(e) < 5 * np.sqrt(np.diag(cov[("b", k)])))


@pytest.mark.parametrize("G", [SE2, SE3], ids=lambda g: g.__name__)
def test_self_calibration_recovers_bias(G):
    bias = np.array([0.05, 0.10])
    hits = 0
    for seed in range(5):
        g, X, _ = _scenario(G, np.random.default_rng(100 + seed), bias=bias)
        res = optimize(g, method="gn", max_iterations=20, step_tolerance=1e-6)
        assert res.converged
        c = g.value("c").params
        S = marginal_covariances(g, ["c"])["c"]
        sig = np.sqrt(np.diag(S))
        assert np.all(np.abs(c - bias) < 3 * sig + 1e-12), f"seed {seed}: c = {c}, σ = {sig}"
        hits += 1
    assert hits == 5


def test_lm_and_gn_agree_and_report():
    g1, _, _ = _scenario(SE2, np.random.default_rng(5))
    g2, _, _ = _scenario(SE2, np.random.default_rng(5))
    r1 = optimize(g1, method="gn", max_iterations=20, step_tolerance=1e-9, relative_tolerance=0, absolute_tolerance=0)
    seen = []
    r2 = optimize(g2, method="lm", callback=seen.append, relative_tolerance=1e-12, absolute_tolerance=0)
    assert seen == r2.iterations and len(seen) >= 2
    costs = [r2.initial_cost] + [r.cost for r in seen]
    assert all(b <= a for a, b in zip(costs, costs[1:]))  # LM accepts only decreasing steps
    assert all(r.lam > 0 for r in seen)
    assert r2.chi2 == pytest.approx(r1.chi2, rel=1e-6)
    for i in range(3):
        assert np.allclose(g1.value(("x", i)).params, g2.value(("x", i)).params, atol=1e-7)
    text = r2.report()
    assert "lambda" in text and "chi2" in text and text.count("\n") == len(seen) + 1


def test_marginal_of_linear_gaussian_chain():
    # R² chain with a prior on x0 and unit-σ differences: Var(x_k) = σ0² + k σ² per axis
    R2 = Rn.of(2)
    g = Graph()
    n = 5
    g.add_variables(list(range(n)), R2(np.zeros((n, 2))))
    g.add(PriorFactors(R2, [0], R2([1.0, 2.0]), sigma=0.5))
    g.add(MotionFactors(R2, list(range(n - 1)), list(range(1, n)), np.ones((n - 1, 2)), sigma=[1.0, 2.0]))
    optimize(g, method="gn", max_iterations=3)
    np.testing.assert_allclose(g.value(4).params, [1.0 + 4, 2.0 + 4], atol=1e-9)
    cov = marginal_covariances(g, [4, 0])
    np.testing.assert_allclose(cov[4], np.diag([0.25 + 4 * 1.0, 0.25 + 4 * 4.0]), atol=1e-9)
    np.testing.assert_allclose(cov[0], np.diag([0.25, 0.25]), atol=1e-9)
    J = marginal_covariances(g, [0, 4], joint=True)
    np.testing.assert_allclose(J[:2, 2:], np.diag([0.25, 0.25]), atol=1e-9)


def test_fixed_variables_do_not_move_and_robust_loss_rejects_outlier():
    R1 = Rn.of(1)
    for loss, expect in ((None, None), (Cauchy(1.0), 0.0)):
        g = Graph()
        g.add_variable("x", R1([5.0]))
        g.add_variable("anchor", R1([0.0]), fixed=True)
        # ten inliers at 0 and one outlier at 100, each a 'motion' from the fixed anchor
        u = np.array([[0.0]] * 10 + [[100.0]])
        g.add(MotionFactors(R1, ["anchor"] * 11, ["x"] * 11, u, sigma=1.0, loss=loss))
        optimize(g, max_iterations=50, relative_tolerance=1e-12, absolute_tolerance=1e-12)
        assert g.value("anchor").params[0] == 0.0
        x = g.value("x").params[0]
        if loss is None:
            assert x == pytest.approx(100.0 / 11, rel=1e-6)
        else:
            assert abs(x - expect) < 0.2


def test_linear_solvers_agree_and_fallback_is_selectable():
    # QDLDL (the default when importable) and the SuperLU fallback solve the same normal equations: same optimum
    g1, _, _ = _scenario(SE3, np.random.default_rng(21))
    g2, _, _ = _scenario(SE3, np.random.default_rng(21))
    r1 = optimize(g1, linear_solver="superlu")
    r2 = optimize(g2)
    assert r1.linear_solver == "superlu"
    try:
        import qdldl  # noqa: F401 - only whether it is importable matters
    except ImportError:
        assert r2.linear_solver == "superlu"
    else:
        assert r2.linear_solver == "qdldl"
    assert r2.chi2 == pytest.approx(r1.chi2, rel=1e-9)
    for i in range(3):
        np.testing.assert_allclose(g1.value(("x", i)).params, g2.value(("x", i)).params, atol=1e-9)
    S1 = marginal_covariances(g1, [("x", 2)], linear_solver="superlu")[("x", 2)]
    S2 = marginal_covariances(g2, [("x", 2)])[("x", 2)]
    np.testing.assert_allclose(S2, S1, rtol=1e-8, atol=1e-14)
    with pytest.raises(ValueError, match="linear_solver"):
        optimize(g1, linear_solver="cholesky")


def test_qdldl_refactorisation_reuses_the_pattern():
    # the ordering is computed by the first factorisation; later ones (new values, same pattern, some of them
    # zero) must still solve exactly: compare with a dense solve each time
    pytest.importorskip("qdldl")
    from lie_estimation.smoothing.solver import Linearization, _QDLDL

    g, _, _ = _scenario(SE2, np.random.default_rng(4))
    lin = Linearization(g)
    solver = _QDLDL(lin)
    rng = np.random.default_rng(0)
    data, grad, _, _ = lin.linearize({G: np.array(g.params(G)) for G in g.groups})
    for damping in (1e-5, 1.0, 1e3):
        d = data * rng.uniform(0.5, 1.5)
        d[lin.diag_slots] += damping
        x = solver.factor(d)(grad)
        np.testing.assert_allclose(x, np.linalg.solve(lin.matrix(d).toarray(), grad), rtol=1e-8, atol=1e-12)
        X = solver.factor(d)(np.stack([grad, 2 * grad], axis=1))
        np.testing.assert_allclose(X[:, 1], 2 * x, rtol=1e-12, atol=1e-15)
