"""The error-state Kalman filter on a Lie group (paper section V-A, eqs. 97-102), written once for every group.

The state is an estimate X̂ ∈ G and the covariance P of the local error δx = X ⊖ X̂ (eqs. 97-98), in the group's
tangent order. Prediction is X̂ ← X̂ ⊕ u with P ← F P Fᵀ + G W Gᵀ, F = Ad⁻¹_{Exp(u)}, G = Jr(u) (eqs. 99-100);
correction is the usual Kalman update with ⊕ in place of + (eq. 101) and a Joseph-form covariance update (in place
of eq. 102, which loses symmetry and positivity under rounding). The same class runs SE2, SE3 and composites such as
``Bundle(SE2, Rn.of(3))`` (pose plus odometry bias), whose process model is a small pluggable object.

Two implementations of the arithmetic sit behind one interface:

* the generic one, here, for any group: library operations with ``jacobians=True`` and numpy matrices;
* a scalar one for a plain SE2 state, which is the common case and the one whose cost is pinned by a benchmark:
  :class:`lie_estimation.filter.scalar_se2.ScalarSE2ESKF`, the subclass that ``ESKF(X0, P0)`` returns for an SE2 X0. It
  calls the same SE2 formulas of the library on Python floats and keeps the 3x3 algebra unrolled, because at this
  size each numpy call (~0.5-1 µs) costs more than the arithmetic it performs. The two agree to rounding
  (``test/test_eskf.py`` checks it); ``ESKF(..., fast=False)`` forces the generic one.

scipy (for the χ² gate quantiles) is imported on first use only: ``import lie_estimation`` stays numpy-only.
How the filter is meant to be used, with the conventions for twist noise, gating and late data: ``docs/eskf.md``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional, Protocol, Sequence

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..sensors.landmarks import CartesianLandmarkModel
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..lie.so2 import SO2
from ..lie.so3 import SO3

__all__ = [
    "ESKF",
    "Correction",
    "FilterStats",
    "FilterState",
    "Increment",
    "ProcessModel",
    "BodyTwistModel",
    "BiasedTwistModel",
    "twist_to_tangent",
    "gate_threshold",
    "measurement_dim",
    "NOISE_MODELS",
]

NOISE_MODELS = ("density", "sample")
"""How a twist covariance becomes the covariance W of u = twist·dt (``docs/eskf.md``):

* ``"density"``: the covariance is the power spectral density Σ of white noise on the twist, so u, the integral of
  the twist over dt, has Var(u) = Σ·dt (paper eq. 93). Splitting an interval into pieces gives the same total.
* ``"sample"``: the covariance is that of the measured average twist over the odometry interval Δ, one error for the
  whole interval, so Var(u) = Σ·dt² for dt = Δ. A piece dt of the interval gets Σ·dt·Δ, so that the pieces of one
  interval add up to Σ·Δ² (the within-interval correlation is not representable by independent noise).
