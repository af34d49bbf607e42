"""The lean implementation of the ESKF for the ``imu`` process model: what ``make_eskf`` builds for an
``imu_state`` X0 (Bundle(SE23, R³, R³)) with an :class:`~lie_estimation.filter.imu.ImuModel`.

Same filter, same interface and the same numbers to rounding (1e-12 relative; ``test/test_fast_imu.py`` compares
both over a long simulated run with landmarks, state and covariance) as the generic
:class:`~lie_estimation.filter.eskf.ESKF` driven by ``ImuModel.increment``. The generic step hands the filter
u = X̂⁺ ⊖ X̂ with the ``du_dx`` and W that make F = Ad⁻¹_{Exp(u)} + Jr(u)·du_dx and G W Gᵀ equal to the exact
transition Φ and noise Q of :mod:`lie_estimation.filter.imu`; this one applies X̂⁺ = X̂ ∘ D and P⁺ = Φ P Φᵀ + Q
directly (D = (ΔR, d_p, d_v), the increment of the imu module's docstring), so it skips u, Log, Exp, the Jacobians
Jr(u) and Jr⁻¹(u), the Bundle objects of ``rplus(jacobians=True)`` and the eigenvalue test of W.

What it does per IMU message, and why it is cheap:

* the mean on Python floats with the library's SO(3) kernels (``half_angle``, ``rotation_matrix``, ``rotate``,
  ``quaternion_product``, ``jacobian_terms``: the rotation of X̂⁺ is the generic step's bit for bit);
* Φ is block-structured: with ΔRᵀ's rows r_i, the pose rows are (ΔRᵀ, dt·ΔRᵀ, −ΔRᵀ[Δp]×, ...) where row i of
  −ΔRᵀ[x]× is x × r_i, and the bias columns are the input matrix B of the reading's noise (the reading and its bias
  enter the step the same way). So the noise is folded into the same products: A = [Φ | B | I_walk] (15x27) and
  P⁺ = A·blockdiag(P, S/dt, N_b²·dt)·Aᵀ, two 27-wide numpy products. A's 9 varying rows are one product of a
  constant map with the 27 numbers they are made of, packed in one ``struct.pack_into``, times dt to each entry's
  power (:func:`_row_maps`; folded into the map while dt repeats). A density's 1/dt is in B's columns as 1/√dt, so
  the noise block is S itself and a new dt (real stamps jitter) costs a gather and the walk's product;
* a message's covariance is reordered and checked for PSD only when its bytes change (Σ PSD ⇒ B Σ Bᵀ PSD);
* P is symmetrised when it is read (``P``, snapshots' ``state_estimate``, the updates), not per prediction, and the
  predictions go on from the product itself: the asymmetry one prediction leaves is a rounding error (~1e-16
  relative) that the next products carry along, not amplify, and reading P changes nothing later.

Anything else (another process model, ``predict`` with an explicit increment, landmark updates, every other
method) goes to the generic implementation, which reads and writes the state through ``X``, ``P`` and ``_put``.
A non-finite reading is counted as an invalid prediction (the generic path raises in Exp).

:class:`FastGyroOdometryESKF` is the same idea for ``gyro_odometry`` (Bundle(SE2, R¹)): the generic step's own
arithmetic without its dispatch, bit for bit.
"""

from __future__ import annotations

import math
import struct
from typing import Any, Optional, Sequence

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..lie import se2 as _se2
from ..lie.kernels import SCALAR as _M
from ..lie.kernels import c_sin, sinc_half
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..lie.se23 import SE23
from ..lie.so3 import half_angle, jacobian_terms, quaternion_product, rotate, rotation_matrix
from .eskf import ESKF, FilterState
from .imu import GyroOdometryModel, ImuModel
from .imu_batch import propagate
from .linalg import isfinite, psd, psd3, readonly, sym3
from .process import noise_scale

__all__ = ["FastImuESKF", "FastGyroOdometryESKF", "IMU_STATE", "GYRO_STATE"]

