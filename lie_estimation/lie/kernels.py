"""Evaluation machinery shared by every group: one formula, three back ends.

Each group writes its closed forms once, as *component kernels*: plain functions of the scalar components of their
arguments that use only arithmetic and the functions of a back end ``m`` (``m.sin``, ``m.guard``, ...). The same
kernel then runs

* on Python floats with the :mod:`math` module, for single elements, where a numpy ufunc call (~1 µs each) would
  dominate the cost, and
* on numpy arrays, one array per component, for batches, in cache-sized chunks so that the temporaries stay in
  cache and are recycled by the allocator instead of page-faulting fresh memory on every operation, and
* on Python floats with mpmath's sin, cos, tan, atan2 and exp (:data:`PORTABLE`, :func:`evaluate_portable`), where the
  last bits must not depend on the machine (the simulator's bags); the other two take those functions from numpy
  and libm, which choose their implementation by CPU feature.

Keeping a single formula per operation is what keeps the two paths comparable (the tests check that they agree)
and the code short.

The small-angle coefficient functions live here too. Each evaluates its closed form written without catastrophic
cancellation (1 - cos x is always 2 sin²(x/2)) and switches to a truncated series below a threshold chosen so that
both sides are accurate to a few ulp of the quantities they end up multiplying; ``test/test_precision.py`` checks
this against mpmath. They take the half-angle sine and cosine precomputed by the kernel, since sin/cos dominate the
cost of a batched call.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

__all__ = ["SCALAR", "VECTOR", "PORTABLE", "evaluate", "evaluate_portable", "block_form", "as_array", "as_matrix",
           "sincos_half", "sinc_half", "c_cos", "c_sin", "c_cot", "c_quint"]

CHUNK = 8192
"""Elements per chunk in batched evaluation (64 KiB per float64 temporary: stays in L2)."""

_NONE = object()


def _guard_scalar(x: float, small: bool, series: Callable, direct: Callable, e: Any = _NONE, *extra: Any) -> float:
    # Most guards pass one extra (all of those on the filter's hot path): a call without star-arguments takes
    # about half the time of the general form (~90 against ~180 ns here), and a filter step makes several.
    if extra:
        return series(x, e, *extra) if small else direct(x, e, *extra)
    if e is _NONE:
        return series(x) if small else direct(x)
    return series(x, e) if small else direct(x, e)


def _guard_vector(x: np.ndarray, small: np.ndarray, series: Callable, direct: Callable, *extra: Any) -> np.ndarray:
    if type(x) is not np.ndarray:  # a value shared by the whole batch (e.g. one tangent applied to N poses)
        return series(x, *extra) if small else direct(x, *extra)
    # The series is evaluated only where needed, and only if needed at all: random batches rarely hold tiny angles.
    if not np.any(small):
        return direct(x, *extra)
    # direct() may divide by the extras' small entries too; whatever it leaves there is overwritten below.
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.array(direct(np.where(small, 1.0, x), *extra), dtype=np.float64)
    out[small] = series(x[small], *(e[small] if np.ndim(e) else e for e in extra))
    return out


SCALAR = SimpleNamespace(
    sin=math.sin, cos=math.cos, tan=math.tan, sqrt=math.sqrt, atan2=math.atan2, abs=abs, copysign=math.copysign,
    guard=_guard_scalar, where=lambda c, a, b: a if c else b,
)
"""Back end for single elements: Python floats and the math module."""

VECTOR = SimpleNamespace(
    sin=np.sin, cos=np.cos, tan=np.tan, sqrt=np.sqrt, atan2=np.arctan2, abs=np.abs, copysign=np.copysign,
    guard=_guard_vector, where=np.where,
)
"""Back end for batches: one numpy array per component.

