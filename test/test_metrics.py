"""Evaluation metrics on synthetic trajectories whose errors are known by construction."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lie_estimation import SE2, SE3
from lie_estimation.eval.metrics import (align, ate, chi2_mean_test, evaluate, nees, nees_monte_carlo, nis,
                                         pose_errors, rpe)
from lie_estimation.eval.trajectory import Trajectory

REPO = Path(__file__).resolve().parent.parent
XI = {SE2: [0.3, 0.0, 0.2], SE3: [0.3, 0.0, 0.02, 0.05, -0.03, 0.2]}


def path(G, n=200, dt=0.1, start=None):
    """A smooth constant-twist path (a circle, or a helix in SE3) sampled every dt."""
    X0 = G.identity() if start is None else start
    return X0.compose(G.exp(np.arange(n)[:, None] * dt * np.asarray(XI[G])[None, :]))


def random_spd(rng, n, d, scales):
    """n random SPD matrices with strongly unequal, randomly oriented axes (so a wrong frame would show)."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, d, d)))
    return Q @ (np.asarray(scales)[None, :, None] ** 2 * np.swapaxes(Q, -1, -2))


def sample_local(rng, P):
    L = np.linalg.cholesky(P)
    return (L @ rng.standard_normal(P.shape[:-1] + (1,)))[..., 0]


def unit_vectors(rng, n, d):
    v = rng.standard_normal((n, d))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ------------------------------------------------------------------------------------------------------------------
# ATE
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [SE2, SE3])
def test_constant_position_offset_gives_that_ate(G):
    rng = np.random.default_rng(1)
    gt = path(G)
    offset = 0.1 * unit_vectors(rng, len(gt), G.dim)  # 0.1 m in a different direction at every time
    params = np.array(gt.params)
    params[:, : G.dim] += offset
    est = G(params)
    a = ate(est, gt)
    assert a.position_rmse == pytest.approx(0.1, rel=1e-12)
    assert a.rotation_rmse == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(a.position_errors, 0.1, rtol=1e-12)


def test_heading_offset_gives_that_heading_rmse_across_the_wrap():
    th = np.linspace(math.pi - 0.2, math.pi - 0.01, 50)  # near +π, so θ + 0.05 wraps to near -π
    gt = SE2.from_xytheta(np.arange(50.0), 0.0, th)
    est = gt.compose(SE2.from_xytheta(0.0, 0.0, 0.05))
    a = ate(est, gt)
    assert a.rotation_rmse == pytest.approx(0.05, rel=1e-9)
    assert a.position_rmse == pytest.approx(0.0, abs=1e-12)
    _, dth = pose_errors(est, gt)
    np.testing.assert_allclose(dth[:, 0], 0.05, rtol=1e-9)  # signed, and positive: estimate turned further


def test_rotation_offset_about_any_axis_gives_that_rotation_rmse():
    rng = np.random.default_rng(2)
    gt = path(SE3)
    axes = unit_vectors(rng, len(gt), 3)
    tau = np.concatenate([np.zeros((len(gt), 3)), 0.05 * axes], axis=1)
    est = gt.rplus(tau)  # rotation about the body axis: positions unchanged
    a = ate(est, gt)
    assert a.rotation_rmse == pytest.approx(0.05, rel=1e-9)
    assert a.position_rmse == pytest.approx(0.0, abs=1e-12)
    _, dth = pose_errors(est, gt)
    # Log(R̂ R_gtᵀ) is the body axis seen from the map: R_gt·axis·0.05
    np.testing.assert_allclose(dth, 0.05 * gt.rotation.act(axes), atol=1e-12)


def test_final_error_is_the_error_at_the_last_time():
    gt = path(SE2, n=20)
    x, y, th = gt.translation[:, 0].copy(), gt.translation[:, 1], gt.angle.copy()
    x[-1] += 0.3
    th[-1] -= 0.2
    est = SE2.from_xytheta(x, y, th)
    a = ate(est, gt)
    assert a.final_position == pytest.approx(0.3, rel=1e-9)
    assert a.final_rotation == pytest.approx(0.2, rel=1e-9)
    assert a.position_rmse == pytest.approx(0.3 / math.sqrt(20), rel=1e-9)


