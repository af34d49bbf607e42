"""Running an experiment's tasks: the task function, the result store, and the loop over an executor.

The task function (:func:`run_task`) runs in a worker (a local process or a Dask worker) and never raises: an
error of the estimator or of the input becomes a record with ``status: failed`` and the error, so one bad bag
does not stop the others. The records come back to the submitting process, which stores each as it arrives
(:class:`ResultStore`, one JSON per task, written to a temporary file and renamed): whatever finished before a
crash, a Ctrl-C or a killed worker is kept, and a rerun skips it.

Executors: a :class:`concurrent.futures.ProcessPoolExecutor` (the default) or ``dask.distributed``'s
``Client.get_executor()``, which has the same interface; :func:`execute` sees only ``submit`` and futures.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import json
import os
import signal
import socket
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

import numpy as np

# The pipelines a task runs are imported here, not in the task: a Dask worker unpickles run_task by importing this
# module and needs them for its first task anyway. Only the smoother waits for a task that needs it (scipy).
from .. import __version__
from ..eval.metrics import nees
from ..eval.trajectory import associate
from ..filter.auto_start import start_failure
from ..pipelines.params import ReplayParams
from ..pipelines.replay import replay
from ..pipelines.simulate import SimulationConfig, simulate
from .experiment import Task

__all__ = ["run_task", "flat_metrics", "ResultStore", "Outcome", "execute", "local_executor", "dask_executor"]


# ----------------------------------------------------------------------------------------------------------------
# One task (in the worker)
# ----------------------------------------------------------------------------------------------------------------
def flat_metrics(report: dict) -> dict:
    """The report's headline numbers under flat, unit-carrying names (the columns of ``summary.csv``)."""
    ate, fin, rpe = report.get("ate") or {}, report.get("final_error") or {}, report.get("rpe") or {}
    rot = "heading" if "heading_rmse_rad" in ate else "rotation"
    out = {
        "ate_position_rmse_m": ate.get("position_rmse_m"),
        "ate_rotation_rmse_rad": ate.get(f"{rot}_rmse_rad"),
        "final_position_m": fin.get("position_m"),
        "rpe_translation_rmse_m": rpe.get("translation_rmse_m"),
        "associated": (report.get("samples") or {}).get("associated"),
    }
    for name in ("nees", "nis"):
        t = report.get(name) or {}
        bm = t.get("batch_means") or {}
        out.update({f"{name}_mean": t.get("mean"), f"{name}_expected": t.get("expected"),
                    f"{name}_lower": t.get("lower"), f"{name}_upper": t.get("upper"), f"{name}_n": t.get("n"),
                    f"{name}_n_effective": bm.get("n_effective"), f"{name}_batch_lower": bm.get("lower"),
                    f"{name}_batch_upper": bm.get("upper"), f"{name}_verdict": bm.get("verdict") or t.get("verdict")})
    for k, v in (report.get("counters") or {}).items():
        out[f"counter_{k}"] = v
    return out


@contextlib.contextmanager
def _local(path: Optional[str], tmp: str):
    """A local path for ``path``: itself, or a copy of an fsspec URL (s3://, gs://, ...) in ``tmp``."""
    if path is None or "://" not in path:
        yield path
        return
    import fsspec

    fs, p = fsspec.core.url_to_fs(path)
    dest = os.path.join(tmp, os.path.basename(p.rstrip("/")) or "bag")
    fs.get(p, dest, recursive=fs.isdir(p))
    yield dest


def _simulate(simulation: dict, tmp: str) -> tuple[str, str]:
    sim = simulate(SimulationConfig(**simulation))
    bag, lmap = os.path.join(tmp, "sim.mcap"), os.path.join(tmp, "sim_map.yaml")
    sim.write_bag(bag)
    sim.write_map(lmap)
    return bag, lmap


MONTE_CARLO_POINTS = 25
"""Times (evenly spaced over the ground truth) at which a simulated task keeps its NEES, for the Monte Carlo
check over the seeds of a simulator block (:func:`lie_estimation.experiments.report.monte_carlo`)."""


