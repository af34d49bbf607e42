"""Speed and memory benchmark of ``lie_estimation`` against jaxlie and GTSAM.

The targets come from the project's issue: batched SE3/SE2 operations on
100 000 elements must take at most half of jaxlie's time per element, single
element calls at most 0.3x jaxlie's and 5x GTSAM's per-call time, and SE3 exp
on 1 000 000 elements must not allocate more than 4x its input plus output.

Called by ``bench/run.py`` through :func:`run`; can also be run directly
(``python bench/bench_lie.py``), with ``--profile`` to print cProfiles of
our ops that missed a target (10 000 single-element calls or 20 batched calls).
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import importlib.metadata
import io
import json
import os
import platform
import pstats
import statistics
import sys
import timeit
import tracemalloc
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import se23_cases  # noqa: E402  (SE_2(3) against a naive numpy baseline: jaxlie and GTSAM have no peer)

N_BATCH = 100_000
N_MEMORY = 1_000_000
TARGET_BATCH_VS_JAXLIE = 0.5
TARGET_SINGLE_VS_JAXLIE = 0.3
TARGET_SINGLE_VS_GTSAM = 5.0
TARGET_MEMORY = 4.0

# Each repeat runs long enough that timer resolution and scheduler noise stay
# well below a percent, yet short enough to keep the whole bench near a minute.
SINGLE_REPEAT_SECONDS = 0.02
BATCH_REPEAT_SECONDS = 0.04
REPEATS = 9

RESULTS_PATH = Path(__file__).resolve().parent / "results" / "lie.json"

SINGLE_OPS = ("exp", "log", "compose", "inverse", "act")
BATCH_OPS = {
    "SE3": ("exp", "log", "compose", "inverse", "act", "adjoint", "jr"),
    "SE2": ("exp", "log", "compose"),
}


@dataclass
class Timing:
    """Seconds per call of one function: the best repeat and the median one."""

    best: float
    median: float
    number: int


@dataclass
class Row:
    """One line of the printed table (one op against one peer target)."""

    section: str
    op: str
    unit: str
    ours: float | None
    peer: str
    peer_time: float | None
    target: float | None
    peer_alt: float | None = None
    peer_alt_label: str = ""
    note: str = ""
    ours_median: float | None = None
    peer_median: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ratio(self) -> float | None:
        if self.ours is None or self.peer_time is None or self.peer_time == 0.0:
            return None
        return self.ours / self.peer_time

    @property
    def met(self) -> bool | None:
        if self.target is None or self.ratio is None:
            return None
        return self.ratio <= self.target


# --------------------------------------------------------------------------
# Measurement helpers
# --------------------------------------------------------------------------


def _calibrate(timer: timeit.Timer, repeat_seconds: float) -> int:
    """Loop count that makes one repeat of ``timer`` last about ``repeat_seconds``."""
    number = 1
    while True:
        elapsed = timer.timeit(number)
        if elapsed >= repeat_seconds / 4 or number >= 1 << 24:
            break
        number *= 8 if elapsed < repeat_seconds / 80 else 2
    return max(1, int(number * repeat_seconds / max(elapsed, 1e-9)))


def measure_together(
    fns: dict[str, Callable[[], object] | None], repeat_seconds: float, repeats: int = REPEATS
) -> dict[str, Timing | None]:
    """Time several implementations of one op timeit-style, interleaving their repeats.

    Each function is warmed up and given a loop count so that one repeat lasts
    about ``repeat_seconds``; then repeat k of every function runs before
    repeat k + 1 of any, so a burst of load from other processes hits all of
    them alike instead of skewing one side of a ratio. The best repeat is the
    reported time (the least disturbed one), the median is kept as a check.
    ``None`` entries, and functions that raise, yield ``None``.
    """
    timers: dict[str, tuple[timeit.Timer, int]] = {}
    for name, fn in fns.items():
        if fn is None:
            continue
        try:
            fn()
            fn()
            timer = timeit.Timer(fn)
            timers[name] = (timer, _calibrate(timer, repeat_seconds))
        except Exception as exc:  # noqa: BLE001 - one broken op must not hide the rest
            print(f"  ! {name}: measurement failed: {type(exc).__name__}: {exc}", file=sys.stderr)
    samples: dict[str, list[float]] = {name: [] for name in timers}
    for _ in range(repeats):
        for name, (timer, number) in timers.items():
            samples[name].append(timer.timeit(number) / number)
    out: dict[str, Timing | None] = {name: None for name in fns}
    for name, per_call in samples.items():
        out[name] = Timing(best=min(per_call), median=statistics.median(per_call), number=timers[name][1])
    return out


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "missing"


# --------------------------------------------------------------------------
# Peers
# --------------------------------------------------------------------------


class Peers:
    """Imports the optional peers and records why one is unavailable."""

    def __init__(self) -> None:
        self.jax: Any = None
        self.jnp: Any = None
        self.jaxlie: Any = None
        self.gtsam: Any = None
        self.missing: dict[str, str] = {}
        try:
            import jax

            # x64 must be switched on before the first array is created,
            # otherwise jaxlie would silently run in float32.
            jax.config.update("jax_enable_x64", True)
            jax.config.update("jax_platforms", "cpu")
            import jax.numpy as jnp
            import jaxlie

            self.jax, self.jnp, self.jaxlie = jax, jnp, jaxlie
        except Exception as exc:  # noqa: BLE001 - any failure means "peer missing"
            self.missing["jaxlie"] = f"{type(exc).__name__}: {exc}"
        try:
            import gtsam

            self.gtsam = gtsam
        except Exception as exc:  # noqa: BLE001
            self.missing["gtsam"] = f"{type(exc).__name__}: {exc}"


def _load_ours() -> tuple[Any, str | None]:
    try:
        import lie_estimation

        # A half-written checkout (no __init__.py yet) imports as an empty
        # namespace package; treat it as missing rather than crash later.
        for name in ("SE2", "SE3"):
            if not hasattr(lie_estimation, name):
                return None, f"lie_estimation has no {name} (loaded from {list(lie_estimation.__path__)})"
        return lie_estimation, None
    except Exception as exc:  # noqa: BLE001
        return None, f"{type(exc).__name__}: {exc}"


# --------------------------------------------------------------------------
# Inputs (shared by all implementations so each sees equivalent data)
# --------------------------------------------------------------------------


@dataclass
class Inputs:
    """Random tangents and points; group elements are Exp of the tangents."""

    tau3: np.ndarray
    sigma3: np.ndarray
    pts3: np.ndarray
    tau2: np.ndarray
    sigma2: np.ndarray
    pts2: np.ndarray


def make_inputs(n: int, seed: int) -> Inputs:
    rng = np.random.default_rng(seed)
    # Rotation angles of order 1 rad keep every op on its generic (non-Taylor)
    # branch, which is the common case in estimation.
    return Inputs(
        tau3=rng.normal(size=(n, 6)),
        sigma3=rng.normal(size=(n, 6)),
        pts3=rng.normal(size=(n, 3)),
        tau2=rng.normal(size=(n, 3)),
        sigma2=rng.normal(size=(n, 3)),
        pts2=rng.normal(size=(n, 2)),
    )


# --------------------------------------------------------------------------
# Function tables: name -> (zero-argument callable)
# --------------------------------------------------------------------------


def ours_calls(lie: Any, group: str, inp: Inputs, index: int | slice) -> dict[str, Callable[[], object]]:
    """Our library on numpy inputs; group objects are built before timing."""
    G = getattr(lie, group)
    if group == "SE3":
        tau, sigma, pts = inp.tau3[index], inp.sigma3[index], inp.pts3[index]
    else:
        tau, sigma, pts = inp.tau2[index], inp.sigma2[index], inp.pts2[index]
    tau = np.ascontiguousarray(tau)
    pts = np.ascontiguousarray(pts)
    X = G.exp(tau)
    Y = G.exp(np.ascontiguousarray(sigma))
    calls: dict[str, Callable[[], object]] = {
        "exp": lambda: G.exp(tau),
        "log": lambda: X.log(),
        "compose": lambda: X.compose(Y),
        "inverse": lambda: X.inverse(),
        "act": lambda: X.act(pts),
    }
    if group == "SE3":
        calls["adjoint"] = lambda: X.adjoint()
        calls["jr"] = lambda: G.jr(tau)
        calls["jr_inv"] = lambda: G.jr_inv(tau)
    return calls


class JaxlieFns:
    """Jitted jaxlie functions, compiled once and reused for every shape.

    ``arr`` functions take and return raw arrays (parameters or matrices) and
    serve as the batched peer and as single-element variant (b); ``obj``
    functions take and return jaxlie group objects, single-element variant (a),
    which is what our API does.
    """

    def __init__(self, peers: Peers) -> None:
        jax, jnp, jaxlie = peers.jax, peers.jnp, peers.jaxlie
        self.jax, self.jnp, self.jaxlie = jax, jnp, jaxlie
        SE3, SE2 = jaxlie.SE3, jaxlie.SE2
        self.arr: dict[str, dict[str, Callable[..., Any]]] = {
            "SE3": {
                "exp": jax.jit(lambda t: SE3.exp(t).wxyz_xyz),
                "log": jax.jit(lambda p: SE3(p).log()),
                "compose": jax.jit(lambda p, q: (SE3(p) @ SE3(q)).wxyz_xyz),
                "inverse": jax.jit(lambda p: SE3(p).inverse().wxyz_xyz),
                "act": jax.jit(lambda p, x: SE3(p).apply(x)),
                "adjoint": jax.jit(lambda p: SE3(p).adjoint()),
                "jr": jax.jit(jax.vmap(self._jr_autodiff)),
                # jlog is Jr^-1 at Log(X); fed Exp(tau) it is the closed-form
                # counterpart of our jr_inv(tau), shown for information only.
                "jr_inv": jax.jit(lambda t: SE3.exp(t).jlog()),
            },
            "SE2": {
                "exp": jax.jit(lambda t: SE2.exp(t).unit_complex_xy),
                "log": jax.jit(lambda p: SE2(p).log()),
                "compose": jax.jit(lambda p, q: (SE2(p) @ SE2(q)).unit_complex_xy),
                "inverse": jax.jit(lambda p: SE2(p).inverse().unit_complex_xy),
                "act": jax.jit(lambda p, x: SE2(p).apply(x)),
            },
        }
        self.obj: dict[str, dict[str, Callable[..., Any]]] = {}
        for name, G in (("SE3", SE3), ("SE2", SE2)):
            self.obj[name] = {
                "exp": jax.jit(G.exp),
                "log": jax.jit(lambda X: X.log()),
                "compose": jax.jit(lambda X, Y: X @ Y),
                "inverse": jax.jit(lambda X: X.inverse()),
                "act": jax.jit(lambda X, x: X.apply(x)),
            }

    def _jr_autodiff(self, tau: Any) -> Any:
        """Jr(tau) as the Jacobian of Log(Exp(tau)^-1 Exp(tau + d)) at d = 0.

        jaxlie 1.5.0 has no closed-form right Jacobian of Exp (its ``jlog`` is
        the inverse of it, evaluated at Log(X)), so forward-mode autodiff is
        the way a jaxlie user would get Jr.
        """
        SE3 = self.jaxlie.SE3
        jnp = self.jnp
        base_inv = SE3.exp(tau).inverse()
        return self.jax.jacfwd(lambda d: (base_inv @ SE3.exp(tau + d)).log())(jnp.zeros(6))

    def calls(self, group: str, inp: Inputs, index: int | slice, variant: str) -> dict[str, Callable[[], object]]:
        jax, jnp, jaxlie = self.jax, self.jnp, self.jaxlie
        if group == "SE3":
            tau, sigma, pts = inp.tau3[index], inp.sigma3[index], inp.pts3[index]
            G = jaxlie.SE3
        else:
            tau, sigma, pts = inp.tau2[index], inp.sigma2[index], inp.pts2[index]
            G = jaxlie.SE2
        # Everything is put on the device and materialised before timing so
        # only the jitted call itself is measured.
        tau_d = jax.device_put(jnp.asarray(tau))
        pts_d = jax.device_put(jnp.asarray(pts))
        p_d = jax.block_until_ready(self.arr[group]["exp"](tau_d))
        q_d = jax.block_until_ready(self.arr[group]["exp"](jax.device_put(jnp.asarray(sigma))))
        block = jax.block_until_ready
        if variant == "arr":
            f = self.arr[group]
            calls: dict[str, Callable[[], object]] = {
                "exp": lambda: block(f["exp"](tau_d)),
                "log": lambda: block(f["log"](p_d)),
                "compose": lambda: block(f["compose"](p_d, q_d)),
                "inverse": lambda: block(f["inverse"](p_d)),
                "act": lambda: block(f["act"](p_d, pts_d)),
            }
            if group == "SE3":
                calls["adjoint"] = lambda: block(f["adjoint"](p_d))
                calls["jr"] = lambda: block(f["jr"](tau_d))
                calls["jr_inv"] = lambda: block(f["jr_inv"](tau_d))
            return calls
        f = self.obj[group]
        X = G(p_d)
        Y = G(q_d)
        return {
            "exp": lambda: block(f["exp"](tau_d)),
            "log": lambda: block(f["log"](X)),
            "compose": lambda: block(f["compose"](X, Y)),
            "inverse": lambda: block(f["inverse"](X)),
            "act": lambda: block(f["act"](X, pts_d)),
        }


def gtsam_calls(gtsam: Any, group: str, inp: Inputs, index: int) -> dict[str, Callable[[], object]]:
    """GTSAM on one element; Pose3 tangents are reordered to rotation first."""
    if group == "SE3":
        G = gtsam.Pose3
        tau = np.ascontiguousarray(np.concatenate([inp.tau3[index, 3:], inp.tau3[index, :3]]))
        sigma = np.ascontiguousarray(np.concatenate([inp.sigma3[index, 3:], inp.sigma3[index, :3]]))
        pt = np.ascontiguousarray(inp.pts3[index])
    else:
        G = gtsam.Pose2
        tau = np.ascontiguousarray(inp.tau2[index])
        sigma = np.ascontiguousarray(inp.sigma2[index])
        pt = np.ascontiguousarray(inp.pts2[index])
    P = G.Expmap(tau)
    Q = G.Expmap(sigma)
    return {
        "exp": lambda: G.Expmap(tau),
        "log": lambda: G.Logmap(P),
        "compose": lambda: P.compose(Q),
        "inverse": lambda: P.inverse(),
        "act": lambda: P.transformFrom(pt),
    }


# --------------------------------------------------------------------------
# Cross-checks: a timing is meaningless if the two sides compute different
# things, so results are compared once on a few elements before timing.
# --------------------------------------------------------------------------


def cross_check(lie: Any, jl: JaxlieFns, inp: Inputs) -> list[str]:
    problems: list[str] = []
    k = slice(0, 64)
    for group in ("SE3", "SE2"):
        ours = ours_calls(lie, group, inp, k)
        theirs = jl.calls(group, inp, k, "arr")
        for op in ours:
            if op not in theirs:
                continue
            try:
                a = ours[op]()
                a = np.asarray(a.params if hasattr(a, "params") else a)
                b = np.asarray(theirs[op]())
                if op in ("exp", "compose", "inverse"):
                    b = _jaxlie_params_to_ours(group, b)
                    # q and -q are the same rotation.
                    if group == "SE3":
                        sign = np.sign(np.sum(a[..., 3:] * b[..., 3:], axis=-1, keepdims=True))
                        b = np.concatenate([b[..., :3], b[..., 3:] * sign], axis=-1)
                if op == "jr_inv":
                    # jlog is evaluated at Log(Exp(tau)), which wraps angles
                    # beyond pi, so only tangents with |theta| < pi compare.
                    keep = np.linalg.norm(inp.tau3[k, 3:], axis=-1) < np.pi - 1e-3
                    a, b = a[keep], b[keep]
                err = float(np.max(np.abs(a - b)))
                if not err < 1e-6:
                    problems.append(f"{group}.{op}: ours and jaxlie differ by {err:.2e}")
            except Exception as exc:  # noqa: BLE001
                problems.append(f"{group}.{op}: cross-check failed: {type(exc).__name__}: {exc}")
    return problems


def _jaxlie_params_to_ours(group: str, p: np.ndarray) -> np.ndarray:
    if group == "SE3":
        # jaxlie stores (qw, qx, qy, qz, x, y, z); ours (x, y, z, qx, qy, qz, qw).
        return np.concatenate([p[..., 4:7], p[..., 1:4], p[..., 0:1]], axis=-1)
    # jaxlie stores (cos, sin, x, y); ours (x, y, cos, sin).
    return np.concatenate([p[..., 2:4], p[..., 0:2]], axis=-1)


# --------------------------------------------------------------------------
# The three sections
# --------------------------------------------------------------------------


def bench_batched(lie: Any, jl: JaxlieFns | None, inp: Inputs) -> list[Row]:
    rows: list[Row] = []
    n = inp.tau3.shape[0]
    for group, ops in BATCH_OPS.items():
        ours = ours_calls(lie, group, inp, slice(None)) if lie is not None else {}
        theirs = jl.calls(group, inp, slice(None), "arr") if jl is not None else {}
        extra_ops = ("jr_inv",) if group == "SE3" else ()
        for op in ops + extra_ops:
            t = measure_together({"ours": ours.get(op), "peer": theirs.get(op)}, BATCH_REPEAT_SECONDS)
            t_ours, t_peer = t["ours"], t["peer"]
            note = ""
            target: float | None = TARGET_BATCH_VS_JAXLIE
            peer = "jaxlie"
            if op == "jr":
                peer = "jaxlie jacfwd"
                note = "jaxlie has no closed-form Jr: vmap(jacfwd(Log(Exp(t)^-1 Exp(t+d)))) at d=0"
            elif op == "jr_inv":
                peer = "jaxlie jlog"
                target = None
                note = "info only: ours jr_inv(t) vs jaxlie SE3.exp(t).jlog() (closed-form Jr^-1)"
            rows.append(
                Row(
                    section=f"batched, N={n}, time per element",
                    op=f"{group} {op}",
                    unit="ns",
                    ours=_scaled(t_ours, 1e9 / n, "best"),
                    ours_median=_scaled(t_ours, 1e9 / n, "median"),
                    peer=peer,
                    peer_time=_scaled(t_peer, 1e9 / n, "best"),
                    peer_median=_scaled(t_peer, 1e9 / n, "median"),
                    target=target,
                    note=note,
                )
            )
    return rows


def bench_single(lie: Any, jl: JaxlieFns | None, gtsam: Any, inp: Inputs) -> list[Row]:
    rows: list[Row] = []
    index = 0
    for group in ("SE3", "SE2"):
        ours = ours_calls(lie, group, inp, index) if lie is not None else {}
        obj = jl.calls(group, inp, index, "obj") if jl is not None else {}
        arr = jl.calls(group, inp, index, "arr") if jl is not None else {}
        gts = gtsam_calls(gtsam, group, inp, index) if gtsam is not None else {}
        for op in SINGLE_OPS:
            t = measure_together(
                {"ours": ours.get(op), "obj": obj.get(op), "arr": arr.get(op), "gtsam": gts.get(op)},
                SINGLE_REPEAT_SECONDS,
            )
            t_ours, t_obj, t_arr, t_gts = t["ours"], t["obj"], t["arr"], t["gtsam"]
            # the same op, timed once, against each peer
            ours_fields = dict(section="single element, time per call", op=f"{group} {op}", unit="us",
                               ours=_scaled(t_ours, 1e6, "best"), ours_median=_scaled(t_ours, 1e6, "median"))
            rows.append(
                Row(
                    **ours_fields,
                    peer="jaxlie (a) obj",
                    peer_time=_scaled(t_obj, 1e6, "best"),
                    peer_median=_scaled(t_obj, 1e6, "median"),
                    peer_alt=_scaled(t_arr, 1e6, "best"),
                    peer_alt_label="jaxlie (b) array out",
                    target=TARGET_SINGLE_VS_JAXLIE,
                )
            )
            rows.append(
                Row(
                    **ours_fields,
                    peer="gtsam",
                    peer_time=_scaled(t_gts, 1e6, "best"),
                    peer_median=_scaled(t_gts, 1e6, "median"),
                    target=TARGET_SINGLE_VS_GTSAM,
                )
            )
    return rows


def bench_se23(lie: Any, n: int = N_BATCH, seed: int = 3) -> list[Row]:
    """SE23 batched and single-element ops against the naive numpy baseline of ``se23_cases`` (info, no target)."""
    if lie is None or not hasattr(lie, "SE23"):
        return []
    rows: list[Row] = []
    for index, ops, section, unit, factor in (
        (slice(None), se23_cases.OPS, f"SE23 batched, N={n}, time per element", "ns", 1e9 / n),
        (0, se23_cases.SINGLE_OPS, "SE23 single element, time per call", "us", 1e6),
    ):
        ours, naive = se23_cases.calls(lie, n, seed, index)
        for op in ops:
            t = measure_together({"ours": ours[op], "peer": naive[op]},
                                 BATCH_REPEAT_SECONDS if unit == "ns" else SINGLE_REPEAT_SECONDS)
            rows.append(Row(section=section, op=f"SE23 {op}", unit=unit, ours=_scaled(t["ours"], factor, "best"),
                            ours_median=_scaled(t["ours"], factor, "median"), peer="naive numpy",
                            peer_time=_scaled(t["peer"], factor, "best"),
                            peer_median=_scaled(t["peer"], factor, "median"), target=None,
                            note="5x5 matrices, Rodrigues, @ (bench/se23_cases.py)"))
    return rows


def bench_memory(lie: Any, n: int = N_MEMORY, seed: int = 1) -> list[Row]:
    if lie is None:
        return []
    rng = np.random.default_rng(seed)
    tau = rng.normal(size=(n, 6))
    # A small call first so lazy imports and caches are not counted.
    lie.SE3.exp(tau[:8])
    gc.collect()
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        out = lie.SE3.exp(tau)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    in_bytes = tau.nbytes
    out_bytes = n * 7 * 8
    actual_out = int(np.asarray(out.params).nbytes)
    del out
    return [
        Row(
            section=f"peak memory, SE3 exp on N={n} (tracemalloc)",
            op="SE3 exp peak",
            unit="MB",
            ours=peak / 1e6,
            peer="in+out",
            peer_time=(in_bytes + out_bytes) / 1e6,
            target=TARGET_MEMORY,
            note=f"in {in_bytes / 1e6:.0f} MB + out {out_bytes / 1e6:.0f} MB; peak includes the output",
            extra={"peak_bytes": peak, "in_bytes": in_bytes, "out_bytes": out_bytes, "out_params_nbytes": actual_out},
        )
    ]


def _scaled(t: Timing | None, factor: float, which: str) -> float | None:
    if t is None:
        return None
    return getattr(t, which) * factor


# --------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------


def _fmt(x: float | None, unit: str = "") -> str:
    if x is None:
        return "n/a"
    if x >= 100:
        s = f"{x:.0f}"
    elif x >= 10:
        s = f"{x:.1f}"
    else:
        s = f"{x:.2f}"
    return f"{s} {unit}".rstrip()


def format_table(rows: list[Row]) -> str:
    headers = ["op", "ours", "peer", "peer time", "ratio", "target", "result", "notes"]
    lines: list[list[str]] = []
    section_of_line: list[str] = []
    for r in rows:
        notes = r.note
        if r.peer_alt is not None or r.peer_alt_label:
            alt = f"{r.peer_alt_label}: {_fmt(r.peer_alt, r.unit)}"
            if r.ours is not None and r.peer_alt:
                alt += f" (ratio {r.ours / r.peer_alt:.2f})"
            notes = f"{alt}; {notes}" if notes else alt
        met = r.met
        result = "n/a" if met is None else ("met" if met else "NOT MET")
        if r.target is None:
            result = "info"
        lines.append(
            [
                r.op,
                _fmt(r.ours, r.unit),
                r.peer,
                _fmt(r.peer_time, r.unit),
                "n/a" if r.ratio is None else f"{r.ratio:.2f}x",
                "-" if r.target is None else f"<= {r.target:g}x",
                result,
                notes,
            ]
        )
        section_of_line.append(r.section)
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(headers)]
    widths[-1] = len(headers[-1])  # the notes column is free-form, do not pad

    def render(cells: list[str]) -> str:
        return " | ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()

    out = [render(headers), "-+-".join("-" * w for w in widths)]
    current = None
    for line, section in zip(lines, section_of_line):
        if section != current:
            out.append(f"[{section}]")
            current = section
        out.append(render(line))
    return "\n".join(out)


def header_line(peers: Peers) -> str:
    versions = ", ".join(
        f"{name} {_version(name)}" + (" (NOT IMPORTABLE)" if name in peers.missing else "")
        for name in ("numpy", "jax", "jaxlib", "jaxlie", "gtsam")
    )
    return (
        f"Lie bench | {versions} | python {platform.python_version()} | "
        f"CPU: {_cpu_model()} ({_usable_cores()} of {os.cpu_count()} logical cores usable) | load avg {_load():.2f}"
    )


def _usable_cores() -> int:
    # XLA spreads large batched kernels over every core it may use while numpy
    # stays on one, so the batched ratios depend on this number.
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def run(*, write_json: bool = True, quiet: bool = False) -> dict[str, Any]:
    """Run all sections, print the table, write ``bench/results/lie.json``.

    Returns the JSON-able result dict; ``summary`` counts met and unmet
    targets so the caller can print an overall verdict.
    """

    def say(msg: str) -> None:
        if not quiet:
            print(msg, flush=True)

    peers = Peers()
    lie, lie_error = _load_ours()
    for name, why in peers.missing.items():
        say(f"PEER MISSING: {name} is not importable ({why}); its columns are n/a, ours is still measured.")
    if lie_error is not None:
        say(f"OURS MISSING: lie_estimation is not importable ({lie_error}); only peers are measured.")

    load_at_start = _load()
    if load_at_start > 0.5 * (os.cpu_count() or 1):
        say(
            f"NOTE: 1-min load average is {load_at_start:.2f} on {os.cpu_count()} cores: other processes compete "
            "for the CPU, absolute times are inflated and ratios noisier than on an idle machine."
        )

    jl = JaxlieFns(peers) if peers.jaxlie is not None else None
    inp = make_inputs(N_BATCH, seed=0)

    problems: list[str] = []
    if lie is not None and jl is not None:
        say("cross-checking ours against jaxlie on 64 elements ...")
        problems = cross_check(lie, jl, inp)
        for p in problems:
            say(f"  WARNING: {p}")

    say(f"batched ops on N={N_BATCH} ...")
    rows = bench_batched(lie, jl, inp)
    say("single-element ops ...")
    rows += bench_single(lie, jl, peers.gtsam, inp)
    if lie is not None and hasattr(lie, "SE23"):
        se23_problems = se23_cases.cross_check(lie)
        for p in se23_problems:
            say(f"  WARNING: {p}")
        problems += se23_problems
    say(f"SE23 against a naive numpy baseline, N={N_BATCH} and single ...")
    rows += bench_se23(lie)
    say(f"peak memory of SE3 exp on N={N_MEMORY} ...")
    rows += bench_memory(lie)

    header = header_line(peers)
    table = format_table(rows)
    say("")
    say(header)
    say(table)

    counted = [r for r in rows if r.target is not None]
    met = sum(1 for r in counted if r.met is True)
    not_met = [r for r in counted if r.met is False]
    unknown = sum(1 for r in counted if r.met is None)
    summary = {"met": met, "not_met": len(not_met), "not_measured": unknown, "total": len(counted)}
    say("")
    say(
        f"Lie targets: {met}/{len(counted)} met, {len(not_met)} NOT MET"
        + (f", {unknown} not measured (peer or ours missing)" if unknown else "")
    )
    if not_met:
        say("  not met: " + ", ".join(f"{r.op} vs {r.peer} ({r.ratio:.2f}x > {r.target:g}x)" for r in not_met))

    result = {
        "header": header,
        "versions": {name: _version(name) for name in ("numpy", "jax", "jaxlib", "jaxlie", "gtsam")},
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cores": _usable_cores(),
        "load_average_at_start": load_at_start,
        "load_average_at_end": _load(),
        "missing": {**peers.missing, **({"lie_estimation": lie_error} if lie_error else {})},
        "cross_check_problems": problems,
        "summary": summary,
        "rows": [
            {**asdict(r), "ratio": r.ratio, "met": r.met}
            for r in rows
        ],
    }
    if write_json:
        RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
        RESULTS_PATH.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        say(f"results written to {RESULTS_PATH}")
    return result


# --------------------------------------------------------------------------
# Profiling of failing single-element ops (for whoever optimises the library)
# --------------------------------------------------------------------------


def profile_ops(ops: list[str], calls: int = 10_000, batch_calls: int = 20, top: int = 15) -> None:
    """Print cProfiles of our ops: single-element and/or batched calls.

    ``ops`` are names like ``"SE3 exp"`` (both modes) or ``"SE3 exp single"``
    / ``"SE3 exp batched"``; an empty list profiles, in the mode that missed,
    every op that missed a target in ``bench/results/lie.json``. Single mode
    runs ``calls`` calls on one element, batched mode ``batch_calls`` calls on
    N = 100 000 elements (where the numpy kernels dominate, so look at which
    library functions own the time).
    """
    lie, err = _load_ours()
    if lie is None:
        print(f"lie_estimation not importable: {err}")
        return
    wanted: list[tuple[str, str, str]] = []
    if not ops and RESULTS_PATH.exists():
        data = json.loads(RESULTS_PATH.read_text(encoding="utf-8"))
        for r in data["rows"]:
            if r["met"] is False and r["unit"] in ("us", "ns"):
                group, op = r["op"].split()
                item = (group, op, "single" if r["unit"] == "us" else "batched")
                if item not in wanted:
                    wanted.append(item)
    for name in ops:
        parts = name.split()
        modes = [parts[2]] if len(parts) > 2 else ["single", "batched"]
        wanted += [(parts[0], parts[1], m) for m in modes]
    single_inp = make_inputs(16, seed=0)
    batch_inp = make_inputs(N_BATCH, seed=0) if any(m == "batched" for _, _, m in wanted) else None
    for group, op, mode in wanted:
        if mode == "single":
            fn, n = ours_calls(lie, group, single_inp, 0).get(op), calls
        else:
            fn, n = ours_calls(lie, group, batch_inp, slice(None)).get(op), batch_calls
        if fn is None:
            print(f"===== {group} {op}: not a benchmarked op =====")
            continue
        fn()
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(n):
            fn()
        prof.disable()
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
        what = "single-element calls" if mode == "single" else f"batched calls, N={N_BATCH}"
        print(f"===== {group} {op}: {n} {what} =====")
        print(buf.getvalue())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--profile",
        nargs="*",
        metavar="OP",
        help='cProfile ops such as "SE3 exp" or "SE3 exp batched" (default: the ops that missed a target last run)',
    )
    args = parser.parse_args(argv)
    if args.profile is not None:
        profile_ops(args.profile)
        return 0
    run()
    return 0


if __name__ == "__main__":
    _root = Path(__file__).resolve().parent.parent
    try:
        import lie_estimation  # noqa: F401
    except ImportError:
        sys.path.insert(0, str(_root))
    sys.exit(main())
