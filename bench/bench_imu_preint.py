"""Preintegrated IMU factors against GTSAM: ``lie_estimation.smoothing.imu_factors`` vs ``gtsam.ImuFactor``.

The same graph in both libraries, from the simulator's 3D figure-eight (:func:`simulate_imu_3d`, 60 s at 200 Hz,
seed 0): a keyframe every ``EVERY`` = 20 IMU readings (10 Hz, 601 keyframes, each an extended pose and a bias), an
IMU factor and a bias random-walk factor between consecutive keyframes (the same noise densities and gravity), a
position fix (σ 5 cm, GNSS-like) at every 5th keyframe, and a prior on the first state (at its start value) and on
the first bias. GTSAM gets ``PreintegratedImuMeasurements`` + ``ImuFactor`` (its default: tangent-space
preintegration, Logmap error), ``BetweenFactorConstantBias``, ``GPSFactor``, ``PriorFactorPose3`` /
``PriorFactorVector`` / ``PriorFactorConstantBias``; ours ``preintegrate`` + ``ImuFactors``,
``bias_random_walk_factors``, ``PositionFactors``, ``PriorFactors``.

Measured, in one process, ours and GTSAM's repeats interleaved (ROUNDS each, best kept):

* χ² at the same values: the start (truth perturbed by 0.3 m, 0.1 m/s, 0.03 rad per axis; biases 0), and each
  library's optimum evaluated by both graphs (target: within 0.1%);
* χ² of the IMU factors alone at the start against GTSAM's on-manifold preintegration
  (``PreintegratedImuMeasurementsManifold.predict`` and ``preintMeasCov``: the same algorithm as ours);
* the time of Levenberg-Marquardt from the same start with the same stopping rule (relative and absolute cost
  decrease 1e-5, at most 100 iterations, λ from 1e-5 by factors of 10) (target: at most 3x GTSAM's); the
  preintegration and graph construction are timed apart.

Called by ``bench/run.py`` through :func:`run`, or directly: ``python bench/bench_imu_preint.py``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

RESULTS_PATH = Path(__file__).resolve().parent / "results" / "imu_preint.json"
EVERY = 20
FIX_EVERY = 5
FIX_SIGMA = 0.05
ROUNDS = 5
TIME_RATIO_TARGET = 3.0
CHI2_TOLERANCE = 1e-3


def _problem():
    """The simulated run, keyframe indices, fixes and the start values (arrays shared by both libraries)."""
    from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_imu_3d
    from lie_estimation.smoothing.imu_factors import PreintegrationParams

    cfg = ImuSimConfig(duration=60.0, imu_rate=200.0, seed=0)
    run = simulate_imu_3d(cfg)
    kf = np.arange(0, len(run.readings) + 1, EVERY)
    K = len(kf)
    rng = np.random.default_rng(1)
    truth = run.truth[kf]
    noise = np.concatenate([0.3 * rng.standard_normal((K, 3)), 0.1 * rng.standard_normal((K, 3)),
                            0.03 * rng.standard_normal((K, 3))], axis=1)
    noise[0] = 0.0  # the first state starts at its prior's mean
    start = truth.rplus(noise)
    fix_idx = np.arange(0, K, FIX_EVERY)
    fixes = truth.translation[fix_idx] + FIX_SIGMA * rng.standard_normal((len(fix_idx), 3))
    params = PreintegrationParams(cfg.gyro_noise_density, cfg.accel_noise_density, cfg.gyro_bias_density,
                                  cfg.accel_bias_density, gravity=cfg.gravity)
    prior_sigma = np.array([0.01] * 3 + [0.01] * 3 + [0.01] * 3)  # (ρ, ν, θ)
    bias_sigma = np.array([cfg.gyro_bias_sigma] * 3 + [cfg.accel_bias_sigma] * 3)  # (b_g, b_a)
    return dict(run=run, kf=kf, start=start, fix_idx=fix_idx, fixes=fixes, params=params, prior_sigma=prior_sigma,
                bias_sigma=bias_sigma)


# ----------------------------------------------------------------------------------------------------------------
# Ours
# ----------------------------------------------------------------------------------------------------------------
def _ours_graph(P):
    from lie_estimation.lie.se23 import SE23
    from lie_estimation.smoothing import Graph, PriorFactors
    from lie_estimation.smoothing.imu_factors import (BIAS_GROUP, PositionFactors, add_imu_chain, interval_readings,
                                                      preintegrate)

    t0 = time.perf_counter()
    pim = preintegrate(*interval_readings(P["run"].t, P["run"].readings, P["kf"]), P["params"])
    t1 = time.perf_counter()
    K = len(P["kf"])
    xs, bs = [("x", k) for k in range(K)], [("b", k) for k in range(K)]
    g = Graph()
    g.add_variables(xs, P["start"])
    g.add_variables(bs, BIAS_GROUP.identity((K,)))
    g.add(PriorFactors(SE23, xs[:1], P["start"][:1], sigma=P["prior_sigma"]))
    g.add(PriorFactors(BIAS_GROUP, bs[:1], BIAS_GROUP.identity((1,)), sigma=P["bias_sigma"]))
    add_imu_chain(g, xs, bs, pim)
    g.add(PositionFactors(SE23, [xs[i] for i in P["fix_idx"]], P["fixes"], sigma=FIX_SIGMA))
    return g, pim, t1 - t0, time.perf_counter() - t1


def _ours_solve(P):
    from lie_estimation.smoothing import optimize

    g, pim, t_pre, t_build = _ours_graph(P)
    t0 = time.perf_counter()
    res = optimize(g)
    return g, res, time.perf_counter() - t0, t_pre, t_build


# ----------------------------------------------------------------------------------------------------------------
# GTSAM
# ----------------------------------------------------------------------------------------------------------------
def _gtsam_values(gtsam, X, B):
    """gtsam.Values of extended poses X (SE23 batch) and biases B (K, 6) = (b_g, b_a)."""
    from gtsam.symbol_shorthand import B as KB, V, X as KX

    values = gtsam.Values()
    R, p, v = X.rotation.matrix(), X.translation, X.velocity
    for k in range(len(X)):
        values.insert(KX(k), gtsam.Pose3(gtsam.Rot3(R[k]), p[k]))
        values.insert(V(k), v[k])
        values.insert(KB(k), gtsam.imuBias.ConstantBias(B[k, 3:], B[k, :3]))
    return values


def _gtsam_params(gtsam, params):
    p = gtsam.PreintegrationParams(params.gravity)
    p.setAccelerometerCovariance(np.diag(params.accel_noise_density ** 2))
    p.setGyroscopeCovariance(np.diag(params.gyro_noise_density ** 2))
    p.setIntegrationCovariance(np.diag(params.integration_density ** 2))
    return p


def _gtsam_graph(gtsam, P):
    from gtsam.symbol_shorthand import B as KB, V, X as KX

    t0 = time.perf_counter()
    run, kf = P["run"], P["kf"]
    p = _gtsam_params(gtsam, P["params"])
    dts = np.diff(run.t)
    acc, gyr = np.ascontiguousarray(run.readings[:, :3]), np.ascontiguousarray(run.readings[:, 3:])
    pims = []
    for a, b in zip(kf[:-1], kf[1:]):
        pim = gtsam.PreintegratedImuMeasurements(p, gtsam.imuBias.ConstantBias())
        for k in range(a, b):
            pim.integrateMeasurement(acc[k], gyr[k], dts[k])
        pims.append(pim)
    t1 = time.perf_counter()
    graph = gtsam.NonlinearFactorGraph()
    s0 = P["start"][0]
    ps = P["prior_sigma"]
    graph.add(gtsam.PriorFactorPose3(KX(0), gtsam.Pose3(gtsam.Rot3(s0.rotation.matrix()), s0.translation),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([ps[6:], ps[:3]]))))
    graph.add(gtsam.PriorFactorVector(V(0), s0.velocity, gtsam.noiseModel.Diagonal.Sigmas(ps[3:6])))
    bsig = P["bias_sigma"]
    graph.add(gtsam.PriorFactorConstantBias(KB(0), gtsam.imuBias.ConstantBias(),
                                            gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([bsig[3:], bsig[:3]]))))
    walk = np.concatenate([P["params"].accel_bias_density, P["params"].gyro_bias_density])
    for k, pim in enumerate(pims):
        graph.add(gtsam.ImuFactor(KX(k), V(k), KX(k + 1), V(k + 1), KB(k), pim))
        graph.add(gtsam.BetweenFactorConstantBias(KB(k), KB(k + 1), gtsam.imuBias.ConstantBias(),
                                                  gtsam.noiseModel.Diagonal.Sigmas(walk * np.sqrt(pim.deltaTij()))))
    fix_noise = gtsam.noiseModel.Isotropic.Sigma(3, FIX_SIGMA)
    for i, z in zip(P["fix_idx"], P["fixes"]):
        graph.add(gtsam.GPSFactor(KX(int(i)), z, fix_noise))
    values = _gtsam_values(gtsam, P["start"], np.zeros((len(kf), 6)))
    return graph, values, t1 - t0, time.perf_counter() - t1


def _gtsam_solve(gtsam, P):
    graph, values, t_pre, t_build = _gtsam_graph(gtsam, P)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-5)
    params.setAbsoluteErrorTol(1e-5)
    params.setMaxIterations(100)
    params.setlambdaInitial(1e-5)
    params.setlambdaFactor(10.0)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    return graph, values, result, opt.iterations(), time.perf_counter() - t0, t_pre, t_build


def _from_gtsam(gtsam, result, K):
    from gtsam.symbol_shorthand import B as KB, V, X as KX

    from lie_estimation.lie.se23 import SE23
    from lie_estimation.lie.so3 import SO3
    from lie_estimation.smoothing.imu_factors import BIAS_GROUP

    poses = [result.atPose3(KX(k)) for k in range(K)]
    R = SO3.from_matrix(np.stack([q.rotation().matrix() for q in poses]))
    p = np.stack([q.translation() for q in poses])
    v = np.stack([result.atVector(V(k)) for k in range(K)])
    b = np.stack([result.atConstantBias(KB(k)).vector() for k in range(K)])  # (acc, gyro)
    return {SE23: SE23.from_parts(R, p, v), BIAS_GROUP: BIAS_GROUP(np.concatenate([b[:, 3:], b[:, :3]], axis=1))}


def _manifold_imu_chi2(gtsam, P, X, B):
    """Σ over the intervals of rᵀΣ⁻¹r with GTSAM's on-manifold preintegration: r = Log(X̂_j⁻¹X_j), X̂_j its
    ``predict`` and Σ its ``preintMeasCov`` (tangent order (θ, p, v), reordered)."""
    from lie_estimation.lie.se23 import SE23
    from lie_estimation.lie.so3 import SO3

    run, kf = P["run"], P["kf"]
    p = _gtsam_params(gtsam, P["params"])
    dts = np.diff(run.t)
    perm = [6, 7, 8, 0, 1, 2, 3, 4, 5]
    R, t, v = X.rotation.matrix(), X.translation, X.velocity
    total = 0.0
    for k, (a, b) in enumerate(zip(kf[:-1], kf[1:])):
        pim = gtsam.PreintegratedImuMeasurementsManifold(p, gtsam.imuBias.ConstantBias())
        for i in range(a, b):
            pim.integrateMeasurement(run.readings[i, :3], run.readings[i, 3:], dts[i])
        pred = pim.predict(gtsam.NavState(gtsam.Rot3(R[k]), t[k], v[k]),
                           gtsam.imuBias.ConstantBias(B[k, 3:], B[k, :3]))
        Xh = SE23.from_parts(SO3.from_matrix(pred.attitude().matrix()), pred.position(), pred.velocity())
        r = Xh.between(X[k + 1]).log()[perm]
        total += float(r @ np.linalg.solve(pim.preintMeasCov(), r))
    return total


def _imu_chi2(g, values):
    """χ² of our graph's IMU factor batch alone at ``values``."""
    from lie_estimation.smoothing.imu_factors import ImuFactors

    k = next(i for i, f in enumerate(g.factors) if isinstance(f, ImuFactors))
    batch = g.factors[k]
    args = [G._wrap(values[G].params[idx]) for G, idx in g.arguments(k)]
    rw = np.einsum("fij,fj->fi", batch.sqrt_info, batch.evaluate(args))
    return float(np.sum(rw * rw))