@pytest.mark.parametrize(
    "G, method, T",
    [
        (SE2, "translation", SE2.from_xytheta(0.5, -1.0, 0.0)),
        (SE2, "se2", SE2.from_xytheta(0.5, -1.0, 0.7)),
        (SE3, "translation", SE3.exp([0.5, -1.0, 0.2, 0, 0, 0])),
        (SE3, "se2", SE3.exp([0.5, -1.0, 0.2, 0, 0, 0.7])),
        (SE3, "se3", SE3.exp([0.5, -1.0, 0.2, 0.3, -0.2, 0.7])),
    ],
)
def test_alignment_removes_a_rigid_offset_of_the_whole_estimate(G, method, T):
    gt = path(G)
    est = T.compose(gt)
    assert ate(est, gt).position_rmse > 0.3
    a = ate(est, gt, alignment=method)
    assert a.position_rmse == pytest.approx(0.0, abs=1e-9)
    assert a.rotation_rmse == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(a.transform.rminus(T.inverse()), 0.0, atol=1e-9)


def test_alignment_fits_only_what_it_is_allowed_to():
    gt = path(SE2)
    est = SE2.from_xytheta(0.5, -1.0, 0.7).compose(gt)
    assert ate(est, gt, alignment="translation").position_rmse > 0.1  # the rotation stays
    with pytest.raises(ValueError, match="se3"):
        align(est, gt, "se3")
    with pytest.raises(ValueError, match="alignment"):
        align(est, gt, "sim3")


# ------------------------------------------------------------------------------------------------------------------
# RPE
# ------------------------------------------------------------------------------------------------------------------
def test_rpe_of_a_pure_scale_drift_is_the_scale_error_times_the_distance():
    x = np.arange(101) * 0.1
    gt = SE2.from_xytheta(x, 0.0, 0.0)
    est = SE2.from_xytheta(1.05 * x, 0.0, 0.0)  # odometry over-reading distance by 5%
    r = rpe(est, gt, distance=1.0)
    assert r.n_pairs == 91  # starts 0 .. 90, each paired with the sample 10 steps (1 m) later
    np.testing.assert_array_equal(r.pairs[:, 1] - r.pairs[:, 0], 10)
    assert r.translation_rmse == pytest.approx(0.05, rel=1e-9)
    assert r.rotation_rmse == pytest.approx(0.0, abs=1e-12)
    r2 = rpe(est, gt, distance=2.0)
    assert r2.translation_rmse == pytest.approx(0.10, rel=1e-9)


def test_rpe_of_a_heading_drift_grows_with_the_distance():
    step_gt = SE2.from_xytheta(0.1, 0.0, 0.0)
    step_est = SE2.from_xytheta(0.1, 0.0, 0.004)  # 0.004 rad of spurious turn per 0.1 m
    gt, est = [SE2.identity()], [SE2.identity()]
    for _ in range(100):
        gt.append(gt[-1] @ step_gt)
        est.append(est[-1] @ step_est)
    gt, est = SE2(np.stack([g.params for g in gt])), SE2(np.stack([e.params for e in est]))
    r = rpe(est, gt, distance=1.0)
    assert r.rotation_rmse == pytest.approx(10 * 0.004, rel=1e-9)
    assert rpe(est, gt, distance=0.5).rotation_rmse == pytest.approx(5 * 0.004, rel=1e-9)


@pytest.mark.parametrize("G", [SE2, SE3])
def test_rpe_ignores_a_rigid_offset_that_ate_sees(G):
    gt = path(G)
    est = G.random(4).compose(gt)
    assert ate(est, gt).position_rmse > 0.1
    r = rpe(est, gt)
    assert r.n_pairs > 100
    assert r.translation_rmse == pytest.approx(0.0, abs=1e-9)
    assert r.rotation_rmse == pytest.approx(0.0, abs=1e-9)


def test_rpe_without_enough_path_has_no_pairs():
    gt = SE2.from_xytheta(np.arange(5) * 0.1, 0.0, 0.0)
    r = rpe(gt, gt, distance=1.0)
    assert r.n_pairs == 0 and math.isnan(r.translation_rmse) and math.isnan(r.rotation_rmse)


