"""Pose-graph optimisation against GTSAM: ``lie_estimation.smoothing`` LM vs ``gtsam.LevenbergMarquardtOptimizer``.

Targets (from the project's smoothing issue), measured in the same run, same initial values (LAGO for M3500, the
file's vertices for sphere2500) and the same stopping rule (LM, relative and absolute cost-decrease tolerances
1e-5, at most 100 iterations, λ from 1e-5 by factors of 10):

* time to converge at most 3x GTSAM's (graph construction + optimisation; file reading and initialisation excluded,
  best of 3 runs in a process, of ROUNDS processes per library alternated with the other library's);
* final χ² (Σ rᵀΩr with the Log error, computed the same way for both results) within 0.1% of GTSAM's;
* peak memory (growth of the process's peak RSS during the optimisation, each library in its own process) reported.

Also UTIAS "Lost in the Woods" (issue 6, when ../shared/data is present; imported once into
$LOCALISATION_LITW_DIR, default /tmp/localisation-bench-litw): the whole run, 12 609 poses and 61 086 range-bearing
readings from a laser 0.219 m ahead of the centre, smoothed by both libraries from the same initial values (the
poses registered on the landmarks) with the same measurements, noise and stopping rule; ATE (target ≤ 0.0305 m)
and time (target < 3x GTSAM's, graph construction from the decoded messages + LM, best of 3) in the same run.

Called by ``bench/run.py`` through :func:`run`, or directly: ``python bench/bench_smoothing.py`` (``--litw`` for
the real-data comparison alone).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(os.environ.get("LOCALISATION_POSE_GRAPHS", ROOT.parent / "shared" / "data" / "pose_graphs"))
RESULTS_PATH = Path(__file__).resolve().parent / "results" / "smoothing.json"
BENCHMARKS = {"M3500": ("input_M3500_g2o.g2o", "lago"), "sphere2500": ("sphere2500.g2o", "file")}
REPEATS = 3
TIME_RATIO_TARGET = 3.0
CHI2_TOLERANCE = 1e-3


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def _ours(pg, X0):
    from lie_estimation.smoothing import optimize

    g = pg.graph(X0)
    res = optimize(g)
    return g.values()[pg.group], res.chi2, len(res.iterations), res.linear_solver


def _gtsam_lm(gtsam, graph, values):
    """GTSAM's Levenberg-Marquardt with the stopping rule ours uses (relative and absolute error 1e-5, 100 its):
    (result, iterations)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-5)
    params.setAbsoluteErrorTol(1e-5)
    params.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    return opt.optimize(), opt.iterations()


def _gtsam(pg, X0):
    import gtsam
    import numpy as np

    from lie_estimation import SE2, SE3

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    ids = [int(v) for v in pg.ids]
    is3d = pg.group is SE3
    for v, M in zip(ids, X0.matrix()):
        values.insert(v, gtsam.Pose3(M) if is3d else gtsam.Pose2(M[0, 2], M[1, 2], np.arctan2(M[1, 0], M[0, 0])))
    # GTSAM orders Pose3 tangents (rotation, translation): permute the information accordingly
    perm = [3, 4, 5, 0, 1, 2] if is3d else [0, 1, 2]
    Zs = pg.measurements.matrix()
    for (i, j), Z, info in zip(pg.edges, Zs, pg.information):
        noise = gtsam.noiseModel.Gaussian.Information(info[np.ix_(perm, perm)])
        if is3d:
            graph.add(gtsam.BetweenFactorPose3(ids[i], ids[j], gtsam.Pose3(Z), noise))
        else:
            graph.add(gtsam.BetweenFactorPose2(ids[i], ids[j], gtsam.Pose2(Z[0, 2], Z[1, 2], np.arctan2(Z[1, 0], Z[0, 0])),
                                               noise))
    d = 6 if is3d else 3
    prior = gtsam.noiseModel.Constrained.All(d)
    P0 = values.atPose3(ids[0]) if is3d else values.atPose2(ids[0])
    graph.add(gtsam.PriorFactorPose3(ids[0], P0, prior) if is3d else gtsam.PriorFactorPose2(ids[0], P0, prior))
    result, iterations = _gtsam_lm(gtsam, graph, values)
    if is3d:
        out = SE3.from_matrix(np.stack([result.atPose3(v).matrix() for v in ids]))
    else:
        p = [result.atPose2(v) for v in ids]
        out = SE2.from_xytheta([q.x() for q in p], [q.y() for q in p], [q.theta() for q in p])
    return out, None, iterations, "gtsam"


