"""Preintegrated IMU factors on SE_2(3) (Forster et al. 2017, "On-manifold preintegration for real-time
visual-inertial odometry"), batched over keyframe intervals.

Preintegration. Between keyframes i and j the readings (a_k, ω_k) (specific force, angular rate; biases b̂ removed,
held for dt_k) are integrated in the frame of keyframe i, without gravity nor the initial velocity:

    ΔR ← ΔR Exp(ω dt),   Δv ← Δv + ΔR a dt,   Δp ← Δp + Δv dt + ½ ΔR a dt²      (Forster eqs. 24-26)

(the position and velocity use the rotation before the step, the zero-order hold of the filter's
:class:`~lie_estimation.filter.imu.ImuModel`). As an extended pose ΔX = (ΔR, Δv, Δp) ∈ SE_2(3) this is
ΔX⁺ = f_dt(ΔX)·U_k with U_k = (Exp(ω dt), a dt, ½ a dt²) and f_dt(R, v, p) = (R, v, p + v dt), an automorphism of
SE_2(3) whose differential is F_dt(ρ, ν, θ) = (ρ + ν dt, ν, θ). So the right (local) error η of ΔX = ΔX̂·Exp(η)
(tangent (ρ, ν, θ), docs/conventions.md) propagates exactly linearly (paper eqs. 80-81 for the input blocks):

    η⁺ = Ad_{U⁻¹} F_dt η + J_ω n_ω + J_a n_a,   J_ω = [0; 0; dt Jr(ω dt)],   J_a = [½ dt² ΔR_kᵀ; dt ΔR_kᵀ; 0]

and the 9x9 covariance Σ ← A Σ Aᵀ + J_a (N_a²/dt) J_aᵀ + J_ω (N_g²/dt) J_ωᵀ (the datasheet densities N over one
sample of length dt, as in the filter), plus ``integration_density``² dt on ρ (GTSAM's integrationCovariance, 0 by
default). The first-order bias Jacobians (Forster eqs. 44-45, Appendix B) are accumulated alongside:

    ∂ΔR/∂b_g ← ΔR_kᵀ ∂ΔR/∂b_g − Jr(ω dt) dt                     (right perturbation of ΔR)
    ∂Δv/∂b_a ← ∂Δv/∂b_a − ΔR dt,    ∂Δv/∂b_g ← ∂Δv/∂b_g − ΔR [a]ₓ ∂ΔR/∂b_g dt
    ∂Δp/∂b_a ← ∂Δp/∂b_a + ∂Δv/∂b_a dt − ½ ΔR dt²,  ∂Δp/∂b_g ← ∂Δp/∂b_g + ∂Δv/∂b_g dt − ½ ΔR [a]ₓ ∂ΔR/∂b_g dt²

With an IMU mounted off base_link (``PreintegrationParams.extrinsic``, the filter's ``imu_extrinsic``), a and ω are
the readings in base_link as the filter forms them (:meth:`~lie_estimation.filter.imu.ImuModel.body_inputs`:
rotated, less the lever arm's centripetal term), the biases and densities stay in the IMU's axes, and each −I
above (and −I in J_a, J_ω for the noise) becomes the input's Jacobian in its bias: ∂a/∂b_a = −R_BI,
∂ω/∂b_g = −R_BI, plus the lever arm's ∂a/∂b_g, which adds ΔR (∂a/∂b_g) dt to ∂Δv/∂b_g (½ dt² to ∂Δp/∂b_g) and
couples the gyro's noise into ρ and ν.

Bias correction (Forster eq. 44): for a bias b = b̂ + δb, ΔR(b) = ΔR Exp(∂ΔR/∂b_g δb_g), Δv(b) = Δv + ∂Δv/∂b δb,
Δp(b) = Δp + ∂Δp/∂b δb, so the factor never re-integrates.

Factor (:class:`ImuFactors`, arguments X_i ∈ SE_2(3), b_i ∈ R⁶ = (b_g, b_a), X_j ∈ SE_2(3)): the state predicted
at j is X̂_j = Γ·f_T(X_i)·ΔX(b_i) with Γ = (I, g T, ½ g T²) (R̂ = R_i ΔR, v̂ = v_i + g T + R_i Δv,
p̂ = p_i + v_i T + ½ g T² + R_i Δp: Forster eq. 33), and the residual is

    r = Log(X̂_j⁻¹ X_j) = X_j ⊖ X̂_j  (ρ, ν, θ),   r ~ N(0, Σ)

(X_j = X̂_j·Exp(η) with η the preintegration error). Its Jacobians, by the chain rule (paper eqs. 41-58):
∂r/∂X_j = Jr⁻¹(r), ∂r/∂X̂ = −Jr⁻¹(r) Ad_{Exp(r)⁻¹}, ∂X̂/∂X_i = Ad_{ΔX(b)⁻¹} F_T, ∂X̂/∂b = the right perturbation of
ΔX(b): (ΔR(b)ᵀ ∂Δp/∂b, ΔR(b)ᵀ ∂Δv/∂b, Jr(∂ΔR/∂b_g δb_g) ∂ΔR/∂b_g). The preintegration is GTSAM's on-manifold
one (PreintegratedImuMeasurementsManifold) and r is its ImuFactor's default (Logmap) error up to the sign, which χ²
does not see (test/test_imu_factors.py and bench/bench_imu_preint.py compare them).

The bias random walk is :func:`bias_random_walk_factors` (r = b_j − b_i, covariance diag(N_bg², N_ba²)·T, a
:class:`~.factors.BetweenFactors` on R⁶); :class:`PositionFactors` (r = p − z) anchors positions (GNSS-like fixes).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Hashable, Optional, Sequence

import numpy as np

from ..filter.imu import STANDARD_GRAVITY, ImuModel
from ..lie.rn import Rn
from ..lie.se23 import SE23
from ..lie.se3 import SE3
from ..lie.so3 import SO3
from .factors import BetweenFactors, FactorBatch, sqrt_info_of
from .losses import Loss

__all__ = ["PreintegrationParams", "Preintegrated", "preintegrate", "interval_readings", "ImuFactors",
           "bias_random_walk_factors", "PositionFactors", "BIAS_GROUP", "add_imu_chain"]

BIAS_GROUP = Rn.of(6)
"""The bias variable: R⁶ = (b_g, b_a), gyro first (the filter's state order, :func:`~lie_estimation.filter.imu.imu_state`)."""


def _vec3(name: str, value: Any, nonnegative: bool = True) -> np.ndarray:
    a = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)))
    if not np.all(np.isfinite(a)) or (nonnegative and np.any(a < 0.0)):
        raise ValueError(f"{name} must be finite{' and >= 0' if nonnegative else ''}, got {value!r}")
    return a