IMU_STATE = Bundle.of(SE23, Rn.of(3), Rn.of(3))
"""The class of the ``imu`` model's state (:func:`~lie_estimation.filter.imu.imu_state`)."""
GYRO_STATE = Bundle.of(SE2, Rn.of(1))
"""The class of the ``gyro_odometry`` model's state (:func:`~lie_estimation.filter.imu.gyro_odometry_state`)."""
_se2_rplus_jacobians = _se2._rplus_jacobians

MIN_BATCH = 100
"""The fewest readings :meth:`FastImuESKF.predict_batch` computes together: below, the lean step one by one is
faster (`bench/bench_imu.py` measures both: the batch has a fixed cost of about 60 numpy calls)."""

_V27 = struct.Struct("<27d")
_V45 = struct.Struct("<45d")
_NO_KEY = object()


def _mul3(a: tuple, b: tuple) -> tuple:
    """a·b for row-major 3x3 tuples."""
    return tuple(a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j] for i in range(3) for j in range(3))


def _row_maps(extrinsic: bool) -> tuple:
    """(L, powers): L (243, n) and powers (243,) such that the 9 pose rows of A = [Φ | B | 0] (15x27, row-major)
    are (L·v)·dt^powers, v the step's numbers: ΔR (row-major d, so ΔRᵀ's row i is r_i = (d_i, d_{3+i}, d_{6+i})),
    c_i = Δv × r_i (row i of −ΔRᵀ[Δv]×), Jr(ω dt) and, with an extrinsic, Jr R_BI, ΔRᵀ R_BI and ΔRᵀ (∂a/∂b_g) in
    place of Jr (n = 27 or 45). Φ's rows (imu module docstring) are

        ρ: (r_i, dt r_i, ½dt c_i, ½dt² (ΔRᵀ ∂a/∂b_g)_i, −½dt² (ΔRᵀ R_BI)_i)
        ν: (0, r_i, c_i, dt (ΔRᵀ ∂a/∂b_g)_i, −dt (ΔRᵀ R_BI)_i)
        θ: (0, 0, r_i, −dt (Jr R_BI)_i, 0)

    and B's columns (noise of ω, of a) are Φ's (b_g, b_a) columns: the reading and its bias enter the step alike.
    Each entry of A is one coefficient (±1, ±½) times one number times a power of dt, so neither L nor the powers
    depend on dt: a new dt costs one gather of (1, dt, dt², √dt, dt√dt), not a new map (real stamps jitter). The
    second row of powers is for a density S of the reading's noise (S/dt per reading): its 1/dt goes into B's
    columns as 1/√dt, so that the noise block of the augmented covariance is S itself, whatever dt."""
    n = 45 if extrinsic else 27
    L = np.zeros((243, n))
    powers = np.zeros((2, 243), dtype=np.intp)  # indices into (1, dt, dt², √dt, dt√dt): as given, and as density

    def put(row: int, col: int, j: int, power: int, coef: float) -> None:
        at = 27 * row + col
        L[at, j] = coef
        powers[:, at] = power
        if 9 <= col < 15:  # a bias column and its noise column; for a density S, B (S/dt) Bᵀ = (B/√dt) S (B/√dt)ᵀ:
            L[at + 6, j] = coef  # dt^(p − ½) there (p = 1, 2: √dt, dt√dt)
            powers[0, at + 6], powers[1, at + 6] = power, 2 + power

    for i in range(3):
        for k in range(3):
            r, ci, jr = 3 * k + i, 9 + 3 * i + k, 18 + 3 * i + k
            dr, dc = (27 + 3 * i + k, 36 + 3 * i + k) if extrinsic else (r, None)
            put(i, k, r, 0, 1.0)
            put(i, 3 + k, r, 1, 1.0)
            put(i, 6 + k, ci, 1, 0.5)
            put(i, 12 + k, dr, 2, -0.5)
            put(3 + i, 3 + k, r, 0, 1.0)
            put(3 + i, 6 + k, ci, 0, 1.0)
            put(3 + i, 12 + k, dr, 1, -1.0)
            put(6 + i, 6 + k, r, 0, 1.0)
            put(6 + i, 9 + k, jr, 1, -1.0)
            if dc is not None:
                put(i, 9 + k, dc, 2, 0.5)
                put(3 + i, 9 + k, dc, 1, 1.0)
    return L, powers


