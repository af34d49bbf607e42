"""Entry point of ``make bench``: runs every ``bench/bench_*.py`` module.

Each module exposes ``run()``, which prints its own table and writes its JSON
under ``bench/results/``. The exit status is 0 even when performance targets
are missed (the tables say so); it is 1 only if a module crashes, so a broken
bench is not mistaken for a slow library.
"""

from __future__ import annotations

import importlib
import sys
import time
import traceback
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO_ROOT = BENCH_DIR.parent


def _ensure_library_importable() -> None:
    # An installed lie_estimation (e.g. the project's .venv) must win over the
    # checkout, so the repo root is added only as a fallback.
    try:
        import lie_estimation  # noqa: F401
    except ImportError:
        sys.path.insert(0, str(REPO_ROOT))


def main() -> int:
    _ensure_library_importable()
    if str(BENCH_DIR) not in sys.path:
        sys.path.insert(0, str(BENCH_DIR))
    modules = sorted(p.stem for p in BENCH_DIR.glob("bench_*.py"))
    if not modules:
        print(f"no bench_*.py modules found in {BENCH_DIR}")
        return 1
    status = 0
    for name in modules:
        print(f"=== {name} ===", flush=True)
        start = time.perf_counter()
        try:
            module = importlib.import_module(name)
            module.run()
        except Exception:  # noqa: BLE001 - report and carry on with the other modules
            traceback.print_exc()
            print(f"=== {name}: CRASHED ===", flush=True)
            status = 1
            continue
        print(f"=== {name}: done in {time.perf_counter() - start:.0f} s ===\n", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