def _skew(w: np.ndarray) -> np.ndarray:
    """[w]ₓ (..., 3, 3) of w (..., 3)."""
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return S


@dataclasses.dataclass(frozen=True)
class PreintegrationParams:
    """Noise densities (datasheet units, one number or three per IMU axis) and gravity of the preintegration.

    gyro_noise_density: rad/s/√Hz; accel_noise_density: m/s²/√Hz; gyro_bias_density: rad/s²/√Hz and
    accel_bias_density: m/s³/√Hz (the bias random walks, used by :func:`bias_random_walk_factors`);
    gravity: a magnitude along −z of ``map`` or a 3-vector in ``map`` (m/s²); integration_density: m/s/√Hz of extra
    white noise on the position increment (GTSAM's integrationCovariance = its square), 0 by default; extrinsic:
    the IMU's pose in base_link (an SE3; None, the default, is the identity), applied to the readings as the
    filter's :class:`~lie_estimation.filter.imu.ImuModel` does (rotation, and the lever arm's centripetal term
    without ω̇), so that the densities and biases stay in the IMU's axes.
    """

    gyro_noise_density: Any = 1e-3
    accel_noise_density: Any = 1e-2
    gyro_bias_density: Any = 1e-5
    accel_bias_density: Any = 1e-4
    gravity: Any = STANDARD_GRAVITY
    integration_density: Any = 0.0
    extrinsic: Any = None

    def __post_init__(self) -> None:
        for name in ("gyro_noise_density", "accel_noise_density", "gyro_bias_density", "accel_bias_density",
                     "integration_density"):
            object.__setattr__(self, name, _vec3(name, getattr(self, name)))
        g = np.asarray(self.gravity, dtype=np.float64)
        g = np.array([0.0, 0.0, -float(g)]) if g.ndim == 0 else g.reshape(-1)
        object.__setattr__(self, "gravity", _vec3("gravity", g, nonnegative=False))
        T = self.extrinsic
        if T is not None and not (isinstance(T, SE3) and T.shape == ()):
            raise TypeError("extrinsic must be None or a single SE3 (the IMU's pose in base_link)")
        if T is not None and np.array_equal(T.params, SE3.identity().params):
            T = None
        object.__setattr__(self, "extrinsic", T)
        # the readings in base_link are the filter's (ImuModel.body_inputs), with their Jacobians in the biases
        object.__setattr__(self, "_inputs", None if T is None else ImuModel(extrinsic=T))

    @classmethod
    def from_model(cls, model: ImuModel, integration_density: Any = 0.0) -> "PreintegrationParams":
        """The densities, gravity and extrinsic of the filter's IMU model."""
        return cls(model.gyro_noise_density, model.accel_noise_density, model.gyro_bias_density,
                   model.accel_bias_density, model.gravity, integration_density, model.extrinsic)


