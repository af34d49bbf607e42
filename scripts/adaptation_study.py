#!/usr/bin/env python3
"""The measurements of issue 19 (online noise adaptation, docs/eskf.md "Noise adaptation"): run once, not in the suite.

Simulated part (the experiment runner, ``lie_estimation.experiments``: one simulator block of N seeds, one
parameter set per (method, stated-noise factor)). A stated noise wrong by a factor c is the filter told c times the
true covariance of both the odometry and the landmarks: ``odometry_noise_scale: c, landmark_noise_scale: c`` (the
bag's own covariances are the simulator's true ones), which is the same filter as a bag whose covariances are
stated c times too large. "true" is the plain filter with the true noise.

Real part (``--real``): the two UTIAS datasets of ../shared/data imported as docs/datasets.md says, replayed with
the importer's ``params.yaml`` (the dataset's stated noise, the plain filter) and ``noise_adaptation`` set.

    PYTHONPATH=$PWD python scripts/adaptation_study.py --out /tmp/adapt_study [--seeds 20] [--workers 1] [--real]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from lie_estimation.experiments.experiment import load_experiment
from lie_estimation.experiments.report import collect
from lie_estimation.experiments.runner import ResultStore, execute, local_executor
from lie_estimation.pipelines.params import ReplayParams
from lie_estimation.pipelines.replay import replay

METHODS = ("none", "auto", "vb")
FACTORS = (1.0, 0.25, 4.0)


def _sets() -> list[dict]:
    out = []
    for method in METHODS:
        for c in FACTORS:
            out.append({"noise_adaptation": method, "odometry_noise_scale": c, "landmark_noise_scale": c})
    return out


def simulated(out: Path, seeds: int, workers: int, scenario: str, duration: float) -> list[dict]:
    """Run (or resume) the experiment and return one summary row per parameter set."""
    out.mkdir(parents=True, exist_ok=True)
    exp_file = out / f"experiment_{scenario}.yaml"
    lines = [f"name: adaptation-{scenario}", "estimator: replay", "runs:",
             f"  - {{simulate: {{scenario: {scenario}, group: se2, duration: {duration}, seeds: {seeds}}}, "
             f"name: sim-{scenario}}}", "parameter_sets:"]
    lines += ["  - " + json.dumps(s) for s in _sets()]
    exp_file.write_text("\n".join(lines) + "\n")
    exp = load_experiment(exp_file)
    tasks = exp.tasks()
    store = ResultStore(out / f"results_{scenario}")
    store.create()
    t0 = time.perf_counter()
    with local_executor(workers) as ex:
        outcome = execute(tasks, store, ex, handle_sigint=False)
    print(f"{scenario}: {outcome.total} tasks ({outcome.skipped} stored) in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    records = collect(tasks, store)
    by_set: dict = {}
    for t, r in zip(tasks, records):
        if r is None or r.get("status") != "ok":
            continue
        m = r["metrics"]
        seed = r["simulation"]["seed"]
        by_set.setdefault(t.param_set, {})[seed] = (m["ate_position_rmse_m"], m["nees_mean"], m["nis_mean"],
                                                    r["params"] if "params" in r else None)
    true_label = [t.param_set for t in tasks if t.params.get("noise_adaptation") == "none"
                  and t.params.get("odometry_noise_scale") == 1.0][0]
    ref = by_set[true_label]
    rows = []
    for label, vals in by_set.items():
        seeds_ok = sorted(set(vals) & set(ref))
        ate = np.array([vals[s][0] for s in seeds_ok])
        ate_ref = np.array([ref[s][0] for s in seeds_ok])
        nees = np.array([vals[s][1] for s in seeds_ok])
        nis = np.array([vals[s][2] for s in seeds_ok])
        rows.append({"scenario": scenario, "params": label, "seeds": len(seeds_ok), "ate_mean_m": ate.mean(),
                     "ate_ratio_to_true": ate.mean() / ate_ref.mean(),
                     "ate_ratio_median": float(np.median(ate / ate_ref)), "nees_mean": nees.mean(),
                     "nees_ratio": nees.mean() / 3.0, "nees_worst_seed": nees.max(), "nis_mean": nis.mean()})
    return rows


def scales(scenario: str, duration: float, seeds: int, tmp: Path) -> list[dict]:
    """The scales each method ends with, from direct replays of the first seeds (the runner keeps only metrics)."""
    from lie_estimation.pipelines.simulate import SimulationConfig, simulate

    rows = []
    for seed in range(seeds):
        sim = simulate(SimulationConfig(scenario=scenario, group="se2", duration=duration, seed=seed))
        bag, lmap = tmp / f"{scenario}_{seed}.mcap", tmp / f"{scenario}_{seed}_map.yaml"
        sim.write_bag(str(bag))
        sim.write_map(str(lmap))
        for method in ("auto", "vb"):
            for c in (0.25, 4.0):
                p = ReplayParams.from_dict({"noise_adaptation": method, "odometry_noise_scale": c,
                                            "landmark_noise_scale": c})
                a = replay(bag, lmap, p).run.noise["adaptation"]
                rows.append({"seed": seed, "method": method, "stated": c, "odometry": a["odometry_noise_scale"],
                             "landmarks": a["landmark_noise_scale"]})
    return rows


def real(out: Path, data: Path) -> list[dict]:
    """Import the two datasets (if not yet) and replay each with its params.yaml and every method."""
    py = [sys.executable, "-m", "lie_estimation.cli"]
    sets = {"lost_in_the_woods": ("utias-2d", data / "lost_in_the_woods" / "dataset2.mat", "lost_in_the_woods.mcap",
                                  3),
            "dataset3": ("utias-stereo", data / "utias_dataset3_stereo" / "dataset3.mat",
                         "utias_stereo_dataset3.mcap", 6)}
    rows = []
    for name, (kind, mat, bag, dof) in sets.items():
        d = out / name
        if not (d / bag).exists():
            subprocess.run([*py, "import", kind, str(mat), str(d), "--force"], check=True, stdout=subprocess.DEVNULL)
        base = ReplayParams.from_yaml(d / "params.yaml")
        for method in METHODS:
            p = dataclasses.replace(base, noise_adaptation=method)
            t0 = time.perf_counter()
            r = replay(d / bag, d / "map.yaml", p)
            rep = r.report.to_dict()
            a = r.run.noise["adaptation"]
            w = r.run.noise["whiteness"]
            rows.append({"dataset": name, "method": method, "ate_m": rep["ate"]["position_rmse_m"],
                         "nees_mean": rep["nees"]["mean"], "nees_ratio": rep["nees"]["mean"] / dof,
                         "nis_mean": rep["nis"]["mean"], "odometry_scale": a["odometry_noise_scale"],
                         "landmark_scale": a["landmark_noise_scale"],
                         "whiteness": {k: (round(v["mean_nis"], 3), round(v["rho1"], 3), v["verdict"])
                                       for k, v in w.items()},
                         "gated": r.run.counters.get("gated"), "time_s": time.perf_counter() - t0})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenarios", default="circle,random_walk")
    ap.add_argument("--scale-seeds", type=int, default=3)
    ap.add_argument("--real", action="store_true")
    ap.add_argument("--no-sim", action="store_true")
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    args = ap.parse_args()
    result: dict = {}
    if not args.no_sim:
        result["simulated"] = []
        result["scales"] = []
        for sc in args.scenarios.split(","):
            result["simulated"] += simulated(args.out, args.seeds, args.workers, sc, args.duration)
            result["scales"] += scales(sc, args.duration, args.scale_seeds, args.out)
    if args.real:
        result["real"] = real(args.out, args.data)
    text = json.dumps(result, indent=1, default=float)
    (args.out / "study.json").write_text(text)
    for row in result.get("simulated", []):
        print(f"{row['scenario']:<12} {row['params']:<75} n={row['seeds']:2d} ATE {row['ate_mean_m']:.4f} "
              f"(x{row['ate_ratio_to_true']:.3f} of true, median x{row['ate_ratio_median']:.3f}) NEES "
              f"{row['nees_mean']:.3f} ({row['nees_ratio']:.3f}x, worst seed {row['nees_worst_seed']:.2f}) "
              f"NIS {row['nis_mean']:.3f}")
    for row in result.get("scales", []):
        print("scales", row)
    for row in result.get("real", []):
        print("real", row)


if __name__ == "__main__":
    main()