"""


# ----------------------------------------------------------------------------------------------------------------
# Result records, counters, saved state
# ----------------------------------------------------------------------------------------------------------------
class Correction(NamedTuple):
    """The outcome of one measurement update.

    ``reason`` is one of ``"accepted"``, ``"gated"`` (rejected by the Mahalanobis gate), ``"invalid"`` (non-finite
    input, non-PSD noise, singular innovation covariance) or ``"unknown_id"`` (landmark not in the map). ``d2`` is
    the squared Mahalanobis distance zᵀZ⁻¹z of the innovation (NaN when it could not be computed) and ``dof`` the
    measurement dimension; the state is changed only when ``accepted``.
    """

    accepted: bool
    reason: str
    d2: float
    dof: int
    id: Optional[int] = None

    @property
    def nis(self) -> float:
        """Normalised innovation squared: the same number as ``d2``, χ²(dof)-distributed for a consistent filter."""
        return self.d2


_new_tuple = tuple.__new__
"""Builds a :class:`Correction` from a tuple of all five fields without the generated ``__new__`` (which costs
as much again, per landmark); the result is the same record."""
_isfinite = math.isfinite


class FilterStats:
    """Counters of what the filter did since construction (``reset`` keeps them unless asked not to)."""

    __slots__ = ("predictions", "invalid_predictions", "accepted", "gated", "unknown_id", "invalid")
    FIELDS = __slots__

    def __init__(self, values: Sequence[int] = (0, 0, 0, 0, 0, 0)) -> None:
        self.load(values)

    def load(self, values: Sequence[int]) -> None:
        """Set every counter, in the order of :attr:`FIELDS`."""
        (self.predictions, self.invalid_predictions, self.accepted, self.gated, self.unknown_id,
         self.invalid) = (int(v) for v in values)

    def as_tuple(self) -> tuple:
        """The counters in the order of :attr:`FIELDS` (written out: this runs once per event in a timeline)."""
        return (self.predictions, self.invalid_predictions, self.accepted, self.gated, self.unknown_id, self.invalid)

    def as_dict(self) -> dict:
        """The counters by name."""
        return dict(zip(self.FIELDS, self.as_tuple()))

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, FilterStats) and self.as_tuple() == other.as_tuple()

    def __repr__(self) -> str:
        return "FilterStats(" + ", ".join(f"{k}={v}" for k, v in self.as_dict().items()) + ")"


class FilterState(NamedTuple):
    """An opaque, immutable snapshot of a filter (estimate, covariance, counters) for ``ESKF.restore_state``."""

    x: Any
    p: Any
    stats: tuple


class Increment(NamedTuple):
    """What a process model supplies for one prediction X̂ ← X̂ ⊕ u.

    ``u`` (DoF,) is the motion in the state's tangent, ``W`` (DoF, DoF) the covariance of its noise, and ``du_dx``
    (DoF, DoF) or None the Jacobian of u with respect to the local state error, for models whose increment depends
    on the state (a bias that is subtracted from the measured twist, for instance).
    """

    u: np.ndarray
    W: np.ndarray
    du_dx: Optional[np.ndarray] = None


class ProcessModel(Protocol):
    """A motion model: turns a twist measurement over dt into an :class:`Increment` for the current estimate."""

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        ...


# ----------------------------------------------------------------------------------------------------------------
# Twists
# ----------------------------------------------------------------------------------------------------------------
_ROS_TWIST_INDICES = {SE2: (0, 1, 5), SE3: (0, 1, 2, 3, 4, 5), SO2: (5,), SO3: (3, 4, 5)}
"""Entries of the ROS twist (vx, vy, vz, ωx, ωy, ωz) that make each group's tangent vector; ROS's (linear, angular)
order is already the paper's (ρ, θ)."""


def twist_to_tangent(group: type, twist: Any, cov: Any) -> tuple[np.ndarray, np.ndarray]:
    """A body twist and its covariance as vectors of ``group``'s tangent: (v (DoF,), Σ (DoF, DoF)).

    ``twist`` is either the group's own tangent vector (DoF,) or the ROS 6-vector (vx, vy, vz, ωx, ωy, ωz), from
    which SE2 takes (vx, vy, ωz); ``cov`` is (DoF, DoF), or the ROS 6x6 (or its 36 row-major entries).
    """
    n = group.DoF
    v = np.asarray(twist, dtype=np.float64).reshape(-1)
    S = np.asarray(cov, dtype=np.float64)
    if S.shape == (36,):
        S = S.reshape(6, 6)
    idx = _ROS_TWIST_INDICES.get(group)
    if v.shape == (6,) and n != 6:
        if idx is None:
            raise ValueError(f"no ROS twist mapping for {group.__name__}; pass its tangent vector ({n},)")
        v = v[list(idx)]
    if v.shape != (n,):
        raise ValueError(f"twist for {group.__name__} must have {n} entries (or the 6 of a ROS twist), got {v.shape}")
    if S.shape == (6, 6) and n != 6:
        if idx is None:
            raise ValueError(f"no ROS twist mapping for {group.__name__}; pass a ({n}, {n}) covariance")
        S = S[np.ix_(idx, idx)]
    if S.shape != (n, n):
        raise ValueError(f"twist covariance for {group.__name__} must be ({n}, {n}) or ROS 6x6, got {S.shape}")
    return v, S