@dataclasses.dataclass
class Preintegrated:
    """F preintegrated intervals: deltas ΔR (F, 3, 3), Δv, Δp (F, 3), duration T (F,), covariance Σ (F, 9, 9) of
    the right error (ρ, ν, θ), the bias b̂ (F, 6) = (b_g, b_a) they were integrated with, and the bias Jacobians
    dR_dbg, dv_dbg, dv_dba, dp_dbg, dp_dba (F, 3, 3), reading count n (F,)."""

    dR: np.ndarray
    dv: np.ndarray
    dp: np.ndarray
    T: np.ndarray
    cov: np.ndarray
    bias: np.ndarray
    dR_dbg: np.ndarray
    dv_dbg: np.ndarray
    dv_dba: np.ndarray
    dp_dbg: np.ndarray
    dp_dba: np.ndarray
    n: np.ndarray
    params: PreintegrationParams

    def __len__(self) -> int:
        return len(self.T)

    def delta(self) -> SE23:
        """ΔX (F,) = (ΔR, Δv, Δp) as extended poses."""
        return SE23.from_parts(SO3.from_matrix(self.dR), self.dp, self.dv)

    def corrected(self, bias: Any) -> tuple:
        """(ΔR(b), Δv(b), Δp(b), θ_c) at biases b (F, 6), the first-order correction of the module docstring."""
        db = np.asarray(bias, dtype=np.float64) - self.bias
        dbg, dba = db[:, :3], db[:, 3:]
        theta = np.einsum("fij,fj->fi", self.dR_dbg, dbg)
        dR = self.dR @ SO3.exp(theta).matrix()
        dv = self.dv + np.einsum("fij,fj->fi", self.dv_dbg, dbg) + np.einsum("fij,fj->fi", self.dv_dba, dba)
        dp = self.dp + np.einsum("fij,fj->fi", self.dp_dbg, dbg) + np.einsum("fij,fj->fi", self.dp_dba, dba)
        return dR, dv, dp, theta

    def predict(self, X_i: SE23, bias: Any) -> SE23:
        """X̂_j = Γ·f_T(X_i)·ΔX(b) (F,): the state at j predicted from X_i (F,) and the biases b (F, 6)."""
        dR, dv, dp, _ = self.corrected(bias)
        return _predict(self, X_i, dR, dv, dp)


def _predict(pim: Preintegrated, X_i: SE23, dR: np.ndarray, dv: np.ndarray, dp: np.ndarray) -> SE23:
    T = pim.T[:, None]
    g = pim.params.gravity
    Ri = X_i.rotation.matrix()
    vi, pi = X_i.velocity, X_i.translation
    R = SO3.from_matrix(Ri @ dR)
    v = vi + g * T + np.einsum("fij,fj->fi", Ri, dv)
    p = pi + vi * T + 0.5 * g * T * T + np.einsum("fij,fj->fi", Ri, dp)
    return SE23.from_parts(R, p, v)