``guard(x, small, series, direct, *extra)`` returns ``series(x, *extra)`` where ``small`` holds and
``direct(x, *extra)`` elsewhere; in the vector back end ``direct`` sees 1.0 in place of the small entries of ``x``, so
it may divide by ``x`` freely, and ``series`` sees only the small entries of ``x`` and of the ``extra`` arrays.
"""


class _Portable(SimpleNamespace):
    """The PORTABLE back end; mpmath is imported on first use (the library itself needs numpy only)."""

    def __getattr__(self, name: str) -> Any:  # only reached before the first use
        from mpmath.libmp import from_float, mpf_atan2, mpf_cos_sin, mpf_exp, round_nearest, to_float

        def one(f: Callable) -> Callable[[float], float]:
            return lambda x: to_float(f(from_float(x), 53, round_nearest), rnd=round_nearest)

        def cos_sin(x: float) -> tuple[float, float]:
            c, s = mpf_cos_sin(from_float(x), 53, round_nearest)
            return to_float(c, rnd=round_nearest), to_float(s, rnd=round_nearest)

        self.__dict__.update(
            sin=one(lambda x, p, r: mpf_cos_sin(x, p, r, 2)), cos=one(lambda x, p, r: mpf_cos_sin(x, p, r, 1)),
            tan=one(lambda x, p, r: mpf_cos_sin(x, p, r, 3)), exp=one(mpf_exp), cos_sin=cos_sin,
            atan2=lambda y, x: to_float(mpf_atan2(from_float(y), from_float(x), 53, round_nearest),
                                        rnd=round_nearest),
        )
        return self.__dict__[name]


PORTABLE = _Portable(sqrt=math.sqrt, abs=abs, copysign=math.copysign, guard=_guard_scalar,
                     where=lambda c, a, b: a if c else b)
"""Back end for numbers that must not depend on the machine (the simulator's bags): Python floats, with sin, cos,
tan, atan2 and exp (plus ``cos_sin``) from mpmath's integer arithmetic, rounded to nearest.

The other back ends give different last bits on different CPUs: numpy picks its float64 tan, arctan2, sin, cos,
exp, log loops at import by CPU feature (SVML on AVX-512 machines: ``numpy.lib.introspect.opt_func_info``), and
glibc's libm, behind the math module, picks FMA or SSE2 builds of sin, cos, tan, atan, atan2, exp, log and pow
the same way. Arithmetic and sqrt are correctly rounded by IEEE 754 everywhere, so kernels that use only those
are portable on any back end. About 100 times slower than SCALAR.
"""


def evaluate_portable(kernel: Callable[..., tuple], *operands: Any) -> np.ndarray:
    """Run a component kernel element by element with :data:`PORTABLE`; operands broadcast as in :func:`evaluate`.

    Returns an array ``broadcast(leading shapes) + (k,)`` (``(k,)`` for single elements).
    """
    arrays = [np.asarray(o if type(o) is np.ndarray else o.params, dtype=np.float64) for o in operands]
    shape = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    n = math.prod(shape)
    rows = [np.broadcast_to(a, shape + a.shape[-1:]).reshape(n, a.shape[-1]).tolist() for a in arrays]
    out = []
    for i in range(n):
        args: list = []
        for r in rows:
            args += r[i]
        out.append(kernel(PORTABLE, *args))
    if not out:
        k = len(kernel(PORTABLE, *[0.0] * sum(a.shape[-1] for a in arrays)))
        return np.empty(shape + (k,))
    return np.array(out, dtype=np.float64).reshape(shape + (-1,))


def evaluate(kernel: Callable[..., tuple], *operands: Any) -> Any:
    """Run a component kernel on group values or float64 arrays whose last axis holds the components.

    When every operand is a single element (or a single vector) the kernel runs on Python floats and its tuple of
    results is returned as is: single elements keep their parameters as that tuple until an array is asked for,
    which saves building and reading back a numpy array at every step of a chain of operations. Otherwise the
    leading axes broadcast and the result is an array of shape ``broadcast(leading shapes) + (k,)``.
    """
    args: list = []
    for o in operands:
        if type(o) is not np.ndarray:
            o = o._v  # a group value: a tuple of floats (single, fresh from a kernel) or its params array
            if type(o) is tuple:
                args += o
                continue
        if o.ndim != 1:
            break
        args += o.tolist()
    else:
        return kernel(SCALAR, *args)
    arrays = [o if type(o) is np.ndarray else o.params for o in operands]
    shape = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    n = math.prod(shape)
    flat = []
    for a in arrays:
        if a.ndim == 1:
            flat.append(a.tolist())  # shared by every element: passed as Python floats
        else:
            flat.append(np.broadcast_to(a, shape + a.shape[-1:]).reshape(n, a.shape[-1]))

    block = getattr(kernel, "block", None)
    if block is not None:
        return _evaluate_blocks(block, kernel.outputs, flat, shape, n)

    def chunk(start: int) -> tuple:
        stop = min(start + CHUNK, n)
        args: list = []
        for a in flat:
            if type(a) is list:
                args.extend(a)
            elif a.strides[0] == a.itemsize:  # component-major (our own results): columns are contiguous
                args.extend(a[start:stop, i] for i in range(a.shape[1]))
            else:
                args.extend(np.ascontiguousarray(a[start:stop].T))
        return kernel(VECTOR, *args)

    def store(start: int, values: tuple) -> None:
        stop = min(start + CHUNK, n)
        for i in written:
            out[i, start:stop] = values[i]
        if zeros:
            out[zeros, start:stop] = 0.0

    starts = range(0, max(n, 1), CHUNK)
    values = chunk(0)
    # Structural zeros (of Jacobians and adjoints) are written chunk by chunk with the rest, into np.empty: a
    # result this size usually reuses the heap block the previous one freed (glibc raises its mmap threshold after
    # the first free), so np.zeros would memset the whole block first instead of getting lazy zero pages.
    written = [i for i, v in enumerate(values) if not (type(v) is float and v == 0.0)]
    zeros = [i for i in range(len(values)) if i not in written]
    out = np.empty((len(values), n))
    store(0, values)
    for start in starts[1:]:
        store(start, chunk(start))
    # Results stay component-major in memory (a transposed view, no copy): every write above is contiguous,
    # and the next kernel reads the components back as contiguous columns.
    return out.T.reshape(shape + (out.shape[0],))


def block_form(kernel: Callable[..., tuple], outputs: int) -> Callable[[Callable], Callable]:
    """Give a component kernel a *block form* for batches: ``block(out, *operands)``.

    The block form computes the same formula on whole blocks: ``out`` is the (outputs, chunk) slice of the
    component-major result, and each operand arrives as a (components, chunk) array (or (components, 1) for a value
    shared by the batch). Writing straight into ``out`` with ufunc ``out=`` arguments, and applying one ufunc call to
    several rows at once, saves the copy of every result component and most of the per-call overhead; that matters
    only for cheap operations whose cost is mostly memory traffic (SE(2) compose, SE(3) adjoint). Single elements
    keep using the component kernel, and the tests hold the two forms to the same bits.
    """

    def attach(block: Callable) -> Callable:
        kernel.block = block  # type: ignore[attr-defined]
        kernel.outputs = outputs  # type: ignore[attr-defined]
        return block

    return attach


def _evaluate_blocks(block: Callable, outputs: int, flat: list, shape: tuple, n: int) -> np.ndarray:
    shared = [np.array(a)[:, None] if type(a) is list else None for a in flat]
    out = np.empty((outputs, n))
    for start in range(0, max(n, 1), CHUNK):
        stop = min(start + CHUNK, n)
        args = []
        for a, s in zip(flat, shared):
            if s is not None:
                args.append(s)
            elif a.strides[0] == a.itemsize:  # component-major: the transposed slice has contiguous rows
                args.append(a[start:stop].T)
            else:
                args.append(np.ascontiguousarray(a[start:stop].T))
        block(out[:, start:stop], *args)
    return out.T.reshape(shape + (outputs,))


def as_array(raw: Any) -> np.ndarray:
    """A kernel result as an array (..., k)."""
    return np.array(raw) if type(raw) is tuple else raw


def as_matrix(raw: Any, rows: int, cols: int) -> np.ndarray:
    """A kernel result holding a row-major matrix as an array (..., rows, cols)."""
    if type(raw) is tuple:
        return np.array(raw).reshape(rows, cols)
    return raw.reshape(raw.shape[:-1] + (rows, cols))


def sincos_half(m: Any, x: Any) -> tuple:
    """(sin(x/2), cos(x/2)) through u = tan(x/4): sin = 2u/(1+u²), cos = (1-u²)/(1+u²).

    numpy vectorises float64 tan but not sin and cos, so one tan is ~10x cheaper than the sin/cos pair in a batch;
    the rational forms keep the relative accuracy of sin near 0 and lose nothing at x = π (u = 1).
    """
    u = m.tan(0.25 * x)
    u2 = u * u
    d = 1.0 + u2
    return 2.0 * u / d, (1.0 - u2) / d


# --- Small-angle safe coefficient functions -------------------------------------------------------------------
# Arguments: t = |θ| >= 0, t2 = t², sh = sin(t/2), ch = cos(t/2). Series are truncated where the first omitted term
# is below 1e-17 relative at the threshold.

def _sinc_half_series(x, sh):
    return 1.0 - x * x / 24.0


def _sinc_half_direct(x, sh):
    return sh / (0.5 * x)


def sinc_half(m: Any, t: Any, sh: Any) -> Any:
    """sin(t/2)/(t/2)."""
    return m.guard(t, t < 2e-4, _sinc_half_series, _sinc_half_direct, sh)


def c_cos(m: Any, t: Any, sh: Any) -> Any:
    """(1 - cos t)/t² = ½ sinc²(t/2), exact to rounding everywhere."""
    s = sinc_half(m, t, sh)
    return 0.5 * s * s


def _c_sin_series(x, sin_t):
    x2 = x * x
    return 1.0 / 6.0 + x2 * (-1.0 / 120.0 + x2 * (1.0 / 5040.0 + x2 * (-1.0 / 362880.0 + x2 / 39916800.0)))


def _c_sin_direct(x, sin_t):
    return (x - sin_t) / (x * x * x)


def c_sin(m: Any, t: Any, sin_t: Any) -> Any:
    """(t - sin t)/t³, eq. (143), given sin t; series below 0.05 where the difference cancels."""
    if m is SCALAR:  # on every SE2 filter prediction: the guard's dispatch call saved
        return _c_sin_series(t, sin_t) if t < 0.05 else _c_sin_direct(t, sin_t)
    return m.guard(t, t < 0.05, _c_sin_series, _c_sin_direct, sin_t)


def _c_cot_series(x, sh, ch):
    x2 = x * x
    return 1.0 / 12.0 + x2 * (1.0 / 720.0 + x2 * (1.0 / 30240.0 + x2 * (1.0 / 1209600.0 + x2 / 47900160.0)))


def _c_cot_direct(x, sh, ch):
    return (1.0 - 0.5 * x * ch / sh) / (x * x)


def c_cot(m: Any, t: Any, sh: Any, ch: Any) -> Any:
    """1/t² - (1 + cos t)/(2 t sin t) = (1 - (t/2) cot(t/2))/t², eq. (144); equals 1/π² at t = π."""
    return m.guard(t, t < 0.05, _c_cot_series, _c_cot_direct, sh, ch)


def _b_series(x, c2):
    x2 = x * x
    return 1.0 / 24.0 + x2 * (-1.0 / 720.0 + x2 * (1.0 / 40320.0 - x2 / 3628800.0))


def _b_direct(x, c2):
    return (0.5 - c2) / (x * x)


def _c_series(x, a, c2):
    x2 = x * x
    return 1.0 / 120.0 + x2 * (-1.0 / 2520.0 + x2 * (1.0 / 120960.0 - x2 / 9979200.0))


def _c_direct(x, a, c2):
    return (3.0 * a - c2) / (2.0 * x * x)


def c_quint(m: Any, t: Any, a: Any, c2: Any) -> tuple:
    """The two higher-order coefficients of SE(3)'s Q(ρ, θ), eq. (180), given a = c_sin and c2 = c_cos.

    b = (t² + 2 cos t - 2)/(2 t⁴) = (½ - c2)/t² and c = (2t - 3 sin t + t cos t)/(2 t⁵) = (3a - c2)/(2 t²); the
    rewritten forms lose only an absolute eps/t² in the coefficient, which the O(t²) and O(t³) matrices they
    multiply turn into an O(eps) error in Q.
    """
    small = t < 0.01
    return m.guard(t, small, _b_series, _b_direct, c2), m.guard(t, small, _c_series, _c_direct, a, c2)
