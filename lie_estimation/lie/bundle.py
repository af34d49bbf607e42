"""Composite manifolds ⟨M1, ..., MM⟩ (paper section IV, eqs. 84-91): a Bundle is a Lie group in its own right.

Parameters and tangent vectors are the concatenations of the blocks'; every primitive acts block-wise, so the
generic operations of :class:`LieGroup` (⊕, ⊖, between, ...) and their Jacobians come out block-diagonal as in
eqs. (86-89) with no code of their own. Used for smoothing states (poses with landmarks) and for Rn biases beside
poses.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, ClassVar

import numpy as np

from .kernels import as_array
from .base import ArrayLike, LieGroup
from .checks import as_float_array

__all__ = ["Bundle"]


def _block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    shape = np.broadcast_shapes(*(b.shape[:-2] for b in blocks))
    rows = sum(b.shape[-2] for b in blocks)
    cols = sum(b.shape[-1] for b in blocks)
    out = np.zeros(shape + (rows, cols))
    r = c = 0
    for b in blocks:
        out[..., r: r + b.shape[-2], c: c + b.shape[-1]] = b
        r += b.shape[-2]
        c += b.shape[-1]
    return out


class Bundle(LieGroup):
    """The direct product of Lie groups. ``Bundle(X1, X2, ...)`` from values; ``Bundle.of(G1, G2, ...)`` the class.

    ``X.elements`` gives the blocks back (broadcast to a common batch shape); ``X[i]`` indexes the batch, not the
    blocks. Tangent order is the concatenation of the blocks' tangents.
    """

    types: ClassVar[tuple] = ()
    _param_slices: ClassVar[tuple] = ()
    _tangent_slices: ClassVar[tuple] = ()
    __slots__ = ()

    def __new__(cls, *elements: Any) -> "Bundle":
        if cls is Bundle:
            if not elements or not all(isinstance(e, LieGroup) for e in elements):
                raise TypeError("Bundle(X1, X2, ...) takes Lie group values; use Bundle.of(G1, ...) for a class")
            cls = Bundle.of(*(type(e) for e in elements))
        return object.__new__(cls)

    def __init__(self, *elements: Any) -> None:
        if len(elements) == 1 and not isinstance(elements[0], LieGroup):
            super().__init__(elements[0])  # parameters of a Bundle.of(...) class: validated block-wise
            return
        if len(elements) != len(self.types) or not all(type(e) is t for e, t in zip(elements, self.types)):
            raise TypeError(f"{type(self).__name__} needs values of types {[t.__name__ for t in self.types]}")
        shape = np.broadcast_shapes(*(e.shape for e in elements))
        p = np.concatenate([np.broadcast_to(e.params, shape + e.params.shape[-1:]) for e in elements], axis=-1)
        p.setflags(write=False)
        object.__setattr__(self, "_v", p)

    @staticmethod
    @lru_cache(maxsize=None)
    def of(*types: type) -> type["Bundle"]:
        """The class of the composite ⟨G1, ..., GM⟩ (cached)."""
        if not types or not all(isinstance(t, type) and issubclass(t, LieGroup) and t is not LieGroup for t in types):
            raise TypeError("Bundle.of takes concrete Lie group classes, e.g. Bundle.of(SE2, Rn.of(2))")
        ps, ts, p0, t0 = [], [], 0, 0
        for t in types:
            if getattr(t, "DoF", None) is None:
                raise TypeError(f"{t.__name__} has no fixed dimension (use Rn.of(n))")
            ps.append(slice(p0, p0 + t._nparams))
            ts.append(slice(t0, t0 + t.DoF))
            p0 += t._nparams
            t0 += t.DoF
        name = "Bundle[" + ", ".join(t.__name__ for t in types) + "]"
        attrs = {
            "types": types, "_param_slices": tuple(ps), "_tangent_slices": tuple(ts),
            "DoF": t0, "_nparams": p0, "__slots__": (),
        }
        return type(name, (Bundle,), attrs)

    @property
    def elements(self) -> tuple:
        """The blocks as values of their own groups."""
        return tuple(t._wrap(np.array(self.params[..., s])) for t, s in zip(self.types, self._param_slices))

    def _blocks(self) -> list:
        return [t._wrap(self.params[..., s]) for t, s in zip(self.types, self._param_slices)]

    def tangent_blocks(self, tau: ArrayLike) -> list[np.ndarray]:
        """Split a tangent vector (..., DoF) into the blocks' tangents."""
        tau = as_float_array(tau, self.DoF, "tangent vector")
        return [tau[..., s] for s in self._tangent_slices]

    @classmethod
    def _concat(cls, parts: list[np.ndarray]) -> np.ndarray:
        shape = np.broadcast_shapes(*(p.shape[:-1] for p in parts))
        return np.concatenate([np.broadcast_to(p, shape + p.shape[-1:]) for p in parts], axis=-1)

    @classmethod
    def _normalize(cls, p: np.ndarray) -> np.ndarray:
        for t, s in zip(cls.types, cls._param_slices):
            p[..., s] = t._normalize(np.array(p[..., s]))
        return p

    @classmethod
    def _canonical(cls, p: np.ndarray) -> np.ndarray:
        return np.concatenate([t._canonical(p[..., s]) for t, s in zip(cls.types, cls._param_slices)], axis=-1)

    def _isclose(self, other: "Bundle", rtol: float, atol: float) -> np.ndarray:
        # every block by its own group's rule, so a large landmark position does not loosen a rotation's test
        ok = [a._isclose(b, rtol, atol) for a, b in zip(self._blocks(), other._blocks())]
        return np.logical_and.reduce(np.broadcast_arrays(*ok)) if len(ok) > 1 else ok[0]

    @classmethod
    def _identity_params(cls) -> np.ndarray:
        return np.concatenate([t._identity_params() for t in cls.types])

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        return np.concatenate([t._random_params(rng, shape) for t in cls.types], axis=-1)

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:  # eq. (85)
        return cls._concat([as_array(t._exp(tau[..., s])) for t, s in zip(cls.types, cls._tangent_slices)])

    def _log(self) -> np.ndarray:  # eq. (85)
        return self._concat([b._log() for b in self._blocks()])

    def _compose(self, other: "Bundle") -> np.ndarray:  # eq. (84)
        return self._concat([as_array(a._compose(b)) for a, b in zip(self._blocks(), other._blocks())])

    def _inverse(self) -> np.ndarray:  # eq. (84)
        return self._concat([as_array(b._inverse()) for b in self._blocks()])

    def _adjoint(self) -> np.ndarray:
        return _block_diag([b._adjoint() for b in self._blocks()])

    def _matrix(self) -> np.ndarray:
        return _block_diag([b._matrix() for b in self._blocks()])

    def act(self, p: ArrayLike, jacobians: bool = False) -> Any:
        raise TypeError("a Bundle has no group action; act with its elements instead")

    @classmethod
    def from_matrix(cls, M: ArrayLike) -> "Bundle":
        raise TypeError("Bundle.from_matrix is not supported; build a Bundle from its elements")

    @classmethod
    def _blockwise(cls, op: str, tau: ArrayLike) -> np.ndarray:
        """The block-diagonal matrix of each block's ``op`` (hat, jr, jr_inv) on its slice of τ."""
        tau = as_float_array(tau, cls.DoF, "tangent vector")
        return _block_diag([getattr(t, op)(tau[..., s]) for t, s in zip(cls.types, cls._tangent_slices)])

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:
        return cls._blockwise("hat", tau)

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        parts, r = [], 0
        for t in cls.types:
            k = t.hat(np.zeros(t.DoF)).shape[-1]
            parts.append(t.vee(m[..., r: r + k, r: r + k]))
            r += k
        return np.concatenate(parts, axis=-1)

    @classmethod
    def jr(cls, tau: ArrayLike) -> np.ndarray:
        return cls._blockwise("jr", tau)

    @classmethod
    def jr_inv(cls, tau: ArrayLike) -> np.ndarray:
        return cls._blockwise("jr_inv", tau)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(" + ", ".join(repr(e) for e in self.elements) + ")"

    def __reduce__(self):
        return (_rebuild_bundle, (self.types, np.array(self.params)))


def _rebuild_bundle(types: tuple, params: np.ndarray) -> Bundle:
    return Bundle.of(*types)(params)
