"""The lean implementation of the ESKF for a plain SE3 state: what ``make_eskf(X0, P0)`` builds for an SE3 X0.

Same filter, same interface and the same numbers, bit for bit, as the generic :class:`~lie_estimation.filter.eskf.ESKF`
(``test/test_eskf.py`` checks it over a bag): it calls the library's SE3 component kernels on Python floats in the
order the generic path does and the same numpy products on the 6x6 matrices, without the generic path's per-call
dispatch, shape handling and checks that cannot fail here. At 6x6 the numpy products are cheaper than unrolled
float arithmetic (as the SE2 filter does at 3x3), so P stays an array.

What it saves, per odometry message: the group-value wrapping and broadcasting of ``rplus(jacobians=True)``, the
process model's tangent conversion, and the eigenvalue test of W = Σ·dt, which is done once per distinct odometry
covariance (Σ symmetric PSD ⇒ Σ·s is, for s ≥ 0). Per landmark: the model's ``predict`` call chain. A process or
landmark model other than the plain ones, an extrinsic, and every other method go to the generic implementation.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import numpy as np

from ..lie import se3 as _se3
from ..lie.kernels import SCALAR as _M
from ..lie.base import LieGroup
from ..lie.se3 import SE3
from ..sensors.cartesian import CartesianLandmarkModel
from ..sensors.landmarks import LandmarkMap
from .eskf import ESKF, Correction, FilterState
from .linalg import inverse_pd, isfinite, landmark_inputs, new_tuple, psd, readonly
from .process import BodyTwistModel, noise_scale

__all__ = ["FastSE3ESKF"]

_exp, _compose, _inverse = _se3._exp, _se3._compose, _se3._inverse
_adjoint, _jr, _act, _act_jacobian = _se3._adjoint, _se3._jr, _se3._act, _se3._act_jacobian

_NO_COVARIANCE = object()
"""Initial key of the twist covariance cache: matches no argument (not even None)."""


def _matrix(entries: tuple, rows: int) -> np.ndarray:
    return np.array(entries).reshape(rows, -1)


class FastSE3ESKF(ESKF):
    """:class:`~lie_estimation.filter.eskf.ESKF` for a plain SE3 state, lean (see the module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._cov_cache: tuple = (_NO_COVARIANCE, None, None, None)  # (array, Σ or None, scale, W = Σ·scale)
        super().__init__(*args, **kwargs)

    @property
    def fast(self) -> bool:
        """Whether a specialised implementation is in use: always, for this class."""
        return True

    # The estimate is also kept as its 7 parameters, the kernels' arguments, so that no step reads them back from X.
    def _put(self, X: LieGroup, P: np.ndarray) -> None:
        self._X, self._P = X, P
        self._x = tuple(X.params.tolist())

    def restore_state(self, state: FilterState) -> None:
        """Return exactly (bit for bit) to a snapshot of this filter."""
        super().restore_state(state)
        self._x = tuple(state.x.params.tolist())

    def stack_states(self, states: Sequence[FilterState]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`ESKF.stack_states <lie_estimation.filter.eskf.ESKF.stack_states>` from the estimates' own
        parameters (a tuple fresh from a kernel, or an array) in one call."""
        if not states:
            raise ValueError("stack_states needs at least one snapshot")
        return np.array([s.x._v for s in states], dtype=np.float64), np.stack([s.p for s in states])

    def _set(self, x: tuple, P: np.ndarray) -> None:
        self._x = x
        self._X = SE3._wrap(x)
        self._P = readonly(0.5 * (P + P.T))

    def predict(self, u: Any, W: Any, *, du_dx: Any = None) -> bool:
        """:meth:`ESKF.predict <lie_estimation.filter.eskf.ESKF.predict>`: generic (its checks are the interface's)."""
        return super().predict(u, W, du_dx=du_dx)

    def _twist_noise(self, cov: Any, sc: float) -> Optional[np.ndarray]:
        """W = Σ·sc for the twist covariance ``cov`` (ROS 6x6 = SE3 tangent order), None if Σ is not symmetric PSD.

        A read-only array (the bag decoder returns one, reused while the message bytes do not change) cannot change
        behind our back: its check, and W for the last scale, are kept for the next message.
        """
        cached, S, cached_sc, W = self._cov_cache
        if cov is not cached:
            C = np.asarray(cov, dtype=np.float64)
            if C.shape == (36,):
                C = C.reshape(6, 6)
            if C.shape != (6, 6):
                raise ValueError(f"twist covariance for SE3 must be (6, 6) or its 36 entries, got {C.shape}")
            S = C if psd(C) else None
            cached_sc = W = None
            if not (type(cov) is np.ndarray and not cov.flags.writeable):
                return None if S is None else S * sc
        if sc != cached_sc:
            W = None if S is None else S * sc
            self._cov_cache = (cov, S, sc, W)
        return W

    def predict_twist(
        self, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> bool:
        """:meth:`ESKF.predict_twist <lie_estimation.filter.eskf.ESKF.predict_twist>`."""
        if type(self.process_model) is not BodyTwistModel or self.process_model.pose_block != 0:
            return super().predict_twist(twist, cov, dt, noise=noise, interval=interval)
        dt = float(dt)
        if not dt >= 0.0 or not isfinite(dt):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        sc = noise_scale(noise, dt, interval)
        t = twist if type(twist) is np.ndarray else np.asarray(twist, dtype=np.float64)
        if t.size != 6:
            raise ValueError(f"twist for SE3 must have 6 entries, got {t.shape}")
        u = (t.reshape(-1) * dt).tolist()  # u = twist·dt, as the process model computes it
        W = self._twist_noise(cov, sc)
        if W is None or not isfinite(sum(u)):  # any inf or NaN makes the sum so
            self.stats.invalid_predictions += 1
            return False
        # Eqs. (99-100): X̂ ← X̂∘Exp(u), P ← F P Fᵀ + G W Gᵀ with F = Ad_{Exp(u)}⁻¹ (eq. 80) and G = Jr(u) (eq. 81),
        # the kernels and products of SE3.rplus(u, jacobians=True) and ESKF.predict, in their order.
        E = _exp(_M, *u)
        if not isfinite(sum(E)):
            self.stats.invalid_predictions += 1
            return False
        F = _matrix(_adjoint(_M, *_inverse(_M, *E)), 6)
        G = _matrix(_jr(_M, *u), 6)
        self._set(_compose(_M, *self._x, *E), F @ self._P @ F.T + G @ W @ G.T)
        self.stats.predictions += 1
        return True

    def correct_landmarks(
        self, ids: Any, points: Any, covs: Any, landmark_map: Any, *, model: Any = None
    ) -> list[Correction]:
        """:meth:`ESKF.correct_landmarks <lie_estimation.filter.eskf.ESKF.correct_landmarks>`.

        For the Cartesian model of a 3D map without extrinsic the update of each landmark is inline: y = X⁻¹·b and
        H = J^{X⁻¹·b}_{X⁻¹}·(−Ad_X) (eqs. 182, 176) from the kernels, then the generic Kalman update.
        """
        if model is None:
            model = self.landmark_model
        if (type(model) is not CartesianLandmarkModel or model.extrinsic is not None or model.pose_block != 0
                or landmark_map.dim != 3):
            return super().correct_landmarks(ids, points, covs, landmark_map, model=model)
        ids_l, pts_l, covs_l = landmark_inputs(ids, points, covs, 3, False)
        stats = self.stats
        get = landmark_map._tuples.get if type(landmark_map) is LandmarkMap else landmark_map.get
        gate = self._gates.get(3) or self._gate(3)
        out = []
        for lid, y, R in zip(ids_l, pts_l, covs_l):
            b = get(lid)
            if b is None:
                stats.unknown_id += 1
                out.append(new_tuple(Correction, (False, "unknown_id", math.nan, 3, lid)))
                continue
            if R is None or not isfinite(sum(y)):
                stats.invalid += 1
                out.append(new_tuple(Correction, (False, "invalid", math.nan, 3, lid)))
                continue
            x = self._x
            xi = _inverse(_M, *x)
            b0, b1, b2 = b
            e0, e1, e2 = _act(_M, *xi, b0, b1, b2)
            H = _matrix(_act_jacobian(_M, *xi, b0, b1, b2), 3) @ -_matrix(_adjoint(_M, *x), 6)
            z = np.array((y[0] - e0, y[1] - e1, y[2] - e2))
            out.append(self._update(z, H, R, lid, gate))
        return out

    def _update(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, lid: Any, gate: float) -> Correction:
        """ESKF._correct's Kalman update (Joseph form) for z, H and a checked R, less the checks of its inputs."""
        stats = self.stats
        P = self._P
        PHt = P @ H.T
        Zi = inverse_pd(H @ PHt + R)
        if Zi is None:
            stats.invalid += 1
            return new_tuple(Correction, (False, "invalid", math.nan, 3, lid))
        Ziz = Zi @ z
        d2 = float(z @ Ziz)
        if self._innovation_hook is not None:  # noise adaptation / whiteness (filter/adaptation.py)
            self._innovation_hook(z, Zi, R, d2)
        if d2 > gate:
            stats.gated += 1
            return new_tuple(Correction, (False, "gated", d2, 3, lid))
        K = PHt @ Zi
        dx = (PHt @ Ziz).tolist()
        A = self._eye - K @ H
        Pn = A @ P @ A.T + K @ R @ K.T
        E = _exp(_M, *dx)
        if not (isfinite(sum(E)) and np.isfinite(Pn).all()):
            stats.invalid += 1
            return new_tuple(Correction, (False, "invalid", d2, 3, lid))
        self._set(_compose(_M, *self._x, *E), Pn)
        stats.accepted += 1
        return new_tuple(Correction, (True, "accepted", d2, 3, lid))