def _estimate(task: Task, bag: str, lmap: Optional[str]) -> tuple[dict, Optional[dict]]:
    """(the report as a dict, the NEES series of a simulated bag or None)."""
    params = ReplayParams.from_dict(task.params, source=f"parameter set {task.param_set}")
    if task.estimator == "replay":
        res = replay(bag, lmap, params)
        failed_start = start_failure(res.start)
        if failed_start:  # no pose estimated: a failed task, not a row of n/a figures
            raise RuntimeError(failed_start)
        est, gt = res.run.estimates, res.bag.ground_truth
    elif task.estimator == "smooth":
        # deferred: scipy (the smoother's sparse solver), loaded only by a worker that runs a smoothing task
        from lie_estimation.pipelines.smooth import smooth_bag
        from lie_estimation.smoothing.solver import SolverOptions  # deferred: scipy (as above)

        o = task.options
        opts = SolverOptions(method=o.get("solver", "lm"), max_iterations=o.get("max_iterations", 100))
        res = smooth_bag(bag, lmap, params, calibrate=bool(o.get("calibrate", False)), options=opts,
                         mode=o.get("mode"))
        est, gt = res.estimates, res.ground_truth
    else:
        raise ValueError(f"unknown estimator {task.estimator!r}")
    series = _nees_series(est, gt, params.max_dt) if task.source.simulation is not None else None
    return res.report.to_dict(), series


def _nees_series(est: Any, gt: Any, max_dt: float) -> Optional[dict]:
    """NEES at MONTE_CARLO_POINTS ground-truth times (the same times for every seed of a simulator block)."""
    if gt is None or len(est) == 0:
        return None
    a = associate(est, gt, max_dt)
    if a.est is None or a.est.covariances is None or len(a) < MONTE_CARLO_POINTS:
        return None
    values = nees(a.est.poses, a.est.covariances, a.gt.poses)
    idx = np.unique(np.round(np.linspace(0, len(values) - 1, MONTE_CARLO_POINTS)).astype(int))
    return {"stamps_ns": [int(s) for s in a.gt.stamps[idx]], "values": [float(v) for v in values[idx]],
            "dof": int(est.poses.DoF)}


def run_task(task: Task) -> dict:
    """Run one task and return its result record (never raises for a failure of the task itself)."""
    t0 = time.perf_counter()
    record: dict[str, Any] = {
        "key": task.key, "bag": task.source.name, "params": task.param_set, "param_values": task.params,
        "estimator": task.estimator, "options": task.options, "simulation": task.source.simulation,
        "version": __version__, "host": socket.gethostname(), "pid": os.getpid(),
    }
    try:
        with tempfile.TemporaryDirectory(prefix="localisation-eval-") as tmp:
            if task.source.simulation is not None:
                bag, lmap = _simulate(task.source.simulation, tmp)
                report, series = _estimate(task, bag, lmap)
            else:
                with _local(task.source.bag, tmp) as bag, _local(task.source.map, tmp) as lmap:
                    report, series = _estimate(task, bag, lmap)
        record.update(status="ok", error=None, metrics=flat_metrics(report), report=report, nees_series=series)
    except Exception as e:  # noqa: BLE001 - a failing task is a result, recorded with its error
        record.update(status="failed", error=f"{type(e).__name__}: {' '.join(str(e).split())}",
                      traceback=traceback.format_exc(), metrics={}, report=None)
    record["duration_s"] = time.perf_counter() - t0
    return record