def _noise_scale(noise: str, dt: float, interval: Optional[float]) -> float:
    if noise == "density":
        return dt
    if noise == "sample":
        return dt * (dt if interval is None else interval)
    raise ValueError(f"noise must be one of {NOISE_MODELS}, got {noise!r}")


def _pose_block(X: LieGroup, block: int) -> tuple[type, int]:
    """The pose's class and its offset in the state's tangent (the state itself unless it is a Bundle)."""
    if isinstance(X, Bundle):
        types = type(X).types
        if not 0 <= block < len(types):
            raise ValueError(f"pose_block {block} out of range for {type(X).__name__}")
        return types[block], sum(t.DoF for t in types[:block])
    return type(X), 0


class BodyTwistModel:
    """The default process model: the pose moves by the body twist, u = twist·dt (paper eqs. 92-94).

    For a Bundle state the pose is block ``pose_block``; every other block stays constant and noise-free.
    """

    def __init__(self, pose_block: int = 0) -> None:
        self.pose_block = int(pose_block)

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        G, off = _pose_block(X, self.pose_block)
        v, S = twist_to_tangent(G, twist, cov)
        n, k = X.DoF, G.DoF
        u = np.zeros(n)
        u[off:off + k] = v * dt
        W = np.zeros((n, n))
        W[off:off + k, off:off + k] = S * _noise_scale(noise, dt, interval)
        return Increment(u, W)


class BiasedTwistModel:
    """Pose plus an additive twist bias: the state is ``Bundle(pose, Rn.of(pose DoF))``.

    The odometry measures twist_m = twist + b + n; the pose moves by u = (twist_m - b)·dt and the bias follows a
    random walk of power spectral density ``bias_density`` (scalar, per-axis vector or matrix; units of the twist
    squared per second). So u_b = 0 with Var = Q_b·dt, and ∂u/∂δb = -dt·I: the one non-zero block of ``du_dx``.
    """

    def __init__(self, bias_density: Any = 0.0, *, pose_block: int = 0, bias_block: int = 1) -> None:
        self.bias_density = np.asarray(bias_density, dtype=np.float64)
        self.pose_block = int(pose_block)
        self.bias_block = int(bias_block)

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        if not isinstance(X, Bundle):
            raise TypeError("BiasedTwistModel needs a Bundle state (pose, bias)")
        G, po = _pose_block(X, self.pose_block)
        B, bo = _pose_block(X, self.bias_block)
        k = G.DoF
        if not issubclass(B, Rn) or B.DoF != k:
            raise ValueError(f"the bias block must be Rn.of({k}) for a {G.__name__} pose, got {B.__name__}")
        v, S = twist_to_tangent(G, twist, cov)
        b = X.elements[self.bias_block].params
        n = X.DoF
        u = np.zeros(n)
        u[po:po + k] = (v - b) * dt
        W = np.zeros((n, n))
        W[po:po + k, po:po + k] = S * _noise_scale(noise, dt, interval)
        Q = self.bias_density
        Q = np.diag(np.broadcast_to(Q, (k,))) if Q.ndim < 2 else Q
        W[bo:bo + k, bo:bo + k] = Q * dt
        du_dx = np.zeros((n, n))
        du_dx[po:po + k, bo:bo + k] = -dt * np.eye(k)
        return Increment(u, W, du_dx)


# ----------------------------------------------------------------------------------------------------------------
# Gate quantiles
# ----------------------------------------------------------------------------------------------------------------
_GATES: dict = {}


def gate_threshold(probability: Optional[float], dof: int) -> float:
    """The χ²(dof) quantile at ``probability`` (cached; ``inf`` when gating is off: probability None or 1)."""
    key = (probability, dof)
    t = _GATES.get(key)
    if t is None:
        if probability is None or probability >= 1.0:
            t = math.inf
        else:
            from scipy.stats import chi2  # lazily: the package itself must import with numpy alone

            t = float(chi2.ppf(probability, dof))
        _GATES[key] = t
    return t