def _child(lib: str, name: str) -> dict:
    """Measure one library on one benchmark (run in its own process for a clean peak-memory figure)."""
    from lie_estimation.smoothing.g2o import read_g2o
    from lie_estimation.smoothing.init import initialize

    if lib == "gtsam":
        import gtsam  # noqa: F401 - import cost outside the timing and the memory baseline
    fname, init = BENCHMARKS[name]
    pg = read_g2o(DATA / fname)
    X0 = initialize(pg, init)
    fn = _gtsam if lib == "gtsam" else _ours
    before = _rss_kib("VmRSS")
    times = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        X, chi2, iters, solver = fn(pg, X0)
        times.append(time.perf_counter() - t)
        if _ == 0:
            peak = _rss_kib("VmHWM") - before
    chi2 = pg.chi2(X)  # the same χ² definition for both results
    return {"time_s": min(times), "chi2": chi2, "iterations": int(iters), "peak_memory_mib": max(peak, 0) / 1024,
            "linear_solver": solver, "initial_chi2": pg.chi2(X0)}


# ----------------------------------------------------------------------------------------------------------------
# UTIAS "Lost in the Woods" (issue 6): the whole run smoothed, all 12 609 poses, the same measurements and noise
# ----------------------------------------------------------------------------------------------------------------
LITW_MAT = ROOT.parent / "shared" / "data" / "lost_in_the_woods" / "dataset2.mat"
LITW_DIR = Path(os.environ.get("LOCALISATION_LITW_DIR", "/tmp/localisation-bench-litw"))
LITW_ATE_TARGET = 0.0305


def _litw_problem():
    """The imported bag, read once per process: (group, events, map, params, X0, P0, extrinsic, ground truth)."""
    from lie_estimation.sensors.landmarks import LandmarkMap
    from lie_estimation.filter.params import initial_state, pose_element as _element
    from lie_estimation.pipelines.replay import ReplayParams, read_bag
    from lie_estimation.lie.se2 import SE2

    bag_path = LITW_DIR / "lost_in_the_woods.mcap"
    if not bag_path.is_file():
        subprocess.run([sys.executable, "-m", "lie_estimation.cli", "import", "utias-2d", str(LITW_MAT), str(LITW_DIR)],
                       check=True, capture_output=True,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])})
    params = ReplayParams.from_yaml(LITW_DIR / "params.yaml")
    lm = LandmarkMap.from_yaml(LITW_DIR / "map.yaml")
    bag = read_bag(bag_path, lm, params, SE2)
    X0, P0 = initial_state(SE2, params, bag.ground_truth)
    S = _element(SE2, params.sensor_extrinsic, "sensor_extrinsic")
    return SE2, bag, lm, params, X0, P0, S


def _litw_ours(prob, anchors):
    """(graph, stamps, iterations, seconds): graph construction from the decoded messages, then LM."""
    from lie_estimation.smoothing import optimize
    from lie_estimation.pipelines.smooth import build_graph

    G, bag, lm, params, X0, P0, S = prob
    t0 = time.perf_counter()
    g, stamps, _ = build_graph(G, bag.events, lm, X0, P0, params.noise, extrinsic=S, polar=bag.polar, anchors=anchors)
    t1 = time.perf_counter()
    res = optimize(g)
    return g, stamps, len(res.iterations), time.perf_counter() - t0, t1 - t0, res.linear_solver


