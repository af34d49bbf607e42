"""The report of an experiment: ``summary.csv``, ``summary.md``, ``tasks.csv``, plots; and comparing two of them.

Rows are in the experiment's order (bags, then parameter sets), never in completion order, and no timing enters
``summary.csv`` or ``summary.md``: an interrupted-and-resumed run writes the same bytes as an uninterrupted one.
Timings (``duration_s``) and the worker's host are in ``tasks.csv`` only.

Per parameter set: ATE mean, median, 95th percentile (linear interpolation) and worst over its bags; the NEES
pooled over its bags (samples weighted by their count) with the χ² interval of the pooled mean, for
Σ n_effective independent samples (the batch-means estimate of each bag, ``docs/metrics.md``), and the number of
bags whose own NEES is consistent; failures. Per bag: the parameter set with the lowest ATE.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..eval.metrics import nees_monte_carlo
from .experiment import Task
from .runner import ResultStore, atomic_write

__all__ = ["collect", "summary_rows", "set_statistics", "monte_carlo", "write_report", "compare", "Comparison",
           "DEFAULT_RELATIVE_TOLERANCE", "DEFAULT_ABSOLUTE_TOLERANCE"]

DEFAULT_RELATIVE_TOLERANCE = 0.05
"""--compare: a bag got worse when its ATE grew by more than this fraction of the old value ..."""
DEFAULT_ABSOLUTE_TOLERANCE = 0.001
"""... and by more than this many metres (so that millimetre noise on a very good bag is not a regression)."""

SUMMARY_COLUMNS = ("bag", "params", "status")


def collect(tasks: Sequence[Task], store: ResultStore) -> list[Optional[dict]]:
    """The stored record of each task, in task order (None where it has not run)."""
    return [store.get(t.key) for t in tasks]


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def summary_rows(tasks: Sequence[Task], records: Sequence[Optional[dict]], metrics: Sequence[str]) -> list[dict]:
    rows = []
    for t, r in zip(tasks, records):
        row = {"bag": t.source.name, "params": t.param_set, "status": "not_run" if r is None else r["status"]}
        m = (r or {}).get("metrics") or {}
        for k in metrics:
            row[k] = m.get(k)
        row["error"] = (r or {}).get("error") or ""
        rows.append(row)
    return rows


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _csv(rows: list[dict], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c)) for c in columns])
    return buf.getvalue()


def set_statistics(tasks: Sequence[Task], records: Sequence[Optional[dict]]) -> list[dict]:
    """Per parameter set, in first-appearance order: counts, ATE statistics, pooled NEES and its interval."""
    from scipy.stats import chi2

    order: list[str] = []
    by: dict[str, list[tuple[Task, Optional[dict]]]] = {}
    for t, r in zip(tasks, records):
        if t.param_set not in by:
            order.append(t.param_set)
            by[t.param_set] = []
        by[t.param_set].append((t, r))
    out = []
    for label in order:
        items = by[label]
        ok = [(t, r) for t, r in items if r is not None and r["status"] == "ok"]
        failed = [(t, r) for t, r in items if r is not None and r["status"] != "ok"]
        ate = np.array([_num(r["metrics"].get("ate_position_rmse_m")) for _, r in ok])
        names = [t.source.name for t, _ in ok]
        finite = np.isfinite(ate)
        s: dict[str, Any] = {"params": label, "tasks": len(items), "ok": len(ok), "failed": len(failed),
                             "not_run": len(items) - len(ok) - len(failed)}
        if finite.any():
            a = ate[finite]
            worst = int(np.flatnonzero(finite)[int(np.argmax(a))])
            s.update(ate_mean=float(a.mean()), ate_median=float(np.median(a)), ate_p95=float(np.percentile(a, 95)),
                     ate_worst=float(a.max()), worst_bag=names[worst])
        n_sum = n_eff_sum = weighted = expected = 0.0
        consistent = counted = 0
        for _, r in ok:
            m = r["metrics"]
            n, mean = m.get("nees_n"), m.get("nees_mean")
            if not n or mean is None:
                continue
            n_eff = m.get("nees_n_effective") or n
            n_sum += n
            n_eff_sum += n_eff
            weighted += n * mean
            expected += n * (m.get("nees_expected") or 0.0)
            counted += 1
            lo = m.get("nees_batch_lower") if m.get("nees_batch_lower") is not None else m.get("nees_lower")
            hi = m.get("nees_batch_upper") if m.get("nees_batch_upper") is not None else m.get("nees_upper")
            consistent += int(lo is not None and hi is not None and lo <= mean <= hi)
        if counted:
            dof = expected / n_sum
            lo, hi = chi2.ppf([0.025, 0.975], dof * n_eff_sum) / n_eff_sum
            s.update(nees_mean=weighted / n_sum, nees_expected=dof, nees_lower=float(lo), nees_upper=float(hi),
                     nees_bags_consistent=consistent, nees_bags=counted)
        out.append(s)
    return out


def monte_carlo(tasks: Sequence[Task], records: Sequence[Optional[dict]], probability: float = 0.95) -> list[dict]:
    """Monte Carlo consistency of each (simulator block, parameter set) with at least two successful seeds.

    NEES: :func:`lie_estimation.eval.metrics.nees_monte_carlo` over the seeds' NEES at the same
    :data:`~lie_estimation.experiments.runner.MONTE_CARLO_POINTS` times (the M-run interval at each time, and the
    grand mean against it). NIS: the seeds' landmark NIS pooled (the innovations of a consistent filter are
    independent, so the pooled mean of N samples of total dof D lies in χ²⁻¹((1∓p)/2; D)/N).
    """
    from scipy.stats import chi2

    groups: dict[tuple[str, str], list[dict]] = {}
    for t, r in zip(tasks, records):
        if t.source.block is None or r is None or r["status"] != "ok":
            continue
        groups.setdefault((t.source.block, t.param_set), []).append(r)
    out = []
    for (block, label), recs in groups.items():
        series = [r.get("nees_series") for r in recs]
        if len(recs) < 2 or any(s is None for s in series):
            continue
        if any(s["stamps_ns"] != series[0]["stamps_ns"] for s in series):
            raise ValueError(f"{block}: the seeds' NEES are not at the same times (different durations or rates?)")
        mc = nees_monte_carlo([s["values"] for s in series], series[0]["dof"], probability)
        row = {"block": block, "params": label, "runs": len(recs), "nees_mean": mc.overall.mean,
               "nees_lower": mc.lower, "nees_upper": mc.upper, "nees_consistent": bool(mc.overall.consistent),
               "nees_fraction_inside": mc.fraction_inside, "nees_per_time": [float(v) for v in mc.per_time]}
        n = sum(r["metrics"].get("nis_n") or 0 for r in recs)
        if n:
            total = sum((r["metrics"].get("nis_n") or 0) * (r["metrics"].get("nis_expected") or 0) for r in recs)
            mean = sum((r["metrics"].get("nis_n") or 0) * (r["metrics"].get("nis_mean") or 0) for r in recs) / n
            lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], total) / n
            row.update(nis_mean=mean, nis_lower=float(lo), nis_upper=float(hi), nis_consistent=bool(lo <= mean <= hi))
        out.append(row)
    return out


def _best_per_bag(tasks: Sequence[Task], records: Sequence[Optional[dict]]) -> list[tuple[str, str, float]]:
    best: dict[str, tuple[str, float]] = {}
    order: list[str] = []
    for t, r in zip(tasks, records):
        if t.source.name not in order:
            order.append(t.source.name)
        if r is None or r["status"] != "ok":
            continue
        a = _num(r["metrics"].get("ate_position_rmse_m"))
        if math.isfinite(a) and (t.source.name not in best or a < best[t.source.name][1]):
            best[t.source.name] = (t.param_set, a)
    return [(b, *best[b]) if b in best else (b, "", math.nan) for b in order]


def _g(v: Any, digits: int = 4) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}g}"


def _markdown(name: str, tasks: Sequence[Task], records: Sequence[Optional[dict]], stats: list[dict]) -> str:
    n_ok = sum(1 for r in records if r is not None and r["status"] == "ok")
    n_failed = sum(1 for r in records if r is not None and r["status"] != "ok")
    n_missing = sum(1 for r in records if r is None)
    lines = [f"# {name}", "", f"{len(tasks)} tasks: {n_ok} ok, {n_failed} failed"
             + (f", {n_missing} not run (the run was stopped: rerun to finish)" if n_missing else "") + ".", "",
             "## Per parameter set", "",
             "| params | ok | failed | ATE mean [m] | median | p95 | worst (bag) | NEES mean | 95% interval | "
             "bags consistent |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in stats:
        interval = (f"[{_g(s['nees_lower'])}, {_g(s['nees_upper'])}]" if "nees_lower" in s else "n/a")
        cons = f"{s['nees_bags_consistent']}/{s['nees_bags']}" if "nees_bags" in s else "n/a"
        worst = f"{_g(s.get('ate_worst'))} ({s['worst_bag']})" if "worst_bag" in s else "n/a"
        lines.append(f"| {s['params']} | {s['ok']} | {s['failed']} | {_g(s.get('ate_mean'))} | "
                     f"{_g(s.get('ate_median'))} | {_g(s.get('ate_p95'))} | {worst} | {_g(s.get('nees_mean'))} | "
                     f"{interval} | {cons} |")
    lines += ["", "NEES: pooled over the set's bags; the interval is the χ² 95% interval of the pooled mean for the "
              "bags' effective sample sizes together (batch means, docs/metrics.md).", "",
              "## Per bag: best parameter set (lowest ATE)", "", "| bag | best params | ATE [m] |", "|---|---|---|"]
    for bag, label, a in _best_per_bag(tasks, records):
        lines.append(f"| {bag} | {label or 'n/a (no successful task)'} | {_g(a)} |")
    mc = monte_carlo(tasks, records)
    if mc:
        lines += ["", "## Monte Carlo consistency (the seeds of each simulator block)", "",
                  "| block | params | runs | NEES mean | M-run 95% interval | times inside | NIS mean | 95% interval |",
                  "|---|---|---|---|---|---|---|---|"]
        for m in mc:
            nis = (f"{_g(m['nis_mean'])} | [{_g(m['nis_lower'])}, {_g(m['nis_upper'])}]" if "nis_mean" in m
                   else "n/a | n/a")
            lines.append(f"| {m['block']} | {m['params']} | {m['runs']} | {_g(m['nees_mean'])} | "
                         f"[{_g(m['nees_lower'])}, {_g(m['nees_upper'])}] | {100 * m['nees_fraction_inside']:.0f}% | "
                         f"{nis} |")
    failures = [(t, r) for t, r in zip(tasks, records) if r is not None and r["status"] != "ok"]
    if failures:
        lines += ["", "## Failures", "", "| bag | params | error |", "|---|---|---|"]
        for t, r in failures:
            lines.append(f"| {t.source.name} | {t.param_set} | {(r.get('error') or '').replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def _tasks_csv(tasks: Sequence[Task], records: Sequence[Optional[dict]]) -> str:
    rows, cols = [], ["key", "bag", "params", "status", "error", "duration_s", "host", "version"]
    extra: list[str] = []
    for t, r in zip(tasks, records):
        r = r or {}
        row = {"key": t.key, "bag": t.source.name, "params": t.param_set, "status": r.get("status", "not_run"),
               "error": r.get("error") or "", "duration_s": r.get("duration_s"), "host": r.get("host"),
               "version": r.get("version")}
        for k, v in (r.get("metrics") or {}).items():
            if k not in extra:
                extra.append(k)
            row[k] = v
        for k, v in (t.params or {}).items():
            row[f"param.{k}"] = json.dumps(v) if isinstance(v, (list, dict)) else v
        rows.append(row)
    pcols = sorted({k for r in rows for k in r if k.startswith("param.")})
    return _csv(rows, cols + extra + pcols)


def write_report(out_dir: str | Path, name: str, tasks: Sequence[Task], store: ResultStore,
                 metrics: Sequence[str], plots: bool = True) -> list[Path]:
    """Write summary.csv, summary.md, tasks.csv (and the plots) into ``out_dir``; returns the paths written."""
    out_dir = Path(out_dir)
    records = collect(tasks, store)
    metrics = list(dict.fromkeys(["ate_position_rmse_m", "nees_mean", *metrics]))
    rows = summary_rows(tasks, records, metrics)
    stats = set_statistics(tasks, records)
    files = {
        "summary.csv": _csv(rows, [*SUMMARY_COLUMNS, *metrics, "error"]),
        "summary_params.csv": _csv(stats, ["params", "tasks", "ok", "failed", "not_run", "ate_mean", "ate_median",
                                           "ate_p95", "ate_worst", "worst_bag", "nees_mean", "nees_expected",
                                           "nees_lower", "nees_upper", "nees_bags_consistent", "nees_bags"]),
        "summary.md": _markdown(name, tasks, records, stats),
        "tasks.csv": _tasks_csv(tasks, records),
    }
    written = []
    for fname, text in files.items():
        atomic_write(out_dir / fname, text)
        written.append(out_dir / fname)
    if plots:
        written += _plots(out_dir, tasks, records, stats)
    return written


def _save(fig: Any, path: Path) -> None:
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _plots(out_dir: Path, tasks: Sequence[Task], records: Sequence[Optional[dict]], stats: list[dict]) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = [(t, r) for t, r in zip(tasks, records) if r is not None and r["status"] == "ok"]
    if not ok:
        return []
    labels = [s["params"] for s in stats]
    paths = []

    # ATE distribution per parameter set
    fig = Figure(figsize=(max(6, 1.2 * len(labels) + 2), 4.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    data = [[_num(r["metrics"].get("ate_position_rmse_m")) for t, r in ok if t.param_set == lab] for lab in labels]
    data = [[v for v in d if math.isfinite(v)] or [math.nan] for d in data]
    ax.boxplot(data, showmeans=True)
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("ATE position RMSE [m]")
    ax.set_title("ATE over the bags, per parameter set")
    p = out_dir / "ate_by_params.png"
    _save(fig, p)
    paths.append(p)

    bags = list(dict.fromkeys(t.source.name for t, _ in ok))
    # NEES per bag against its interval (the bag's batch-means interval), one marker per parameter set
    fig = Figure(figsize=(max(6, 0.35 * len(bags) + 3), 4.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for j, lab in enumerate(labels):
        xs, ys, lo, hi = [], [], [], []
        for t, r in ok:
            if t.param_set != lab or r["metrics"].get("nees_mean") is None:
                continue
            m = r["metrics"]
            xs.append(bags.index(t.source.name) + (j - (len(labels) - 1) / 2) * 0.8 / max(len(labels), 1))
            ys.append(m["nees_mean"])
            lo.append(_num(m.get("nees_batch_lower") if m.get("nees_batch_lower") is not None else m.get("nees_lower")))
            hi.append(_num(m.get("nees_batch_upper") if m.get("nees_batch_upper") is not None else m.get("nees_upper")))
        if xs:
            ax.vlines(xs, lo, hi, colors="0.7", linewidth=4)
            ax.plot(xs, ys, "o", label=lab)
    ax.set_xticks(range(len(bags)), bags, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("NEES mean (bar: its 95% interval)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title("NEES per bag against its interval")
    p = out_dir / "nees_by_bag.png"
    _save(fig, p)
    paths.append(p)

    # ATE per bag, sorted, under the set with the lowest mean ATE
    best = min((s for s in stats if "ate_mean" in s), key=lambda s: s["ate_mean"], default=None)
    if best is not None:
        vals = sorted(((_num(r["metrics"].get("ate_position_rmse_m")), t.source.name) for t, r in ok
                       if t.param_set == best["params"]), key=lambda x: (-x[0] if math.isfinite(x[0]) else 0, x[1]))
        fig = Figure(figsize=(max(6, 0.35 * len(vals) + 3), 4.5), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        ax.bar(range(len(vals)), [v for v, _ in vals], color="tab:blue")
        ax.set_xticks(range(len(vals)), [b for _, b in vals], rotation=60, ha="right", fontsize=7)
        ax.set_ylabel("ATE position RMSE [m]")
        ax.set_title(f"ATE per bag, worst first ({best['params']})")
        p = out_dir / "ate_by_bag.png"
        _save(fig, p)
        paths.append(p)
    return paths


# ----------------------------------------------------------------------------------------------------------------
# Comparing two result directories
# ----------------------------------------------------------------------------------------------------------------
class Comparison:
    """Per (bag, params) in both directories: ATE before and after, and the verdict."""

    def __init__(self, rows: list[dict], only_a: list[tuple], only_b: list[tuple]) -> None:
        self.rows, self.only_a, self.only_b = rows, only_a, only_b

    @property
    def worse(self) -> list[dict]:
        return [r for r in self.rows if r["verdict"] == "worse"]

    @property
    def better(self) -> list[dict]:
        return [r for r in self.rows if r["verdict"] == "better"]

    def table(self) -> str:
        lines = [f"{'bag':<40} {'params':<30} {'ATE A [m]':>10} {'ATE B [m]':>10} {'change':>8}  verdict"]
        for r in self.rows:
            ch = "" if not math.isfinite(r["change"]) else f"{100 * r['change']:+.1f}%"
            lines.append(f"{r['bag']:<40} {r['params']:<30} {_g(r['ate_a']):>10} {_g(r['ate_b']):>10} {ch:>8}  "
                         f"{r['verdict']}")
        lines.append(f"{len(self.better)} better, {len(self.worse)} worse, "
                     f"{len(self.rows) - len(self.better) - len(self.worse)} unchanged within tolerance"
                     + (f"; {len(self.only_a)} only in A" if self.only_a else "")
                     + (f"; {len(self.only_b)} only in B" if self.only_b else ""))
        return "\n".join(lines)


def _read_summary(d: Path) -> dict[tuple[str, str], dict]:
    p = Path(d) / "summary.csv"
    if not p.is_file():
        raise FileNotFoundError(f"no summary.csv in {d} (not an evaluate output directory?)")
    with open(p, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if rows and not {"bag", "params", "status", "ate_position_rmse_m"} <= set(rows[0]):
        raise ValueError(f"{p}: missing columns (need bag, params, status, ate_position_rmse_m)")
    return {(r["bag"], r["params"]): r for r in rows}


def compare(dir_a: str | Path, dir_b: str | Path, relative: float = DEFAULT_RELATIVE_TOLERANCE,
            absolute: float = DEFAULT_ABSOLUTE_TOLERANCE) -> Comparison:
    """Compare ``summary.csv`` of two runs, A the reference and B the candidate.

    A (bag, params) got *worse* when it succeeded in A and failed in B, or when its ATE grew by more than both
    ``relative`` (fraction of A's) and ``absolute`` (metres); *better* symmetrically.
    """
    a, b = _read_summary(Path(dir_a)), _read_summary(Path(dir_b))
    rows = []
    for key, ra in a.items():
        if key not in b:
            continue
        rb = b[key]
        xa, xb = _num(ra["ate_position_rmse_m"] or None), _num(rb["ate_position_rmse_m"] or None)
        oka, okb = ra["status"] == "ok", rb["status"] == "ok"
        change = (xb - xa) / xa if oka and okb and xa > 0 else math.nan
        if oka and not okb:
            verdict = "worse"
        elif okb and not oka:
            verdict = "better"
        elif not (oka and okb):
            verdict = "failed in both"
        elif xb - xa > max(relative * xa, absolute):
            verdict = "worse"
        elif xa - xb > max(relative * xa, absolute):
            verdict = "better"
        else:
            verdict = "same"
        rows.append({"bag": key[0], "params": key[1], "ate_a": xa, "ate_b": xb, "change": change, "verdict": verdict})
    return Comparison(rows, sorted(set(a) - set(b)), sorted(set(b) - set(a)))