def preintegrate(readings: Any, dt: Any, params: PreintegrationParams, bias: Any = None) -> Preintegrated:
    """Preintegrate F intervals at once: ``readings`` (F, N, 6) as (a, ω) (linear first, as the filter's IMU model
    and a ROS twist), each held for ``dt`` (F, N) seconds; a step with dt = 0 is padding (no effect), so intervals
    of different lengths share one array. ``bias`` (F, 6) or (6,) = (b_g, b_a), removed before integrating
    (default 0). The loop runs over the N steps, each batched over the F intervals."""
    a_all = np.asarray(readings, dtype=np.float64)
    dts = np.asarray(dt, dtype=np.float64)
    if a_all.ndim != 3 or a_all.shape[2] != 6 or dts.shape != a_all.shape[:2]:
        raise ValueError(f"readings must be (F, N, 6) and dt (F, N), got {a_all.shape} and {dts.shape}")
    if not (np.all(np.isfinite(a_all)) and np.all(np.isfinite(dts)) and np.all(dts >= 0.0)):
        raise ValueError("readings must be finite and dt finite and >= 0")
    F, N = dts.shape
    b = np.array(np.broadcast_to(np.zeros(6) if bias is None else np.asarray(bias, dtype=np.float64), (F, 6)))
    I3 = np.broadcast_to(np.eye(3), (F, 3, 3))
    dR = np.array(I3)
    dv, dp, T = np.zeros((F, 3)), np.zeros((F, 3)), np.zeros(F)
    cov = np.zeros((F, 9, 9))
    J = {k: np.zeros((F, 3, 3)) for k in ("dR_dbg", "dv_dbg", "dv_dba", "dp_dbg", "dp_dba")}
    Na2, Ng2 = params.accel_noise_density ** 2, params.gyro_noise_density ** 2
    Ni2 = params.integration_density ** 2
    A = np.zeros((F, 9, 9))
    G = np.zeros((F, 9, 6))  # noise input per unit density: columns (n_a, n_ω), scaled by √dt below
    inputs = params._inputs
    minus_I = -np.array(I3)
    Dw, Dag, Daa = minus_I, np.zeros((F, 3, 3)), minus_I  # ∂ω/∂b_g, ∂a/∂b_g, ∂a/∂b_a without an extrinsic
    for k in range(N):
        h = dts[:, k]
        if inputs is None:
            a = a_all[:, k, :3] - b[:, 3:]
            w = a_all[:, k, 3:] - b[:, :3]
        else:  # in base_link, as the filter's step (one call per reading: only with an extrinsic)
            w, a, Dw, Dag, Daa = (np.array(v) for v in zip(*(inputs.body_inputs(a_all[f, k], b[f, :3], b[f, 3:])
                                                              for f in range(F))))
        h1, h2 = h[:, None, None], (0.5 * h * h)[:, None, None]
        theta = w * h[:, None]
        Rk = SO3.exp(theta).matrix()
        Jr = SO3.jr(theta)
        Rkt = np.swapaxes(Rk, 1, 2)
        Ra = np.einsum("fij,fj->fi", dR, a)
        RaX = dR @ _skew(a)
        # covariance: A = Ad_{U⁻¹} F_dt, U⁻¹ = (ΔR_kᵀ, −ΔR_kᵀ a dt, −ΔR_kᵀ ½ a dt²); Ad of (R', v', t') is
        # [[R', 0, [t']ₓR'], [0, R', [v']ₓR'], [0, 0, R']] (eq. 175 with the velocity block)
        vU = -np.einsum("fij,fj->fi", Rkt, a * h[:, None])
        tU = 0.5 * h[:, None] * vU
        A[:] = 0.0
        for s in range(3):
            A[:, 3 * s:3 * s + 3, 3 * s:3 * s + 3] = Rkt
        A[:, 0:3, 6:9] = _skew(tU) @ Rkt
        A[:, 3:6, 6:9] = _skew(vU) @ Rkt
        A[:, 0:3, 3:6] = h1 * Rkt  # F_dt: ρ += ν dt, then Ad_{U⁻¹}'s diagonal block
        # noise of density N over one sample has covariance N²/dt: J (N²/dt) Jᵀ = (J/√dt) N² (J/√dt)ᵀ, and J ∝ dt;
        # a reading's noise enters as its bias does, with the opposite sign (∂a/∂n_a = −∂a/∂b_a, ...)
        sq = np.sqrt(h)[:, None, None]
        Ma, Mg = Rkt @ -Daa, Rkt @ -Dag
        G[:, 0:3, 0:3] = 0.5 * h1 * sq * Ma
        G[:, 3:6, 0:3] = sq * Ma
        G[:, 0:3, 3:6] = 0.5 * h1 * sq * Mg
        G[:, 3:6, 3:6] = sq * Mg
        G[:, 6:9, 3:6] = sq * (Jr @ -Dw)
        cov = A @ cov @ np.swapaxes(A, 1, 2)
        cov += np.einsum("fik,k,fjk->fij", G, np.concatenate([Na2, Ng2]), G)
        cov[:, 0:3, 0:3] += h1 * np.diag(Ni2)
        # bias Jacobians (module docstring), with the rotation before the step
        dRg = J["dR_dbg"]
        RaX_Rg = RaX @ dRg
        dRa, dRg_a = dR @ Daa, dR @ Dag  # ∂(ΔR a)/∂b_a and the lever arm's ∂(ΔR a)/∂b_g
        J["dp_dba"] += J["dv_dba"] * h1 + h2 * dRa
        J["dp_dbg"] += J["dv_dbg"] * h1 - h2 * RaX_Rg + h2 * dRg_a
        J["dv_dba"] += dRa * h1
        J["dv_dbg"] += (dRg_a - RaX_Rg) * h1
        J["dR_dbg"] = Rkt @ dRg + (Jr @ Dw) * h1
        # the deltas
        dp += dv * h[:, None] + 0.5 * Ra * (h * h)[:, None]
        dv += Ra * h[:, None]
        dR = dR @ Rk
        T += h
    n = np.count_nonzero(dts > 0.0, axis=1)
    return Preintegrated(dR, dv, dp, T, 0.5 * (cov + np.swapaxes(cov, 1, 2)), b, n=n, params=params, **J)