def _litw_gtsam(prob, anchors):
    """GTSAM on the same graph: the laser poses Y_i = X_i·S are its variables (GTSAM's bearing-range factor has no
    sensor offset), so the odometry Z = Exp(u) becomes S⁻¹·Z·S with covariance Ad(S⁻¹) W Ad(S⁻¹)ᵀ, the prior too;
    the whitened residuals are then those of the body-pose problem. Landmarks are held by σ = 1e-9 priors.
    Timed: the GTSAM graph's construction from the arrays of ours (built untimed), then LM."""
    import gtsam
    import numpy as np

    from lie_estimation.pipelines.smooth import build_graph
    from lie_estimation.smoothing.factors import MotionFactors, PolarLandmarkFactors, PriorFactors

    G, bag, lm, params, X0, P0, S = prob
    g, stamps, _ = build_graph(G, bag.events, lm, X0, P0, params.noise, extrinsic=S, polar=bag.polar, anchors=anchors)
    t0 = time.perf_counter()
    A = S.inverse().adjoint()
    Sinv_m, S_m = S.inverse().matrix(), S.matrix()
    cov = {}
    for f in g.factors:
        info = np.einsum("fki,fkj->fij", f.sqrt_info, f.sqrt_info)
        cov[type(f)] = (f, np.linalg.inv(info))
    mot, Wm = cov[MotionFactors]
    obs, Rm = cov[PolarLandmarkFactors]
    pri, Pm = cov[PriorFactors]
    init = g.params(G)
    n = len(init)
    X = gtsam.symbol_shorthand.X
    L = gtsam.symbol_shorthand.L
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()

    def pose2(M):
        return gtsam.Pose2(M[0, 2], M[1, 2], np.arctan2(M[1, 0], M[0, 0]))

    Yinit = G(init).matrix() @ S_m
    for i in range(n):
        values.insert(X(i), pose2(Yinit[i]))
    graph.add(gtsam.PriorFactorPose2(X(0), pose2(X0.matrix() @ S_m),
                                     gtsam.noiseModel.Gaussian.Covariance(A @ Pm[0] @ A.T)))
    Z = G.exp(mot.increments).matrix()
    Zy = Sinv_m @ Z @ S_m
    Wy = A @ Wm @ A.T
    for k in range(n - 1):
        graph.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), pose2(Zy[k]), gtsam.noiseModel.Gaussian.Covariance(Wy[k])))
    ids = sorted(lm.ids.tolist())
    tight = gtsam.noiseModel.Isotropic.Sigma(2, 1e-9)
    for j in ids:
        values.insert(L(j), gtsam.Point2(*lm[j]))
        graph.add(gtsam.PriorFactorPoint2(L(j), gtsam.Point2(*lm[j]), tight))
    pose_idx = g.arguments(g.factors.index(obs))[0][1]
    lm_keys = [k[1] for k in obs.keys[1]]
    y = obs.measurements
    sig = np.sqrt(np.stack([Rm[:, 1, 1], Rm[:, 0, 0]], axis=1))  # GTSAM's order: bearing, range
    for i, j, (r, b), s in zip(pose_idx.tolist(), lm_keys, y.tolist(), sig.tolist()):
        graph.add(gtsam.BearingRangeFactor2D(X(i), L(j), gtsam.Rot2(b), r, gtsam.noiseModel.Diagonal.Sigmas(s)))
    t1 = time.perf_counter()
    result, iterations = _gtsam_lm(gtsam, graph, values)
    Y = np.stack([result.atPose2(X(i)).matrix() for i in range(n)])
    elapsed = time.perf_counter() - t0
    g.set_values({G: G.from_matrix(Y @ Sinv_m)})
    return g, stamps, iterations, elapsed, t1 - t0, "gtsam"


def _litw_child(lib: str) -> dict:
    import numpy as np

    from lie_estimation.eval.metrics import evaluate
    from lie_estimation.pipelines.smooth import register_poses
    from lie_estimation.eval.trajectory import Trajectory

    if lib == "gtsam":
        import gtsam  # noqa: F401 - import cost outside the timing and the memory baseline
    prob = _litw_problem()
    G, bag, lm, params, X0, P0, S = prob
    anchors = register_poses(G, bag.events, lm, S, bag.polar)  # the same initial values for both
    fn = _litw_gtsam if lib == "gtsam" else _litw_ours
    before = _rss_kib("VmRSS")
    times, builds = [], []
    for rep in range(REPEATS):
        g, stamps, iters, elapsed, build, solver = fn(prob, anchors)
        times.append(elapsed)
        builds.append(build)
        if rep == 0:
            peak = _rss_kib("VmHWM") - before
    from lie_estimation.smoothing.solver import Linearization

    lin = Linearization(g)
    _, chi2 = lin.cost({H: np.array(g.params(H)) for H in g.groups})
    poses = G(g.params(G))
    rep = evaluate(Trajectory(stamps, poses), bag.ground_truth, max_dt=params.max_dt).to_dict()
    return {"time_s": min(times), "construction_s": builds[int(np.argmin(times))], "chi2": chi2,
            "iterations": int(iters), "peak_memory_mib": max(peak, 0) / 1024, "ate_m": rep["ate"]["position_rmse_m"],
            "heading_rmse_rad": rep["ate"]["heading_rmse_rad"], "poses": int(len(stamps)), "linear_solver": solver}


