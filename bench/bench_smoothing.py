"""Pose-graph optimisation against GTSAM: ``lie_estimation.smoothing`` LM vs ``gtsam.LevenbergMarquardtOptimizer``.

Targets (from the project's smoothing issue), measured in the same run, same initial values (LAGO for M3500, the
file's vertices for sphere2500) and the same stopping rule (LM, relative and absolute cost-decrease tolerances
1e-5, at most 100 iterations, λ from 1e-5 by factors of 10):

* time to converge at most 3x GTSAM's (graph construction + optimisation; file reading and initialisation excluded,
  best of 3 runs);
* final χ² (Σ rᵀΩr with the Log error, computed the same way for both results) within 0.1% of GTSAM's;
* peak memory (growth of the process's peak RSS during the optimisation, each library in its own process) reported.

Called by ``bench/run.py`` through :func:`run`, or directly: ``python bench/bench_smoothing.py``.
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
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-5)
    params.setAbsoluteErrorTol(1e-5)
    params.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    if is3d:
        out = SE3.from_matrix(np.stack([result.atPose3(v).matrix() for v in ids]))
    else:
        p = [result.atPose2(v) for v in ids]
        out = SE2.from_xytheta([q.x() for q in p], [q.y() for q in p], [q.theta() for q in p])
    return out, None, opt.iterations(), "gtsam"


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
        ours, ref = _measure("ours", name), _measure("gtsam", name)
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
    RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_PATH.write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {RESULTS_PATH}")
    return rows


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        print(json.dumps(_child(sys.argv[2], sys.argv[3])))
    else:
        run()
