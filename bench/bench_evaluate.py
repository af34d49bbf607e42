"""Throughput of ``localisation evaluate``'s runner (issue 18 targets), on 20 simulated 60-s SE(2) bags.

* local pool: 2 workers vs 1 (target ≥ 1.8× the throughput);
* ``dask.distributed.LocalCluster`` on loopback: 2 worker processes vs 1 (target ≥ 1.7×; cluster start-up not
  counted: a user's cluster already runs);
* the runner's overhead per task on 1 local worker against ``replay()`` called on the same bag in one process
  (target ≤ 5%), and against ``localisation replay`` as a command (which also pays the interpreter start).

The bags are written once to a temporary directory (the simulator is not what is measured). The local pool's runs
and the bare replays are the best of ``--rounds`` (3) interleaved rounds; the clusters run once each, after a
warm-up task per worker. The machine's load average is recorded: on a shared machine the ratios are only
indicative. Usage: ``python bench/bench_evaluate.py [--bags N] [--duration S] [--rounds R]``; ``make bench`` runs it
with the defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS_PATH = Path(__file__).resolve().parent / "results" / "evaluate.json"
TARGETS = {"local_speedup": 1.8, "dask_speedup": 1.7, "overhead": 0.05}


def _bags(root: Path, n: int, duration: float) -> Path:
    from lie_estimation.pipelines.simulate import SimulationConfig, simulate

    (root / "bags").mkdir()
    for s in range(n):
        sim = simulate(SimulationConfig(scenario="circle", group="se2", duration=duration, seed=s))
        sim.write_bag(root / "bags" / f"b{s:02d}.mcap")
        sim.write_map(root / "bags" / f"b{s:02d}_map.yaml")
    exp = root / "experiment.yaml"
    exp.write_text("runs:\n  - {bag: 'bags/*.mcap', map: 'bags/{stem}_map.yaml'}\n")
    return exp


def _timed_run(tasks, root: Path, name: str, executor) -> float:
    from lie_estimation.experiments import ResultStore, execute

    store = ResultStore(root / name)
    store.create()
    t0 = time.perf_counter()
    out = execute(tasks, store, executor, handle_sigint=False)
    dt = time.perf_counter() - t0
    if out.done != len(tasks):
        raise RuntimeError(f"{name}: {out}")
    return dt


def run(*, write_json: bool = True, quiet: bool = False, bags: int = 20, duration: float = 60.0,
        rounds: int = 3) -> dict:
    from lie_estimation.experiments import load_experiment
    from lie_estimation.experiments.runner import dask_executor, local_executor
    from lie_estimation.pipelines.replay import replay

    root = Path(tempfile.mkdtemp(prefix="bench-evaluate-"))
    result: dict = {"bags": bags, "duration_s": duration, "rounds": rounds,
                    "load_average_before": os.getloadavg()[0]}
    try:
        exp = _bags(root, bags, duration)
        tasks = load_experiment(exp).tasks()
        # best of `rounds` interleaved rounds of the local pool (1 and 2 workers) and of the bare replays, so that a
        # slow spell of the shared machine (which swings by ±10 % over a minute here) hits every side of a ratio
        wall: dict = {}

        def best(name: str, seconds: float) -> None:
            wall[name] = min(wall.get(name, seconds), seconds)

        for r in range(rounds):
            for w in (1, 2):
                with local_executor(w) as pool:
                    best(f"local_{w}", _timed_run(tasks, root, f"local{w}-{r}", pool))
            # the same bags replayed in this process, one after the other: the work without any runner
            t0 = time.perf_counter()
            for t in tasks:
                replay(t.source.bag, t.source.map)
            best("in_process", time.perf_counter() - t0)
        try:
            from dask.distributed import LocalCluster
        except ImportError:
            LocalCluster = None
        if LocalCluster is not None:  # one round: a cluster's start-up is long, and not what is measured
            for w in (1, 2):
                with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
                    client, ex = dask_executor(cluster.scheduler_address)
                    try:
                        _timed_run(tasks[:w], root, f"dask{w}-warm", ex)  # imports in the workers
                        wall[f"dask_{w}"] = _timed_run(tasks, root, f"dask{w}", ex)
                    finally:
                        client.close()
        # `localisation replay` as a command, on the first bag (3 runs, the median)
        cli = []
        for _ in range(3):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "lie_estimation.cli", "replay", tasks[0].source.bag, "--map",
                            tasks[0].source.map, "--json"], check=True, stdout=subprocess.DEVNULL)
            cli.append(time.perf_counter() - t0)
        cli.sort()
        per_task_1 = wall["local_1"] / bags
        per_replay = wall["in_process"] / bags
        result.update(
            wall_s=wall,
            local_speedup=wall["local_1"] / wall["local_2"],
            dask_speedup=(wall["dask_1"] / wall["dask_2"]) if "dask_2" in wall else None,
            runner_per_task_s=per_task_1,
            replay_in_process_per_bag_s=per_replay,
            overhead_vs_in_process=per_task_1 / per_replay - 1.0,
            replay_command_s=cli[1],
            overhead_vs_command=per_task_1 / cli[1] - 1.0,
            load_average_after=os.getloadavg()[0],
            cpu_count=os.cpu_count(),
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    if not quiet:
        def verdict(v, target, higher=True):
            if v is None:
                return "n/a"
            return "meets" if (v >= target if higher else v <= target) else "MISSES"

        print(f"{bags} simulated {duration:g}-s SE2 bags; load average {result['load_average_before']:.2f} -> "
              f"{result['load_average_after']:.2f} on {result['cpu_count']} cores")
        for k, v in result["wall_s"].items():
            print(f"  {k:<12} {v:8.2f} s  ({bags / v:.2f} bags/s)")
        print(f"  local pool 2 vs 1 worker:   {result['local_speedup']:.2f}x (target >= 1.8: "
              f"{verdict(result['local_speedup'], 1.8)})")
        ds = result["dask_speedup"]
        print(f"  LocalCluster 2 vs 1 worker: {'n/a' if ds is None else f'{ds:.2f}x'} (target >= 1.7: "
              f"{verdict(ds, 1.7)})")
        print(f"  runner per task {per_task_1:.3f} s vs replay() in process {per_replay:.3f} s: overhead "
              f"{100 * result['overhead_vs_in_process']:+.1f}% (target <= 5%: "
              f"{verdict(result['overhead_vs_in_process'], 0.05, higher=False)}); vs `localisation replay` "
              f"{result['replay_command_s']:.2f} s: {100 * result['overhead_vs_command']:+.1f}%")
    if write_json:
        RESULTS_PATH.parent.mkdir(exist_ok=True)
        RESULTS_PATH.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=int, default=20)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the local pool and the bare replays (best)")
    ap.add_argument("--no-json", action="store_true", help="do not write bench/results/evaluate.json")
    a = ap.parse_args()
    run(write_json=not a.no_json, bags=a.bags, duration=a.duration, rounds=a.rounds)