def run() -> dict:
    """Print the comparison and write bench/results/imu_preint.json."""
    try:
        import gtsam
    except ImportError:
        print("bench_imu_preint: gtsam not importable, skipped (it lives in the bench venv, see bench/README.md)")
        return {}
    from lie_estimation.smoothing.imu_factors import BIAS_GROUP

    P = _problem()
    K = len(P["kf"])
    times = {"ours": [], "gtsam": []}
    for _ in range(ROUNDS):
        g, res, t_ours, pre_o, build_o = _ours_solve(P)
        times["ours"].append((t_ours, pre_o, build_o, len(res.iterations)))
        graph, values0, result, iters, t_gtsam, pre_g, build_g = _gtsam_solve(gtsam, P)
        times["gtsam"].append((t_gtsam, pre_g, build_g, iters))
    g0, _, _, _ = _ours_graph(P)
    start = g0.values()
    ours_opt = g.values()
    gtsam_opt = _from_gtsam(gtsam, result, K)
    chi2 = {
        "start": (g0.chi2(start), 2.0 * graph.error(values0)),
        "ours_optimum": (g0.chi2(ours_opt), 2.0 * graph.error(_gtsam_values(gtsam, ours_opt[type(P["start"])],
                                                                            ours_opt[BIAS_GROUP].params))),
        "gtsam_optimum": (g0.chi2(gtsam_opt), 2.0 * graph.error(result)),
        "final_own": (res.chi2, 2.0 * graph.error(result)),
    }
    imu_start = (_imu_chi2(g0, start), _manifold_imu_chi2(gtsam, P, start[type(P["start"])], start[BIAS_GROUP].params))
    best = {lib: min(ts, key=lambda x: x[0]) for lib, ts in times.items()}
    ratio = best["ours"][0] / best["gtsam"][0]
    rows = {}
    print(f"{K} keyframes, {len(P['run'].readings)} IMU readings, {len(P['fix_idx'])} position fixes; best of "
          f"{ROUNDS} interleaved rounds")
    head = f"{'chi2 at':<16} {'ours':>14} {'gtsam':>14} {'rel diff':>9} {'<= 0.1%':>8}"
    print(head)
    print("-" * len(head))
    for name, (a, b) in chi2.items():
        rel = abs(a - b) / b
        rows[name] = {"ours": a, "gtsam": b, "relative_difference": rel, "met": rel <= CHI2_TOLERANCE}
        print(f"{name:<16} {a:14.6e} {b:14.6e} {rel:9.2e} {'met' if rel <= CHI2_TOLERANCE else 'NOT MET':>8}")
    rel = abs(imu_start[0] - imu_start[1]) / imu_start[1]
    rows["imu_factors_start_vs_gtsam_manifold"] = {"ours": imu_start[0], "gtsam": imu_start[1],
                                                   "relative_difference": rel}
    print(f"{'IMU only, start':<16} {imu_start[0]:14.6e} {imu_start[1]:14.6e} {rel:9.2e}  (vs GTSAM's manifold "
          "preintegration)")
    o, q = best["ours"], best["gtsam"]
    print(f"LM time: ours {o[0]:.3f} s ({o[3]} iterations), gtsam {q[0]:.3f} s ({q[3]} iterations), ratio "
          f"{ratio:.2f} (<= {TIME_RATIO_TARGET:g}x {'met' if ratio <= TIME_RATIO_TARGET else 'NOT MET'}); "
          f"preintegration ours {o[1]:.3f} s / gtsam {q[1]:.3f} s; graph construction {o[2]:.3f} / {q[2]:.3f} s")
    out = {"keyframes": K, "readings": int(len(P["run"].readings)), "chi2": rows,
           "time": {lib: {"lm_s": b[0], "preintegration_s": b[1], "construction_s": b[2], "iterations": int(b[3]),
                          "lm_s_per_round": [t[0] for t in times[lib]]} for lib, b in best.items()},
           "time_ratio": ratio, "time_target": TIME_RATIO_TARGET, "time_met": ratio <= TIME_RATIO_TARGET,
           "chi2_target": CHI2_TOLERANCE}
    RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_PATH.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS_PATH}")
    return out


if __name__ == "__main__":
    run()
