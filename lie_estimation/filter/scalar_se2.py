"""The scalar implementation of the ESKF for a plain SE2 state: what ``make_eskf(X0, P0)`` builds for an SE2 X0.

Same filter, same interface and the same numbers to rounding as the generic :class:`~lie_estimation.filter.eskf.ESKF`
(``test/test_eskf.py`` checks it): it calls the library's SE2 formulas on Python floats and keeps the 3x3 Kalman
algebra unrolled, because at this size each numpy call (~0.5-1 µs) costs more than the arithmetic it performs. The
state is kept as the 4 SE2 parameters and the upper triangle (p00, p01, p02, p11, p12, p22) of P, so P is symmetric
by construction. ``predict_twist`` and ``correct_landmarks`` are written out in full here (no dispatch call on the
hot path, whose cost a benchmark pins); a process or landmark model other than the plain ones, and every other
method, go to the generic implementation, which reads and writes the state through ``X``, ``P`` and ``_put``.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import numpy as np

from ..lie import se2 as _se2
from ..lie.kernels import SCALAR as _M
from ..lie.base import LieGroup
from ..lie.se2 import SE2
from ..sensors.cartesian import CartesianLandmarkModel
from ..sensors.landmarks import LandmarkMap
from .eskf import ESKF, Correction, FilterState
from .linalg import isfinite, landmark_inputs, new_tuple, psd3, readonly, sym3
from .process import NOISE_MODELS, BodyTwistModel, twist_to_tangent

__all__ = ["ScalarSE2ESKF"]

_se2_exp, _se2_compose, _se2_inverse = _se2._exp, _se2._compose, _se2._inverse
_se2_adjoint, _se2_act_jacobians, _se2_rplus_jacobians = _se2._adjoint, _se2._act_jacobians, _se2._rplus_jacobians


def _sym3_from_array(P: np.ndarray) -> tuple:
    (a, b, c), (d, e, f), (g, h, i) = P.tolist()
    return (a, 0.5 * (b + d), 0.5 * (c + g), e, 0.5 * (f + h), i)


def _scaled_psd3(w: Optional[tuple], s: float) -> Optional[tuple]:
    """W = Σ·s (upper triangles) if that is symmetric PSD (:func:`psd3`), else None; None stays None."""
    if w is None:
        return None
    w = (w[0] * s, w[1] * s, w[2] * s, w[3] * s, w[4] * s, w[5] * s)
    return w if psd3(w) else None


_NO_COVARIANCE = object()
"""Initial key of the twist covariance cache: matches no argument (not even None)."""


_SYM3_GATHER = [0, 1, 2, 1, 3, 4, 2, 4, 5]
"""Where the 9 entries of a 3x3 come from in the 6-tuple of its upper triangle (:func:`_sym3_to_array`)."""


def _sym3_to_array(p: tuple) -> np.ndarray:
    a, b, c, d, e, f = p
    return np.array((a, b, c, b, d, e, c, e, f)).reshape(3, 3)  # flat then reshape: half the cost of nested


class ScalarSE2ESKF(ESKF):
    """:class:`~lie_estimation.filter.eskf.ESKF` for a plain SE2 state on Python floats (see the module docstring)."""

    _scales_natively = True
    """Its scalar branches apply ``_q_scale`` and ``_r_scale`` themselves (filter/adaptation.py sets them)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._cov_cache: tuple = (_NO_COVARIANCE, None, None, None)  # (array, Σ, scale, W = Σ·scale or None)
        super().__init__(*args, **kwargs)

    @property
    def fast(self) -> bool:
        """Whether the scalar SE2 implementation is in use: always, for this class."""
        return True

    @property
    def X(self) -> LieGroup:
        """The current estimate X̂."""
        if self._X is None:
            self._X = SE2._wrap(self._x)
        return self._X

    @property
    def P(self) -> np.ndarray:
        """The covariance (3, 3) of the local error X ⊖ X̂, read-only."""
        if self._P is None:
            self._P = readonly(_sym3_to_array(self._p))
        return self._P

    def _put(self, X: LieGroup, P: np.ndarray) -> None:
        self._X, self._P = X, P
        self._x = tuple(X.params.tolist())
        self._p = _sym3_from_array(P)

    def save_state(self) -> FilterState:
        """A snapshot of estimate, covariance and counters (cheap: the stored values are immutable)."""
        return FilterState(self._x, self._p, self.stats.as_tuple())

    def state_estimate(self, state: FilterState) -> tuple[LieGroup, np.ndarray]:
        """The estimate X̂ and covariance P (read-only) held by a snapshot of this filter."""
        return SE2._wrap(state.x), readonly(_sym3_to_array(state.p))

    def stack_states(self, states: Sequence[FilterState]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`ESKF.stack_states <lie_estimation.filter.eskf.ESKF.stack_states>`: two arrays of the snapshots'
        tuples, the covariances' 6 entries gathered into 3x3 as :func:`_sym3_to_array` places them."""
        if not states:
            raise ValueError("stack_states needs at least one snapshot")
        return (np.array([s.x for s in states], dtype=np.float64),
                np.array([s.p for s in states], dtype=np.float64)[:, _SYM3_GATHER].reshape(-1, 3, 3))

    def restore_state(self, state: FilterState) -> None:
        """Return exactly (bit for bit) to a snapshot of this filter."""
        self._x, self._p = state.x, state.p
        self._X = self._P = None
        self.stats.load(state.stats)

    def predict(self, u: Any, W: Any, *, du_dx: Any = None) -> bool:
        """:meth:`ESKF.predict <lie_estimation.filter.eskf.ESKF.predict>` (scalar with the plain body-twist process
        model, which predict_twist then applies with dt = 1 s; generic otherwise, and with ``du_dx``)."""
        if du_dx is not None or type(self.process_model) is not BodyTwistModel:
            return super().predict(u, W, du_dx=du_dx)
        u = np.asarray(u, dtype=np.float64)
        W = np.asarray(W, dtype=np.float64)
        if u.shape != (3,) or W.shape != (3, 3):
            raise ValueError(f"predict needs u (3,) and W (3, 3), got {u.shape} and {W.shape}")
        return self.predict_twist(u, W, 1.0)  # u = twist·1 s, W = Σ·1 s (density): exactly u and W

    def predict_twist(
        self, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> bool:
        """:meth:`ESKF.predict_twist <lie_estimation.filter.eskf.ESKF.predict_twist>`."""
        if type(self.process_model) is not BodyTwistModel:
            return super().predict_twist(twist, cov, dt, noise=noise, interval=interval)
        dt = float(dt)
        if not dt >= 0.0 or not isfinite(dt):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        if noise == "density":
            sc = dt
        elif noise == "sample":
            sc = dt * (dt if interval is None else float(interval))
        else:
            raise ValueError(f"noise must be one of {NOISE_MODELS}, got {noise!r}")
        sc *= self._q_scale  # the process noise scale of filter/adaptation.py (1.0: exactly sc)
        t = twist if type(twist) is np.ndarray else np.asarray(twist, dtype=np.float64)
        t = t.tolist() if t.ndim == 1 else t.ravel().tolist()
        cached, w, cached_sc, ws = self._cov_cache
        if cov is cached and len(t) == 6:
            v0, v1, v2 = t[0], t[1], t[5]
            if sc != cached_sc:  # a new dt: scale and check again (the check is the same as for a fresh array)
                ws = _scaled_psd3(w, sc)
                self._cov_cache = (cached, w, sc, ws)
        else:
            c = (cov if type(cov) is np.ndarray else np.asarray(cov, dtype=np.float64)).ravel().tolist()
            if len(t) == 6 and len(c) == 36:  # ROS: (vx, vy, ωz) are entries 0, 1, 5
                v0, v1, v2 = t[0], t[1], t[5]
                c = (c[0], c[1], c[5], c[6], c[7], c[11], c[30], c[31], c[35])
            elif len(t) == 3 and len(c) == 9:
                v0, v1, v2 = t
            else:  # mixed forms (ROS twist with a 3x3 covariance, ...) or wrong shapes: the general conversion
                v, S = twist_to_tangent(SE2, twist, cov)
                (v0, v1, v2), c = v.tolist(), S.ravel().tolist()
            w = sym3(c)
            ws = _scaled_psd3(w, sc)
            # Odometry covariances rarely change, and a read-only array (the bag decoder returns one, reused while
            # the bytes do not change) cannot change behind our back: keep its checked, scaled conversion (W for
            # this dt) for the next message.
            if type(cov) is np.ndarray and not cov.flags.writeable and len(t) == 6 and len(c) == 9:
                self._cov_cache = (cov, w, sc, ws)
        u0, u1, u2 = v0 * dt, v1 * dt, v2 * dt
        if ws is None or not isfinite(u0 + u1 + u2):  # any inf or NaN makes the sum so
            self.stats.invalid_predictions += 1
            return False
        # Eqs. (99-100): X̂ ← X̂∘Exp(u), P ← F P Fᵀ + G W Gᵀ with F = Ad_{Exp(u)}⁻¹, G = Jr(u) from the library's
        # kernel for SE2.rplus(u, jacobians=True). Both blocks have the last row (0, 0, 1) (eqs. 159, 163: θ is
        # left alone), so their products with it are written out: bit for bit what the full 3x3 products give
        # (x·0 = 0, x·1 = x, y + 0 = y in floating point) for two thirds of the arithmetic (test_eskf.py checks
        # the structure and the equality).
        w00, w01, w02, w11, w12, w22 = ws
        x0, x1, x2, x3 = self._x  # passed one by one: a *tuple call costs twice as much
        (x0, x1, x2, x3, f00, f01, f02, f10, f11, f12, _, _, _,
         g00, g01, g02, g10, g11, g12, _, _, _) = _se2_rplus_jacobians(_M, x0, x1, x2, x3, u0, u1, u2)
        p00, p01, p02, p11, p12, p22 = self._p
        # rows 0, 1 of F P and of G W (their row 2 is that of P and of W)
        a00 = f00 * p00 + f01 * p01 + f02 * p02
        a01 = f00 * p01 + f01 * p11 + f02 * p12
        a02 = f00 * p02 + f01 * p12 + f02 * p22
        a10 = f10 * p00 + f11 * p01 + f12 * p02
        a11 = f10 * p01 + f11 * p11 + f12 * p12
        a12 = f10 * p02 + f11 * p12 + f12 * p22
        if w01 == 0.0 and w02 == 0.0 and w12 == 0.0:
            # a diagonal twist covariance, what most odometry drivers publish: the products with its zeros are
            # dropped, which changes nothing (x + 0 = x; G is finite)
            b00, b01, b02 = g00 * w00, g01 * w11, g02 * w22
            b10, b11, b12 = g10 * w00, g11 * w11, g12 * w22
        else:
            b00 = g00 * w00 + g01 * w01 + g02 * w02
            b01 = g00 * w01 + g01 * w11 + g02 * w12
            b02 = g00 * w02 + g01 * w12 + g02 * w22
            b10 = g10 * w00 + g11 * w01 + g12 * w02
            b11 = g10 * w01 + g11 * w11 + g12 * w12
            b12 = g10 * w02 + g11 * w12 + g12 * w22
        self._p = (
            a00 * f00 + a01 * f01 + a02 * f02 + b00 * g00 + b01 * g01 + b02 * g02,
            a00 * f10 + a01 * f11 + a02 * f12 + b00 * g10 + b01 * g11 + b02 * g12,
            a02 + b02,
            a10 * f10 + a11 * f11 + a12 * f12 + b10 * g10 + b11 * g11 + b12 * g12,
            a12 + b12,
            p22 + w22,
        )
        self._x = (x0, x1, x2, x3)
        self._X = self._P = None
        self.stats.predictions += 1
        return True

    def correct_landmarks(
        self, ids: Any, points: Any, covs: Any, landmark_map: Any, *, model: Any = None
    ) -> list[Correction]:
        """:meth:`ESKF.correct_landmarks <lie_estimation.filter.eskf.ESKF.correct_landmarks>`.

        For the Cartesian model on a 2D map the Kalman update of each landmark is inline in the loop (no method
        call per landmark): the arithmetic of the generic update on the upper triangle of P, with H by the chain
        rule of the library's SE2 kernels.
        """
        if model is None:
            model = self.landmark_model
        if type(model) is not CartesianLandmarkModel or landmark_map.dim != 2:
            return super().correct_landmarks(ids, points, covs, landmark_map, model=model)
        S = model.extrinsic
        if S is not None:
            # y = (X·S)⁻¹·b = S⁻¹·(X⁻¹·b): with a static S the measurement is moved to the body frame once,
            # (S·y, R_S R R_Sᵀ), which gives the same update as the model with the extrinsic.
            if type(S) is not SE2:
                raise TypeError("an SE2 state needs an SE2 extrinsic")
            sx, sy, sc, ss = S.params.tolist()
        if (type(covs) is np.ndarray and type(points) is np.ndarray and type(ids) is np.ndarray and ids.ndim == 1
                and points.shape == (len(ids), 2) and covs.shape == (len(ids), 2, 2)):
            # what the decoders hand out, one covariance per landmark: landmark_inputs' first case, without its
            # conversions and checks of other forms (a third of the update of a single landmark)
            ids, pts, covs = ids.tolist(), points.tolist(), covs.tolist()
        else:
            ids, pts, covs = landmark_inputs(ids, points, covs, 2, True)  # covariances unchecked: done below
        stats = self.stats
        gate = self._gates.get(2) or self._gate(2)
        # LandmarkMap.get without its method call
        get = landmark_map._tuples.get if type(landmark_map) is LandmarkMap else landmark_map.get
        out = []
        isfinite = math.isfinite
        hook = self._innovation_hook2  # noise adaptation / whiteness (filter/adaptation.py); None: plain filter
        rs = self._r_scale  # and its landmark noise scale (1.0: R as given)
        for lid, (y0, y1), r in zip(ids, pts, covs):
            b = get(lid)
            if b is None:
                stats.unknown_id += 1
                out.append(new_tuple(Correction, (False, "unknown_id", math.nan, 2, lid)))
                continue
            if r is not None:
                # R finite, symmetric to rounding and PSD (the test of _psd), here rather than in a call per entry
                (r00, r01), (r10, r11) = r
                if r01 != r10:  # (NaN included: it fails the tolerance test)
                    if abs(r01 - r10) <= 1e-9 * max(abs(r00), abs(r11), abs(r01), abs(r10)):
                        r01 = 0.5 * (r01 + r10)
                    else:
                        r = None
                if not (r00 >= 0.0 and r11 >= 0.0 and r00 * r11 - r01 * r01 >= -1e-12 * r00 * r11
                        and isfinite(r00 + r01 + r11)):
                    r = None
            if r is None or not isfinite(y0 + y1):
                stats.invalid += 1
                out.append(new_tuple(Correction, (False, "invalid", math.nan, 2, lid)))
                continue
            if rs != 1.0:
                r00, r01, r11 = r00 * rs, r01 * rs, r11 * rs
            if S is not None:
                y0, y1 = sx + sc * y0 - ss * y1, sy + ss * y0 + sc * y1
                t00 = sc * r00 - ss * r01
                t01 = sc * r01 - ss * r11
                t10 = ss * r00 + sc * r01
                t11 = ss * r01 + sc * r11
                r00, r01, r11 = t00 * sc - t01 * ss, t00 * ss + t01 * sc, t10 * ss + t11 * sc
            bx, by = b
            # (the kernels get their arguments one by one: a *tuple call costs twice as much)
            x0, x1, x2, x3 = self._x
            # H = J^{X⁻¹·b}_{X⁻¹} · J^{X⁻¹}_X, the chain rule of the library's Jacobians (act, inverse = -Ad_X)
            xi0, xi1, xi2, xi3 = _se2_inverse(_M, x0, x1, x2, x3)
            e0, e1, j00, j01, j02, j10, j11, j12 = _se2_act_jacobians(_M, xi0, xi1, xi2, xi3, bx, by)
            # Ad_X's last row is (0, 0, 1) (eq. 159): its products are written out, bit for bit the same
            a00, a01, a02, a10, a11, a12, _, _, _ = _se2_adjoint(_M, x0, x1, x2, x3)
            h00 = -(j00 * a00 + j01 * a10)
            h01 = -(j00 * a01 + j01 * a11)
            h02 = -(j00 * a02 + j01 * a12 + j02)
            h10 = -(j10 * a00 + j11 * a10)
            h11 = -(j10 * a01 + j11 * a11)
            h12 = -(j10 * a02 + j11 * a12 + j12)
            p00, p01, p02, p11, p12, p22 = self._p
            # M = P Hᵀ (3x2), Z = H M + R
            m00 = p00 * h00 + p01 * h01 + p02 * h02
            m10 = p01 * h00 + p11 * h01 + p12 * h02
            m20 = p02 * h00 + p12 * h01 + p22 * h02
            m01 = p00 * h10 + p01 * h11 + p02 * h12
            m11 = p01 * h10 + p11 * h11 + p12 * h12
            m21 = p02 * h10 + p12 * h11 + p22 * h12
            z00 = h00 * m00 + h01 * m10 + h02 * m20 + r00
            z01 = h00 * m01 + h01 * m11 + h02 * m21 + r01
            z11 = h10 * m01 + h11 * m11 + h12 * m21 + r11
            det = z00 * z11 - z01 * z01
            if not (z00 > 0.0 and det > 0.0 and isfinite(det)):
                stats.invalid += 1
                out.append(new_tuple(Correction, (False, "invalid", math.nan, 2, lid)))
                continue
            i00, i01, i11 = z11 / det, -z01 / det, z00 / det
            v0, v1 = y0 - e0, y1 - e1
            w0, w1 = i00 * v0 + i01 * v1, i01 * v0 + i11 * v1  # Z⁻¹ z
            d2 = v0 * w0 + v1 * w1
            if hook is not None:
                hook(v0, v1, i00, i01, i11, r00, r01, r11, d2)
            if d2 > gate:
                stats.gated += 1
                out.append(new_tuple(Correction, (False, "gated", d2, 2, lid)))
                continue
            # K = M Z⁻¹, δx = K z = M (Z⁻¹ z)
            k00, k01 = m00 * i00 + m01 * i01, m00 * i01 + m01 * i11
            k10, k11 = m10 * i00 + m11 * i01, m10 * i01 + m11 * i11
            k20, k21 = m20 * i00 + m21 * i01, m20 * i01 + m21 * i11
            d0, d1, d2x = m00 * w0 + m01 * w1, m10 * w0 + m11 * w1, m20 * w0 + m21 * w1
            # Joseph form P ← A P Aᵀ + K R Kᵀ, A = I - K H, expanded for the symmetric P (H P = Mᵀ) and regrouped:
            # P - K Mᵀ - M Kᵀ + K Z Kᵀ = P - K Mᵀ + L Kᵀ with L = K Z - M. This holds for any gain K, so an error δ
            # in K still costs only δ Z δᵀ in P (the Joseph property); with the optimal K, L is the rounding error
            # of K. Upper triangle only: 72 operations instead of the 102 of A P Aᵀ + K R Kᵀ.
            l00 = k00 * z00 + k01 * z01 - m00
            l01 = k00 * z01 + k01 * z11 - m01
            l10 = k10 * z00 + k11 * z01 - m10
            l11 = k10 * z01 + k11 * z11 - m11
            l20 = k20 * z00 + k21 * z01 - m20
            l21 = k20 * z01 + k21 * z11 - m21
            n00 = p00 - (k00 * m00 + k01 * m01) + (l00 * k00 + l01 * k01)
            n01 = p01 - (k00 * m10 + k01 * m11) + (l00 * k10 + l01 * k11)
            n02 = p02 - (k00 * m20 + k01 * m21) + (l00 * k20 + l01 * k21)
            n11 = p11 - (k10 * m10 + k11 * m11) + (l10 * k10 + l11 * k11)
            n12 = p12 - (k10 * m20 + k11 * m21) + (l10 * k20 + l11 * k21)
            n22 = p22 - (k20 * m20 + k21 * m21) + (l20 * k20 + l21 * k21)
            if not isfinite(d0 + d1 + d2x + n00 + n01 + n02 + n11 + n12 + n22):  # any inf or NaN makes the sum so
                stats.invalid += 1
                out.append(new_tuple(Correction, (False, "invalid", d2, 2, lid)))
                continue
            t0, t1, t2, t3 = _se2_exp(_M, d0, d1, d2x)
            self._x = _se2_compose(_M, x0, x1, x2, x3, t0, t1, t2, t3)
            self._p = (n00, n01, n02, n11, n12, n22)
            self._X = self._P = None
            stats.accepted += 1
            out.append(new_tuple(Correction, (True, "accepted", d2, 2, lid)))
        return out
