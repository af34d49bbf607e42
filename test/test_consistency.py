"""Statistical consistency of the ESKF over 50 seeded Monte Carlo runs (NEES and NIS against χ² bounds).

Scenario (SE2 and SE3): the paper's constant-twist circle (a helix in SE3), six known landmarks, a reading of all
of them every second step. The truth moves by X ⊕ (twist·dt + w) with w ~ N(0, Σ·dt) from a start drawn from the
filter's prior, the filter predicts with the noise-free twist and the density convention (W = Σ·dt), and the
landmarks are seen with σ_y.

NEES = eᵀP⁻¹e with e = X_true ⊖ X̂, averaged over the 50 runs, at the final step and at three intermediate ones,
must lie in the two-sided 95% interval χ²([0.025, 0.975], 50·DoF)/50. NIS = zᵀZ⁻¹z of the landmark updates at the
same steps, averaged over the N = 50·6 updates of that step, must lie in χ²([0.025, 0.975], N·dim)/N (sequential
innovations of a consistent filter are independent). Each check is a 95% test: a consistent filter fails one with
probability 5%; the seeds are fixed, so the outcome is reproducible.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3
from lie_estimation.eskf import ESKF
from lie_estimation.landmarks import LandmarkMap

chi2 = pytest.importorskip("scipy.stats").chi2

RUNS, STEPS, DT, SIGMA_Y, EVERY = 50, 60, 0.1, 0.05, 2
CHECKS = (16, 30, 46, 60)
SEEDS = range(1000, 1000 + RUNS)


def _scenario(G):
    ring = [(4 * math.cos(i * math.pi / 3), 2 + 4 * math.sin(i * math.pi / 3)) for i in range(6)]
    if G is SE2:
        twist = np.array([1.0, 0.0, 0.5])  # a circle of radius 2 m around (0, 2)
        S = np.diag([0.02, 0.01, 0.01])
        lm = LandmarkMap(dict(enumerate(ring)))
        P0 = np.diag([0.05**2, 0.05**2, 0.02**2])
    else:
        twist = np.array([1.0, 0.0, 0.1, 0.0, 0.0, 0.5])  # a helix
        S = np.diag([0.02, 0.01, 0.01, 0.002, 0.002, 0.005])
        lm = LandmarkMap({i: (x, y, 1.5 * (i % 3 - 1)) for i, (x, y) in enumerate(ring)})
        P0 = np.diag([0.05**2] * 3 + [0.02**2] * 3)
    return twist, S, lm, P0


def _run(G, seed: int, noise_scale: float = 1.0) -> tuple[dict, dict]:
    """One Monte Carlo run: NEES and the landmark NIS values at the CHECKS steps."""
    twist, S, lm, P0 = _scenario(G)
    rng = np.random.default_rng(seed)
    X_hat0 = G.identity()
    X = X_hat0.rplus(np.linalg.cholesky(P0) @ rng.standard_normal(G.DoF))
    f = ESKF(X_hat0, P0)
    L = np.linalg.cholesky(S * DT)
    nees, nis = {}, {}
    for k in range(1, STEPS + 1):
        X = X.rplus(twist * DT + L @ rng.standard_normal(G.DoF))
        assert f.predict_twist(twist, S * noise_scale, DT)
        if k % EVERY == 0:
            y = X.inverse().act(lm.positions) + SIGMA_Y * rng.standard_normal(lm.positions.shape)
            res = f.correct_landmarks(lm.ids, y, SIGMA_Y, lm)
            if k in CHECKS:
                nis[k] = [r.d2 for r in res]
        if k in CHECKS:
            e = X - f.X
            nees[k] = float(e @ np.linalg.solve(f.P, e))
    return nees, nis


@pytest.fixture(scope="module", params=[SE2, SE3], ids=["SE2", "SE3"])
def monte_carlo(request):
    G = request.param
    return G, [_run(G, s) for s in SEEDS]


def test_average_nees_is_in_the_chi2_interval(monte_carlo) -> None:
    G, runs = monte_carlo
    lo, hi = chi2.ppf([0.025, 0.975], RUNS * G.DoF) / RUNS
    for k in CHECKS:
        anees = np.mean([nees[k] for nees, _ in runs])
        assert lo <= anees <= hi, f"{G.__name__} step {k}: average NEES {anees:.3f} not in [{lo:.3f}, {hi:.3f}]"


def test_average_nis_is_in_the_chi2_interval(monte_carlo) -> None:
    G, runs = monte_carlo
    for k in CHECKS:
        values = np.concatenate([nis[k] for _, nis in runs])
        n = values.size
        assert n == RUNS * 6
        lo, hi = chi2.ppf([0.025, 0.975], n * G.dim) / n
        anis = values.mean()
        assert lo <= anis <= hi, f"{G.__name__} step {k}: average NIS {anis:.3f} not in [{lo:.3f}, {hi:.3f}]"


def test_the_check_detects_an_overconfident_filter() -> None:
    """The same data, but the filter told the twist noise is 4x smaller: its NEES must leave the interval."""
    runs = [_run(SE2, s, noise_scale=0.25) for s in SEEDS]
    hi = chi2.ppf(0.975, RUNS * 3) / RUNS
    assert np.mean([nees[STEPS] for nees, _ in runs]) > hi
