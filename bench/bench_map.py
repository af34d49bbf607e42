"""Reading a large landmark map: seconds per 100 000 landmarks for each file form (docs/bag_schema.md).

A random 2-D map of 100 000 landmarks (ids spread over UINT32, positions with exponents from 1e-8 to 1e8) is
written in each form by ``LandmarkMap.to_yaml`` / ``to_npz`` and read back with ``LandmarkMap.from_file``, best of
``REPEATS``; every read is checked equal to the map written. Target: under 1 s per 100 000 landmarks for the block
YAML that ``to_yaml`` writes, the columnar YAML and the ``.npz``. For information, a block YAML the fast reader
declines (one trailing comment) goes through PyYAML (libyaml's CSafeLoader), timed on 10 000 landmarks and
scaled, and so does the plain ``yaml.safe_load`` the reader used before, both ~40x slower.

Called by ``bench/run.py`` through :func:`run`; ``python bench/bench_map.py`` runs it alone.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
RESULTS_PATH = BENCH_DIR / "results" / "map.json"
N = 100_000
N_SLOW = 10_000
REPEATS = 3
TARGET_S_PER_100K = 1.0

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def _best(fn, repeats: int = REPEATS) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(*, write_json: bool = True) -> dict:
    """Time every form, print the table, write ``bench/results/map.json``; returns the results."""
    import yaml

    from lie_estimation.sensors.landmarks import LandmarkMap

    rng = np.random.default_rng(0)
    ids = rng.choice(2**32 - 1, size=N, replace=False)
    pos = rng.normal(size=(N, 2)) * 10.0 ** rng.integers(-8, 9, size=(N, 2))
    m = LandmarkMap.from_arrays(ids, pos)
    small = LandmarkMap.from_arrays(ids[:N_SLOW], pos[:N_SLOW])
    rows = []
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_map.") as tmp:
        d = Path(tmp)
        m.to_yaml(d / "block.yaml")
        m.to_yaml(d / "columnar.yaml", columnar=True)
        m.to_npz(d / "map.npz")
        small.to_yaml(d / "small.yaml")
        declined = d / "declined.yaml"
        declined.write_text((d / "small.yaml").read_text().rstrip("\n") + "  # a comment\n")

        def check(path: Path, expected: LandmarkMap) -> None:
            if LandmarkMap.from_file(path) != expected:
                raise AssertionError(f"{path.name}: read back a different map")

        for name, path, n, target in (
            ("block YAML (to_yaml), fast reader", d / "block.yaml", N, True),
            ("columnar YAML (ids + flat positions)", d / "columnar.yaml", N, True),
            (".npz (ids, positions)", d / "map.npz", N, True),
            ("block YAML via PyYAML CSafeLoader (info)", declined, N_SLOW, False),
        ):
            expected = m if n == N else small
            check(path, expected)
            t = _best(lambda: LandmarkMap.from_file(path), REPEATS if n == N else 1)
            rows.append({"form": name, "landmarks": n, "size_mib": path.stat().st_size / 2**20,
                         "seconds": t, "s_per_100k": t * 100_000 / n, "target": target})
        text = (d / "small.yaml").read_text()
        t = _best(lambda: LandmarkMap.from_dict(yaml.safe_load(text)), 1)
        rows.append({"form": "block YAML, yaml.safe_load + from_dict (the old reader, info)", "landmarks": N_SLOW,
                     "size_mib": len(text) / 2**20, "seconds": t, "s_per_100k": t * 100_000 / N_SLOW,
                     "target": False})
    for r in rows:
        r["met"] = r["s_per_100k"] < TARGET_S_PER_100K if r["target"] else None
    print(f"bench_map: Python {platform.python_version()}, {os.cpu_count()} cores, load avg "
          f"{load_start:.2f}-{os.getloadavg()[0]:.2f}; best of {REPEATS} (1 for the info rows)")
    header = ("form", "landmarks", "MiB", "s", "s per 100k", "target", "result")
    cells = [header] + [(r["form"], str(r["landmarks"]), f"{r['size_mib']:.1f}", f"{r['seconds']:.3f}",
                         f"{r['s_per_100k']:.3f}", f"< {TARGET_S_PER_100K:g}" if r["target"] else "-",
                         ("met" if r["met"] else "NOT MET") if r["target"] else "info") for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(header))]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("  ".join("-" * w for w in widths))
    for c in cells[1:]:
        print("  ".join(x.ljust(w) for x, w in zip(c, widths)).rstrip())
    results = {"python": platform.python_version(), "cores": os.cpu_count(), "load_avg_1min_start": load_start,
               "load_avg_1min_end": os.getloadavg()[0], "rows": rows}
    if write_json:
        RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
        RESULTS_PATH.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {RESULTS_PATH.relative_to(REPO)}")
    return results


if __name__ == "__main__":
    run()
    sys.exit(0)
