"""Preintegrated IMU factors (lie_estimation.smoothing.imu_factors): Jacobians and covariance against finite
differences on the manifold, the first-order bias correction, agreement with GTSAM (when importable), a smoother
that recovers a simulated figure-eight's trajectory and biases, and ``smooth_bag`` with a bag's /imu
(lie_estimation.pipelines.smooth_imu)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lie_estimation.lie.se3 import SE3
from lie_estimation.lie.se23 import SE23
from lie_estimation.lie.so3 import SO3
from lie_estimation.filter.factory import make_eskf
from lie_estimation.filter.imu import ImuModel, imu_state
from lie_estimation.pipelines.imu_bag import write_imu_bag
from lie_estimation.pipelines.replay import ReplayParams, replay
from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_imu_3d
from lie_estimation.pipelines.smooth import smooth_bag
from lie_estimation.pipelines.smooth_imu import keyframe_readings
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.smoothing import Graph, PriorFactors, marginal_covariances, optimize
from lie_estimation.smoothing.imu_factors import (BIAS_GROUP, ImuFactors, PositionFactors, PreintegrationParams,
                                                  add_imu_chain, bias_random_walk_factors, interval_readings,
                                                  preintegrate)

PARAMS = PreintegrationParams(2e-3, 2e-2, 2e-5, 4e-4, gravity=9.81)
# an IMU mounted rotated and 0.3 m off base_link, with per-axis densities (the readings' noise in the IMU's axes)
MOUNT = SE3.from_rotation_translation(SO3.from_rpy(0.3, -0.2, 1.1), [0.3, -0.1, 0.05])
PARAMS_EXT = PreintegrationParams([2e-3, 3e-3, 1e-3], [2e-2, 1e-2, 3e-2], 2e-5, 4e-4, gravity=9.81, extrinsic=MOUNT)
PERM = [6, 7, 8, 0, 1, 2, 3, 4, 5]  # GTSAM's NavState tangent (θ, p, v) from ours (ρ, ν, θ)


def _readings(rng, F, N, dt=0.01):
    acc = rng.standard_normal((F, N, 3)) + [0.0, 0.0, 9.8]
    gyr = 0.7 * rng.standard_normal((F, N, 3))
    return np.concatenate([acc, gyr], axis=2), np.full((F, N), dt)


def _case(seed=3, F=4, N=30):
    rng = np.random.default_rng(seed)
    r, dt = _readings(rng, F, N)
    dt[1, 20:] = 0.0  # a shorter interval, padded
    pim = preintegrate(r, dt, PARAMS, 0.02 * rng.standard_normal((F, 6)))
    Xi = SE23.exp(rng.standard_normal((F, 9)))
    b = BIAS_GROUP(0.05 * rng.standard_normal((F, 6)))
    Xj = pim.predict(Xi, b.params).rplus(0.1 * rng.standard_normal((F, 9)))
    return rng, r, dt, pim, [Xi, b, Xj]


def _numeric(batch, args, a, eps=1e-6):
    X = args[a]
    J = np.zeros((len(batch), batch.dof, X.DoF))
    for k in range(X.DoF):
        e = np.zeros((len(batch), X.DoF))
        e[:, k] = eps
        plus, minus = list(args), list(args)
        plus[a], minus[a] = X.rplus(e), X.rplus(-e)
        J[:, :, k] = (batch.evaluate(plus) - batch.evaluate(minus)) / (2 * eps)
    return J


def test_factor_jacobians_match_finite_differences():
    _, _, _, pim, args = _case()
    batch = ImuFactors(range(4), range(4), range(4), pim)
    r, Js = batch.evaluate(args, jacobians=True)
    assert np.allclose(r, batch.evaluate(args))
    for a in range(3):
        assert np.allclose(Js[a], _numeric(batch, args, a), atol=1e-7, rtol=1e-6), a


def test_padding_changes_nothing():
    rng, r, dt, pim, _ = _case()
    alone = preintegrate(r[1:2, :20], dt[1:2, :20], PARAMS, pim.bias[1:2])
    for name in ("dR", "dv", "dp", "T", "cov", "dR_dbg", "dv_dbg", "dv_dba", "dp_dbg", "dp_dba"):
        assert np.allclose(getattr(pim, name)[1:2], getattr(alone, name), rtol=1e-12, atol=1e-15), name
    assert pim.n.tolist() == [30, 20, 30, 30]


@pytest.mark.parametrize("prm", [PARAMS, PARAMS_EXT], ids=["base_link", "extrinsic"])
def test_bias_jacobians_match_reintegration(prm):
    """∂ΔX/∂b (the factor's bias correction at b = b̂) equals the finite difference of integrating again with
    b̂ ± ε: the corrected deltas are first-order exact (with an extrinsic too: biases in the IMU's axes)."""
    rng = np.random.default_rng(7)
    r, dt = _readings(rng, 1, 40)
    b0 = 0.01 * rng.standard_normal(6)
    eps = 1e-6
    E = np.concatenate([eps * np.eye(6), -eps * np.eye(6)])
    runs = preintegrate(np.repeat(r, 12, axis=0), np.repeat(dt, 12, axis=0), prm, b0 + E)
    base = preintegrate(r, dt, prm, b0)
    X0 = base.delta()
    num = ((runs.delta()[:6].rminus(X0) - runs.delta()[6:].rminus(X0)) / (2 * eps)).T  # (9, 6)
    # the factor's correction, as the right perturbation of ΔX(b): the blocks of ImuFactors' ∂X̂/∂b at b = b̂
    dRt = base.dR[0].T
    ana = np.zeros((9, 6))
    ana[0:3] = dRt @ np.hstack([base.dp_dbg[0], base.dp_dba[0]])
    ana[3:6] = dRt @ np.hstack([base.dv_dbg[0], base.dv_dba[0]])
    ana[6:9, 0:3] = base.dR_dbg[0]
    assert np.allclose(num, ana, atol=1e-7)
    # and the corrected deltas at a bias 1e-3 away are second-order close to a new integration
    db = 1e-3 * rng.standard_normal(6)
    again = preintegrate(r, dt, prm, b0 + db)
    dR, dv, dp, _ = base.corrected((b0 + db)[None])
    assert np.allclose(dR, again.dR, atol=1e-5) and np.allclose(dv, again.dv, atol=1e-5)
    assert np.allclose(dp, again.dp, atol=1e-5)


@pytest.mark.parametrize("prm", [PARAMS, PARAMS_EXT], ids=["base_link", "extrinsic"])
def test_covariance_is_the_linear_propagation_of_the_reading_noise(prm):
    """Σ = Σ_k J_k (N²/dt) J_kᵀ with J_k = ∂ΔX/∂(reading k) by finite differences (all readings perturbed at once
    as one batch of intervals; with an extrinsic, N is in the IMU's axes and J passes the mounting)."""
    rng = np.random.default_rng(11)
    N = 12
    r, dt = _readings(rng, 1, N, dt=0.02)
    eps = 1e-6
    pert = np.repeat(r, 2 * 6 * N, axis=0)
    for k in range(N):
        for c in range(6):
            pert[2 * (6 * k + c), k, c] += eps
            pert[2 * (6 * k + c) + 1, k, c] -= eps
    runs = preintegrate(pert, np.repeat(dt, 2 * 6 * N, axis=0), prm)
    base = preintegrate(r, dt, prm)
    D = runs.delta().rminus(base.delta())
    J = ((D[0::2] - D[1::2]) / (2 * eps)).reshape(N, 6, 9)  # (k, input, tangent)
    S = np.concatenate([prm.accel_noise_density, prm.gyro_noise_density]) ** 2 / 0.02
    expected = np.einsum("kci,c,kcj->ij", J, S, J)
    # central differences are exact to ~1e-9 of the largest entry; the tiny cross terms only to that absolute level
    assert np.max(np.abs(base.cov[0] - expected)) <= 1e-7 * np.max(np.abs(expected))


@pytest.mark.parametrize("mount", [None, MOUNT], ids=["base_link", "extrinsic"])
def test_preintegrated_prediction_is_the_filters_steps(mount):
    """Γ·f_T(X_i)·ΔX(b̂) equals the IMU filter's own predictions over the same readings from X_i with the biases b̂
    (the same body inputs, the same zero-order hold), for an IMU at base_link and one mounted off it."""
    rng = np.random.default_rng(5)
    r, dt = _readings(rng, 1, 50)
    bias = np.concatenate([0.01 * rng.standard_normal(3), 0.1 * rng.standard_normal(3)])  # (b_g, b_a)
    model = ImuModel(2e-3, 2e-2, 2e-5, 4e-4, gravity=9.81, extrinsic=mount)
    pim = preintegrate(r, dt, PreintegrationParams.from_model(model), bias)
    Xi = SE23.from_parts(SO3.from_rpy(0.2, -0.1, 0.7), [1.0, 2.0, 0.5], [0.4, -0.2, 0.1])
    X, P = imu_state(Xi, np.eye(9) * 1e-2, 1e-2, 1e-1, bias[:3], bias[3:])
    flt = make_eskf(X, P, process_model=model)
    for reading, h in zip(r[0], dt[0]):
        assert flt.predict_twist(reading, None, float(h))
    predicted = pim.predict(SE23(Xi.params[None]), bias[None])
    assert np.linalg.norm(predicted.rminus(SE23(flt.X.elements[0].params[None]))) < 1e-10
    assert pim.params.extrinsic is mount  # the model's, and None for base_link (identity)
    with pytest.raises(TypeError, match="extrinsic"):
        PreintegrationParams(extrinsic=SO3.identity())


def test_invalid_inputs_are_refused():
    with pytest.raises(ValueError, match="readings must be"):
        preintegrate(np.zeros((2, 3, 5)), np.zeros((2, 3)), PARAMS)
    with pytest.raises(ValueError, match=">= 0"):
        preintegrate(np.zeros((1, 2, 6)), -np.ones((1, 2)), PARAMS)
    with pytest.raises(ValueError, match="gyro_noise_density"):
        PreintegrationParams(gyro_noise_density=-1.0)
    with pytest.raises(ValueError, match="no IMU reading"):
        ImuFactors([0], [0], [1], preintegrate(np.zeros((1, 2, 6)), np.zeros((1, 2)), PARAMS))
    with pytest.raises(ValueError, match="keyframes"):
        interval_readings(np.arange(5.0), np.zeros((4, 6)), [0, 0, 3])
    with pytest.raises(ValueError, match="durations"):
        bias_random_walk_factors([0], [1], [0.0], PARAMS)
    with pytest.raises(TypeError, match="SE23 or SE3"):
        PositionFactors(BIAS_GROUP, [0], np.zeros(3), sigma=1.0)


def test_same_chi2_as_gtsam():
    """Our preintegration equals GTSAM's on-manifold one (PreintegratedImuMeasurementsManifold: deltas, Σ,
    prediction with a corrected bias) to rounding, and a factor's χ² at fixed values equals GTSAM's ImuFactor's
    (its default Logmap error on its default tangent-space preintegration) to 0.1%."""
    gtsam = pytest.importorskip("gtsam", reason="gtsam is not installed (bench venv only): comparison skipped")
    rng = np.random.default_rng(5)
    r, dt = _readings(rng, 1, 100, dt=0.005)
    r[..., 3:] *= 0.5
    b0 = np.array([0.01, -0.02, 0.015, 0.05, -0.03, 0.02])
    pim = preintegrate(r, dt, PARAMS, b0)
    p = gtsam.PreintegrationParams.MakeSharedU(9.81)
    p.setAccelerometerCovariance(np.diag(PARAMS.accel_noise_density ** 2))
    p.setGyroscopeCovariance(np.diag(PARAMS.gyro_noise_density ** 2))
    p.setIntegrationCovariance(np.zeros((3, 3)))
    bias = gtsam.imuBias.ConstantBias(b0[3:], b0[:3])
    manifold, tangent = gtsam.PreintegratedImuMeasurementsManifold(p, bias), gtsam.PreintegratedImuMeasurements(p, bias)
    for k in range(r.shape[1]):
        manifold.integrateMeasurement(r[0, k, :3], r[0, k, 3:], 0.005)
        tangent.integrateMeasurement(r[0, k, :3], r[0, k, 3:], 0.005)
    assert np.allclose(manifold.deltaRij().matrix(), pim.dR[0], atol=1e-12)
    assert np.allclose(manifold.deltaVij(), pim.dv[0], atol=1e-12)
    assert np.allclose(manifold.deltaPij(), pim.dp[0], atol=1e-12)
    assert np.allclose(manifold.preintMeasCov(), pim.cov[0][np.ix_(PERM, PERM)], rtol=1e-10, atol=1e-18)
    factor = ImuFactors([0], [1], [2], pim)
    chi2_ours, chi2_gtsam = [], []
    for trial in range(5):
        Xi = SE23.exp(rng.standard_normal((1, 9)))
        b = b0 + np.concatenate([3e-3 * rng.standard_normal(3), 3e-2 * rng.standard_normal(3)])
        Xh = pim.predict(Xi, b[None])
        nav = gtsam.NavState(gtsam.Rot3(Xi.rotation.matrix()[0]), Xi.translation[0], Xi.velocity[0])
        pred = manifold.predict(nav, gtsam.imuBias.ConstantBias(b[3:], b[:3]))
        assert np.allclose(pred.attitude().matrix(), Xh.rotation.matrix()[0], atol=1e-12)
        assert np.allclose(pred.position(), Xh.translation[0], atol=1e-12)
        assert np.allclose(pred.velocity(), Xh.velocity[0], atol=1e-12)
        Xj = Xh.rplus(0.01 * (trial + 1) * rng.standard_normal((1, 9)))
        v = gtsam.Values()
        for key, X in ((0, Xi), (2, Xj)):
            v.insert(key, gtsam.Pose3(gtsam.Rot3(X.rotation.matrix()[0]), X.translation[0]))
            v.insert(key + 1, X.velocity[0])
        v.insert(4, gtsam.imuBias.ConstantBias(b[3:], b[:3]))
        f = gtsam.ImuFactor(0, 1, 2, 3, 4, tangent)
        rw = np.einsum("fij,fj->fi", factor.sqrt_info, factor.evaluate([Xi, BIAS_GROUP(b[None]), Xj]))
        chi2_ours.append(float(np.sum(rw * rw)))
        chi2_gtsam.append(2.0 * f.error(v))
    assert np.allclose(chi2_ours, chi2_gtsam, rtol=1e-3), (chi2_ours, chi2_gtsam)


def test_smoother_recovers_the_simulated_trajectory_and_biases():
    """A 20-s figure-eight at 100 Hz, keyframes every 0.25 s, a position fix (σ 5 cm) at every keyframe and a
    prior on the first state: from a start 0.5 m / 0.2 m/s / 0.05 rad off and zero biases, LM converges to
    a χ² inside its 99.8% interval, positions within 10 cm and roll/pitch within 0.02 rad of the truth, the whole
    trajectory's error consistent with its joint marginal covariance (NEES inside the 99.8% interval) and every
    final bias within 3σ (its marginal) of the simulated one."""
    cfg = ImuSimConfig(duration=20.0, imu_rate=100.0, seed=4)
    run = simulate_imu_3d(cfg)
    rng = np.random.default_rng(0)
    every = 25
    kf = np.arange(0, len(run.readings) + 1, every)
    params = PreintegrationParams(cfg.gyro_noise_density, cfg.accel_noise_density, cfg.gyro_bias_density,
                                  cfg.accel_bias_density, gravity=cfg.gravity)
    pim = preintegrate(*interval_readings(run.t, run.readings, kf), params)
    truth = run.truth[kf]
    K = len(kf)
    g = Graph()
    xs, bs = [("x", k) for k in range(K)], [("b", k) for k in range(K)]
    start = truth.rplus(np.concatenate([0.3 * rng.standard_normal((K, 3)), 0.1 * rng.standard_normal((K, 3)),
                                        0.03 * rng.standard_normal((K, 3))], axis=1))
    g.add_variables(xs, start)
    g.add_variables(bs, BIAS_GROUP.identity((K,)))
    g.add(PriorFactors(SE23, xs[:1], truth[:1], sigma=[0.01] * 3 + [0.01] * 3 + [0.01] * 3))
    g.add(PriorFactors(BIAS_GROUP, bs[:1], BIAS_GROUP.identity((1,)),
                       sigma=[cfg.gyro_bias_sigma] * 3 + [cfg.accel_bias_sigma] * 3))
    add_imu_chain(g, xs, bs, pim)
    fixes = truth.translation + 0.05 * rng.standard_normal((K, 3))
    g.add(PositionFactors(SE23, xs, fixes, sigma=0.05))
    res = optimize(g)
    assert res.converged and res.chi2 < res.initial_chi2
    # dof: 9(K−1) IMU + 6(K−1) walk + 3K fixes + 15 prior residuals against 15K unknowns
    dof = 9 * (K - 1) + 6 * (K - 1) + 3 * K + 15 - 15 * K
    assert chi2.ppf(0.001, dof) < res.chi2 < chi2.ppf(0.999, dof)
    est = g.values()[SE23]
    err = est.rminus(truth).reshape(-1)
    assert np.max(np.linalg.norm(est.translation - truth.translation, axis=1)) < 0.1
    # roll and pitch are observed through gravity; yaw only through the accelerations (its σ is ~0.05 rad)
    assert np.max(np.abs(est.rotation.between(truth.rotation).log()[:, :2])) < 0.02
    # the whole trajectory's error against its joint marginal covariance: one χ²(9K) draw if consistent
    nees = err @ np.linalg.solve(marginal_covariances(g, xs, joint=True), err)
    assert chi2.ppf(0.001, 9 * K) < nees < chi2.ppf(0.999, 9 * K)
    cov = marginal_covariances(g, [bs[-1]])[bs[-1]]
    b_est = g.value(bs[-1]).params
    assert np.all(np.abs(b_est - run.bias[kf[-1]]) <= 3.0 * np.sqrt(np.diag(cov)))


def test_keyframe_readings_split_the_holds():
    """Reading k holds over (t_{k−1}, t_k]; a keyframe inside a hold splits it, and every interval's durations add
    up to its length."""
    stamps = np.array([0, 10, 20, 30, 40], dtype=np.int64) * 1_000_000
    readings = np.arange(30.0).reshape(5, 6)
    r, dt = keyframe_readings(stamps, readings, np.array([0, 15, 40]) * 1_000_000)
    assert np.allclose(dt.sum(axis=1), [0.015, 0.025])
    assert np.allclose(dt[0, :2], [0.01, 0.005]) and np.allclose(dt[1, :3], [0.005, 0.01, 0.01])
    assert np.array_equal(r[0, 1], readings[2]) and np.array_equal(r[1, 0], readings[2])  # the split reading
    with pytest.raises(ValueError, match="within the IMU"):
        keyframe_readings(stamps, readings, np.array([0, 50]) * 1_000_000)


def test_smooth_bag_with_the_imu(tmp_path):
    """``smooth_bag`` with ``imu_model: imu`` on a simulated 3D IMU bag: preintegrated factors between the landmark
    readings' keyframes; more accurate than the IMU filter's replay of the same bag, χ² near its dof."""
    cfg = ImuSimConfig(duration=4.0, imu_rate=100.0, seed=2)
    run = simulate_imu_3d(cfg)
    write_imu_bag(run, tmp_path / "a.mcap")
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    params = ReplayParams(imu_model="imu", mode="se3", imu_gyro_noise_density=cfg.gyro_noise_density,
                          imu_accel_noise_density=cfg.accel_noise_density, imu_gyro_bias_density=cfg.gyro_bias_density,
                          imu_accel_bias_density=cfg.accel_bias_density, imu_gyro_bias_sigma=cfg.gyro_bias_sigma,
                          imu_accel_bias_sigma=cfg.accel_bias_sigma, gate_probability=None, imu_velocity_sigma=3.0,
                          initial_sigma=[0.1, 0.1, 0.1, 0.02, 0.02, 0.02])
    res = smooth_bag(tmp_path / "a.mcap", lmap, params)
    filt = replay(tmp_path / "a.mcap", lmap, params)
    K = len(res.estimates)
    assert K == 41 and res.group is SE3 and res.solver.converged
    obs = sum(len(ids) for ids, _ in run.observations.values())
    dof = 15 * (K - 1) + 3 * obs + 15 - 15 * K
    assert chi2.ppf(0.001, dof) < res.solver.chi2 < chi2.ppf(0.999, dof)
    assert res.report.ate_position < filt.report.ate_position and res.report.ate_position < 0.03
    assert res.estimates.covariances.shape == (K, 6, 6)
    with pytest.raises(ValueError, match="needs a landmark map"):
        smooth_bag(tmp_path / "a.mcap", None, params)