# ----------------------------------------------------------------------------------------------------------------
# Small linear algebra helpers (generic path)
# ----------------------------------------------------------------------------------------------------------------
def _psd(M: np.ndarray) -> bool:
    """Finite, symmetric and positive semi-definite, up to rounding relative to the matrix's own scale."""
    n = M.shape[0]
    if n == 3:  # the common measurement size: closed form, no LAPACK call
        w = _sym3(M.ravel().tolist())
        return w is not None and _psd3(w)
    if n == 2:
        (a, b), (c, d) = M.tolist()
        w = _sym3((a, b, 0.0, c, d, 0.0, 0.0, 0.0, 0.0))
        return w is not None and _psd3(w)
    if not np.isfinite(M).all():
        return False
    scale = float(np.abs(M).max()) if M.size else 0.0
    if scale == 0.0:
        return True
    if float(np.abs(M - M.T).max()) > 1e-9 * scale:
        return False
    return bool(np.linalg.eigvalsh(M)[0] >= -1e-12 * scale)


def _inverse_pd(Z: np.ndarray) -> Optional[np.ndarray]:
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


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------------------------------------------
# 3x3 symmetric matrices as upper triangles (p00, p01, p02, p11, p12, p22): the generic path's closed-form PSD test
# and the scalar SE2 filter (eskf_se2.py) share them.
# ----------------------------------------------------------------------------------------------------------------
def _sym3(c: Sequence[float]) -> Optional[tuple]:
    """Upper triangle of a row-major 3x3, or None if it is not symmetric to rounding (the test of :func:`_psd`)."""
    a, b, c_, d, e, f, g, h, i = c
    if b != d or c_ != g or f != h:
        tol = 1e-9 * max(abs(a), abs(b), abs(c_), abs(e), abs(f), abs(i), abs(d), abs(g), abs(h))
        if not (abs(b - d) <= tol and abs(c_ - g) <= tol and abs(f - h) <= tol):
            return None
        return (a, 0.5 * (b + d), 0.5 * (c_ + g), e, 0.5 * (f + h), i)
    return (a, b, c_, e, f, i)


def _psd3(p: tuple) -> bool:
    """Sylvester's criterion for semi-definiteness (all principal minors), with a rounding allowance."""
    a, b, c, d, e, f = p
    if not (a >= 0.0 and d >= 0.0 and f >= 0.0):  # also rejects NaN
        return False
    tol = 1e-12
    if a * d - b * b < -tol * a * d or a * f - c * c < -tol * a * f or d * f - e * e < -tol * d * f:
        return False
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    return det >= -tol * a * d * f and math.isfinite(det)


