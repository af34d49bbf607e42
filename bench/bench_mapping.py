"""Live mapping's cost (issue 16): one prediction and one landmark-reading update of
:class:`lie_estimation.filter.mapping.MappingFilter` with 10, 100 and 500 landmarks in the state (SE2).

The filter is given N landmarks (one reading each, on a ring around the start), then a prediction (one odometry
message) and an update with one reading of an estimated landmark are timed, each from the same saved state
(``restore_state``, timed alone and subtracted), best of ``ROUNDS`` rounds of ``REPS`` calls. The update is
O(n²·m) with n = 3 + 2N (the covariance downdate), the prediction O(1) in N (the pose block and the accumulated
F; docs/mapping.md). The real-time load is the share of one core for 200 Hz odometry plus 20 Hz readings of 5
landmarks each: 200·t_predict + 100·t_update per second; target < 0.5 at 100 landmarks (the node's
budget beside its ROS work). This measures the filter; `bench_node_mapping.py` measures the mapping node.

Called by ``bench/run.py`` through :func:`run`; ``python bench/bench_mapping.py`` runs it alone.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
RESULTS_PATH = BENCH_DIR / "results" / "mapping.json"
SIZES = (10, 100, 500)
ROUNDS = 5
REPS = 50
TARGET_LOAD_AT_100 = 0.5

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def _best(fn, reps: int = REPS, rounds: int = ROUNDS) -> float:
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def _filter(n: int):
    from lie_estimation.filter.mapping import MappingFilter
    from lie_estimation.lie.se2 import SE2
    from lie_estimation.sensors.landmarks import LandmarkMap

    f = MappingFilter(SE2.identity(), np.eye(3) * 1e-4, max_landmarks=n, dim=2)
    empty = LandmarkMap({}, dim=2)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.stack([5 * np.cos(a), 5 * np.sin(a)], axis=1)
    for i in range(n):  # one reading each: all added
        f.correct_landmarks([i], pts[i:i + 1], 0.05, empty)
    return f, empty, pts


def _print_columns(cells: list) -> None:
    """Left-aligned columns, a rule under the first row."""
    w = [max(len(row[i]) for row in cells) for i in range(len(cells[0]))]
    lines = ["  ".join(x.ljust(n) for x, n in zip(row, w)).rstrip() for row in cells]
    print("\n".join(lines[:1] + ["  ".join("-" * n for n in w)] + lines[1:]))


def run(*, write_json: bool = True) -> dict:
    """Time each size, print the table, write ``bench/results/mapping.json``; returns the results."""
    rows = []
    load_start = os.getloadavg()[0]
    twist = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.2])
    cov = np.diag([0.04, 0.04, 0.0, 0.0, 0.0, 0.01])
    R = np.eye(2) * 0.05**2
    for n in SIZES:
        f, empty, pts = _filter(n)
        assert len(f.landmark_ids) == n
        s = f.save_state()
        y = pts[n // 2:n // 2 + 1] + 0.01

        def restore():
            f.restore_state(s)

        def predict():
            f.restore_state(s)
            f.predict_twist(twist, cov, 0.005, noise="sample", interval=0.005)

        def update():
            f.restore_state(s)
            c = f.correct_landmarks([n // 2], y, R[None], empty)
            assert c[0].accepted

        def predict_then_update():  # the first reading after predictions also applies the accumulated F
            f.restore_state(s)
            f.predict_twist(twist, cov, 0.005, noise="sample", interval=0.005)
            f.correct_landmarks([n // 2], y, R[None], empty)

        t_restore = _best(restore)
        t_pred = max(_best(predict) - t_restore, 0.0)
        t_upd = max(_best(update) - t_restore, 0.0)
        t_first = max(_best(predict_then_update) - t_restore - t_pred, 0.0)
        load = 200 * t_pred + 80 * t_upd + 20 * t_first
        rows.append({"landmarks": n, "state_dim": 3 + 2 * n, "predict_us": t_pred * 1e6, "update_us": t_upd * 1e6,
                     "first_update_us": t_first * 1e6, "load_200hz_20hz_x5": load,
                     "target": n == 100, "met": (load < TARGET_LOAD_AT_100) if n == 100 else None})
    print(f"bench_mapping: Python {platform.python_version()}, {os.cpu_count()} cores, load avg "
          f"{load_start:.2f}-{os.getloadavg()[0]:.2f}; best of {ROUNDS} rounds of {REPS}")
    header = ("landmarks", "state dim", "predict µs", "update µs", "first update µs", "load 200+20x5 Hz",
              "target", "result")
    cells = [header] + [(str(r["landmarks"]), str(r["state_dim"]), f"{r['predict_us']:.1f}",
                         f"{r['update_us']:.1f}", f"{r['first_update_us']:.1f}", f"{r['load_200hz_20hz_x5']:.3f}",
                         f"< {TARGET_LOAD_AT_100:g}" if r["target"] else "-",
                         ("met" if r["met"] else "NOT MET") if r["target"] else "info") for r in rows]
    _print_columns(cells)
    results = dict(python=platform.python_version(), cores=os.cpu_count(), load_avg_1min_start=load_start,
                   load_avg_1min_end=os.getloadavg()[0], rows=rows)
    return _saved(results) if write_json else results


def _saved(results: dict) -> dict:
    """``results`` written to :data:`RESULTS_PATH` (the bench convention: bench/results/<name>.json)."""
    RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_PATH.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS_PATH.relative_to(REPO)}")
    return results


if __name__ == "__main__":
    run()
