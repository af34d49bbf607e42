"""The checks every group shares on what it is given: shapes, finiteness, the last row of a homogeneous matrix.

Each raises ValueError naming the first bad batch index and the reason, the library's form for refused input.
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_float_array", "check_finite", "check_last_row", "first_bad_index"]


def as_float_array(x: object, last: int, what: str) -> np.ndarray:
    """``x`` as a float64 array of shape (..., last); ValueError naming ``what`` and the shape otherwise."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f"{what} must have shape (..., {last}), got {a.shape}")
    return a


def first_bad_index(mask: np.ndarray) -> tuple:
    """The batch index of the first True of ``mask`` (``()`` for a 0-d mask)."""
    return tuple(int(i) for i in np.argwhere(mask)[0]) if mask.ndim else ()


def check_finite(a: np.ndarray, what: str, cls: type | None = None) -> None:
    """Raise ValueError naming the first batch index of ``a`` (..., k) that holds NaN or Inf; the message starts
    with ``cls.what`` (built only then: formatting it on every call would cost more than the test).

    Callers run it when a fast test of their own failed (lie/base.py, the tangent checks); it returns when nothing
    is bad.
    """
    bad = ~np.isfinite(a)
    if a.ndim:
        bad = bad.any(axis=-1)
    if bad.any():
        what = what if cls is None else f"{cls.__name__}.{what}"
        raise ValueError(f"{what} contains NaN or Inf at batch index {first_bad_index(bad)}")


def check_last_row(M: np.ndarray, name: str) -> None:
    """Raise ValueError naming the batch index unless the last row of the homogeneous matrices M is (0, ..., 0, 1)
    (NaN fails: the comparison is written so that it must hold, not so that its negation must fail)."""
    n = M.shape[-1]
    bottom = np.zeros(n)
    bottom[-1] = 1.0
    bad = ~(np.abs(M[..., -1, :] - bottom) <= 1e-9).all(axis=-1)
    if np.any(bad):
        row = ", ".join(["0"] * (n - 1) + ["1"])
        raise ValueError(f"{name}: last row of the homogeneous matrix at batch index {first_bad_index(bad)} "
                         f"is not ({row})")