# ----------------------------------------------------------------------------------------------------------------
# The filter
# ----------------------------------------------------------------------------------------------------------------
class ESKF:
    """Error-state Kalman filter on any Lie group of the library (paper eqs. 97-102).

    Parameters
    ----------
    X0, P0:
        Initial estimate (a single group element) and the covariance (DoF, DoF) of its local error.
    gate_probability:
        Measurements whose squared Mahalanobis distance exceeds the χ²(dof) quantile at this probability are
        rejected and counted as ``gated``; None (or 1) disables the gate.
    process_model:
        Turns twists into increments for :meth:`predict_twist`; default :class:`BodyTwistModel`.
    landmark_model:
        The measurement model of :meth:`correct_landmarks`; default the Cartesian y = X⁻¹·b of
        :class:`lie_estimation.sensors.landmarks.CartesianLandmarkModel`.
    fast:
        Allow the scalar implementation for a plain SE2 state (see the module docstring).
    """

    def __init__(
        self,
        X0: LieGroup,
        P0: Any,
        *,
        gate_probability: Optional[float] = 0.999,
        process_model: Optional[ProcessModel] = None,
        landmark_model: Any = None,
        fast: bool = True,
    ) -> None:
        if not isinstance(X0, LieGroup) or X0.shape != ():
            raise TypeError("X0 must be a single Lie group element")
        self.group: type = type(X0)
        self.dof: int = X0.DoF
        self.gate_probability = gate_probability
        self.process_model: ProcessModel = process_model if process_model is not None else BodyTwistModel()
        self.landmark_model = CartesianLandmarkModel() if landmark_model is None else landmark_model
        self.stats = FilterStats()
        self._eye = np.eye(self.dof)
        self._initial = (X0, self._check_P(P0))
        self._put(*self._initial)

    # --- state -------------------------------------------------------------------------------------------------
    def __new__(cls, X0: Any = None, *args: Any, fast: bool = True, **kwargs: Any) -> "ESKF":
        # A plain SE2 state gets the scalar implementation (a subclass, so that its hot methods are the public ones
        # themselves, without a dispatch call); fast=False or any other group keeps this generic one.
        if cls is ESKF and fast and type(X0) is SE2:
            from .scalar_se2 import ScalarSE2ESKF

            cls = ScalarSE2ESKF
        return super().__new__(cls)

    @property
    def gate_probability(self) -> Optional[float]:
        """Probability of the χ² gate of the updates (None: no gate); setting it takes effect at the next update."""
        return self._gate_probability

    @gate_probability.setter
    def gate_probability(self, probability: Optional[float]) -> None:
        if probability is not None and not 0.0 < float(probability) <= 1.0:
            raise ValueError(f"gate_probability must be in (0, 1] or None, got {probability!r}")
        self._gate_probability = None if probability is None else float(probability)
        self._gates: dict = {}  # thresholds by measurement dimension, for this probability

    @property
    def fast(self) -> bool:
        """Whether the scalar SE2 implementation (:class:`lie_estimation.filter.scalar_se2.ScalarSE2ESKF`) is in use."""
        return False

    @property
    def X(self) -> LieGroup:
        """The current estimate X̂."""
        return self._X

    @property
    def P(self) -> np.ndarray:
        """The covariance (DoF, DoF) of the local error X ⊖ X̂, read-only."""
        return self._P

    def _check_P(self, P: Any) -> np.ndarray:
        P = np.array(P, dtype=np.float64)
        n = self.dof
        if P.shape != (n, n):
            raise ValueError(f"P must have shape ({n}, {n}) for {self.group.__name__}, got {P.shape}")
        if not _psd(P):
            raise ValueError("P must be finite, symmetric and positive semi-definite")
        return _readonly(0.5 * (P + P.T))

    def _put(self, X: LieGroup, P: np.ndarray) -> None:
        """Store a new estimate (X, P from the generic path; P symmetric and read-only)."""
        self._X, self._P = X, P

    def reset(self, X0: Optional[LieGroup] = None, P0: Any = None, *, clear_stats: bool = False) -> None:
        """Back to the initial estimate (or to the given X0, P0, which then become the initial one)."""
        X = self._initial[0] if X0 is None else X0
        if type(X) is not self.group or X.shape != ():
            raise TypeError(f"X0 must be a single {self.group.__name__}")
        P = self._initial[1] if P0 is None else self._check_P(P0)
        self._initial = (X, P)
        self._put(X, P)
        if clear_stats:
            self.stats.load((0,) * len(FilterStats.FIELDS))

    def save_state(self) -> FilterState:
        """A snapshot of estimate, covariance and counters (cheap: the stored values are immutable)."""
        return FilterState(self._X, self._P, self.stats.as_tuple())

    def state_estimate(self, state: FilterState) -> tuple[LieGroup, np.ndarray]:
        """The estimate X̂ and covariance P (read-only) held by a snapshot of this filter."""
        return state.x, state.p

    def restore_state(self, state: FilterState) -> None:
        """Return exactly (bit for bit) to a snapshot of this filter."""
        self._X, self._P = state.x, state.p
        self.stats.load(state.stats)

    # --- prediction ----------------------------------------------------------------------------------------------
    def predict(self, u: Any, W: Any, *, du_dx: Any = None) -> bool:
        """X̂ ← X̂ ⊕ u, P ← F P Fᵀ + G W Gᵀ with F = Ad⁻¹_{Exp(u)} (+ Jr(u)·du_dx) and G = Jr(u), eqs. (99-100).

        ``u`` (DoF,) is the increment in the tangent at X̂, ``W`` (DoF, DoF) its noise covariance; ``du_dx`` is
        the Jacobian of u with respect to the state error when u depends on the state (see :class:`Increment`).
        Returns False, counting ``invalid_predictions`` and leaving the state alone, for non-finite input or a W
        that is not symmetric PSD.
        """
        n = self.dof
        u = np.asarray(u, dtype=np.float64)
        W = np.asarray(W, dtype=np.float64)
        if u.shape != (n,) or W.shape != (n, n):
            raise ValueError(f"predict needs u ({n},) and W ({n}, {n}), got {u.shape} and {W.shape}")
        if not (np.isfinite(u).all() and _psd(W)) or (du_dx is not None and not np.isfinite(du_dx).all()):
            self.stats.invalid_predictions += 1
            return False
        X, P = self.X, self.P
        Xn, F, G = X.rplus(u, jacobians=True)
        if du_dx is not None:
            F = F + G @ np.asarray(du_dx, dtype=np.float64)
        Pn = F @ P @ F.T + G @ W @ G.T
        self._put(Xn, _readonly(0.5 * (Pn + Pn.T)))
        self.stats.predictions += 1
        return True

    def predict_twist(
        self, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> bool:
        """Predict with a body twist held for ``dt`` seconds: u = twist·dt through the process model.

        ``twist`` is the group's tangent vector or the ROS 6-vector (vx, vy, vz, ωx, ωy, ωz) (SE2 uses
        (vx, vy, ωz)); ``cov`` its covariance ((DoF, DoF), ROS 6x6 or 36 entries). ``noise`` selects how the
        covariance scales with time (:data:`NOISE_MODELS`): W = Σ·dt for ``"density"``, Σ·dt·interval for
        ``"sample"`` where ``interval`` (default dt) is the odometry interval that dt is a piece of.
        """
        dt = float(dt)
        if not dt >= 0.0 or not _isfinite(dt):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        inc = self.process_model.increment(self.X, twist, cov, dt, noise=noise, interval=interval)
        return self.predict(inc.u, inc.W, du_dx=inc.du_dx)

    # --- correction ----------------------------------------------------------------------------------------------
    def _gate(self, m: int) -> float:
        g = self._gates.get(m)
        if g is None:
            g = self._gates[m] = gate_threshold(self.gate_probability, m)
        return g

    def correct(self, y: Any, y_pred: Any, H: Any, R: Any, *, id: Optional[int] = None) -> Correction:
        """Kalman update with a vector measurement y of prediction ŷ = h(X̂), H = ∂h/∂δx, noise covariance R.

        z = y - ŷ, Z = H P Hᵀ + R, d² = zᵀ Z⁻¹ z (gated against χ²(dim y)), K = P Hᵀ Z⁻¹, X̂ ← X̂ ⊕ K z (eq. 101),
        P ← (I - KH) P (I - KH)ᵀ + K R Kᵀ (Joseph form), symmetrised. Non-finite input, an R that is not
        symmetric PSD or a singular Z is rejected as ``invalid``; the state changes only if the result is accepted.
        """
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        m = y.shape[0]
        y_pred = np.asarray(y_pred, dtype=np.float64).reshape(-1)
        H = np.asarray(H, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        if y_pred.shape != (m,) or H.shape != (m, self.dof) or R.shape != (m, m):
            raise ValueError(
                f"correct needs y, ŷ ({m},), H ({m}, {self.dof}) and R ({m}, {m}); got {y_pred.shape}, "
                f"{H.shape}, {R.shape}"
            )
        return self._correct(y - y_pred, H, R, id, True)

    def _correct(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, id: Optional[int], check_R: bool) -> Correction:
        m = z.shape[0]
        stats = self.stats
        if not (np.isfinite(z).all() and np.isfinite(H).all() and (not check_R or _psd(R))):
            stats.invalid += 1
            return Correction(False, "invalid", math.nan, m, id)
        P = self.P
        PHt = P @ H.T
        Z = H @ PHt + R
        Zi = _inverse_pd(Z)
        if Zi is None:
            stats.invalid += 1
            return Correction(False, "invalid", math.nan, m, id)
        Ziz = Zi @ z
        d2 = float(z @ Ziz)
        if d2 > self._gate(m):
            stats.gated += 1
            return Correction(False, "gated", d2, m, id)
        K = PHt @ Zi
        dx = PHt @ Ziz
        A = self._eye - K @ H
        Pn = A @ P @ A.T + K @ R @ K.T
        if not (np.isfinite(dx).all() and np.isfinite(Pn).all()):
            stats.invalid += 1
            return Correction(False, "invalid", d2, m, id)
        self._put(self.X.rplus(dx), _readonly(0.5 * (Pn + Pn.T)))
        stats.accepted += 1
        return Correction(True, "accepted", d2, m, id)

    # --- landmarks -----------------------------------------------------------------------------------------------
    def correct_landmarks(
        self, ids: Any, points: Any, covs: Any, landmark_map: Any, *, model: Any = None
    ) -> list[Correction]:
        """Update with one sensor reading of known landmarks: y_i = X⁻¹·b_i + n_i (eq. 95), one at a time.

        ``ids`` (k,) index ``landmark_map`` (a :class:`~lie_estimation.sensors.landmarks.LandmarkMap`); ``points``
        (k, dim) are the measurements: positions in the body frame (or the sensor frame of ``model.extrinsic``),
        or what the model measures, ``dim`` being :func:`measurement_dim`; ``covs`` is a scalar σ for all, (k,) σ
        per landmark, one (dim, dim) covariance for all or (k, dim, dim).
        The landmarks are processed sequentially, each linearised at the estimate the previous one left and gated
        on its own; unknown ids are counted (``unknown_id``) and skipped. Returns one :class:`Correction` each.
        """
        model = self.landmark_model if model is None else model
        dim = measurement_dim(model, landmark_map)
        ids_l, pts_l, covs_l = _landmark_inputs(ids, points, covs, dim, False)
        out = []
        stats = self.stats
        innovation = getattr(model, "innovation", None)
        for lid, y, R in zip(ids_l, pts_l, covs_l):
            b = landmark_map.get(lid)
            if b is None:
                stats.unknown_id += 1
                out.append(Correction(False, "unknown_id", math.nan, dim, lid))
                continue
            if R is None or not all(map(math.isfinite, y)):
                stats.invalid += 1
                out.append(Correction(False, "invalid", math.nan, dim, lid))
                continue
            y_pred, H = model.predict(self.X, np.array(b))
            # a model with angles in its measurement (bearings) supplies the difference with the angles wrapped
            z = innovation(np.array(y), y_pred) if innovation is not None else np.array(y) - y_pred
            out.append(self._correct(z, H, R, lid, False))  # R checked by _landmark_inputs
        return out

def measurement_dim(model: Any, landmark_map: Any) -> int:
    """Numbers per landmark in a reading: the model's ``measurement_dim`` if it has one (a stereo pixel quadruple
    has 4), else the map's dimension (a Cartesian or polar point)."""
    return getattr(model, "measurement_dim", None) or landmark_map.dim


def _landmark_inputs(ids: Any, points: Any, covs: Any, dim: int, raw: bool) -> tuple[list, list, list]:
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
            return ids_l, pts, (C.tolist() if raw else [_cov_entry(R) for R in C.tolist()])
        if C.ndim == 0 or shape == (k,):
            sig = [float(C)] * k if C.ndim == 0 else C.tolist()
        elif shape == (dim, dim):
            return ids_l, pts, [C.tolist() if raw else _cov_entry(C.tolist())] * k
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


def _cov_entry(R: list) -> Optional[np.ndarray]:
    """One measurement covariance given as nested lists, checked: symmetrised, or None if not finite symmetric PSD."""
    A = np.array(R)
    return 0.5 * (A + A.T) if _psd(A) else None