_MAPS = {False: _row_maps(False), True: _row_maps(True)}
_ORDER = np.ix_((3, 4, 5, 0, 1, 2), (3, 4, 5, 0, 1, 2))  # a reading's (a, ω) covariance in Φ's bias order (ω, a)


def _extrinsic_blocks(model: ImuModel, d: tuple, J: tuple, w: tuple) -> tuple:
    """Jr R_BI, ΔRᵀ R_BI and ΔRᵀ ∂a/∂b_g with ∂a/∂b_g = (ω pᵀ + (ω·p) I − 2 p ωᵀ) R_BI, the lever arm's
    (ImuModel.body_inputs; zero without one), row-major."""
    Rbi = model._R_bi_t
    Dt = (d[0], d[3], d[6], d[1], d[4], d[7], d[2], d[5], d[8])
    if model._lever:
        w0, w1, w2 = w
        l0, l1, l2 = model._p_bi_t
        wp = w0 * l0 + w1 * l1 + w2 * l2
        C = (w0 * l0 + wp - 2.0 * l0 * w0, w0 * l1 - 2.0 * l0 * w1, w0 * l2 - 2.0 * l0 * w2,
             w1 * l0 - 2.0 * l1 * w0, w1 * l1 + wp - 2.0 * l1 * w1, w1 * l2 - 2.0 * l1 * w2,
             w2 * l0 - 2.0 * l2 * w0, w2 * l1 - 2.0 * l2 * w1, w2 * l2 + wp - 2.0 * l2 * w2)
        DC = _mul3(Dt, _mul3(C, Rbi))
    else:
        DC = (0.0,) * 9
    return _mul3(J, Rbi) + _mul3(Dt, Rbi) + DC