def run_litw() -> dict | None:
    """Lost in the Woods smoothed by both libraries; None (with a message) when the dataset is absent."""
    if not LITW_MAT.is_file():
        print(f"Lost in the Woods: {LITW_MAT} not found, skipped (needs ../shared/data)")
        return None
    ours, ref = _measure_pair("litw")
    ratio = ours["time_s"] / ref["time_s"]
    row = {"ours": ours, "gtsam": ref, "time_ratio": ratio, "time_target": TIME_RATIO_TARGET,
           "time_met": ratio < TIME_RATIO_TARGET, "ate_target_m": LITW_ATE_TARGET,
           "ate_met": ours["ate_m"] <= LITW_ATE_TARGET,
           "chi2_relative_difference": abs(ours["chi2"] - ref["chi2"]) / ref["chi2"]}
    print(f"Lost in the Woods, {ours['poses']} poses: ours {ours['time_s']:.3f} s, gtsam {ref['time_s']:.3f} s, ratio "
          f"{ratio:.2f} (< 3x {'met' if row['time_met'] else 'NOT MET'}); ATE ours {ours['ate_m']:.5f} m "
          f"(<= {LITW_ATE_TARGET} {'met' if row['ate_met'] else 'NOT MET'}), gtsam {ref['ate_m']:.5f} m; heading "
          f"{ours['heading_rmse_rad']:.5f} / {ref['heading_rmse_rad']:.5f} rad; chi2 {ours['chi2']:.6e} / "
          f"{ref['chi2']:.6e}; iterations {ours['iterations']}/{ref['iterations']}; peak MiB "
          f"{ours['peak_memory_mib']:.1f}/{ref['peak_memory_mib']:.1f}; of which graph construction "
          f"{ours['construction_s']:.3f} / {ref['construction_s']:.3f} s")
    return row


ROUNDS = 3


def _measure_pair(name: str) -> tuple[dict, dict]:
    """Ours and GTSAM, each in its own process, alternated ROUNDS times; the best time of each is kept. The machine
    is shared (2 cores), and a burst of load during one library's only process would decide the ratio."""
    runs = {"ours": [], "gtsam": []}
    for _ in range(ROUNDS):
        for lib in runs:
            runs[lib].append(_measure(lib, name))
    out = []
    for lib, rs in runs.items():
        best = dict(rs[0])
        best["time_s"] = min(r["time_s"] for r in rs)
        best["time_s_per_round"] = [r["time_s"] for r in rs]
        out.append(best)
    return out[0], out[1]


def _measure(lib: str, name: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", lib, name], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])})
    if out.returncode != 0:
        raise RuntimeError(f"{lib} on {name} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run() -> dict:
    """Print the comparison table and write bench/results/smoothing.json."""
    rows = {}
    for name, (fname, init) in BENCHMARKS.items():
        if not (DATA / fname).is_file():
            print(f"{name}: {DATA / fname} not found, skipped (set LOCALISATION_POSE_GRAPHS)")
            continue
        ours, ref = _measure_pair(name)
        ratio = ours["time_s"] / ref["time_s"]
        chi2_rel = abs(ours["chi2"] - ref["chi2"]) / ref["chi2"]
        rows[name] = {"init": init, "ours": ours, "gtsam": ref, "time_ratio": ratio, "chi2_relative_difference": chi2_rel,
                      "time_target": TIME_RATIO_TARGET, "time_met": ratio <= TIME_RATIO_TARGET,
                      "chi2_target": CHI2_TOLERANCE, "chi2_met": chi2_rel <= CHI2_TOLERANCE}
    head = (f"{'graph':<11} {'init':<5} {'ours s':>8} {'gtsam s':>8} {'ratio':>6} {'target':>7} {'met':>8}  "
            f"{'ours chi2':>12} {'gtsam chi2':>12} {'rel diff':>9} {'met':>8}  {'iters':>7}  {'peak MiB o/g':>13}  solver")
    print(head)
    print("-" * len(head))
    for name, r in rows.items():
        o, g = r["ours"], r["gtsam"]
        print(f"{name:<11} {r['init']:<5} {o['time_s']:8.3f} {g['time_s']:8.3f} {r['time_ratio']:6.2f} "
              f"{'<= 3x':>7} {'met' if r['time_met'] else 'NOT MET':>8}  {o['chi2']:12.6e} {g['chi2']:12.6e} "
              f"{r['chi2_relative_difference']:9.2e} {'met' if r['chi2_met'] else 'NOT MET':>8}  "
              f"{o['iterations']:>3}/{g['iterations']:<3}  {o['peak_memory_mib']:6.1f}/{g['peak_memory_mib']:<6.1f}  "
              f"{o['linear_solver']}")
    litw = run_litw()
    if litw is not None:
        rows["lost_in_the_woods"] = litw
    RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_PATH.write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {RESULTS_PATH}")
    return rows


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        child = _litw_child(sys.argv[2]) if sys.argv[3] == "litw" else _child(sys.argv[2], sys.argv[3])
        print(json.dumps(child))
    elif sys.argv[1:] == ["--litw"]:
        run_litw()
    else:
        run()