# ----------------------------------------------------------------------------------------------------------------
# Storage (in the submitting process)
# ----------------------------------------------------------------------------------------------------------------
def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path`` and rename it: a reader sees the old file or the new one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class ResultStore:
    """``DIR/results/<task key>.json``, one record per task."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.dir = self.root / "results"

    def create(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.json"

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def get(self, key: str) -> Optional[dict]:
        p = self.path(key)
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            return None
        except json.JSONDecodeError as e:  # cannot come from atomic_write; a hand-edited or truncated copy
            raise ValueError(f"{p}: not a result record ({e})") from None

    def put(self, record: dict) -> None:
        atomic_write(self.path(record["key"]), json.dumps(record, indent=1, sort_keys=True, default=str))


# ----------------------------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Outcome:
    total: int
    skipped: int = 0
    """Already in the store before this run."""
    done: int = 0
    failed: int = 0
    not_run: int = 0
    interrupted: bool = False
    abandoned: bool = False
    """A second SIGINT: the tasks still running were left without waiting for them."""
    worker_died: Optional[str] = None
    """Why the executor broke (a worker killed), when it did; the tasks it took along are in ``not_run``."""
    elapsed_s: float = 0.0

    @property
    def complete(self) -> bool:
        return self.not_run == 0


Progress = Callable[[int, int, int, int, int, float], None]
"""progress(done, running, failed, remaining, total, eta_s) after every change (done counts skipped tasks)."""


def _ignore_sigint() -> None:
    # Ctrl-C reaches the whole foreground process group: the workers leave it to the parent, which stops cleanly.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def local_executor(workers: Optional[int] = None) -> cf.ProcessPoolExecutor:
    """A process pool of ``workers`` processes (default: the core count) that ignore SIGINT.

    The smoother's modules (scipy) are imported here first, like the filter's at the top of this module: on Linux
    the workers are forked and inherit them, instead of each importing them again on its first task.
    """
    import lie_estimation.pipelines.smooth  # noqa: F401  # deferred: scipy (the smoother), before the fork

    return cf.ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1, initializer=_ignore_sigint)


def dask_executor(address: str) -> tuple[Any, Any]:
    """(client, executor) for a Dask scheduler address (``tcp://host:port``) or a scheduler file path."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise RuntimeError("--scheduler needs dask.distributed: pip install 'localisation[cluster]'") from None
    if "://" in address:
        client = Client(address, timeout="30s")
    else:
        if not Path(address).is_file():
            raise FileNotFoundError(f"scheduler file not found: {address}")
        client = Client(scheduler_file=address, timeout="30s")
    return client, client.get_executor(pure=False)


def execute(tasks: Iterable[Task], store: ResultStore, executor: cf.Executor, progress: Optional[Progress] = None,
            task_fn: Callable[[Task], dict] = run_task, handle_sigint: bool = True,
            retry_failed: bool = False) -> Outcome:
    """Run every task not already in ``store`` on ``executor``, storing each record as it arrives.

    Tasks with the same key run once; with ``retry_failed`` a stored failure counts as not done (a transient
    error: a filesystem that was unreachable). The first SIGINT cancels the queued tasks and lets the running ones finish
    (and be stored); a second one abandons those too. A broken executor (a worker process killed) stops the run:
    what finished is stored, the rest is counted in ``not_run`` for a rerun to pick up.
    """
    t0 = time.perf_counter()
    unique: dict[str, Task] = {}
    for t in tasks:
        unique.setdefault(t.key, t)
    def done(t: Task) -> bool:
        if not retry_failed:
            return store.has(t.key)
        r = store.get(t.key)
        return r is not None and r.get("status") == "ok"

    todo = [t for t in unique.values() if not done(t)]
    out = Outcome(total=len(unique), skipped=len(unique) - len(todo))
    stop = {"n": 0}

    def on_sigint(signum, frame):  # noqa: ARG001
        stop["n"] += 1
        if stop["n"] > 1:
            raise KeyboardInterrupt

    old = None
    if handle_sigint and _main_thread():
        old = signal.signal(signal.SIGINT, on_sigint)
    pending: dict[cf.Future, Task] = {}
    try:
        for t in todo:
            pending[executor.submit(task_fn, t)] = t
        cancelled = False

        def report() -> None:
            if progress is not None:
                running = sum(1 for f in pending if f.running())
                finished = out.done + out.failed
                rate = finished / max(time.perf_counter() - t0, 1e-9)
                remaining = len(pending)
                eta = remaining / rate if finished else float("nan")
                progress(out.skipped + finished, running, out.failed, remaining, out.total, eta)

        report()
        while pending:
            if stop["n"] and not cancelled:
                cancelled = True
                out.interrupted = True
                for f in list(pending):
                    if f.cancel():
                        del pending[f]
                        out.not_run += 1
            finished, _ = cf.wait(list(pending), timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for f in finished:
                t = pending.pop(f)
                try:
                    record = f.result()
                except cf.CancelledError:
                    out.not_run += 1
                    continue
                except cf.process.BrokenProcessPool as e:
                    out.worker_died = out.worker_died or (str(e) or "a worker process died")
                    out.not_run += 1
                    continue
                except Exception as e:  # noqa: BLE001 - e.g. dask's KilledWorker: the task itself kills workers
                    record = {"key": t.key, "bag": t.source.name, "params": t.param_set, "param_values": t.params,
                              "estimator": t.estimator, "status": "failed", "metrics": {}, "report": None,
                              "error": f"{type(e).__name__}: {' '.join(str(e).split())}"}
                store.put(record)
                if record["status"] == "ok":
                    out.done += 1
                else:
                    out.failed += 1
            if out.worker_died:
                for f in list(pending):
                    f.cancel()
                # the pool is broken: every remaining future fails the same way; nothing more will finish
                out.not_run += len(pending)
                pending.clear()
            report()
    except KeyboardInterrupt:
        out.interrupted = out.abandoned = True
        out.not_run += len(pending)
        for f in pending:
            f.cancel()
        pending.clear()
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
    out.interrupted = out.interrupted or bool(stop["n"])
    out.elapsed_s = time.perf_counter() - t0
    return out


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
