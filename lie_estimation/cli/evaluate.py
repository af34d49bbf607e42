"""``localisation evaluate EXPERIMENT.yaml --output DIR``: run an experiment (bags × parameter sets × seeds) on a
process pool or a Dask cluster, resumably, and write one aggregated report; ``--compare DIR_A DIR_B`` for CI."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# At the top, not in run(): add_parser needs the report's defaults, so the experiment modules load with this
# module anyway (which cli/__init__ imports only for the `evaluate` command).
from .. import __version__
from ..experiments.experiment import ExperimentError, load_experiment
from ..experiments.report import DEFAULT_ABSOLUTE_TOLERANCE, DEFAULT_RELATIVE_TOLERANCE, compare, write_report
from ..experiments.runner import ResultStore, atomic_write, dask_executor, execute, local_executor
from . import COMMANDS, CommandError

MANIFEST = "experiment.json"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "evaluate",
        help=COMMANDS["evaluate"][1],
        description="Run every (bag, parameter set) task of an experiment file (docs/evaluate.md) on a local "
        "process pool or a Dask cluster. Each result is stored in DIR/results/ as it finishes; a rerun with the "
        "same DIR skips what is done. The report is DIR/summary.md, summary.csv, summary_params.csv, tasks.csv "
        "and plots. Exit status: 0 every task succeeded, 1 a task failed or was not run (the report is still "
        "written), 2 a usage or experiment-file error, 130 interrupted (results so far kept).",
    )
    p.add_argument("experiment", nargs="?", type=Path, metavar="EXPERIMENT.yaml", help="the experiment file")
    p.add_argument("--output", "-o", type=Path, metavar="DIR", help="result directory (created; reused to resume)")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: the core count)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on a Dask distributed cluster: tcp://host:port or a scheduler file (pip install "
                   "'localisation[cluster]'); bags must be reachable from the workers at the same paths or URLs")
    p.add_argument("--force", action="store_true",
                   help="use DIR even if it holds something else (results of other experiments are kept; the "
                   "report files are replaced)")
    p.add_argument("--retry-failed", action="store_true",
                   help="rerun the tasks whose stored record is a failure (by default a rerun skips them too)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--compare", nargs=2, type=Path, metavar=("DIR_A", "DIR_B"),
                   help="compare two result directories (A the reference); exit 1 if a bag got worse")
    p.add_argument("--tolerance", type=float, default=DEFAULT_RELATIVE_TOLERANCE, metavar="FRACTION",
                   help="--compare: relative ATE growth that counts as worse (default %(default)s) ...")
    p.add_argument("--abs-tolerance", type=float, default=DEFAULT_ABSOLUTE_TOLERANCE, metavar="METRES",
                   help="... and absolute growth that must be exceeded too (default %(default)s m)")
    return p


def run(args: argparse.Namespace) -> int:
    if args.compare is not None:
        if args.experiment is not None or args.output is not None:
            raise CommandError("--compare takes two result directories and no experiment or --output", status=2)
        return _compare(args)
    if args.experiment is None or args.output is None:
        raise CommandError("give EXPERIMENT.yaml and --output DIR (or --compare DIR_A DIR_B)", status=2)
    if args.workers is not None and args.workers < 1:
        raise CommandError("--workers must be >= 1", status=2)
    if args.workers is not None and args.scheduler is not None:
        raise CommandError("--workers is for the local pool; a Dask cluster has its own workers", status=2)

    try:
        exp = load_experiment(args.experiment)
        tasks = exp.tasks()
    except ExperimentError as e:
        raise CommandError(str(e), status=2) from None
    out = args.output
    _check_output(out, exp, args.force)
    store = ResultStore(out)
    store.create()
    atomic_write(out / MANIFEST, json.dumps({"experiment": str(exp.path), "name": exp.name, "tasks": len(tasks),
                                             "version": __version__}, indent=1) + "\n")
    client = None
    if args.scheduler:
        client, executor = dask_executor(args.scheduler)
    else:
        executor = local_executor(args.workers)
    progress = _Progress() if _interactive() else None
    outcome = None
    try:
        outcome = execute(tasks, store, executor, progress=progress, retry_failed=args.retry_failed)
    finally:
        if progress:
            progress.done()
        if client is not None:
            client.close()
        else:
            if outcome is None or outcome.abandoned:  # a second Ctrl-C: do not wait for the running tasks
                for proc in list((getattr(executor, "_processes", None) or {}).values()):
                    proc.terminate()
            executor.shutdown(wait=True, cancel_futures=True)
    written = write_report(out, exp.name, tasks, store, exp.metrics, plots=not args.no_plots)
    ran = outcome.done + outcome.failed
    print(f"{outcome.total} tasks: {outcome.skipped} already done, {ran} run ({outcome.failed} failed), "
          f"{outcome.not_run} not run, in {outcome.elapsed_s:.1f} s")
    print(f"report: {out / 'summary.md'} ({len(written)} files)")
    if outcome.worker_died:
        print(f"localisation evaluate: error: a worker process died ({outcome.worker_died}); {outcome.not_run} "
              "task(s) not run: rerun the same command to finish them", file=sys.stderr)
        return 1
    if outcome.interrupted:
        print(f"localisation evaluate: interrupted; {outcome.not_run} task(s) not run: rerun the same command to "
              "finish them", file=sys.stderr)
        return 130
    failed = sum(1 for t in {t.key: t for t in tasks}.values() if (store.get(t.key) or {}).get("status") != "ok")
    if failed:
        print(f"localisation evaluate: {failed} task(s) failed (errors in {out / 'summary.md'})", file=sys.stderr)
        return 1
    return 0


def _check_output(out: Path, exp, force: bool) -> None:
    """Refuse a DIR that is a file, an input's directory, or holds anything but a previous run of this experiment."""
    if out.exists() and not out.is_dir():
        raise CommandError(f"--output {out} exists and is not a directory")
    rout = out.resolve()
    inputs = [exp.path.parent] + [Path(s.bag).resolve() for s in exp.sources if s.bag and "://" not in s.bag]
    inputs += [Path(s.bag).resolve().parent for s in exp.sources if s.bag and "://" not in s.bag]
    if rout in inputs:
        raise CommandError(f"--output {out} is the experiment's or a bag's directory: give a directory of its own",
                           status=2)
    if not out.exists() or not any(out.iterdir()):
        return
    manifest = out / MANIFEST
    previous = None
    if manifest.is_file():
        try:
            previous = json.loads(manifest.read_text()).get("experiment")
        except (json.JSONDecodeError, AttributeError):
            previous = None
    if previous == str(exp.path) or force:
        return
    what = f"the results of {previous}" if previous else "files that are not an evaluate run"
    raise CommandError(f"--output {out} holds {what}; give another directory, or --force to use it anyway "
                       "(nothing in it is deleted)")


