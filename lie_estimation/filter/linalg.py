"""Small linear algebra shared by the two ESKF implementations (generic :mod:`.eskf`, scalar :mod:`.scalar_se2`).

Closed-form tests and inverses for the common measurement sizes (2, 3), 3x3 symmetric matrices as upper triangles
(p00, p01, p02, p11, p12, p22), and the conversion of a landmark reading's inputs to lists: at these sizes a numpy
call costs more than the arithmetic it performs, and the benchmarks pin the cost of the filter's step.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import numpy as np

__all__ = ["new_tuple", "isfinite", "psd", "inverse_pd", "readonly", "sym3", "psd3", "landmark_inputs", "cov_entry"]

new_tuple = tuple.__new__
"""Builds a a ``Correction`` from a tuple of all five fields without the generated ``__new__`` (which costs
as much again, per landmark); the result is the same record."""
isfinite = math.isfinite


# ----------------------------------------------------------------------------------------------------------------
# Small linear algebra helpers (generic path)
# ----------------------------------------------------------------------------------------------------------------
def psd(M: np.ndarray) -> bool:
    """Finite, symmetric and positive semi-definite, up to rounding relative to the matrix's own scale."""
    n = M.shape[0]
    if n == 3:  # the common measurement size: closed form, no LAPACK call
        w = sym3(M.ravel().tolist())
        return w is not None and psd3(w)
    if n == 2:
        (a, b), (c, d) = M.tolist()
        w = sym3((a, b, 0.0, c, d, 0.0, 0.0, 0.0, 0.0))
        return w is not None and psd3(w)
    if not np.isfinite(M).all():
        return False
    scale = float(np.abs(M).max()) if M.size else 0.0
    if scale == 0.0:
        return True
    if float(np.abs(M - M.T).max()) > 1e-9 * scale:
        return False
    return bool(np.linalg.eigvalsh(M)[0] >= -1e-12 * scale)


def inverse_pd(Z: np.ndarray) -> Optional[np.ndarray]:
    """Z⁻¹ for a symmetric positive-definite Z, or None if it is not (numerically) positive definite."""
    m = Z.shape[0]
    if m == 1:
        z = float(Z[0, 0])
        return np.array([[1.0 / z]]) if z > 0.0 and math.isfinite(z) else None
    if m == 2:
        a, b, c = float(Z[0, 0]), 0.5 * float(Z[0, 1] + Z[1, 0]), float(Z[1, 1])
        det = a * c - b * b
        if not (a > 0.0 and det > 0.0 and math.isfinite(det)):
            return None
        return np.array([[c / det, -b / det], [-b / det, a / det]])
    if m == 3:  # adjugate over determinant; leading minors > 0 is Sylvester's test for definiteness
        (a, b, c), (_, d, e), (_, _, f) = Z.tolist()
        A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
        det = a * A + b * B + c * C
        if not (a > 0.0 and a * d - b * b > 0.0 and det > 0.0 and math.isfinite(det)):
            return None
        D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
        return np.array(((A, B, C), (B, D, E), (C, E, F))) / det
    try:
        L = np.linalg.cholesky(0.5 * (Z + Z.T))
    except np.linalg.LinAlgError:
        return None
    Li = np.linalg.solve(L, np.eye(m))  # triangular, tiny: cheaper than a general inverse and symmetric below
    return Li.T @ Li


def readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------------------------------------------
# 3x3 symmetric matrices as upper triangles (p00, p01, p02, p11, p12, p22): the generic path's closed-form PSD test
# and the scalar SE2 filter (eskf_se2.py) share them.
# ----------------------------------------------------------------------------------------------------------------
def sym3(c: Sequence[float]) -> Optional[tuple]:
    """Upper triangle of a row-major 3x3, or None if it is not symmetric to rounding (the test of :func:`psd`)."""
    a, b, c_, d, e, f, g, h, i = c
    if b != d or c_ != g or f != h:
        tol = 1e-9 * max(abs(a), abs(b), abs(c_), abs(e), abs(f), abs(i), abs(d), abs(g), abs(h))
        if not (abs(b - d) <= tol and abs(c_ - g) <= tol and abs(f - h) <= tol):
            return None
        return (a, 0.5 * (b + d), 0.5 * (c_ + g), e, 0.5 * (f + h), i)
    return (a, b, c_, e, f, i)


def psd3(p: tuple) -> bool:
    """Sylvester's criterion for semi-definiteness (all principal minors), with a rounding allowance."""
    a, b, c, d, e, f = p
    if not (a >= 0.0 and d >= 0.0 and f >= 0.0):  # also rejects NaN
        return False
    tol = 1e-12
    if a * d - b * b < -tol * a * d or a * f - c * c < -tol * a * f or d * f - e * e < -tol * d * f:
        return False
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    return det >= -tol * a * d * f and math.isfinite(det)


def landmark_inputs(ids: Any, points: Any, covs: Any, dim: int, raw: bool) -> tuple[list, list, list]:
    """A reading as lists: ids, points (as float lists) and one noise covariance each.

    Without ``raw`` a covariance is a checked symmetric (dim, dim) array, or None if it is not finite symmetric
    PSD. With ``raw`` (the scalar SE2 path, which checks them in its loop) it is the 2x2 as nested sequences
    ((r00, r01), (r10, r11)), unchecked, or None for an invalid σ.
    """
    # the decoders hand out 1-D id arrays and float64 arrays: they skip the conversions (~0.2 µs each)
    ids_l = (ids if type(ids) is np.ndarray and ids.ndim == 1 else np.asarray(ids).reshape(-1)).tolist()
    k = len(ids_l)
    P = points if type(points) is np.ndarray else np.asarray(points, dtype=np.float64)
    if P.shape != (k, dim):
        raise ValueError(f"points must have shape ({k}, {dim}) for {k} ids, got {P.shape}")
    pts = P.tolist()
    if type(covs) is float or type(covs) is int:  # the common "sigma" case, without numpy
        sig = [float(covs)] * k
    else:
        C = covs if type(covs) is np.ndarray else np.asarray(covs, dtype=np.float64)
        shape = C.shape
        if len(shape) == 3 and shape == (k, dim, dim):
            return ids_l, pts, (C.tolist() if raw else [cov_entry(R) for R in C.tolist()])
        if C.ndim == 0 or shape == (k,):
            sig = [float(C)] * k if C.ndim == 0 else C.tolist()
        elif shape == (dim, dim):
            return ids_l, pts, [C.tolist() if raw else cov_entry(C.tolist())] * k
        else:
            raise ValueError(
                f"covs must be a scalar sigma, ({k},) sigmas, a ({dim}, {dim}) covariance or ({k}, {dim}, {dim}); "
                f"got {shape}"
            )
    out: list = []
    for s in sig:
        if not (s >= 0.0 and math.isfinite(s)):
            out.append(None)
        else:
            v = s * s
            out.append(((v, 0.0), (0.0, v)) if raw else v * np.eye(dim))
    return ids_l, pts, out


def cov_entry(R: list) -> Optional[np.ndarray]:
    """One measurement covariance given as nested lists, checked: symmetrised, or None if not finite symmetric PSD."""
    A = np.array(R)
    return 0.5 * (A + A.T) if psd(A) else None
