"""SO(2): planar rotations, stored as (cos θ, sin θ). Paper appendix A, eqs. (112-130)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from .kernels import as_array, evaluate
from .base import ArrayLike, LieGroup
from .checks import as_float_array, check_finite, first_bad_index

__all__ = ["SO2", "wrap_angle"]

_TWO_PI = 2.0 * np.pi


def wrap_angle(a: ArrayLike, centre: float = 0.0) -> np.ndarray:
    """Angles mapped into [centre - π, centre + π): the one angle wrap of the library (bearings, heading errors)."""
    a = np.asarray(a, dtype=np.float64)
    return centre + np.mod(a - centre + np.pi, _TWO_PI) - np.pi

UNIT_TOLERANCE = 1e-6
"""Parameters whose rotation part is off unit norm by more than this are rejected rather than renormalised."""

UNIT_ROUNDING = 4 * np.finfo(np.float64).eps
"""Norms within this of one are rounding (the library's own results are within 2 eps): left as they are."""


def normalize_unit(p: np.ndarray, what: str, name: str) -> np.ndarray:
    """Renormalise the unit-norm block ``p`` in place if within tolerance, else raise ValueError naming the index."""
    n = np.sqrt(np.sum(p * p, axis=-1))
    off = np.abs(n - 1.0)
    bad = off > UNIT_TOLERANCE
    if np.any(bad):
        idx = first_bad_index(bad)
        raise ValueError(
            f"{name}: {what} at batch index {idx} has norm {float(np.asarray(n)[idx]):.9g}, "
            f"not 1 within {UNIT_TOLERANCE:g}"
        )
    # A block already unit to rounding (as every value the library computes is) is kept bit for bit, so that
    # G(X.params) == X exactly and renormalising twice is renormalising once.
    if n.ndim == 0:
        if off > UNIT_ROUNDING:
            p /= n
        return p
    p /= np.where(off <= UNIT_ROUNDING, 1.0, n)[..., None]
    return p


def check_rotation_matrix(R: np.ndarray, n: int, name: str) -> None:
    """Raise ValueError unless R (..., n, n) is orthonormal with determinant +1 within tolerance."""
    if R.ndim < 2 or R.shape[-2:] != (n, n):
        raise ValueError(f"{name}: rotation matrix must have shape (..., {n}, {n}), got {R.shape}")
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(n)).max(axis=(-2, -1))
    bad = ~(err <= UNIT_TOLERANCE) | ~(np.linalg.det(R) > 0)
    if np.any(bad):
        raise ValueError(f"{name}: matrix at batch index {first_bad_index(bad)} is not a rotation")


def _compose(m, c1, s1, c2, s2):
    return c1 * c2 - s1 * s2, s1 * c2 + c1 * s2


def _act(m, c, s, x, y):
    return c * x - s * y, s * x + c * y


def _act_jacobian(m, c, s, x, y):
    # R [1]x p = [1]x R p, eq. (129): planar rotations commute with [1]x.
    return -(s * x + c * y), c * x - s * y


class SO2(LieGroup):
    """Rotations of the plane. Parameters (cos θ, sin θ); tangent θ."""

    DoF: ClassVar[int] = 1
    dim: ClassVar[int] = 2
    _nparams: ClassVar[int] = 2
    __slots__ = ()

    @classmethod
    def _normalize(cls, p: np.ndarray) -> np.ndarray:
        return normalize_unit(p, "(cos, sin)", cls.__name__)

    @classmethod
    def _identity_params(cls) -> np.ndarray:
        return np.array([1.0, 0.0])

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        return cls._exp(rng.uniform(-np.pi, np.pi, shape + (1,)))

    @classmethod
    def _from_matrix_params(cls, M: np.ndarray) -> np.ndarray:
        check_rotation_matrix(M, 2, cls.__name__)
        return np.stack([M[..., 0, 0], M[..., 1, 0]], axis=-1)

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:  # eq. (114)
        return np.concatenate([np.cos(tau), np.sin(tau)], axis=-1)

    def _log(self) -> np.ndarray:  # eq. (115)
        p = self.params
        return np.arctan2(p[..., 1:2], p[..., 0:1])

    def _compose(self, other: "SO2") -> np.ndarray:
        return evaluate(_compose, self, other)

    def _inverse(self) -> np.ndarray:  # eq. (118)
        return self.params * np.array([1.0, -1.0])

    def _act(self, p: np.ndarray) -> np.ndarray:
        return as_array(evaluate(_act, self, p))

    def _act_jacobian(self, p: np.ndarray) -> np.ndarray:
        return as_array(evaluate(_act_jacobian, self, p))[..., None]

    def _rotation_matrix(self) -> np.ndarray:
        c, s = self.params[..., 0], self.params[..., 1]
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)

    def _matrix(self) -> np.ndarray:
        return self._rotation_matrix()

    def _adjoint(self) -> np.ndarray:  # eq. (123)
        return np.ones(self.shape + (1, 1))

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:
        t = as_float_array(tau, 1, "tangent vector")[..., 0]
        z = np.zeros_like(t)
        return np.stack([np.stack([z, -t], -1), np.stack([t, z], -1)], -2)

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        return m[..., 1, 0:1].copy()

    @classmethod
    def jr(cls, tau: ArrayLike) -> np.ndarray:  # eq. (126)
        t = as_float_array(tau, 1, "tangent vector")
        return np.ones(t.shape[:-1] + (1, 1))

    jr_inv = jr

    @property
    def angle(self) -> np.ndarray:
        """θ in (-π, π], shape ``X.shape``."""
        return self._log()[..., 0]

    @property
    def rotation(self) -> "SO2":
        return self

    @classmethod
    def from_angle(cls, theta: ArrayLike) -> "SO2":
        """From the angle θ (any shape)."""
        t = np.asarray(theta, dtype=np.float64)[..., None]
        check_finite(t, "from_angle: theta", cls)
        return cls._wrap(cls._exp(t))
