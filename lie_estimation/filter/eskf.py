"""The error-state Kalman filter on a Lie group (paper section V-A, eqs. 97-102), written once for every group.

The state is an estimate X̂ ∈ G and the covariance P of the local error δx = X ⊖ X̂ (eqs. 97-98), in the group's
tangent order. Prediction is X̂ ← X̂ ⊕ u with P ← F P Fᵀ + G W Gᵀ, F = Ad⁻¹_{Exp(u)}, G = Jr(u) (eqs. 99-100);
correction is the usual Kalman update with ⊕ in place of + (eq. 101) and a Joseph-form covariance update (in place
of eq. 102, which loses symmetry and positivity under rounding). The same class runs SE2, SE3 and composites such as
``Bundle(SE2, Rn.of(3))`` (pose plus odometry bias), whose process model is a small pluggable object.

Three implementations of the arithmetic sit behind one interface:

* the generic one, here, for any group: library operations with ``jacobians=True`` and numpy matrices;
* a scalar one for a plain SE2 state, which is the common case and the one whose cost is pinned by a benchmark:
  :class:`lie_estimation.filter.scalar_se2.ScalarSE2ESKF`, the subclass that the factory
  :func:`lie_estimation.filter.factory.make_eskf` returns for an SE2 X0 (``ESKF`` itself is always the generic one). It
  calls the same SE2 formulas of the library on Python floats and keeps the 3x3 algebra unrolled, because at this
  size each numpy call (~0.5-1 µs) costs more than the arithmetic it performs. The two agree to rounding
  (``test/test_eskf.py`` checks it); ``make_eskf(..., fast=False)`` forces the generic one;
* a lean one for a plain SE3 state, :class:`lie_estimation.filter.fast_se3.FastSE3ESKF`: the same kernels and numpy
  products in the same order, without the generic path's dispatch, so the same numbers bit for bit.

scipy (for the χ² gate quantiles) is imported on first use only: ``import lie_estimation`` stays numpy-only.
How the filter is meant to be used, with the conventions for twist noise, gating and late data: ``docs/eskf.md``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional, Sequence

import numpy as np

from ..lie.base import LieGroup
from ..sensors.base import LandmarkModel
from ..sensors.cartesian import CartesianLandmarkModel
from .linalg import inverse_pd, isfinite, landmark_inputs, psd, readonly
from .process import NOISE_MODELS, BiasedTwistModel, BodyTwistModel, Increment, ProcessModel, twist_to_tangent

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
        The measurement model of :meth:`correct_landmarks` (a :class:`~lie_estimation.sensors.base.LandmarkModel`);
        default the Cartesian y = X⁻¹·b of :class:`lie_estimation.sensors.cartesian.CartesianLandmarkModel`.
    fast:
        Accepted for the factory's signature (:func:`lie_estimation.filter.factory.make_eskf` chooses the scalar
        implementation); this class is always the generic one.
    """

    _innovation_hook: Any = None
    """Called as hook(z, Z⁻¹, R, d²) by every gated or accepted update when set (filter/adaptation.py)."""
    _innovation_hook2: Any = None
    """The scalar SE2 path's: hook(z0, z1, Z⁻¹00, Z⁻¹01, Z⁻¹11, R00, R01, R11, d²)."""
    _q_scale: float = 1.0
    _r_scale: float = 1.0
    """Noise scales the scalar SE2 path applies in its own branches (filter/adaptation.py); unused here."""
    _scales_natively: bool = False

    def __init__(
        self,
        X0: LieGroup,
        P0: Any,
        *,
        gate_probability: Optional[float] = 0.999,
        process_model: Optional[ProcessModel] = None,
        landmark_model: Optional[LandmarkModel] = None,
        fast: bool = True,
    ) -> None:
        if not isinstance(X0, LieGroup) or X0.shape != ():
            raise TypeError("X0 must be a single Lie group element")
        self.group: type = type(X0)
        self.dof: int = X0.DoF
        self.gate_probability = gate_probability
        self.process_model: ProcessModel = process_model if process_model is not None else BodyTwistModel()
        self.landmark_model: LandmarkModel = CartesianLandmarkModel() if landmark_model is None else landmark_model
        self.stats = FilterStats()
        self._eye = np.eye(self.dof)
        self._initial = (X0, self._check_P(P0))
        self._put(*self._initial)

    # --- state -------------------------------------------------------------------------------------------------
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
        """Whether a specialised implementation (:class:`~lie_estimation.filter.scalar_se2.ScalarSE2ESKF`,
        :class:`~lie_estimation.filter.fast_se3.FastSE3ESKF`) is in use."""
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
        if not psd(P):
            raise ValueError("P must be finite, symmetric and positive semi-definite")
        return readonly(0.5 * (P + P.T))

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

    def stack_states(self, states: Sequence[FilterState]) -> tuple[np.ndarray, np.ndarray]:
        """The parameters (n, k) and covariances (n, d, d) of n snapshots of this filter, the numbers
        :meth:`state_estimate` gives one by one (the lean filters gather them in a few numpy calls)."""
        if not states:
            raise ValueError("stack_states needs at least one snapshot")
        pairs = [self.state_estimate(s) for s in states]
        return np.stack([X.params for X, _ in pairs]), np.stack([P for _, P in pairs])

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
        if not (np.isfinite(u).all() and psd(W)) or (du_dx is not None and not np.isfinite(du_dx).all()):
            self.stats.invalid_predictions += 1
            return False
        X, P = self.X, self.P
        Xn, F, G = X.rplus(u, jacobians=True)
        if du_dx is not None:
            F = F + G @ np.asarray(du_dx, dtype=np.float64)
        Pn = F @ P @ F.T + G @ W @ G.T
        self._put(Xn, readonly(0.5 * (Pn + Pn.T)))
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
        if not dt >= 0.0 or not isfinite(dt):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        inc = self.process_model.increment(self.X, twist, cov, dt, noise=noise, interval=interval)
        return self.predict(inc.u, inc.W, du_dx=inc.du_dx)

    batch_predictions = False
    """Whether :meth:`predict_batch` is faster than its readings one by one (a Timeline then holds them for it)."""

    def predict_batch(self, twists: Sequence, covs: Sequence, dts: Sequence, *, noise: str = "density",
                      intervals: Optional[Sequence] = None) -> list[FilterState]:
        """:meth:`predict_twist` with each (twist, cov, dt[, interval]) in turn; returns the snapshot after each.

        Here one by one; an implementation whose steps share work (:attr:`batch_predictions`) overrides it."""
        out = []
        for k in range(len(dts)):
            self.predict_twist(twists[k], covs[k], dts[k], noise=noise,
                               interval=None if intervals is None else intervals[k])
            out.append(self.save_state())
        return out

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
        if not (np.isfinite(z).all() and np.isfinite(H).all() and (not check_R or psd(R))):
            stats.invalid += 1
            return Correction(False, "invalid", math.nan, m, id)
        P = self.P
        PHt = P @ H.T
        Z = H @ PHt + R
        Zi = inverse_pd(Z)
        if Zi is None:
            stats.invalid += 1
            return Correction(False, "invalid", math.nan, m, id)
        Ziz = Zi @ z
        d2 = float(z @ Ziz)
        if self._innovation_hook is not None:  # noise adaptation / whiteness (filter/adaptation.py)
            self._innovation_hook(z, Zi, R, d2)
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
        self._put(self.X.rplus(dx), readonly(0.5 * (Pn + Pn.T)))
        stats.accepted += 1
        return Correction(True, "accepted", d2, m, id)

    # --- landmarks -----------------------------------------------------------------------------------------------
    def correct_landmarks(
        self, ids: Any, points: Any, covs: Any, landmark_map: Any, *, model: Optional[LandmarkModel] = None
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
        ids_l, pts_l, covs_l = landmark_inputs(ids, points, covs, dim, False)
        out = []
        stats = self.stats
        innovation, valid = model.innovation, model.valid
        for lid, y, R in zip(ids_l, pts_l, covs_l):
            b = landmark_map.get(lid)
            if b is None:
                stats.unknown_id += 1
                out.append(Correction(False, "unknown_id", math.nan, dim, lid))
                continue
            if R is None or not valid(y):
                stats.invalid += 1
                out.append(Correction(False, "invalid", math.nan, dim, lid))
                continue
            y_pred, H = model.predict(self.X, np.array(b))
            # a model with angles in its measurement (bearings) wraps them in its innovation
            z = innovation(np.array(y), y_pred)
            out.append(self._correct(z, H, R, lid, False))  # R checked by landmark_inputs
        return out

def measurement_dim(model: LandmarkModel, landmark_map: Any) -> int:
    """Numbers per landmark in a reading: the model's ``measurement_dim`` if it sets one (a stereo pixel quadruple
    has 4), else (None) the map's dimension (a Cartesian or polar point)."""
    return model.measurement_dim or landmark_map.dim