# ------------------------------------------------------------------------------------------------------------------
# NEES, NIS and the χ² tests
# ------------------------------------------------------------------------------------------------------------------
def test_chi2_interval_matches_tabulated_quantiles():
    one = chi2_mean_test([1.0], 1)
    assert one.lower == pytest.approx(0.000982, rel=1e-3)  # χ²(1) 2.5% and 97.5% points from tables
    assert one.upper == pytest.approx(5.024, rel=1e-3)
    fifty = chi2_mean_test(np.full(50, 3.0), 3)  # mean of 50 samples of χ²(3): χ²(150) points / 50
    assert fifty.lower == pytest.approx(117.98 / 50, rel=1e-3)
    assert fifty.upper == pytest.approx(185.80 / 50, rel=1e-3)
    assert fifty.expected == 3.0 and fifty.consistent


def correlated_chi2(rng, n, dof, rho):
    """n samples of χ²(dof), each the squared norm of dof AR(1) Gaussian channels of lag-1 correlation rho (the
    shape of one filter run's NEES: consistent, but every error lasts)."""
    e = np.empty((n, dof))
    e[0] = rng.normal(size=dof)
    w = rng.normal(size=(n, dof)) * math.sqrt(1 - rho * rho)
    for k in range(1, n):
        e[k] = rho * e[k - 1] + w[k]
    return np.sum(e * e, axis=1)


@pytest.mark.parametrize("rho", [0.0, 0.9, 0.97])
def test_effective_sample_size_of_correlated_samples(rho):
    from lie_estimation.eval.metrics import effective_sample_size

    rng = np.random.default_rng(int(rho * 100))
    n = 20000
    x = correlated_chi2(rng, n, 3, rho)
    n_eff, b, B = effective_sample_size(x)
    assert (b, B) == (141, 141)
    # squared AR(1) has lag-k correlation ρ^(2k): integrated time (1 + ρ²)/(1 − ρ²)
    tau = (1 + rho**2) / (1 - rho**2)
    assert n_eff == pytest.approx(n / tau, rel=0.35)
    assert effective_sample_size(x[:99]) is None
    with pytest.raises(ValueError, match="batches"):
        effective_sample_size(x, batches=1)


def test_batch_means_region_accepts_a_correlated_consistent_run_and_rejects_a_scaled_one():
    rng = np.random.default_rng(5)
    verdicts = {"iid": [], "batch": [], "scaled": []}
    for _ in range(20):
        x = correlated_chi2(rng, 2000, 6, 0.95)
        t = chi2_mean_test(x, 6)
        verdicts["iid"].append(t.verdict)
        verdicts["batch"].append(t.batch_verdict)
        assert t.batch_lower < t.lower < t.upper < t.batch_upper and t.n_effective < 2000
        verdicts["scaled"].append(chi2_mean_test(1.5 * x, 6).batch_verdict)
    # the independent-sample interval rejects most consistent runs, the batch-means region about 5 % of them
    assert verdicts["iid"].count("consistent") <= 8
    assert verdicts["batch"].count("consistent") >= 17
    assert verdicts["scaled"].count("over-confident") >= 17
    short = chi2_mean_test(np.full(50, 3.0), 3)
    assert short.batches == 0 and short.batch_verdict == "n/a" and math.isnan(short.batch_lower)
    d = chi2_mean_test(correlated_chi2(rng, 500, 2, 0.5), 2).to_dict()["batch_means"]
    assert d["batches"] == 22 and d["batch_length"] == 22 and d["verdict"] in ("consistent", "under-confident",
                                                                               "over-confident")


