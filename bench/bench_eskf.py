"""Speed of the ESKF and of ``localisation replay`` against the I/O limit: rosbags reading and deserialising.

Targets (from the project's ESKF/replay issue), measured in the same run:

* ``replay`` throughput on each bundled bag (SE2; SE3 too since the fleet-evaluation issue) at least 0.5x the
  throughput of merely reading and deserialising the same bag with rosbags;
* one SE2 predict + one landmark update at most the cost of deserialising one nav_msgs/Odometry with rosbags;
* the same step with online noise adaptation (``noise_adaptation: auto``) at most 1.5x the step without it (issue
  19; "peer" is then the step without adaptation), on the scalar SE2 path and on the generic one.

Called by ``bench/run.py`` through :func:`run`, or directly: ``python bench/bench_eskf.py``.
"""

from __future__ import annotations

import json
import math
import os
import timeit
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BAGS = {"se2": ROOT / "bags" / "se2_circle.mcap", "se3": ROOT / "bags" / "se3_figure8.mcap"}
RESULTS_PATH = Path(__file__).resolve().parent / "results" / "eskf.json"
REPEATS = 7


def _rosbags_read_deserialise(path: Path) -> int:
    """Read every message of a bag with rosbags and deserialise it: the I/O limit of any replay tool."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    n = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, data in reader.messages():
            reader.deserialize(data, conn.msgtype)
            n += 1
    return n


def _replay(path: Path) -> int:
    from lie_estimation.pipelines.replay import replay

    return replay(path, path.with_name(path.stem + "_map.yaml")).bag.messages


def _single_step_costs() -> dict:
    """µs of one rosbags Odometry deserialisation, one SE2 predict and one SE2 landmark update (same run)."""
    from lie_estimation import SE2
    from lie_estimation.io import bagio
    from lie_estimation.filter.factory import make_eskf
    from lie_estimation.sensors.landmarks import LandmarkMap

    bag = bagio.open_bag(BAGS["se2"])
    odom = next(r for r in bag.raw([bagio.ODOM_TOPIC]))
    store = bagio.typestore()
    lm_map = LandmarkMap({1: (3.0, 1.0)})
    twist = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.2])
    cov = np.diag([0.04, 0.04, 1e-6, 1e-6, 1e-6, 0.01])
    # As in a bag replay: the decoder hands out the same read-only covariance while its bytes do not change.
    cov_reused = cov.copy()
    cov_reused.setflags(write=False)
    ids, pts, covs = np.array([1], dtype=np.uint32), np.array([[2.9, 1.1]]), np.array([[[0.01, 0.0], [0.0, 0.01]]])
    f = make_eskf(SE2.identity(), np.eye(3) * 0.01, gate_probability=None)
    state = f.save_state()
    # noise adaptation on (issue 19), scales away from 1 so that every covariance is scaled: the scalar SE2 path
    # and the generic one (fast=False), each against itself without adaptation
    adapt = {"method": "auto", "window": 500, "q0": 2.0, "s0": 2.0}
    fa = make_eskf(SE2.identity(), np.eye(3) * 0.01, gate_probability=None, adaptation=adapt)
    fg = make_eskf(SE2.identity(), np.eye(3) * 0.01, gate_probability=None, fast=False)
    fga = make_eskf(SE2.identity(), np.eye(3) * 0.01, gate_probability=None, fast=False, adaptation=adapt)

    def step(c: np.ndarray, flt: Any = f) -> Callable[[], None]:
        s0 = flt.save_state()

        def run() -> None:
            flt.restore_state(s0)  # the same step every time: the cost does not drift with the estimate
            flt.predict_twist(twist, c, 0.01, noise="sample")
            flt.correct_landmarks(ids, pts, covs, lm_map)
        return run

    saved = {name: flt.save_state() for name, flt in (("fa", fa), ("fg", fg), ("fga", fga))}
    best = _interleaved_best({
        "deserialise": lambda: store.deserialize_cdr(odom.data, odom.msgtype),
        "restore": lambda: f.restore_state(state),
        # each filter's own restore, subtracted from its own steps: an adaptive filter restores its scales too
        "restore_fa": lambda: fa.restore_state(saved["fa"]),
        "restore_fg": lambda: fg.restore_state(saved["fg"]),
        "restore_fga": lambda: fga.restore_state(saved["fga"]),
        "reused": step(cov_reused),
        "fresh": step(cov),
        "adaptive": step(cov_reused, fa),
        "adaptive_fresh": step(cov, fa),
        "generic": step(cov_reused, fg),
        "generic_adaptive": step(cov_reused, fga),
    }, number=1000, rounds=3 * REPEATS)
    bag.close()
    own = {"adaptive": "restore_fa", "adaptive_fresh": "restore_fa", "generic": "restore_fg",
           "generic_adaptive": "restore_fga"}
    us = {k: (v - best[own.get(k, "restore")]) * 1e6 for k, v in best.items()}
    return {"deserialise_odometry_us": best["deserialise"] * 1e6,
            "predict_plus_update_us": us["reused"],
            "predict_plus_update_fresh_covariance_us": us["fresh"],
            "adaptive_us": us["adaptive"], "adaptive_fresh_covariance_us": us["adaptive_fresh"],
            "generic_us": us["generic"], "generic_adaptive_us": us["generic_adaptive"]}


def _interleaved_best(fns: dict[str, Callable[[], Any]], number: int, rounds: int) -> dict[str, float]:
    """Seconds per call of each function: the best of ``rounds`` rounds of ``number`` calls, the rounds of all the
    functions interleaved so that a slow spell of the (shared) machine hits every side of a ratio alike."""
    for fn in fns.values():
        fn()
    best = {name: math.inf for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            best[name] = min(best[name], timeit.timeit(fn, number=number) / number)
    return best


def _fmt_row(cells: list) -> str:
    widths = (36, 14, 14, 8, 9, 8)
    return " | ".join(str(c).ljust(w) for c, w in zip(cells, widths))


def run(*, write_json: bool = True, quiet: bool = False) -> dict:
    rows = []
    result: dict = {"load_average": os.getloadavg()[0], "rows": rows}
    for mode, path in BAGS.items():
        n = _rosbags_read_deserialise(path)
        # interleaved: the peer's own throughput swings by 1.5x on this shared machine between runs
        best = _interleaved_best({"io": lambda: _rosbags_read_deserialise(path), "replay": lambda: _replay(path)},
                                 number=1, rounds=5)
        t_io, t_rep = best["io"], best["replay"]
        rows.append({
            "metric": f"{mode} replay throughput (msg/s)", "ours": n / t_rep, "peer": n / t_io,
            "ratio": t_io / t_rep, "target": ">= 0.5", "met": t_io / t_rep >= 0.5,
        })
    c = _single_step_costs()
    r = c["predict_plus_update_us"] / c["deserialise_odometry_us"]
    rows.append({
        "metric": "SE2 predict + 1 landmark update (us)", "ours": c["predict_plus_update_us"],
        "peer": c["deserialise_odometry_us"], "ratio": r, "target": "<= 1.0", "met": r <= 1.0,
    })
    r2 = c["predict_plus_update_fresh_covariance_us"] / c["deserialise_odometry_us"]
    rows.append({
        "metric": "  same, new covariance array each step", "ours": c["predict_plus_update_fresh_covariance_us"],
        "peer": c["deserialise_odometry_us"], "ratio": r2, "target": "info", "met": None,
    })
    for label, a, b in (("SE2 step, noise_adaptation auto / none", "adaptive_us", "predict_plus_update_us"),
                        ("  same, new covariance array each step", "adaptive_fresh_covariance_us",
                         "predict_plus_update_fresh_covariance_us"),
                        ("  generic path (fast=False), auto / none", "generic_adaptive_us", "generic_us")):
        r3 = c[a] / c[b]
        rows.append({"metric": label, "ours": c[a], "peer": c[b], "ratio": r3, "target": "<= 1.5",
                     "met": r3 <= 1.5})
    if not quiet:
        print(f"ESKF bench | peer: rosbags read + deserialise (I/O limit) | load avg {result['load_average']:.2f}")
        print(_fmt_row(["metric", "ours", "rosbags", "ratio", "target", "result"]))
        for row in rows:
            verdict = "info" if row["met"] is None else ("met" if row["met"] else "NOT MET")
            print(_fmt_row([row["metric"], f"{row['ours']:,.1f}", f"{row['peer']:,.1f}", f"{row['ratio']:.2f}",
                            row["target"], verdict]))
    if write_json:
        RESULTS_PATH.parent.mkdir(exist_ok=True)
        RESULTS_PATH.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    run()
