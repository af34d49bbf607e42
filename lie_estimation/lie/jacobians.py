"""Changing the frames of a Jacobian: right (local) to left (global) and crossed forms, eqs. (46-48, 57).

Every Jacobian the library returns is a right Jacobian ˣDf/ˣDX: perturbations local to the input X and to the
output Y = f(X). Estimators that keep global (left) perturbations, or mix the two, convert with these helpers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import LieGroup

__all__ = ["right_to_left", "right_to_crossed"]


def _ad(Z: Any) -> np.ndarray:
    return Z.adjoint() if isinstance(Z, LieGroup) else np.asarray(Z, dtype=np.float64)


def right_to_left(J: Any, X: Any, Y: Any) -> np.ndarray:
    """ᴱDY/ᴱDX = Ad_Y · ˣDY/ˣDX · Ad_X⁻¹, eq. (57).

    ``X`` and ``Y`` are the input and output elements, or their adjoint matrices. For a vector input (e.g. the
    tangent argument of rplus) pass ``X=None``; for a vector output pass ``Y=None``.
    """
    out = np.asarray(J, dtype=np.float64)
    if Y is not None:
        out = _ad(Y) @ out
    if X is not None:
        out = out @ np.linalg.inv(_ad(X))
    return out


def right_to_crossed(J: Any, *, X: Any = None, Y: Any = None) -> np.ndarray:
    """Crossed Jacobians: give exactly one of X (input) or Y (output).

    * ``Y`` given: ᴱDY/ˣDX = Ad_Y · ˣDY/ˣDX, eq. (47) — global output perturbation, local input.
    * ``X`` given: ʸDY/ᴱDX = ˣDY/ˣDX · Ad_X⁻¹, eq. (48) — local output perturbation, global input.
    """
    if (X is None) == (Y is None):
        raise ValueError("right_to_crossed needs exactly one of X (global input) or Y (global output)")
    if Y is not None:
        return right_to_left(J, None, Y)
    return right_to_left(J, X, None)
