"""The Lie group base class: every generic operation of the paper, written once on a few group primitives.

A concrete group (``so2.py``, ``se2.py``, ...) supplies, as in manif, only its primitives:

* parameter handling: ``_normalize`` (validation of user input), ``_identity_params``, ``_random_params``,
  ``_from_matrix_params``;
* the maps ``_exp`` (tangent -> params), ``_log`` (params -> tangent), ``_compose``, ``_inverse``, ``_act``;
* the matrices ``_adjoint``, ``_matrix``, ``_act_jacobian`` (J_X of the action; J_p is the rotation matrix),
  ``hat``/``vee`` and the right Jacobian ``jr`` with its inverse ``jr_inv``.

From these, this class derives ⊕, ⊖, between, interpolation, the left Jacobians and every Jacobian of section III
(eqs. 62-83), with broadcasting over leading batch axes. Conventions are documented in ``docs/conventions.md``.
What makes an element a value (batch shape, indexing, equality, closeness) is in ``value.py``, the input checks
every group shares in ``checks.py``.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, TypeVar

import numpy as np

from .checks import as_float_array, check_finite, first_bad_index
from .kernels import as_matrix, evaluate
from .value import ArrayLike, GroupValue

__all__ = ["LieGroup", "ArrayLike"]

G = TypeVar("G", bound="LieGroup")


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
            check_finite(a, f"{op}: tangent vector", cls)
    elif not cls._tuple_exp and not math.isfinite(sum(a.tolist())):
        check_finite(a, f"{op}: tangent vector", cls)
    return a


def _check_single(raw: tuple, tau: np.ndarray, op: str, cls: type) -> None:
    """The check of a single tangent τ on the tuple of parameters computed from it (Exp(τ), X ⊕ τ), called when
    their sum is not finite (the callers test that inline: for one element it costs half of testing τ, there being
    no list to build). Raises ValueError naming the tangent, or the overflow of the result; returns if neither."""
    check_finite(tau, f"{op}: tangent vector", cls)
    if not all(map(math.isfinite, raw)):
        raise ValueError(f"{cls.__name__}.{op}: the result overflows (not finite)")


def _broadcast_matrix(J: np.ndarray, shape: tuple) -> np.ndarray:
    """Give a Jacobian the batch shape of the result (a fresh, writable array)."""
    if J.shape[:-2] == shape:
        return J
    return np.array(np.broadcast_to(J, shape + J.shape[-2:]))


def _eye(n: int, shape: tuple) -> np.ndarray:
    return np.array(np.broadcast_to(np.eye(n), shape + (n, n)))


class LieGroup(GroupValue):
    """An immutable, batch-shaped element (or array of elements) of a matrix Lie group.

    ``params`` holds float64 parameters with the group's storage on the last axis and any leading batch shape
    (``X.shape``). Construct with ``G(params)`` (validated), ``G.identity``, ``G.exp``, ``G.from_matrix`` or
    ``G.random``. Operations broadcast over the leading axes like numpy. The value side (batch shape, indexing,
    equality, closeness) is :class:`~.value.GroupValue`'s.
    """

    DoF: ClassVar[int]
    """Size of the tangent space."""
    dim: ClassVar[int]
    """Size of the vectors the group acts on."""
    _tuple_exp: ClassVar[bool] = False
    """Whether ``_exp`` of a single tangent returns a kernel's tuple of floats (checked on it, see _tangent)."""

    __slots__ = ()  # the parameters' slot is GroupValue's

    # ----------------------------------------------------------------------------------------------------------
    # Construction of elements
    # ----------------------------------------------------------------------------------------------------------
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
                                 f"{first_bad_index(bad)}")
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
        return as_matrix(evaluate(cls._jr_kernel, as_float_array(tau, cls.DoF, "tangent vector")), cls.DoF, cls.DoF)

    @classmethod
    def jr_inv(cls, tau: ArrayLike) -> np.ndarray:
        """Inverse right Jacobian Jr⁻¹(τ), shape (..., DoF, DoF)."""
        if cls._jr_inv_kernel is None:
            raise NotImplementedError
        tau = as_float_array(tau, cls.DoF, "tangent vector")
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
        p = as_float_array(p, self.dim, "point")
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
                check_finite(tau, "rplus: tangent vector", cls)   # batch runs on it (it is cheap beside the batch)
            try:
                raw, F, G = self._rplus_jacobians(tau)
            except ValueError:
                check_finite(tau, "rplus: tangent vector", cls)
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
            check_finite(tau, f"{op}: tangent vector", cls)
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