class FastImuESKF(ESKF):
    """:class:`~lie_estimation.filter.eskf.ESKF` for the ``imu`` model's state, lean (see the module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._noise_key: tuple = (_NO_KEY,)  # (covariance bytes or None, dt, noise model, process model)
        self._cov_key: tuple = (_NO_KEY,)  # (covariance bytes or None, process model)
        self._noise_ok = False
        self._S: Optional[np.ndarray] = None  # the reading's noise (6x6 in Φ's bias order) and whether it is a density
        self._S_density = True
        A = np.zeros((15, 27))
        for j in range(6):  # the bias rows: identity on the biases and on their random walks
            A[9 + j, 9 + j] = A[9 + j, 21 + j] = 1.0
        self._A = A
        self._At = A.T
        self._A_top = A.reshape(-1)[:243]  # a view: the 9 pose rows, written by one product per step
        self._v = np.zeros(45)
        self._L, self._powers = _MAPS[True]
        self._dt_powers = np.ones(243)  # dt to the powers, for the last (dt, extrinsic, density)
        self._map_key: tuple = (None,)
        self._L_dt: Optional[np.ndarray] = None  # L with the powers in, once a dt repeats
        self._map_extrinsic = True
        self._M = np.zeros((15, 27))  # A·blockdiag(P, N), the first product
        self._Paug = Pa = np.zeros((27, 27))
        self._N_reading, self._N_walk = Pa[15:21, 15:21], Pa[21:27, 21:27]  # views: the noise block's two parts
        self._P_block = Pa[:15, :15]
        self._walk = np.zeros((6, 6))  # diag(N_bg², N_ba²) of the model the block was made for
        self._pw = np.ones(5)  # (1, dt, dt², √dt, dt√dt): the powers of dt in A
        super().__init__(*args, **kwargs)

    # --- state: the 16 parameters as floats, P as the last product (symmetrised on reading) ---------------------
    @property
    def X(self) -> LieGroup:
        """The current estimate X̂ (built from the 16 parameters when first read after a prediction)."""
        X = self._X
        if X is None:
            X = self._X = IMU_STATE._wrap(self._x)
        return X

    @property
    def fast(self) -> bool:
        """True: the lean IMU implementation is in use."""
        return True

    @property
    def P(self) -> np.ndarray:
        """The covariance (15, 15) of the local error X ⊖ X̂, read-only."""
        P = self._Ps
        if P is None:  # cached; the predictions go on from the product itself, so reading P changes nothing
            Pr = self._P
            P = self._Ps = readonly(0.5 * (Pr + Pr.T))
        return P

    def _put(self, X: LieGroup, P: np.ndarray) -> None:
        self._X, self._P, self._Ps = X, P, P
        self._x = tuple(X.params.tolist())

    def save_state(self) -> FilterState:
        """A snapshot of estimate, covariance and counters (cheap: the stored values are immutable)."""
        return FilterState(self._x, (self._P, self._Ps), self.stats.as_tuple())

    def state_estimate(self, state: FilterState) -> tuple[LieGroup, np.ndarray]:
        """The estimate X̂ and covariance P (read-only) held by a snapshot of this filter."""
        Pr, Ps = state.p
        return IMU_STATE._wrap(state.x), readonly(0.5 * (Pr + Pr.T)) if Ps is None else Ps

    def restore_state(self, state: FilterState) -> None:
        """Return exactly (bit for bit) to a snapshot of this filter."""
        self._x = state.x
        self._P, self._Ps = state.p
        self._X = None
        self.stats.load(state.stats)

    # --- prediction ----------------------------------------------------------------------------------------------
    def _noise(self, model: ImuModel, C: Optional[np.ndarray], ck: Optional[bytes], dt: float, noise: str) -> bool:
        """Write blockdiag(S_n, N_bg²·dt, N_ba²·dt) into the augmented covariance (rows/columns 15-26), S_n the
        reading's noise covariance in Φ's bias order (ω, a) as ``ImuModel.increment`` forms it from the message's
        covariance C (None, or all zero: the model's densities, S_n = S/dt); False if C is not symmetric PSD (the
        generic step's W would not be: B has full column rank). C is reordered and checked only when its bytes
        (``ck``) change; a new dt costs two products into the block."""
        if self._cov_key[0] != ck or self._cov_key[1] is not model:
            S, density = None, True
            if C is not None:
                C = C.reshape(6, 6)
                if C.any():
                    if not psd(C):
                        self._cov_key, self._S = (ck, model), None
                        return False
                    S, density = C, False
            self._S = (model._density_matrix if S is None else S)[_ORDER]
            self._S_density = density
            self._walk[:3, :3], self._walk[3:, 3:] = model._gyro_walk, model._accel_walk
            self._cov_key = (ck, model)
            self._N_reading[...] = self._S  # S/dt for a density: its 1/√dt is in A's noise columns (_row_maps)
        if self._S is None:
            return False
        np.multiply(self._walk, dt, out=self._N_walk)
        return True

    def _map(self, key: tuple) -> None:
        """For key = (dt, extrinsic, density): the row map of the extrinsic case or not (:func:`_row_maps`) and dt
        to its powers."""
        dt, extrinsic, density = key
        if extrinsic is not self._map_extrinsic:
            self._L, self._powers = _MAPS[extrinsic]
            self._v = np.zeros(self._L.shape[1])
            self._map_extrinsic = extrinsic
        r = math.sqrt(dt)
        self._pw[1:] = (dt, dt * dt, r, dt * r)
        self._dt_powers = self._pw[self._powers[int(density)]]
        self._map_key, self._L_dt = key, None

    def predict_twist(
        self, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> bool:
        """:meth:`ESKF.predict_twist <lie_estimation.filter.eskf.ESKF.predict_twist>` with the IMU reading
        (a_x, a_y, a_z, ω_x, ω_y, ω_z) as ``twist`` (:meth:`ImuModel.increment`)."""
        model = self.process_model
        if type(model) is not ImuModel:
            return super().predict_twist(twist, cov, dt, noise=noise, interval=interval)
        dt = float(dt)
        if not dt > 0.0 or not isfinite(dt):  # dt = 0 (and the errors of a bad dt): the generic step
            return super().predict_twist(twist, cov, dt, noise=noise, interval=interval)
        t = twist if type(twist) is np.ndarray else np.asarray(twist, dtype=np.float64)
        if t.size != 6:
            raise ValueError(f"an IMU reading is 6 numbers (ax, ay, az, wx, wy, wz), got {t.shape}")
        am0, am1, am2, wm0, wm1, wm2 = t.tolist() if t.ndim == 1 else t.ravel().tolist()
        # the noise block is rebuilt (and a message's covariance checked) only when its inputs change: the key is
        # the covariance's bytes, so an array reused or refilled with the same numbers costs one comparison
        C = None
        if cov is not None:
            C = cov if type(cov) is np.ndarray and cov.dtype == np.float64 else np.asarray(cov, dtype=np.float64)
        key = (None if C is None else C.tobytes(), dt, noise, model)
        if key != self._noise_key:
            self._noise_ok = self._noise(model, C, key[0], dt, noise)
            self._noise_key = key
        if not (self._noise_ok and isfinite(am0 + am1 + am2 + wm0 + wm1 + wm2)):
            self.stats.invalid_predictions += 1
            return False
        x = self._x
        px, py, pz, qx, qy, qz, qw, vx, vy, vz, bg0, bg1, bg2, ba0, ba1, ba2 = x
        # the body inputs (ImuModel.body_inputs), the biases removed
        w0, w1, w2 = wm0 - bg0, wm1 - bg1, wm2 - bg2
        a0, a1, a2 = am0 - ba0, am1 - ba1, am2 - ba2
        ext = None
        if model._R_bi_t is not None:
            ext = model._R_bi_t
            w0, w1, w2 = (ext[0] * w0 + ext[1] * w1 + ext[2] * w2, ext[3] * w0 + ext[4] * w1 + ext[5] * w2,
                          ext[6] * w0 + ext[7] * w1 + ext[8] * w2)
            a0, a1, a2 = (ext[0] * a0 + ext[1] * a1 + ext[2] * a2, ext[3] * a0 + ext[4] * a1 + ext[5] * a2,
                          ext[6] * a0 + ext[7] * a1 + ext[8] * a2)
            if model._lever:  # the centripetal term −ω × (ω × p) and its Jacobian in b_g (ImuModel.body_inputs)
                l0, l1, l2 = model._p_bi_t
                c0, c1, c2 = w1 * l2 - w2 * l1, w2 * l0 - w0 * l2, w0 * l1 - w1 * l0
                a0 -= w1 * c2 - w2 * c1
                a1 -= w2 * c0 - w0 * c2
                a2 -= w0 * c1 - w1 * c0
        # ΔR = Exp(ω dt) (eq. 132) and Jr(ω dt) (eq. 143) from one set of trigonometric terms, as SE23's Exp and
        # SO3's Jr form them; the mean X̂⁺ = X̂ ∘ D, D = (ΔR, Δv + Rᵀg dt, Rᵀv dt + Δp + ½Rᵀg dt²)
        th0, th1, th2 = w0 * dt, w1 * dt, w2 * dt
        t_, sh, ch = half_angle(_M, th0, th1, th2)
        sc = sinc_half(_M, t_, sh)
        k = 0.5 * sc
        eq = (k * th0, k * th1, k * th2, ch)
        d0, d1, d2, d3, d4, d5, d6, d7, d8 = rotation_matrix(_M, *eq)
        J = jacobian_terms(_M, th0, th1, th2, -k * sc, c_sin(_M, t_, 2.0 * sh * ch))
        v0, v1, v2 = a0 * dt, a1 * dt, a2 * dt  # Δv
        h = 0.5 * dt
        hh = h * dt
        gx, gy, gz = model._g
        rx, ry, rz = rotate(_M, qx, qy, qz, qw, v0, v1, v2)
        q0, q1, q2, q3 = quaternion_product(_M, qx, qy, qz, qw, *eq)
        x = (px + vx * dt + h * rx + hh * gx, py + vy * dt + h * ry + hh * gy, pz + vz * dt + h * rz + hh * gz,
             q0, q1, q2, q3, vx + rx + gx * dt, vy + ry + gy * dt, vz + rz + gz * dt, bg0, bg1, bg2, ba0, ba1, ba2)
        # the 9 pose rows of A from the 27 (45) numbers they are made of: (L·v)·dt^powers (_row_maps)
        c = (v1 * d6 - v2 * d3, v2 * d0 - v0 * d6, v0 * d3 - v1 * d0, v1 * d7 - v2 * d4, v2 * d1 - v0 * d7,
             v0 * d4 - v1 * d1, v1 * d8 - v2 * d5, v2 * d2 - v0 * d8, v0 * d5 - v1 * d2)  # Δv × r_i, i = 0, 1, 2
        mk = (dt, ext is not None, noise != "sample" or self._S_density)
        if mk != self._map_key:
            self._map(mk)
        elif self._L_dt is None:  # the same dt twice: the powers go into the map, one product per step from now on
            self._L_dt = self._L * self._dt_powers[:, None]
        if ext is None:
            _V27.pack_into(self._v, 0, d0, d1, d2, d3, d4, d5, d6, d7, d8, *c, *J)
        else:
            _V45.pack_into(self._v, 0, d0, d1, d2, d3, d4, d5, d6, d7, d8, *c,
                           *_extrinsic_blocks(model, (d0, d1, d2, d3, d4, d5, d6, d7, d8), J, (w0, w1, w2)))
        if self._L_dt is not None:
            self._L_dt.dot(self._v, out=self._A_top)  # the method: no dispatch wrapper, the same BLAS call
        else:  # dt changed (real stamps jitter): the constant map, then the powers
            np.multiply(self._L.dot(self._v, out=self._A_top), self._dt_powers, out=self._A_top)
        self._P_block[...] = self._P  # blockdiag(P, N): P into its place
        self._P = self._A.dot(self._Paug, out=self._M).dot(self._At)
        self._Ps = None
        self._x = x
        self._X = None
        self.stats.predictions += 1
        return True

    batch_predictions = True

    def predict_batch(self, twists: Sequence, covs: Sequence, dts: Sequence, *, noise: str = "density",
                      intervals: Optional[Sequence] = None) -> list[FilterState]:
        """:meth:`ESKF.predict_batch <lie_estimation.filter.eskf.ESKF.predict_batch>`: the readings' steps computed
        together (:mod:`lie_estimation.filter.imu_batch`), the numbers of :meth:`predict_twist` to rounding.

        Together when the run is the common case: at least :data:`MIN_BATCH` finite readings with dt > 0, one
        covariance for all (the same array, or the same bytes: the model's densities, or a message's that does not
        change) and no IMU extrinsic. Otherwise, and for what a step would refuse, one by one."""
        model = self.process_model
        n = len(dts)
        if n < MIN_BATCH or type(model) is not ImuModel or model._R_bi_t is not None:
            return super().predict_batch(twists, covs, dts, noise=noise, intervals=intervals)
        c0 = covs[0]
        C = None if c0 is None else np.asarray(c0, dtype=np.float64)
        ck = None if C is None else C.tobytes()
        for c in covs:
            if c is not c0 and (c is None or C is None or np.asarray(c, dtype=np.float64).tobytes() != ck):
                return super().predict_batch(twists, covs, dts, noise=noise, intervals=intervals)
        R = np.array(twists, dtype=np.float64).reshape(n, 6)
        dt = np.array(dts, dtype=np.float64)
        if not (np.isfinite(R).all() and np.isfinite(dt).all() and (dt > 0.0).all()):
            return super().predict_batch(twists, covs, dts, noise=noise, intervals=intervals)
        key = (ck, float(dt[-1]), noise, model)  # the lean step's noise block, left as for the last reading
        if key != self._noise_key:
            self._noise_ok = self._noise(model, C, ck, key[1], noise)
            self._noise_key = key
        if not self._noise_ok:
            return super().predict_batch(twists, covs, dts, noise=noise, intervals=intervals)
        xs, Ps = propagate(self._x, self._P, R, dt, model._g, self._S, self._walk,
                           noise != "sample" or self._S_density)
        Ps.setflags(write=False)
        stats = self.stats
        first, rest = stats.predictions, stats.as_tuple()[1:]
        out = [FilterState(x, (Ps[k], None), (first + k + 1,) + rest) for k, x in enumerate(xs)]
        stats.predictions += n
        self._x, self._P, self._Ps, self._X = xs[-1], Ps[-1], None, None
        return out


class FastGyroOdometryESKF(ESKF):
    """:class:`~lie_estimation.filter.eskf.ESKF` for the ``gyro_odometry`` model's state Bundle(SE2, R¹), lean:
    the generic step's arithmetic (the SE2 kernel of ``rplus(jacobians=True)``, then the same numpy products on
    the same 4x4 matrices, so the same numbers bit for bit) without the Bundle dispatch, the process model's
    tangent conversion and the eigenvalue test of W, which is blockdiag(Σ_v·s, N_g² dt, N_b² dt): PSD when the
    2x2 linear block Σ_v·s is (closed-form test, :func:`~lie_estimation.filter.linalg.psd3`)."""

    @property
    def fast(self) -> bool:
        """True: the lean gyro-aided odometry implementation is in use."""
        return True

    def predict_twist(
        self, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> bool:
        """:meth:`ESKF.predict_twist <lie_estimation.filter.eskf.ESKF.predict_twist>` with (v_x, v_y, ω_gyro)
        or the ROS 6-vector as ``twist`` (:meth:`GyroOdometryModel.increment`)."""
        model = self.process_model
        t, c = twist, cov
        if (type(model) is not GyroOdometryModel or type(t) is not np.ndarray or t.shape not in ((6,), (3,))
                or type(c) is not np.ndarray or c.shape not in ((6, 6), (3, 3), (36,))):
            return super().predict_twist(twist, cov, dt, noise=noise, interval=interval)
        dt = float(dt)
        if not dt >= 0.0 or not isfinite(dt):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        r = t.tolist()
        vx, vy, w = (r[0], r[1], r[5]) if len(r) == 6 else r
        C = c.reshape(6, 6) if c.shape == (36,) else c
        sc = noise_scale(noise, dt, interval)
        (s00, s01), (s10, s11) = (C[:2, :2] * sc).tolist()
        x, y, c0, s0, b = self._X.params.tolist()
        u0, u1, u2 = vx * dt, vy * dt, (w - b) * dt
        w3 = sym3((s00, s01, 0.0, s10, s11, 0.0, 0.0, 0.0, 0.0))  # the 2x2 test of linalg.psd
        if not (isfinite(u0 + u1 + u2) and w3 is not None and psd3(w3)):
            self.stats.invalid_predictions += 1
            return False
        k = _se2_rplus_jacobians(_M, x, y, c0, s0, u0, u1, u2)
        j2, j5 = k[15], k[18]
        F = np.array((k[4], k[5], k[6], j2 * -dt, k[7], k[8], k[9], j5 * -dt, k[10], k[11], k[12], 1.0 * -dt,
                      0.0, 0.0, 0.0, 1.0)).reshape(4, 4)
        G = np.array(k[13:16] + (0.0,) + k[16:19] + (0.0,) + k[19:22] + (0.0, 0.0, 0.0, 0.0, 1.0)).reshape(4, 4)
        W = np.array((s00, s01, 0.0, 0.0, s10, s11, 0.0, 0.0, 0.0, 0.0, model.gyro_noise_density ** 2 * dt, 0.0,
                      0.0, 0.0, 0.0, model.gyro_bias_density ** 2 * dt)).reshape(4, 4)
        Pn = F @ self._P @ F.T + G @ W @ G.T
        self._put(GYRO_STATE._wrap(k[:4] + (b,)), readonly(0.5 * (Pn + Pn.T)))
        self.stats.predictions += 1
        return True