@pytest.mark.parametrize("G, seed", [(SE2, 11), (SE3, 12)])
def test_nees_of_correctly_sampled_errors_is_consistent_and_shrunk_covariance_is_not(G, seed):
    rng = np.random.default_rng(seed)
    n = 1000
    est = G.random(rng, (n,))
    scales = [0.3, 0.01, 0.1] if G is SE2 else [0.3, 0.01, 0.1, 0.05, 0.2, 0.002]
    P = random_spd(rng, n, G.DoF, scales)
    gt = est.rplus(sample_local(rng, P))  # X_gt = X̂ ⊕ τ, τ ~ N(0, P): the convention's definition of P
    v = nees(est, P, gt)
    assert v.shape == (n,)
    test = chi2_mean_test(v, G.DoF)
    assert test.consistent and test.verdict == "consistent"
    assert test.mean == pytest.approx(G.DoF, rel=0.1)
    over = chi2_mean_test(nees(est, P / 10, gt), G.DoF)
    assert over.consistent is False and over.verdict == "over-confident"
    under = chi2_mean_test(nees(est, P * 10, gt), G.DoF)
    assert under.consistent is False and under.verdict == "under-confident"


def test_nees_uses_the_estimates_local_tangent():
    # The error is large along the body x axis only; the estimate faces map +y.
    est = SE2.from_xytheta([0.0], [0.0], [math.pi / 2])
    gt = SE2.from_xytheta([0.0], [1.0], [math.pi / 2])  # 1 m ahead = along body x
    P = np.diag([1.0, 1e-4, 1e-4])[None]
    assert nees(est, P, gt)[0] == pytest.approx(1.0, rel=1e-9)
    P_wrong = np.diag([1e-4, 1.0, 1e-4])[None]  # the same numbers read in the map frame
    assert nees(est, P_wrong, gt)[0] == pytest.approx(1e4, rel=1e-6)


def test_nees_rejects_a_covariance_that_is_not_positive_definite():
    est = SE2.identity((3,))
    P = np.stack([np.eye(3), np.diag([1.0, 0.0, 1.0]), np.eye(3)])
    with pytest.raises(ValueError, match="covariance 1"):
        nees(est, P, est)


def test_nis_of_mixed_size_innovations():
    rng = np.random.default_rng(5)
    innovations, covs = [], []
    for k in range(600):
        d = 2 if k % 3 else 3
        S = random_spd(rng, 1, d, [0.5, 0.02, 0.1][:d])[0]
        innovations.append(sample_local(rng, S[None])[0])
        covs.append(S)
    values, dofs = nis(innovations, covs)
    assert sorted(set(dofs.tolist())) == [2, 3]
    test = chi2_mean_test(values, dofs)
    assert test.expected == pytest.approx((400 * 2 + 200 * 3) / 600)
    assert test.consistent
    assert not chi2_mean_test(nis(innovations, [S / 10 for S in covs])[0], dofs).consistent
    v, d = nis([[1.0, 2.0]], [np.diag([1.0, 4.0])])
    assert v[0] == pytest.approx(2.0) and d[0] == 2
    with pytest.raises(ValueError, match="innovation 0"):
        nis([[1.0, 2.0]], [np.eye(3)])


def test_monte_carlo_nees_averages_over_runs():
    rng = np.random.default_rng(8)
    runs, times, dof = 50, 40, 3
    # a temporally correlated error (random walk, as a filter's is), whitened by its true covariance per time
    steps = rng.standard_normal((runs, times, dof))
    walk = np.cumsum(steps, axis=1) / np.sqrt(np.arange(1, times + 1))[None, :, None]
    good = np.sum(walk**2, axis=-1)
    mc = nees_monte_carlo(good, dof)
    assert mc.per_time.shape == (times,)
    assert mc.lower == pytest.approx(117.98 / 50, rel=1e-3) and mc.upper == pytest.approx(185.80 / 50, rel=1e-3)
    assert mc.overall.consistent
    assert mc.fraction_inside >= 0.85
    bad = nees_monte_carlo(good * 10, dof)  # what P/10 would give
    assert bad.overall.verdict == "over-confident" and bad.fraction_inside == 0.0


# ------------------------------------------------------------------------------------------------------------------
# The report
# ------------------------------------------------------------------------------------------------------------------
def _run(G, n=300, seed=3):
    rng = np.random.default_rng(seed)
    stamps = 1_000 * 10**9 + np.arange(n) * 50_000_000
    X = path(G, n=n, dt=0.05)
    P = random_spd(rng, n, G.DoF, np.linspace(0.01, 0.05, G.DoF))
    est = X.rplus(-sample_local(rng, P))  # the truth is X = est ⊕ τ to first order
    return Trajectory(stamps, est, P), Trajectory(stamps, X)