def interval_readings(stamps: Any, readings: Any, keyframes: Any) -> tuple:
    """(readings (F, N, 6), dt (F, N)) for :func:`preintegrate` from a stream: reading k (of ``readings`` (K, 6))
    is held from ``stamps[k]`` to ``stamps[k + 1]`` (seconds, K + 1 stamps: the zero-order hold), and interval f
    runs from step ``keyframes[f]`` to ``keyframes[f + 1]`` (indices into the stamps, increasing)."""
    t = np.asarray(stamps, dtype=np.float64)
    r = np.asarray(readings, dtype=np.float64)
    kf = np.asarray(keyframes, dtype=np.int64)
    if r.ndim != 2 or r.shape[1] != 6 or t.shape != (len(r) + 1,):
        raise ValueError("readings must be (K, 6) and stamps (K + 1,)")
    if kf.ndim != 1 or len(kf) < 2 or np.any(np.diff(kf) <= 0) or kf[0] < 0 or kf[-1] > len(r):
        raise ValueError("keyframes must be at least two increasing step indices within the readings")
    counts = np.diff(kf)
    F, N = len(counts), int(counts.max())
    idx = kf[:-1, None] + np.arange(N)[None, :]
    valid = np.arange(N)[None, :] < counts[:, None]
    idx = np.where(valid, idx, 0)
    dt_all = np.diff(t)
    return np.where(valid[..., None], r[idx], 0.0), np.where(valid, dt_all[idx], 0.0)


class ImuFactors(FactorBatch):
    """r = Log(X̂_j⁻¹X_j), X̂_j = Γ·f_T(X_i)·ΔX(b_i): F preintegrated IMU factors between extended poses (SE23) with
    the bias variables b_i (R⁶ = (b_g, b_a)) of the start of each interval; whitened by the preintegrated Σ."""

    dof = 9

    def __init__(self, keys_i: Sequence[Hashable], bias_keys: Sequence[Hashable], keys_j: Sequence[Hashable],
                 pim: Preintegrated, *, loss: Optional[Loss] = None) -> None:
        if len(pim) != len(keys_i):
            raise ValueError(f"ImuFactors: {len(keys_i)} keys for {len(pim)} preintegrated intervals")
        if np.any(pim.n == 0):
            raise ValueError("ImuFactors: an interval has no IMU reading")
        self.groups = (SE23, BIAS_GROUP, SE23)
        self.pim = pim
        super().__init__([keys_i, bias_keys, keys_j], sqrt_info_of(len(pim), 9, None, pim.cov, None, None), loss)

    def evaluate(self, args, jacobians=False):
        Xi, b, Xj = args
        pim = self.pim
        dR, dv, dp, theta = pim.corrected(b.params)
        Xhat = _predict(pim, Xi, dR, dv, dp)
        if not jacobians:
            return Xhat.between(Xj).log()
        E, J_hat, J_j = Xhat.between(Xj, jacobians=True)
        r, Jl = E.log(jacobians=True)
        J_hat, J_j = Jl @ J_hat, Jl @ J_j
        # ∂X̂/∂X_i = Ad_{ΔX(b)⁻¹} F_T
        D = SE23.from_parts(SO3.from_matrix(dR), dp, dv)
        FT = np.broadcast_to(np.eye(9), (len(pim), 9, 9)).copy()
        FT[:, 0:3, 3:6] = pim.T[:, None, None] * np.eye(3)
        J_i = J_hat @ (D.inverse().adjoint() @ FT)
        # ∂X̂/∂b: the right perturbation of ΔX(b)
        dRt = np.swapaxes(dR, 1, 2)
        Db = np.zeros((len(pim), 9, 6))
        Db[:, 0:3, 0:3], Db[:, 0:3, 3:6] = dRt @ pim.dp_dbg, dRt @ pim.dp_dba
        Db[:, 3:6, 0:3], Db[:, 3:6, 3:6] = dRt @ pim.dv_dbg, dRt @ pim.dv_dba
        Db[:, 6:9, 0:3] = SO3.jr(theta) @ pim.dR_dbg
        return r, [J_i, J_hat @ Db, J_j]


