"""The value side of a Lie group element: immutable float64 parameters with a leading batch shape.

:class:`GroupValue` is what ``LieGroup`` (lie/base.py) inherits for everything that treats an element as a value,
not as a group member: construction from parameters (validated) and wrapping of trusted ones, the batch shape,
indexing, iteration and reshaping, immutability, pickling, exact equality and hashing, and closeness (isclose,
allclose). The group operations themselves stay in the base, written once over each group's primitives.
"""

from __future__ import annotations

from typing import Any, ClassVar, Sequence, TypeVar, Union

import numpy as np

from .checks import as_float_array, first_bad_index

__all__ = ["GroupValue"]

ArrayLike = Union[np.ndarray, Sequence[float], float]
V = TypeVar("V", bound="GroupValue")


class GroupValue:
    """Immutable parameters (..., n) of a group's elements: ``params`` holds float64 values with the group's
    storage on the last axis and any leading batch shape (``X.shape``)."""

    _nparams: ClassVar[int]
    """Size of the parameter vector (the group's storage)."""

    # A single element computed by the library keeps its parameters as a tuple of floats until someone reads
    # ``params`` (see _math.evaluate); everything else holds a read-only float64 array.
    __slots__ = ("_v",)

    # numpy's operators defer to ours (an array == X is False, not an object array of X's elements)
    __array_ufunc__ = None

    # ----------------------------------------------------------------------------------------------------------
    # Construction from parameters
    # ----------------------------------------------------------------------------------------------------------
    def __init__(self, params: ArrayLike) -> None:
        """Validated parameters: shape (..., n), finite, rotations renormalised within tolerance (or refused)."""
        p = as_float_array(params, self._nparams, f"{type(self).__name__} parameters")
        bad = ~np.isfinite(p).all(axis=-1)
        if bad.any():
            raise ValueError(
                f"{type(self).__name__} parameters contain NaN or Inf at batch index {first_bad_index(bad)}"
            )
        p = self._normalize(np.array(p))
        p.setflags(write=False)
        object.__setattr__(self, "_v", p)

    @classmethod
    def _wrap(cls: type[V], params: Any) -> V:
        """Wrap trusted parameters (an array, or a kernel's tuple for one element) without validation."""
        obj = object.__new__(cls)
        if type(params) is not tuple:
            params.setflags(write=False)
        object.__setattr__(obj, "_v", params)
        return obj

    @property
    def params(self) -> np.ndarray:
        """The parameters, a read-only float64 array (..., n) in the group's storage order."""
        v = self._v
        if type(v) is tuple:
            v = np.array(v)
            v.setflags(write=False)
            object.__setattr__(self, "_v", v)
        return v

    @classmethod
    def _normalize(cls, p: np.ndarray) -> np.ndarray:
        """Validate user parameters (finite already checked); renormalise rotations within tolerance."""
        return p

    # ----------------------------------------------------------------------------------------------------------
    # Batch handling
    # ----------------------------------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple:
        """Leading batch shape (``()`` for a single element)."""
        v = self._v
        return () if type(v) is tuple else v.shape[:-1]

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError(f"len() of a single {type(self).__name__} element")
        return self.shape[0]

    def __getitem__(self: V, index: Any) -> V:
        if not self.shape:
            raise IndexError(f"cannot index a single {type(self).__name__} element")
        if isinstance(index, tuple):
            index = index + (slice(None),)
        else:
            index = (index, slice(None))
        return type(self)._wrap(np.array(self.params[index]))

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def reshape(self: V, *shape: Any) -> V:
        """The same elements with another batch shape."""
        if len(shape) == 1 and isinstance(shape[0], tuple):
            shape = shape[0]
        return type(self)._wrap(self.params.reshape(tuple(shape) + (self._nparams,)).copy())

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"{type(self).__name__} values are immutable")

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"{type(self).__name__} values are immutable")

    def __repr__(self) -> str:
        body = np.array2string(self.params, precision=6, separator=", ", threshold=20)
        return f"{type(self).__name__}({body})"

    def __reduce__(self):
        return (type(self), (np.array(self.params),))

    def _check_same(self, other: Any, op: str) -> None:
        if type(other) is not type(self):
            raise TypeError(f"{op} needs two {type(self).__name__} values, got {type(other).__name__}")

    # ----------------------------------------------------------------------------------------------------------
    # Comparison (docs/conventions.md, "Equality and closeness")
    # ----------------------------------------------------------------------------------------------------------
    @classmethod
    def _canonical(cls, p: np.ndarray) -> np.ndarray:
        """The parameters with the storage's redundancy removed (a quaternion and its negation are one element)."""
        return p

    def __eq__(self, other: Any) -> Any:
        """Exact equality of the whole value: same group, same batch shape, the same elements bit for bit (a
        quaternion q and −q being the same rotation). One bool, like ``np.array_equal``; ``isclose`` compares
        element by element with tolerances."""
        if not isinstance(other, GroupValue):
            return NotImplemented
        if type(other) is not type(self):
            return False
        a, b = self.params, other.params
        if a.shape != b.shape:
            return False
        return bool(np.array_equal(self._canonical(a), self._canonical(b)))

    def __hash__(self) -> int:
        # Values are immutable, so they hash, consistently with ==: −0.0 + 0.0 is 0.0, and NaN never occurs.
        p = self._canonical(self.params) + 0.0
        return hash((type(self), p.shape, p.tobytes()))

    def _isclose(self, other: "GroupValue", rtol: float, atol: float) -> np.ndarray:
        """Element-wise closeness (see isclose) of the rotation part, the translation part or both."""
        cls = type(self)
        has_rotation, has_translation = hasattr(cls, "rotation"), hasattr(cls, "translation")
        if not (has_rotation or has_translation):
            raise NotImplementedError(f"{cls.__name__} defines no closeness")
        ok = np.ones(np.broadcast_shapes(self.shape, other.shape), dtype=bool)
        if has_rotation:
            # the angle of R_X⁻¹R_Y, through the group: q and −q are at angle 0
            angle = np.linalg.norm(other.rotation.rminus(self.rotation), axis=-1)
            ok &= angle <= atol + rtol
        if has_translation:
            ta, tb = self.translation, other.translation
            gap = np.linalg.norm(tb - ta, axis=-1)
            ok &= gap <= atol + rtol * np.maximum(np.linalg.norm(ta, axis=-1), np.linalg.norm(tb, axis=-1))
        return ok

    def isclose(self, other: "GroupValue", rtol: float = 1e-5, atol: float = 1e-8) -> Any:
        """Element-wise closeness, broadcast over the batch shapes like ``np.isclose`` (and with its defaults).

        Rotations are close when the angle of R_X⁻¹R_Y is at most ``atol + rtol`` (an angle has the scale of one
        radian; q and −q are at angle 0); translations when ‖t_Y − t_X‖ ≤ atol + rtol·max(‖t_X‖, ‖t_Y‖), in the
        parent frame; an SE(n) element needs both, a Bundle every block. Returns a bool array of the broadcast
        batch shape (a numpy bool for single elements).
        """
        self._check_same(other, "isclose")
        if rtol < 0 or atol < 0:
            raise ValueError(f"tolerances must be >= 0, got rtol={rtol}, atol={atol}")
        out = self._isclose(other, float(rtol), float(atol))
        return out[()] if out.ndim == 0 else out

    def allclose(self, other: "GroupValue", rtol: float = 1e-5, atol: float = 1e-8) -> bool:
        """Whether every element pair is close (see isclose), like ``np.allclose``."""
        return bool(np.all(self.isclose(other, rtol, atol)))
