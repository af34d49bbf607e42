"""(R^n, +): the translation group, for landmarks, biases and other Euclidean states. Paper appendix E."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from .base import ArrayLike, LieGroup
from .checks import as_float_array, check_last_row, first_bad_index

__all__ = ["Rn"]


class Rn(LieGroup):
    """Vectors under addition. ``Rn.of(n)`` is the class of R^n; ``Rn(v)`` picks n from the last axis of v.

    Exp, Log and both Jacobians are the identity; ⊕ and ⊖ are + and - (eqs. 185-193). It acts on R^n by
    translation, which makes it the T(n) subgroup of SE(n) (eq. 184) and gives ``matrix()`` its (n+1)x(n+1) form.
    """

    __slots__ = ()

    def __new__(cls, params: ArrayLike = None, *args: Any, **kwargs: Any) -> "Rn":
        if cls is Rn:
            a = np.asarray(params, dtype=np.float64)
            if a.ndim == 0:
                raise ValueError(f"Rn parameters must have shape (..., n), got {a.shape}")
            cls = Rn.of(a.shape[-1])
        return object.__new__(cls)

    @staticmethod
    @lru_cache(maxsize=None)
    def of(n: int) -> type["Rn"]:
        """The class of R^n (cached: ``Rn.of(3) is Rn.of(3)``)."""
        if int(n) != n or n < 1:
            raise ValueError(f"Rn.of needs a positive integer dimension, got {n!r}")
        n = int(n)
        return type(f"R{n}", (Rn,), {"DoF": n, "dim": n, "_nparams": n, "__slots__": (), "__module__": __name__})

    @classmethod
    def _require_n(cls) -> int:
        if cls is Rn:
            raise TypeError("Rn needs a dimension: use Rn.of(n).identity(), Rn.of(n).exp(...), etc.")
        return cls.DoF

    @classmethod
    def _identity_params(cls) -> np.ndarray:
        return np.zeros(cls._require_n())

    @classmethod
    def exp(cls, tau: ArrayLike, jacobians: bool = False) -> Any:
        if cls is Rn:
            cls = Rn.of(np.shape(tau)[-1])
        return super(Rn, cls).exp.__func__(cls, tau, jacobians)

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        return rng.standard_normal(shape + (cls._require_n(),))

    @classmethod
    def _from_matrix_params(cls, M: np.ndarray) -> np.ndarray:
        n = M.shape[-1] - 1
        if cls is not Rn and n != cls.DoF:
            raise ValueError(f"{cls.__name__}: matrix must be ({cls.DoF + 1}, {cls.DoF + 1}), got {M.shape}")
        if M.ndim < 2 or M.shape[-2] != n + 1:
            raise ValueError(f"Rn: not a T(n) matrix [[I, t], [0, 1]] of shape {M.shape}")
        bad = ~(np.abs(M[..., :n, :n] - np.eye(n)) <= 1e-9).all(axis=(-2, -1))  # NaN fails
        if np.any(bad):
            raise ValueError(f"{cls.__name__}: matrix at batch index {first_bad_index(bad)} is not [[I, t], [0, 1]]")
        check_last_row(M, cls.__name__)
        return np.array(M[..., :n, n])

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:
        return np.array(tau)

    def _log(self) -> np.ndarray:
        return np.array(self.params)

    def _compose(self, other: "Rn") -> np.ndarray:
        return self.params + other.params

    def _inverse(self) -> np.ndarray:
        return -self.params

    def _act(self, p: np.ndarray) -> np.ndarray:
        return self.params + p

    def _act_jacobian(self, p: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.eye(self.DoF), np.broadcast_shapes(self.shape, p.shape[:-1]) + (self.DoF,) * 2)

    def _rotation_matrix(self) -> np.ndarray:
        return np.broadcast_to(np.eye(self.DoF), self.shape + (self.DoF, self.DoF))

    def _adjoint(self) -> np.ndarray:  # eq. (188)
        return np.array(self._rotation_matrix())

    def _matrix(self) -> np.ndarray:  # eq. (184)
        n = self.DoF
        M = np.array(np.broadcast_to(np.eye(n + 1), self.shape + (n + 1, n + 1)))
        M[..., :n, n] = self.params
        return M

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:
        t = np.asarray(tau, dtype=np.float64)
        n = t.shape[-1]
        M = np.zeros(t.shape[:-1] + (n + 1, n + 1))
        M[..., :n, n] = t
        return M

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        n = m.shape[-1] - 1
        return np.array(m[..., :n, n])

    @classmethod
    def jr(cls, tau: ArrayLike) -> np.ndarray:  # eq. (191)
        t = np.asarray(tau, dtype=np.float64)
        if cls is not Rn:
            t = as_float_array(t, cls.DoF, "tangent vector")
        n = t.shape[-1]
        return np.array(np.broadcast_to(np.eye(n), t.shape[:-1] + (n, n)))

    jr_inv = jr

    @property
    def translation(self) -> np.ndarray:
        return np.array(self.params)


def __getattr__(name: str) -> type:
    # Rn.of(n) classes are made on demand; naming them here lets pickle find R3 & co. by reference (PEP 562)
    if name[:1] == "R" and name[1:].isdigit() and int(name[1:]) > 0:
        return Rn.of(int(name[1:]))
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
