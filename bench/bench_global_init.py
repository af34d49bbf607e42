"""Cost of the global initialisation per message: the time of ``AutoStartTimeline.add`` (what the live node's input
callback runs for each message, after decoding it) while the filter is initialising, p50 / p99 / max.

Target (issue 15): initialisation must not block the node's executor for more than 50 ms per message (p99).

Cases: the bundled SE(2) and SE(3) bags (they commit within the first readings), and the worst case: the same bags
with a commit made impossible (``max_position_sigma`` 0), so that the initialiser registers a full window (5 s of
readings, ~10 landmarks per message at 10 Hz) on every reading for the first ``--seconds`` of the bag; with
``--real DIR`` (an imported dataset directory, ``localisation import``) that bag too.

    PYTHONPATH=. python bench/bench_global_init.py [--seconds 15] [--real DIR ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from lie_estimation.filter.auto_start import make_auto_filter
from lie_estimation.filter.global_init import InitConfig
from lie_estimation.lie import GROUPS
from lie_estimation.pipelines.replay import ReplayParams, read_bag
from lie_estimation.sensors.base import model_for_field_set
from lie_estimation.sensors.landmarks import LandmarkMap

REPO = Path(__file__).resolve().parent.parent
RESULTS_PATH = Path(__file__).resolve().parent / "results" / "global_init.json"
TARGET_MS = 50.0


def measure(bag: Path, mp: Path, params: ReplayParams, seconds: float, config: InitConfig | None) -> dict:
    group = GROUPS[params.mode]
    lm = LandmarkMap.from_yaml(mp)
    ev = read_bag(bag, lm, params, group)
    tl = make_auto_filter(group, params, lm, model_for_field_set(ev.field_set), config=config)
    t0 = ev.events[0].stamp_ns
    times = []
    for e in ev.events:
        if (e.stamp_ns - t0) * 1e-9 > seconds:
            break
        if tl.tracking:
            break
        s = time.perf_counter()
        tl.add(e)
        times.append(time.perf_counter() - s)
    t = np.array(times) * 1e3
    return {"bag": bag.name, "messages": len(t), "committed": tl.tracking,
            "commit_s": (tl.commits[0] - t0) * 1e-9 if tl.commits else None,
            "held": tl.initialiser.held, "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max()), "met": bool(np.percentile(t, 99) <= TARGET_MS)}


def run(*, write_json: bool = True, seconds: float = 15.0, real: tuple = ()) -> dict:
    """Every case (module docstring); prints one line each, writes ``bench/results/global_init.json``."""
    rows = []
    never = InitConfig(max_position_sigma=0.0)  # no commit: the steady cost of a full window
    for mode, name in (("se2", "se2_circle"), ("se3", "se3_figure8")):
        bag, mp = REPO / "bags" / f"{name}.mcap", REPO / "bags" / f"{name}_map.yaml"
        for label, cfg in (("commits", None), ("full window, never commits", never)):
            rows.append({"case": label, **measure(bag, mp, ReplayParams(mode=mode), seconds, cfg)})
    for d in real:
        params = dataclasses.replace(ReplayParams.from_yaml(d / "params.yaml"), initial_pose="auto")
        rows.append({"case": "real data", **measure(next(d.glob("*.mcap")), d / "map.yaml", params, 60.0, None)})
    for r in rows:
        print(json.dumps(r))
    result = {"target_p99_ms": TARGET_MS, "rows": rows, "met": all(r["met"] for r in rows)}
    if write_json:
        RESULTS_PATH.parent.mkdir(exist_ok=True)
        RESULTS_PATH.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--real", type=Path, action="append", default=[])
    ap.add_argument("--no-json", action="store_true", help="do not write bench/results/global_init.json")
    a = ap.parse_args(argv)
    return 0 if run(write_json=not a.no_json, seconds=a.seconds, real=tuple(a.real))["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