def bias_random_walk_factors(keys_i: Sequence[Hashable], keys_j: Sequence[Hashable], durations: Any,
                             params: PreintegrationParams, *, loss: Optional[Loss] = None) -> BetweenFactors:
    """r = b_j − b_i for bias variables (R⁶ = (b_g, b_a)) T apart: covariance diag(N_bg², N_ba²)·T, the integral of
    the random walks' white noise over the interval."""
    T = np.asarray(durations, dtype=np.float64).reshape(-1)
    if len(T) != len(keys_i) or not np.all(T > 0.0):
        raise ValueError("durations must be one positive number per factor")
    d2 = np.concatenate([params.gyro_bias_density, params.accel_bias_density]) ** 2
    if not np.all(d2 > 0.0):
        raise ValueError("bias random-walk densities must be > 0 for a bias random-walk factor")
    cov = np.einsum("f,ij->fij", T, np.diag(d2))
    return BetweenFactors(BIAS_GROUP, keys_i, keys_j, BIAS_GROUP.identity((len(T),)), covariance=cov, loss=loss)


class PositionFactors(FactorBatch):
    """r = p − z: the position of an extended pose (SE23) or a pose (SE3) measured in its parent frame (a GNSS-like
    fix); ∂r/∂δx = R on the ρ block (the right perturbation moves p by R ρ)."""

    def __init__(self, group: type, keys: Sequence[Hashable], positions: Any, *, information: Any = None,
                 covariance: Any = None, sigma: Any = None, sqrt_info: Any = None,
                 loss: Optional[Loss] = None) -> None:
        if group.dim != 3 or not hasattr(group, "translation"):
            raise TypeError(f"PositionFactors need SE23 or SE3 variables, got {group.__name__}")
        self.dof = 3
        self.groups = (group,)
        F = len(keys)
        self.positions = np.array(np.broadcast_to(np.asarray(positions, dtype=np.float64), (F, 3)))
        super().__init__([keys], sqrt_info_of(F, 3, information, covariance, sigma, sqrt_info), loss)

    def evaluate(self, args, jacobians=False):
        (X,) = args
        r = X.translation - self.positions
        if not jacobians:
            return r
        J = np.zeros((self.count, 3, X.DoF))
        J[:, :, 0:3] = X.rotation.matrix()
        return r, [J]


def add_imu_chain(graph: Any, pose_keys: Sequence[Hashable], bias_keys: Sequence[Hashable], pim: Preintegrated,
                  *, loss: Optional[Loss] = None) -> tuple:
    """Add to ``graph`` the IMU factors between consecutive keyframes (``pim`` holds their K − 1 intervals) and
    the bias random walks between consecutive bias variables (one per keyframe); returns the two batches."""
    pose_keys, bias_keys = list(pose_keys), list(bias_keys)
    if len(pose_keys) != len(pim) + 1 or len(bias_keys) != len(pose_keys):
        raise ValueError(f"{len(pim)} intervals need {len(pim) + 1} pose and bias keys")
    imu = graph.add(ImuFactors(pose_keys[:-1], bias_keys[:-1], pose_keys[1:], pim, loss=loss))
    walk = graph.add(bias_random_walk_factors(bias_keys[:-1], bias_keys[1:], pim.T, pim.params))
    return imu, walk