@pytest.mark.parametrize("G", [SE2, SE3])
def test_evaluate_fills_the_report(G):
    est, gt = _run(G)
    params = np.array(gt.poses.params)
    params[:, 0] += 0.1
    dr = Trajectory(gt.stamps, G(params))  # a dead reckoning that is off by 0.1 m in x throughout
    r = evaluate(est, gt, counters={"gated": 4, "dropped": 1, "late": 0, "unknown_ids": 2}, messages=1200,
                 run_time=0.4, dead_reckoning=dr, nis=(np.full(100, 2.0), 2))
    a = ate(est.poses, gt.poses)
    assert r.n_associated == 300 and r.group == G.__name__
    assert r.ate_position == pytest.approx(a.position_rmse)
    assert r.dead_reckoning_ate_position == pytest.approx(0.1, rel=1e-9)
    assert r.nees is not None and r.nees.n == 300 and r.nees.consistent
    assert r.nis.mean == 2.0 and r.nis.consistent
    assert r.messages_per_s == pytest.approx(3000.0)
    assert r.rpe_pairs > 0 and r.rpe_translation > 0

    d = r.to_dict()
    text = json.dumps(d, allow_nan=False)  # strictly JSON: no NaN or Infinity tokens
    back = json.loads(text)
    assert back["counters"] == {"gated": 4, "dropped": 1, "late": 0, "unknown_ids": 2}
    assert back["ate"]["position_rmse_m"] == pytest.approx(r.ate_position)
    rot_key = "heading_rmse_rad" if G is SE2 else "rotation_rmse_rad"
    assert back["ate"][rot_key] == pytest.approx(r.ate_rotation)
    assert back["nees"]["consistent"] is True
    assert back["throughput"]["messages_per_s"] == pytest.approx(3000.0)


def test_report_without_ground_truth_prints_not_available():
    est, _ = _run(SE2, n=20)
    r = evaluate(est, None, counters={"gated": 0})
    d = r.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["ate"]["position_rmse_m"] is None and d["nees"] is None
    assert "n/a" in r.table()


def test_table_has_aligned_columns_units_and_values():
    est, gt = _run(SE2)
    r = evaluate(est, gt, counters={"gated": 7}, messages=10, run_time=2.0)
    lines = r.table().splitlines()
    rule = lines[1]
    value_end = len(rule.split("  ")[0]) + 2 + len(rule.split("  ")[1])
    body = lines[2:]
    assert len(body) >= 12
    for line in body:
        # every value column ends at the same offset, followed by two spaces or the end of the line
        assert line[value_end:value_end + 2] in ("  ", "")
        assert line[value_end - 1] != " "
    by_name = {ln[: len(rule.split("  ")[0])].strip(): ln for ln in body}
    ate_line = by_name["ATE position RMSE"]
    assert f"{r.ate_position:.4g}" in ate_line and " m" in ate_line and "no alignment" in ate_line
    assert "rad" in by_name["ATE heading RMSE"] and "°" in by_name["ATE heading RMSE"]
    assert by_name["gated"].split()[1] == "7"
    assert "consistent" in next(v for k, v in by_name.items() if k.startswith("mean NEES"))
    assert by_name["messages/s"].split()[1] == "5"


def test_rpe_with_no_pairs_is_json_null():
    est, gt = _run(SE2, n=5)
    d = evaluate(est, gt, rpe_distance=100.0).to_dict()
    json.dumps(d, allow_nan=False)
    assert d["rpe"]["pairs"] == 0 and d["rpe"]["translation_rmse_m"] is None


def test_importing_the_evaluation_modules_needs_numpy_only():
    code = (
        "import sys, lie_estimation.eval.metrics, lie_estimation.eval.trajectory, lie_estimation.eval.plots\n"
        "bad = [m for m in ('scipy', 'matplotlib', 'yaml', 'rosbags') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO)
    assert result.returncode == 0, result.stderr
