"""The Lie group base class: every generic operation of the paper, written once on a few group primitives.

A concrete group (``so2.py``, ``se2.py``, ...) supplies, as in manif, only its primitives:

* parameter handling: ``_normalize`` (validation of user input), ``_identity_params``, ``_random_params``,
  ``_from_matrix_params``;
* the maps ``_exp`` (tangent -> params), ``_log`` (params -> tangent), ``_compose``, ``_inverse``, ``_act``;
* the matrices ``_adjoint``, ``_matrix``, ``_act_jacobian`` (J_X of the action; J_p is the rotation matrix),
  ``hat``/``vee`` and the right Jacobian ``jr`` with its inverse ``jr_inv``.

From these, this class derives ⊕, ⊖, between, interpolation, the left Jacobians and every Jacobian of section III
(eqs. 62-83), with broadcasting over leading batch axes. Conventions are documented in ``docs/conventions.md``.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Sequence, TypeVar, Union

import numpy as np

from .kernels import as_matrix, evaluate

__all__ = ["LieGroup", "ArrayLike"]

ArrayLike = Union[np.ndarray, Sequence[float], float]
G = TypeVar("G", bound="LieGroup")


def _as_float_array(x: ArrayLike, last: int, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f"{what} must have shape (..., {last}), got {a.shape}")
    return a


def _tangent(x: ArrayLike, n: int, op: str, cls: type) -> np.ndarray:
    """A tangent vector (..., n) as float64, refused (ValueError naming ``cls.op`` and the first bad batch index) if
    it holds NaN or Inf; for the groups whose single-element Exp is a tuple kernel (``_tuple_exp``), a single vector
    is left to the caller, which checks the tuple it gives (_check_single).

    Exp and ⊕ map finite tangents to finite parameters (up to overflow, for magnitudes near the float range), so
    this check on the input is what keeps every element the library makes finite. For a single vector the fast
    test is a sum, finite whenever every term is; only a non-finite sum (NaN, Inf, or an overflow of huge terms)
    pays for the element-wise test.
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ValueError(f"tangent vector must have shape (..., {n}), got {a.shape}")
    if a.ndim > 1:
        if not np.isfinite(a).all():  # measured cheaper on batches than a sum (and exact)
            _check_finite(a, f"{op}: tangent vector", cls)
    elif not cls._tuple_exp and not math.isfinite(sum(a.tolist())):
        _check_finite(a, f"{op}: tangent vector", cls)
    return a


def _check_single(raw: tuple, tau: np.ndarray, op: str, cls: type) -> None:
    """The check of a single tangent τ on the tuple of parameters computed from it (Exp(τ), X ⊕ τ), called when
    their sum is not finite (the callers test that inline: for one element it costs half of testing τ, there being
    no list to build). Raises ValueError naming the tangent, or the overflow of the result; returns if neither."""
    _check_finite(tau, f"{op}: tangent vector", cls)
    if not all(map(math.isfinite, raw)):
        raise ValueError(f"{cls.__name__}.{op}: the result overflows (not finite)")


def _broadcast_matrix(J: np.ndarray, shape: tuple) -> np.ndarray:
    """Give a Jacobian the batch shape of the result (a fresh, writable array)."""
    if J.shape[:-2] == shape:
        return J
    return np.array(np.broadcast_to(J, shape + J.shape[-2:]))


def _eye(n: int, shape: tuple) -> np.ndarray:
    return np.array(np.broadcast_to(np.eye(n), shape + (n, n)))


def _first_bad_index(mask: np.ndarray) -> tuple:
    return tuple(int(i) for i in np.argwhere(mask)[0]) if mask.ndim else ()


