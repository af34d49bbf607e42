"""Gauss-Newton and Levenberg-Marquardt on a :class:`~lie_estimation.smoothing.graph.Graph` (paper eqs. 109-110).

Each iteration linearises every factor batch in one call (whitened residuals L·r and Jacobians L·J, robust
reweighting), accumulates the normal equations H = JᵀJ, g = Jᵀr block by block with numpy, and scatters the blocks
into a sparse matrix whose pattern is computed once (``np.bincount`` on precomputed slots, no Python loop over
factors). The step solves (H + λD)·δx = −g with a sparse LDLᵀ (QDLDL, from the OSQP project; AMD ordering and
elimination tree computed once, numeric refactorisation afterwards), or, when the ``qdldl`` package is not
installed (a ROS install from apt), scipy's SuperLU with a minimum-degree ordering of H; then X ← X ⊕ δx per group
(eq. 110).

The cost is F(X) = ½ Σ ρ(‖L·r‖²), GTSAM's convention, so its tolerances carry over; χ² = Σ rᵀΩr is reported too.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Hashable, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .graph import Graph

__all__ = ["SolverOptions", "IterationRecord", "SolverResult", "optimize", "marginal_covariances", "Linearization"]


@dataclasses.dataclass
class SolverOptions:
    """Stopping rule and damping.

    method: ``"lm"`` (Levenberg-Marquardt) or ``"gn"`` (Gauss-Newton).
    max_iterations: outer iterations (linearisations).
    relative_tolerance, absolute_tolerance: stop when the cost decreases by less than this fraction / amount
        (GTSAM's relativeErrorTol / absoluteErrorTol, same defaults).
    step_tolerance: stop when ‖δx‖ < this (0 disables).
    lambda_initial, lambda_factor, lambda_max: LM damping schedule (GTSAM's defaults); D = I, or diag(H) with
        ``diagonal_damping``.
    linear_solver: ``"auto"`` (QDLDL's sparse LDLᵀ if the ``qdldl`` package is importable, else scipy's
        SuperLU), ``"qdldl"`` or ``"superlu"``.
    """

    method: str = "lm"
    max_iterations: int = 100
    relative_tolerance: float = 1e-5
    absolute_tolerance: float = 1e-5
    step_tolerance: float = 0.0
    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_max: float = 1e5
    diagonal_damping: bool = False
    linear_solver: str = "auto"

    def __post_init__(self) -> None:
        if self.method not in ("lm", "gn"):
            raise ValueError(f"method must be 'lm' or 'gn', got {self.method!r}")
        if self.linear_solver not in ("auto", "qdldl", "superlu"):
            raise ValueError(f"linear_solver must be auto, qdldl or superlu, got {self.linear_solver!r}")
        if int(self.max_iterations) < 0:
            raise ValueError("max_iterations must be >= 0")


@dataclasses.dataclass
class IterationRecord:
    """One outer iteration: cost and χ² after it, ‖δx‖ of the accepted step, λ used, LM tries, wall time (s)."""

    iteration: int
    cost: float
    chi2: float
    step_norm: float
    lam: float
    tries: int
    time: float

    def line(self) -> str:
        lam = f"{self.lam:9.2e}" if self.lam > 0 else "        -"
        return (f"iter {self.iteration:3d}  cost {self.cost:14.6e}  chi2 {self.chi2:14.6e}  |dx| {self.step_norm:10.3e}"
                f"  lambda {lam}  tries {self.tries:2d}  time {self.time:7.3f} s")


@dataclasses.dataclass
class SolverResult:
    """The outcome: final values (also written into the graph), the report, why it stopped.

    ``failed`` is set when the linear system could not be solved (Gauss-Newton on a singular system): the values
    are then those of the last accepted iteration, not a solution, and ``reason`` says why.
    """

    values: dict
    initial_cost: float
    initial_chi2: float
    cost: float
    chi2: float
    iterations: list
    converged: bool
    reason: str
    time: float
    linear_solver: str
    failed: bool = False

    def report(self) -> str:
        """GTSAM-verbose-like text: the initial cost, one line per iteration, the stop reason."""
        lines = [f"initial      cost {self.initial_cost:14.6e}  chi2 {self.initial_chi2:14.6e}"]
        lines += [r.line() for r in self.iterations]
        lines.append(f"{'converged' if self.converged else 'stopped'}: {self.reason}; "
                     f"{len(self.iterations)} iterations, {self.time:.3f} s, final chi2 {self.chi2:.6e}")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------------
# The linear system
# ----------------------------------------------------------------------------------------------------------------
class _QDLDL:
    """Sparse LDLᵀ of the damped normal equations with QDLDL (the OSQP project's factorisation, AMD ordering).

    H + λD is symmetric positive definite for LM (and for GN on a graph with its gauge fixed), so LDLᵀ without
    pivoting is a Cholesky factorisation in another form. The AMD ordering and the elimination tree depend only on
    the pattern of H, which the :class:`Linearization` fixes once (every slot kept, zeros included), so they are
    computed by the first factorisation and every later one is ``update`` (numeric phase only).
    """

    name = "qdldl"

    def __init__(self, lin: "Linearization") -> None:
        import qdldl

        self._qdldl = qdldl
        self._lin = lin
        self._indptr, self._indices = lin.upper_csc_pattern()
        self._solver: Any = None

    def factor(self, data: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """Factor H given as its values in :class:`Linearization` slot order; returns x = solve(b) for b (n,) or
        (n, k), valid until the next call (the factorisation is updated in place). A zero pivot (H singular:
        Gauss-Newton without a gauge) raises RuntimeError, which the LM loop answers with more damping."""
        n = self._lin.n
        U = sp.csc_matrix((self._lin.upper(data), self._indices, self._indptr), shape=(n, n))
        if self._solver is None:
            self._solver = self._qdldl.Solver(U, upper=True)
        else:
            self._solver.update(U, upper=True)
        solver = self._solver

        def solve(b: np.ndarray) -> np.ndarray:
            b = np.asarray(b, dtype=np.float64)
            if b.ndim == 1:
                return solver.solve(b)
            return np.column_stack([solver.solve(np.ascontiguousarray(b[:, j])) for j in range(b.shape[1])])

        return solve


class _SuperLU:
    """Fallback when qdldl is not importable (e.g. a ROS install from apt): scipy's SuperLU, symmetric mode (no
    pivoting off the diagonal), with a minimum-degree ordering of H. An LU, not a Cholesky: it does not use the
    symmetry to halve the work, but its supernodes make it the faster of the two on sphere2500 (docs/smoothing.md)."""

    name = "superlu"

    def __init__(self, lin: "Linearization") -> None:
        self._lin = lin

    def factor(self, data: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """Factor H given as its values in :class:`Linearization` slot order; returns x = solve(b)."""
        lu = spla.splu(self._lin.matrix(data), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
        return lu.solve


def _make_linear_solver(name: str, lin: "Linearization") -> Any:
    if name in ("auto", "qdldl"):
        try:
            return _QDLDL(lin)
        except ImportError:
            if name == "qdldl":
                raise ImportError("linear_solver='qdldl' needs the qdldl package (pip install qdldl)") from None
    return _SuperLU(lin)


class Linearization:
    """The sparsity pattern of H for a graph, computed once, and the per-iteration assembly."""

    def __init__(self, graph: Graph) -> None:
        self.graph = graph
        self.cols: dict[type, np.ndarray] = {}
        n = 0
        for g in graph.groups:
            free = ~graph.fixed_mask(g)
            c = np.full(graph.count(g), -1, dtype=np.int64)
            c[free] = n + g.DoF * np.arange(int(free.sum()))
            n += g.DoF * int(free.sum())
            self.cols[g] = c
        self.n = n
        rows_all, cols_all = [np.arange(n)], [np.arange(n)]  # the diagonal always, so that damping has a slot
        self._blocks = []  # per batch: list of (a, b, mask) in the order their values are concatenated
        self._grad = []
        for k, batch in enumerate(graph.factors):
            args = graph.arguments(k)
            starts = [self.cols[g][idx] for g, idx in args]
            dofs = [g.DoF for g, _ in args]
            blocks = []
            for a in range(len(args)):
                for b in range(len(args)):
                    r = starts[a][:, None, None] + np.arange(dofs[a])[None, :, None]
                    c = starts[b][:, None, None] + np.arange(dofs[b])[None, None, :]
                    r, c = np.broadcast_arrays(r, c)
                    ok = (starts[a] >= 0) & (starts[b] >= 0)
                    if not ok.any():
                        continue
                    rows_all.append(r[ok].ravel())
                    cols_all.append(c[ok].ravel())
                    blocks.append((a, b, ok))
            self._blocks.append(blocks)
            grad = []
            for a in range(len(args)):
                ok = starts[a] >= 0
                grad.append((starts[a][ok][:, None] + np.arange(dofs[a])[None, :]).ravel())
            self._grad.append(grad)
        rows = np.concatenate(rows_all)
        cols = np.concatenate(cols_all)
        key = rows * max(n, 1) + cols
        uniq, self._slot = np.unique(key, return_inverse=True)
        self.nnz = len(uniq)
        r_u, c_u = uniq // max(n, 1), uniq % max(n, 1)
        # Sorted by (row, col): CSR order; H is symmetric, so the same arrays are its CSC transpose.
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.add.at(indptr, r_u + 1, 1)
        self.indptr = np.cumsum(indptr)
        self.indices = c_u.astype(np.int32)
        self.diag_slots = self._slot[:n]
        # The slots are sorted by (row, col); read as CSC (column = row, H being symmetric) the ones with
        # col <= row are the upper triangle, column by column with sorted row indices: what QDLDL takes.
        self._upper = c_u <= r_u
        up_ptr = np.zeros(n + 1, dtype=np.int64)
        np.add.at(up_ptr, r_u[self._upper] + 1, 1)
        self._upper_indptr = np.cumsum(up_ptr)
        self._upper_indices = c_u[self._upper].astype(np.int64)

    def upper_csc_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """(indptr, indices) of the upper triangle of H in CSC form, in the order of :meth:`upper`'s data."""
        return self._upper_indptr, self._upper_indices

    def pattern(self) -> sp.csc_matrix:
        return sp.csc_matrix((np.ones(self.nnz), self.indices, self.indptr), shape=(self.n, self.n))

    def gather(self, values: dict, k: int) -> list:
        return [g._wrap(values[g][idx]) for g, idx in self.graph.arguments(k)]

    def cost(self, values: dict) -> tuple[float, float]:
        """(½ Σ ρ(s), Σ s) at parameter arrays ``values`` (group -> (N, params))."""
        cost = chi2 = 0.0
        for k, batch in enumerate(self.graph.factors):
            r = batch.evaluate(self.gather(values, k))
            rw = np.einsum("fij,fj->fi", batch.sqrt_info, r)
            s = np.einsum("fi,fi->f", rw, rw)
            chi2 += float(s.sum())
            cost += 0.5 * float((batch.loss.rho(s) if batch.loss is not None else s).sum())
        return cost, chi2

    def linearize(self, values: dict) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(H data in slot order, g, cost, χ²) at ``values``."""
        hvals = [np.zeros(self.n)]
        grad = np.zeros(self.n)
        cost = chi2 = 0.0
        for k, batch in enumerate(self.graph.factors):
            r, Js = batch.evaluate(self.gather(values, k), jacobians=True)
            L = batch.sqrt_info
            rw = np.einsum("fij,fj->fi", L, r)
            A = [L @ J for J in Js]
            s = np.einsum("fi,fi->f", rw, rw)
            chi2 += float(s.sum())
            if batch.loss is not None:
                cost += 0.5 * float(batch.loss.rho(s).sum())
                w = np.sqrt(batch.loss.weight(s))
                rw = rw * w[:, None]
                A = [Aa * w[:, None, None] for Aa in A]
            else:
                cost += 0.5 * float(s.sum())
            for a, b, ok in self._blocks[k]:
                Aa, Ab = (A[a], A[b]) if ok.all() else (A[a][ok], A[b][ok])
                hvals.append(np.einsum("fma,fmb->fab", Aa, Ab).ravel())
            args = self.graph.arguments(k)
            for a in range(len(args)):
                ok = self.cols[args[a][0]][args[a][1]] >= 0
                ga = np.einsum("fma,fm->fa", A[a][ok], rw[ok]).ravel()
                grad += np.bincount(self._grad[k][a], weights=ga, minlength=self.n)
        data = np.bincount(self._slot, weights=np.concatenate(hvals), minlength=self.nnz)
        return data, grad, cost, chi2

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def upper(self, data: np.ndarray) -> np.ndarray:
        """The upper-triangle values of H (slot-order ``data``), in :meth:`upper_csc_pattern` order."""
        return data[self._upper]

    def retract(self, values: dict, dx: np.ndarray) -> dict:
        out = {}
        for g, P in values.items():
            c = self.cols[g]
            free = c >= 0
            if not free.any():
                out[g] = P
                continue
            tau = np.zeros((len(P), g.DoF))
            tau[free] = dx[c[free][:, None] + np.arange(g.DoF)]
            new = np.array(g._wrap(P).rplus(tau).params)
            new[~free] = P[~free]
            out[g] = new
        return out


# ----------------------------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------------------------
def optimize(graph: Graph, options: Optional[SolverOptions] = None, callback: Optional[Callable] = None,
             **kw: Any) -> SolverResult:
    """Minimise the graph's cost from its current values; the solution is written back into the graph.

    ``kw`` overrides fields of ``options``; ``callback(record)`` is called after each iteration (e.g. to print).
    """
    opts = dataclasses.replace(options or SolverOptions(), **kw)
    t0 = time.perf_counter()
    lin = Linearization(graph)
    values = {g: np.array(graph.params(g)) for g in graph.groups}
    if lin.n == 0:
        cost, chi2 = lin.cost(values)
        return SolverResult(graph.values(), cost, chi2, cost, chi2, [], True, "no free variables", 0.0, "none")
    linsolver = _make_linear_solver(opts.linear_solver, lin)
    data, grad, cost, chi2 = lin.linearize(values)
    initial_cost, initial_chi2 = cost, chi2
    lam = opts.lambda_initial if opts.method == "lm" else 0.0
    records: list[IterationRecord] = []
    converged, failed, reason = False, False, "maximum iterations reached"
    diag = data[lin.diag_slots].copy()
    for it in range(1, opts.max_iterations + 1):
        tries = 0
        accepted = False
        while True:
            tries += 1
            d = data.copy()
            if opts.method == "lm":
                damp = lam * (np.maximum(diag, 1e-6) if opts.diagonal_damping else 1.0)
                d[lin.diag_slots] += damp
            try:
                solve = linsolver.factor(d)
                dx = -solve(grad)
                ok = bool(np.all(np.isfinite(dx)))
            except (RuntimeError, ArithmeticError, ValueError):
                ok = False
            if ok:
                new_values = lin.retract(values, dx)
                new_cost, new_chi2 = lin.cost(new_values)
            if opts.method == "gn":
                if not ok:
                    failed, reason = True, "singular system (Gauss-Newton); fix a gauge or use lm"
                    break
                accepted = True
                break
            if ok and new_cost <= cost:
                accepted = True
                lam = max(lam / opts.lambda_factor, 1e-12)
                break
            lam *= opts.lambda_factor
            if lam > opts.lambda_max:
                reason = "lambda exceeded its maximum (no decrease possible)"
                break
        if not accepted:
            # LM that cannot decrease the cost with any damping is at a (local) minimum
            converged = opts.method == "lm"
            break
        # not np.linalg.norm: BLAS threads a dot of this size, and on a loaded machine their hand-off costs ms
        step = float(np.sqrt(np.einsum("i,i->", dx, dx)))
        old_cost = cost
        values = new_values
        data, grad, cost, chi2 = lin.linearize(values)
        diag = data[lin.diag_slots].copy()
        rec = IterationRecord(it, cost, chi2, step, lam if opts.method == "lm" else 0.0, tries,
                              time.perf_counter() - t0)
        records.append(rec)
        if callback is not None:
            callback(rec)
        decrease = old_cost - cost
        if opts.step_tolerance > 0 and step < opts.step_tolerance:
            converged, reason = True, f"|dx| < {opts.step_tolerance:g}"
            break
        if cost <= 0.0:
            converged, reason = True, "zero cost"
            break
        if 0 <= decrease <= opts.absolute_tolerance:
            converged, reason = True, f"absolute cost decrease < {opts.absolute_tolerance:g}"
            break
        if 0 <= decrease <= opts.relative_tolerance * old_cost:
            converged, reason = True, f"relative cost decrease < {opts.relative_tolerance:g}"
            break
    graph.set_values(values)
    return SolverResult(graph.values(), initial_cost, initial_chi2, cost, chi2, records, converged, reason,
                        time.perf_counter() - t0, linsolver.name, failed)


def marginal_covariances(graph: Graph, keys: Sequence[Hashable], joint: bool = False,
                         linear_solver: str = "auto") -> Any:
    """Marginal covariances (in each variable's tangent, right/local perturbation) at the graph's current values:
    blocks of H⁻¹ for the chosen free variables. Returns {key: (DoF, DoF)}, or with ``joint`` the full
    (Σ DoF, Σ DoF) covariance of the keys in the given order. ``linear_solver`` as in :class:`SolverOptions`."""
    lin = Linearization(graph)
    values = {g: np.array(graph.params(g)) for g in graph.groups}
    data, _, _, _ = lin.linearize(values)
    cols, sizes = [], []
    for key in keys:
        g, i = graph.index(key)
        c = lin.cols[g][i]
        if c < 0:
            raise ValueError(f"variable {key!r} is fixed: it has no covariance")
        cols.extend(range(c, c + g.DoF))
        sizes.append(g.DoF)
    E = np.zeros((lin.n, len(cols)))
    E[cols, np.arange(len(cols))] = 1.0
    S = _make_linear_solver(linear_solver, lin).factor(data)(E)[cols]
    S = 0.5 * (S + S.T)
    if joint:
        return S
    out, o = {}, 0
    for key, d in zip(keys, sizes):
        out[key] = S[o:o + d, o:o + d]
        o += d
    return out