def _interactive() -> bool:
    return sys.stderr.isatty() and os.environ.get("CI", "").lower() not in ("true", "1", "yes")


class _Progress:
    """One line on stderr: [####    ] done/total, running, failed, ETA."""

    def __init__(self) -> None:
        self._last = ""

    def __call__(self, done: int, running: int, failed: int, remaining: int, total: int, eta: float) -> None:
        frac = done / total if total else 1.0
        bar = "#" * int(25 * frac)
        eta_s = "--:--" if eta != eta else time.strftime("%H:%M:%S", time.gmtime(max(eta, 0)))
        line = f"\r[{bar:<25}] {done}/{total} done, {running} running, {failed} failed, ETA {eta_s}"
        if line != self._last:
            self._last = line
            sys.stderr.write(line)
            sys.stderr.flush()

    def done(self) -> None:
        sys.stderr.write("\r" + " " * 80 + "\r")
        sys.stderr.flush()


def _compare(args: argparse.Namespace) -> int:
    if args.tolerance < 0 or args.abs_tolerance < 0:
        raise CommandError("--tolerance and --abs-tolerance must be >= 0", status=2)
    a, b = args.compare
    for d in (a, b):
        if not d.is_dir():
            raise CommandError(f"not a directory: {d}", status=2)
    c = compare(a, b, relative=args.tolerance, absolute=args.abs_tolerance)
    if not c.rows:
        raise CommandError(f"{a} and {b} have no (bag, params) in common: nothing to compare")
    print(c.table())
    return 1 if c.worse else 0