def _check_finite(a: np.ndarray, what: str, cls: type | None = None) -> None:
    """Raise ValueError naming the first batch index of ``a`` (..., k) that holds NaN or Inf; the message starts
    with ``cls.what`` (built only then: formatting it on every call would cost more than the test).

    Callers run it when the fast test of :func:`_tangent` (or their own) failed; it returns when nothing is bad.
    """
    bad = ~np.isfinite(a)
    if a.ndim:
        bad = bad.any(axis=-1)
    if bad.any():
        what = what if cls is None else f"{cls.__name__}.{what}"
        raise ValueError(f"{what} contains NaN or Inf at batch index {_first_bad_index(bad)}")


def _check_last_row(M: np.ndarray, name: str) -> None:
    """Raise ValueError naming the batch index unless the last row of the homogeneous matrices M is (0, ..., 0, 1)
    (NaN fails: the comparison is written so that it must hold, not so that its negation must fail)."""
    n = M.shape[-1]
    bottom = np.zeros(n)
    bottom[-1] = 1.0
    bad = ~(np.abs(M[..., -1, :] - bottom) <= 1e-9).all(axis=-1)
    if np.any(bad):
        row = ", ".join(["0"] * (n - 1) + ["1"])
        raise ValueError(f"{name}: last row of the homogeneous matrix at batch index {_first_bad_index(bad)} "
                         f"is not ({row})")


class LieGroup:
    """An immutable, batch-shaped element (or array of elements) of a matrix Lie group.

    ``params`` holds float64 parameters with the group's storage on the last axis and any leading batch shape
    (``X.shape``). Construct with ``G(params)`` (validated), ``G.identity``, ``G.exp``, ``G.from_matrix`` or
    ``G.random``. Operations broadcast over the leading axes like numpy.
    """

    DoF: ClassVar[int]
    """Size of the tangent space."""
    dim: ClassVar[int]
    """Size of the vectors the group acts on."""
    _nparams: ClassVar[int]
    _tuple_exp: ClassVar[bool] = False
    """Whether ``_exp`` of a single tangent returns a kernel's tuple of floats (checked on it, see _tangent)."""

    # A single element computed by the library keeps its parameters as a tuple of floats until someone reads
    # ``params`` (see _math.evaluate); everything else holds a read-only float64 array.
    __slots__ = ("_v",)

    # numpy's operators defer to ours (an array == X is False, not an object array of X's elements)
    __array_ufunc__ = None

    # ----------------------------------------------------------------------------------------------------------
    # Construction
    # ----------------------------------------------------------------------------------------------------------
    def __init__(self, params: ArrayLike) -> None:
        p = _as_float_array(params, self._nparams, f"{type(self).__name__} parameters")
        bad = ~np.isfinite(p).all(axis=-1)
        if bad.any():
            raise ValueError(
                f"{type(self).__name__} parameters contain NaN or Inf at batch index {_first_bad_index(bad)}"
            )
        p = self._normalize(np.array(p))
        p.setflags(write=False)
        object.__setattr__(self, "_v", p)

    @classmethod
    def _wrap(cls: type[G], params: Any) -> G:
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

    @classmethod
    def identity(cls: type[G], shape: tuple = ()) -> G:
        """The identity element, broadcast to ``shape``."""
        return cls._wrap(np.array(np.broadcast_to(cls._identity_params(), tuple(shape) + (cls._nparams,))))

    @classmethod
    def random(cls: type[G], rng: np.random.Generator | int | None = None, shape: tuple = ()) -> G:
        """Random elements (rotations uniform on the group; translations standard normal)."""
        return cls._wrap(cls._random_params(np.random.default_rng(rng), tuple(shape)))

    @classmethod
    def from_matrix(cls: type[G], M: ArrayLike) -> G:
        """From the matrix representation (rotation matrix, or homogeneous transform for SE(n))."""
        M = np.asarray(M, dtype=np.float64)
        if M.ndim >= 2:
            bad = ~np.isfinite(M).all(axis=(-2, -1))
            if bad.any():
                raise ValueError(f"{cls.__name__}.from_matrix: matrix contains NaN or Inf at batch index "
                                 f"{_first_bad_index(bad)}")
        return cls(cls._from_matrix_params(M))

    @classmethod
    def exp(cls: type[G], tau: ArrayLike, jacobians: bool = False) -> Any:
        """Exp: tangent vector (..., DoF) -> group element, eq. (23). Jacobian: Jr(τ), eq. (67)."""
        tau = _tangent(tau, cls.DoF, "exp", cls)
        X = cls._wrap(cls._exp_checked(tau, "exp"))
        if jacobians:
            return X, cls.jr(tau)
        return X

    # ----------------------------------------------------------------------------------------------------------
    # Primitives supplied by each group
    # ----------------------------------------------------------------------------------------------------------
    @classmethod
    def _identity_params(cls) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def _from_matrix_params(cls, M: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _log(self) -> np.ndarray:
        raise NotImplementedError

    def _compose(self, other: "LieGroup") -> np.ndarray:
        raise NotImplementedError

    def _inverse(self) -> np.ndarray:
        raise NotImplementedError

    def _act(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _act_jacobian(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _rotation_matrix(self) -> np.ndarray:
        raise NotImplementedError

    def _adjoint(self) -> np.ndarray:
        raise NotImplementedError

    def _matrix(self) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:
        """Tangent vector (..., DoF) -> Lie algebra matrix, eq. (10)."""
        raise NotImplementedError

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        """Lie algebra matrix -> tangent vector (..., DoF), eq. (11)."""
        raise NotImplementedError

    # Component kernels of Jr and Jr⁻¹ (row-major DoF x DoF), for the groups that compute them in closed form.
    _jr_kernel: ClassVar[Any] = None
    _jr_inv_kernel: ClassVar[Any] = None

    @classmethod
    def jr(cls, tau: ArrayLike) -> np.ndarray:
        """Right Jacobian Jr(τ) of Exp, eq. (67), shape (..., DoF, DoF)."""
        if cls._jr_kernel is None:
            raise NotImplementedError
        return as_matrix(evaluate(cls._jr_kernel, _as_float_array(tau, cls.DoF, "tangent vector")), cls.DoF, cls.DoF)

    @classmethod
    def jr_inv(cls, tau: ArrayLike) -> np.ndarray:
        """Inverse right Jacobian Jr⁻¹(τ), shape (..., DoF, DoF)."""
        if cls._jr_inv_kernel is None:
            raise NotImplementedError
        tau = _as_float_array(tau, cls.DoF, "tangent vector")
        return as_matrix(evaluate(cls._jr_inv_kernel, tau), cls.DoF, cls.DoF)

    # ----------------------------------------------------------------------------------------------------------
    # Derived class methods
    # ----------------------------------------------------------------------------------------------------------
    @classmethod
    def jl(cls, tau: ArrayLike) -> np.ndarray:
        """Left Jacobian Jl(τ) = Jr(-τ), eq. (71, 76)."""
        return cls.jr(-np.asarray(tau, dtype=np.float64))

    @classmethod
    def jl_inv(cls, tau: ArrayLike) -> np.ndarray:
        """Inverse left Jacobian Jl⁻¹(τ) = Jr⁻¹(-τ)."""
        return cls.jr_inv(-np.asarray(tau, dtype=np.float64))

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

    def __getitem__(self: G, index: Any) -> G:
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

    def reshape(self: G, *shape: Any) -> G:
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
        if not isinstance(other, LieGroup):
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

    def _isclose(self, other: "LieGroup", rtol: float, atol: float) -> np.ndarray:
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

    def isclose(self, other: "LieGroup", rtol: float = 1e-5, atol: float = 1e-8) -> Any:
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

    def allclose(self, other: "LieGroup", rtol: float = 1e-5, atol: float = 1e-8) -> bool:
        """Whether every element pair is close (see isclose), like ``np.allclose``."""
        return bool(np.all(self.isclose(other, rtol, atol)))

    # ----------------------------------------------------------------------------------------------------------
    # Group operations with Jacobians (section III-B)
    # ----------------------------------------------------------------------------------------------------------
    def log(self, jacobians: bool = False) -> Any:
        """Log: element -> tangent vector (..., DoF), eq. (24). Jacobian: Jr⁻¹(τ), eq. (79)."""
        tau = self._log()
        if jacobians:
            return tau, self.jr_inv(tau)
        return tau

    def inverse(self: G, jacobians: bool = False) -> Any:
        """X⁻¹. Jacobian: -Ad_X, eq. (62)."""
        Xi = type(self)._wrap(self._inverse())
        if jacobians:
            return Xi, -self.adjoint()
        return Xi

    def compose(self: G, other: G, jacobians: bool = False) -> Any:
        """X∘Y. Jacobians: Ad_Y⁻¹ and I, eqs. (65-66)."""
        cls = type(self)
        if type(other) is not cls:
            self._check_same(other, "compose")
        # _wrap inlined: compose is on the hot path of every estimator and of chains of single elements
        raw = self._compose(other)
        if type(raw) is not tuple:
            raw.setflags(write=False)
        Z = object.__new__(cls)
        object.__setattr__(Z, "_v", raw)
        if jacobians:
            return Z, _broadcast_matrix(other._inverse_adjoint(), Z.shape), _eye(self.DoF, Z.shape)
        return Z

    def between(self: G, other: G, jacobians: bool = False) -> Any:
        """X⁻¹∘Y. Jacobians: -Ad_{(X⁻¹Y)⁻¹} and I."""
        self._check_same(other, "between")
        Z = type(self)._wrap(type(self)._wrap(self._inverse())._compose(other))
        if jacobians:
            return Z, -Z._inverse_adjoint(), _eye(self.DoF, Z.shape)
        return Z

    def act(self, p: ArrayLike, jacobians: bool = False) -> Any:
        """Group action X·p on points (..., dim). Jacobians: J_X (..., dim, DoF) and J_p = R, eqs. (77-78)."""
        p = _as_float_array(p, self.dim, "point")
        q = self._act(p)
        if jacobians:
            shape = q.shape[:-1]
            return q, _broadcast_matrix(self._act_jacobian(p), shape), _broadcast_matrix(
                self._rotation_matrix(), shape
            )
        return q

    def adjoint(self) -> np.ndarray:
        """Ad_X, the adjoint matrix (..., DoF, DoF), eq. (30-31)."""
        return self._adjoint()

    def _inverse_adjoint(self) -> np.ndarray:
        """Ad_X⁻¹ = Ad_{X⁻¹}, eq. (33)."""
        return type(self)._wrap(self._inverse())._adjoint()

    def matrix(self) -> np.ndarray:
        """Matrix representation: rotation matrix, or homogeneous transform (..., n+1, n+1) for SE(n)."""
        return self._matrix()

    def rplus(self: G, tau: ArrayLike, jacobians: bool = False) -> Any:
        """Right plus X ⊕ τ = X∘Exp(τ), eq. (25). Jacobians: Ad_{Exp(τ)}⁻¹ and Jr(τ), eqs. (80-81)."""
        cls = type(self)
        tau = _tangent(tau, self.DoF, "rplus", cls)
        if jacobians:
            if cls._tuple_exp and tau.ndim == 1 and self.shape:  # one tangent for a batch: checked before the
                _check_finite(tau, "rplus: tangent vector", cls)   # batch runs on it (it is cheap beside the batch)
            try:
                raw, F, G = self._rplus_jacobians(tau)
            except ValueError:
                _check_finite(tau, "rplus: tangent vector", cls)
                raise
            if type(raw) is tuple and not math.isfinite(sum(raw)):
                _check_single(raw, tau, "rplus", cls)
            Y = cls._wrap(raw)
            return Y, _broadcast_matrix(F, Y.shape), _broadcast_matrix(G, Y.shape)
        E = self._exp_checked(tau, "rplus")
        return cls._wrap(self._compose(cls._wrap(E)))

    @classmethod
    def _exp_checked(cls, tau: np.ndarray, op: str) -> Any:
        """Parameters of Exp(τ) (for Exp, ⊕), a single τ checked on them (composing two valid elements is valid)."""
        try:
            E = cls._exp(tau)
        except ValueError:  # the math module's domain error on an infinite angle
            _check_finite(tau, f"{op}: tangent vector", cls)
            raise
        if type(E) is tuple and not math.isfinite(sum(E)):
            _check_single(E, tau, op, cls)
        return E

    def _rplus_jacobians(self, tau: np.ndarray) -> tuple:
        """Parameters of X ⊕ τ, Ad_{Exp(τ)}⁻¹ and Jr(τ); a group may fuse them into one kernel."""
        E = type(self)._wrap(self._exp(tau))
        return self._compose(E), E._inverse_adjoint(), self.jr(tau)

    def rminus(self, other: "LieGroup", jacobians: bool = False) -> Any:
        """Right minus X ⊖ Y = Log(Y⁻¹∘X), eq. (26). Jacobians: Jr⁻¹(τ) and -Jl⁻¹(τ), eqs. (82-83)."""
        self._check_same(other, "rminus")
        tau = type(self)._wrap(other._inverse())._compose(self)
        tau = type(self)._wrap(tau)._log()
        if jacobians:
            return tau, self.jr_inv(tau), -self.jl_inv(tau)
        return tau

    def lplus(self: G, tau: ArrayLike, jacobians: bool = False) -> Any:
        """Left plus τ ⊕ X = Exp(τ)∘X, eq. (27). Jacobians: I and Ad_X⁻¹ Jr(τ)."""
        tau = _tangent(tau, self.DoF, "lplus", type(self))
        E = type(self)._wrap(self._exp_checked(tau, "lplus"))
        Y = type(self)._wrap(E._compose(self))
        if jacobians:
            J_tau = _broadcast_matrix(self._inverse_adjoint() @ self.jr(tau), Y.shape)
            return Y, _eye(self.DoF, Y.shape), J_tau
        return Y

    def lminus(self, other: "LieGroup", jacobians: bool = False) -> Any:
        """Left minus X ⊖ Y = Log(X∘Y⁻¹), eq. (28). Jacobians: Jr⁻¹(τ)·Ad_Y and -Jr⁻¹(τ)·Ad_Y."""
        self._check_same(other, "lminus")
        tau = type(self)._wrap(self._compose(type(other)._wrap(other._inverse())))._log()
        if jacobians:
            J = self.jr_inv(tau) @ other._adjoint()
            J = _broadcast_matrix(J, tau.shape[:-1])
            return tau, J, -J
        return tau

    def interpolate(self: G, other: G, t: ArrayLike) -> G:
        """Geodesic interpolation X ⊕ t·(Y ⊖ X); t broadcasts against the batch shape."""
        t = np.asarray(t, dtype=np.float64)
        return self.rplus(t[..., None] * other.rminus(self))

    # ----------------------------------------------------------------------------------------------------------
    # Operators: X @ Y (compose), X @ p (act), X + τ (rplus), X - Y (rminus)
    # ----------------------------------------------------------------------------------------------------------
    def __matmul__(self, other: Any) -> Any:
        if isinstance(other, LieGroup):
            return self.compose(other)
        return self.act(other)

    def __add__(self: G, tau: ArrayLike) -> G:
        if isinstance(tau, LieGroup):
            return NotImplemented
        return self.rplus(tau)

    def __sub__(self, other: "LieGroup") -> np.ndarray:
        if not isinstance(other, LieGroup):
            return NotImplemented
        return self.rminus(other)
