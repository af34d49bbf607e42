"""IMU process models, as plug-ins of the process-model protocol (docs/architecture.md, "Adding a process model").

``"imu"`` (:class:`ImuModel`): the 3D strapdown model on the extended pose. The state is
``Bundle(SE23, Rn.of(3) gyro bias, Rn.of(3) accelerometer bias)`` (:func:`imu_state`), tangent
(ρ, ν, θ, δb_g, δb_a), 15 numbers. One IMU reading (a_m, ω_m) (specific force and angular rate in the IMU frame)
held for dt moves the state as

    R⁺ = R Exp(ω dt),   v⁺ = v + R a dt + g dt,   p⁺ = p + v dt + ½ R a dt² + ½ g dt²,
    ω = R_BI (ω_m − b_g),   a = R_BI (a_m − b_a) − ω × (ω × p_BI)

with (R_BI, p_BI) the IMU's pose in base_link (the extrinsic; the lever arm's centripetal term is kept, its angular
acceleration term is not: the gyro does not measure ω̇), and g = (0, 0, −g) in ``map``. On SE_2(3) this is
X⁺ = Γ ∘ f(X) ∘ U (Barrau and Bonnabel's group-affine form): Γ = (I, g dt, ½ g dt²) in the world, U = (Exp(ω dt),
a dt, ½ a dt²) in the body, and f(R, v, p) = (R, v, p + v dt) an automorphism whose differential is
F(ρ, ν, θ) = (ρ + ν dt, ν, θ). So the right (local) error δ of X = X̂ ⊕ δ propagates exactly as

    δ⁺ = Ad_Û⁻¹ F δ + J_ω δω + J_a δa,   J_ω = [0; 0; dt Jr(ω dt)],   J_a = [½ dt² ΔRᵀ; dt ΔRᵀ; 0]

(paper eqs. 80-81 for the input blocks; the error dynamics of the pose do not depend on the state estimate, the
property that makes the filter's covariance honest on SE_2(3)). The measurement noise is white with the datasheet's
densities N_g (rad/s/√Hz) and N_a (m/s²/√Hz), so its mean over one sample has covariance N²/dt; the biases are
random walks of densities (rad/s²/√Hz, m/s³/√Hz), covariance N_b² dt per step. Within one step the model is a zero
order hold of the reading (exact for a reading constant over dt); the bias random walk's own effect on the pose
within the step (O(N_b² dt³)) is dropped.

The ESKF applies a process model as X̂ ⊕ u with F = Ad⁻¹_{Exp(u)} + Jr(u)·du_dx and noise Jr(u) W Jr(u)ᵀ; the
model hands it u = X̂⁺ ⊖ X̂ and the ``du_dx`` and W that make those equal to the transition Φ and noise Q above, so
the filter needs no change.

``"gyro_odometry"`` (:class:`GyroOdometryModel`): the planar configuration most robot_localization users run, wheel
speeds from the odometry and the yaw rate from the gyro, with a gyro bias state: ``Bundle(SE2, Rn.of(1))``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import numpy as np

from ..lie.bundle import Bundle
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..lie.se23 import SE23
from ..lie.se3 import SE3
from ..lie.so3 import SO3
from .process import Increment, noise_scale, register_process_model, twist_to_tangent

__all__ = ["ImuModel", "GyroOdometryModel", "imu_state", "gyro_odometry_state", "STANDARD_GRAVITY",
           "imu_transition", "imu_filter_parts", "StaticAlignment", "static_alignment"]

STANDARD_GRAVITY = 9.80665
"""m/s², the default magnitude of gravity, along −z of ``map``."""

_R3 = Rn.of(3)
_R1 = Rn.of(1)


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _inverse_adjoint_into(M: np.ndarray, Rt: np.ndarray, t: np.ndarray, v: np.ndarray) -> None:
    """Ad of (R, v, t)⁻¹ = (Rᵀ, −Rᵀv, −Rᵀt) into the 9x9 block M (eq. 175 with the velocity block), from Rᵀ."""
    for i in range(3):
        M[3 * i:3 * i + 3, 3 * i:3 * i + 3] = Rt
    M[0:3, 6:9] = _skew(-Rt @ t) @ Rt
    M[3:6, 6:9] = _skew(-Rt @ v) @ Rt


def imu_state(E: SE23, P_pose: Any, gyro_bias_sigma: Any, accel_bias_sigma: Any,
              gyro_bias: Any = (0.0, 0.0, 0.0), accel_bias: Any = (0.0, 0.0, 0.0)) -> tuple:
    """(Bundle(SE23, R³, R³), P0 (15, 15)) from the extended pose, its 9x9 covariance and the bias priors
    (one σ or three each, in rad/s and m/s²)."""
    P = np.zeros((15, 15))
    P[:9, :9] = np.asarray(P_pose, dtype=np.float64)
    P[9:12, 9:12] = np.diag(np.broadcast_to(np.asarray(gyro_bias_sigma, dtype=np.float64), (3,)) ** 2)
    P[12:, 12:] = np.diag(np.broadcast_to(np.asarray(accel_bias_sigma, dtype=np.float64), (3,)) ** 2)
    return Bundle(E, _R3(np.asarray(gyro_bias, dtype=np.float64)), _R3(np.asarray(accel_bias, dtype=np.float64))), P


def gyro_odometry_state(X: SE2, P_pose: Any, gyro_bias_sigma: float, gyro_bias: float = 0.0) -> tuple:
    """(Bundle(SE2, R¹ gyro bias), P0 (4, 4))."""
    P = np.zeros((4, 4))
    P[:3, :3] = np.asarray(P_pose, dtype=np.float64)
    P[3, 3] = float(gyro_bias_sigma) ** 2
    return Bundle(X, _R1(np.array([float(gyro_bias)]))), P


def imu_transition(E: SE23, omega: np.ndarray, accel: np.ndarray, dt: float, gravity: np.ndarray) -> tuple:
    """The exact step of the module docstring for body rates ω and accelerations a (base frame, biases removed):
    (X̂⁺, A = Ad_Û⁻¹ F, J_ω, J_a) with A (9, 9) and J_ω, J_a (9, 3)."""
    dR = SO3.exp(omega * dt)
    Rm = dR.matrix()
    U = SE23.from_parts(dR, 0.5 * dt * dt * accel, dt * accel)
    p, v = E.translation, E.velocity
    R = E.rotation
    Rw = R.matrix()
    Rn_ = R.compose(dR)
    vn = v + Rw @ (dt * accel) + dt * gravity
    pn = p + dt * v + Rw @ (0.5 * dt * dt * accel) + 0.5 * dt * dt * gravity
    En = SE23.from_parts(Rn_, pn, vn)
    F = np.eye(9)
    F[0:3, 3:6] = dt * np.eye(3)
    A = U.inverse().adjoint() @ F
    J_w = np.zeros((9, 3))
    J_w[6:, :] = dt * SO3.jr(omega * dt)
    J_a = np.zeros((9, 3))
    J_a[0:3, :] = 0.5 * dt * dt * Rm.T
    J_a[3:6, :] = dt * Rm.T
    return En, A, J_w, J_a


def _density(name: str, value: Any) -> np.ndarray:
    a = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)).copy()
    if not (np.all(np.isfinite(a)) and np.all(a >= 0.0)):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return a


@register_process_model("imu")
class ImuModel:
    """The 3D IMU model of the module docstring: state Bundle(SE23, gyro bias, accel bias).

    Parameters are the datasheet's: ``gyro_noise_density`` (rad/s/√Hz), ``accel_noise_density`` (m/s²/√Hz),
    ``gyro_bias_density`` (rad/s²/√Hz), ``accel_bias_density`` (m/s³/√Hz), each one number or three (IMU axes);
    ``gravity`` the magnitude along −z of ``map`` (m/s²) or a 3-vector in ``map``; ``extrinsic`` the IMU's pose in
    base_link (an SE3, default identity).
    """

    def __init__(self, gyro_noise_density: Any = 1e-3, accel_noise_density: Any = 1e-2,
                 gyro_bias_density: Any = 1e-5, accel_bias_density: Any = 1e-4, *,
                 gravity: Any = STANDARD_GRAVITY, extrinsic: Optional[SE3] = None) -> None:
        self.gyro_noise_density = _density("gyro_noise_density", gyro_noise_density)
        self.accel_noise_density = _density("accel_noise_density", accel_noise_density)
        self.gyro_bias_density = _density("gyro_bias_density", gyro_bias_density)
        self.accel_bias_density = _density("accel_bias_density", accel_bias_density)
        g = np.asarray(gravity, dtype=np.float64)
        g = np.array([0.0, 0.0, -float(g)]) if g.ndim == 0 else g.reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ValueError(f"gravity must be a finite magnitude or a 3-vector in map, got {gravity!r}")
        self.gravity = g
        T = SE3.identity() if extrinsic is None else extrinsic
        if not isinstance(T, SE3) or T.shape != ():
            raise TypeError("extrinsic must be a single SE3 (the IMU's pose in base_link)")
        self.extrinsic = T
        self._R_bi = T.rotation.matrix()
        self._p_bi = T.translation
        self._lever = bool(np.any(self._p_bi != 0.0))
        # the same as Python floats for the lean filter (filter/fast_imu.py): None for the identity extrinsic
        self._R_bi_t = (None if not self._lever and np.array_equal(self._R_bi, np.eye(3))
                        else tuple(self._R_bi.ravel().tolist()))
        self._p_bi_t = tuple(self._p_bi.tolist())
        self._g = tuple(g.tolist())
        self._density_matrix = np.diag(np.concatenate([self.accel_noise_density, self.gyro_noise_density]) ** 2)
        self._gyro_walk = np.diag(self.gyro_bias_density ** 2)
        self._accel_walk = np.diag(self.accel_bias_density ** 2)

    def body_inputs(self, reading: np.ndarray, bg: np.ndarray, ba: np.ndarray) -> tuple:
        """(ω, a, dω/db_g, da/db_g, da/db_a): the reading with the biases removed, in base_link."""
        Rbi = self._R_bi
        w = Rbi @ (reading[3:] - bg)
        dw_dbg = -Rbi
        a = Rbi @ (reading[:3] - ba)
        da_dba = -Rbi
        da_dbg = np.zeros((3, 3))
        if self._lever:
            p = self._p_bi
            a = a - np.cross(w, np.cross(w, p))
            dc_dw = np.outer(w, p) + float(w @ p) * np.eye(3) - 2.0 * np.outer(p, w)
            da_dbg = -dc_dw @ dw_dbg
        return w, a, dw_dbg, da_dbg, da_dba

    def increment(self, X: Any, twist: Any, cov: Any, dt: float, *, noise: str = "density",
                  interval: Optional[float] = None) -> Increment:
        """``twist`` is the IMU reading (a_x, a_y, a_z, ω_x, ω_y, ω_z) (linear first, as a ROS twist); ``cov`` None
        or all zero (the densities of the model), else 6x6 in the same order: the power spectral density of the
        white noise with ``noise="density"``, the covariance of the reading (the message's) with ``"sample"``."""
        if not (isinstance(X, Bundle) and type(X).types == (SE23, _R3, _R3)):
            raise TypeError("ImuModel needs a Bundle(SE23, Rn.of(3), Rn.of(3)) state (imu_state)")
        reading = np.asarray(twist, dtype=np.float64).reshape(-1)
        if reading.shape != (6,):
            raise ValueError(f"an IMU reading is 6 numbers (ax, ay, az, wx, wy, wz), got {reading.shape}")
        E, bg_v, ba_v = X.elements
        w, a, dw_dbg, da_dbg, da_dba = self.body_inputs(reading, bg_v.params, ba_v.params)
        # The step in matrices (the module docstring), written on 3x3 blocks: at 15x15 every group-object call
        # would cost more than its arithmetic. ΔR = Exp(ω dt), D = X̂⁻¹X̂⁺ = (ΔR, Δv + Rᵀg dt, Rᵀv dt + Δp + ½Rᵀg dt²).
        theta = w * dt
        dR = SO3.exp(theta).matrix()
        Rt = E.rotation.matrix().T
        gb = Rt @ self.gravity
        dv = a * dt
        dp = 0.5 * dt * dv
        d_v = dv + gb * dt
        d_p = Rt @ E.velocity * dt + dp + 0.5 * dt * dt * gb
        Vi = SO3.jl_inv(theta)
        u = np.zeros(15)
        u[0:3], u[3:6], u[6:9] = Vi @ d_p, Vi @ d_v, theta
        dRt = dR.T
        # Φ: A = Ad_{U⁻¹} F, U⁻¹ = (ΔRᵀ, −ΔRᵀΔv, −ΔRᵀΔp); F adds dt·(ν column) to the ρ column
        Phi = np.eye(15)
        _inverse_adjoint_into(Phi[:9, :9], dRt, dp, dv)
        Phi[0:3, 3:6] = dt * dRt
        # input blocks: δω = dω/db_g (δb_g + n_g), δa = da/db_a (δb_a + n_a) + da/db_g (δb_g + n_g)
        Jw = dt * SO3.jr(theta)
        Ja_r, Ja_v = 0.5 * dt * dt * dRt, dt * dRt
        B = np.zeros((9, 6))  # columns (a, ω): the reading's order
        B[0:3, 0:3], B[3:6, 0:3] = Ja_r @ da_dba, Ja_v @ da_dba
        B[0:3, 3:6], B[3:6, 3:6], B[6:9, 3:6] = Ja_r @ da_dbg, Ja_v @ da_dbg, Jw @ dw_dbg
        Phi[:9, 9:12] = B[:, 3:6]
        Phi[:9, 12:15] = B[:, 0:3]
        S = None if cov is None else np.asarray(cov, dtype=np.float64).reshape(6, 6)
        if S is None or not S.any():  # none, or all zero (the message's "unknown"): the model's densities
            S, cov = self._density_matrix, None
        # white noise of density S averaged over one sample has covariance S/dt; with noise="sample" and a given
        # cov, cov is already the covariance of the reading (the mean over its interval)
        Sn = S if (noise == "sample" and cov is not None) else S / max(dt, 1e-300)
        Q = np.zeros((15, 15))
        Q[:9, :9] = B @ Sn @ B.T
        Q[9:12, 9:12] = self._gyro_walk * dt
        Q[12:, 12:] = self._accel_walk * dt
        # the ESKF's F = Ad⁻¹_{Exp(u)} + Jr(u)·du_dx and G = Jr(u): du_dx and W chosen so that F = Φ, G W Gᵀ = Q.
        # Exp(u) = D, so Ad⁻¹_{Exp(u)} = Ad_{D⁻¹}, D⁻¹ = (ΔRᵀ, −ΔRᵀd_v, −ΔRᵀd_p).
        Ad_inv = np.eye(15)
        _inverse_adjoint_into(Ad_inv[:9, :9], dRt, d_p, d_v)
        Jri = SE23.jr_inv(u[:9])
        du_dx = Phi - Ad_inv
        du_dx[:9] = Jri @ du_dx[:9]
        W = Q.copy()
        W[:9, :9] = Jri @ Q[:9, :9] @ Jri.T
        W[:9, 9:] = 0.0
        return Increment(u, 0.5 * (W + W.T), du_dx)


@register_process_model("gyro_odometry")
class GyroOdometryModel:
    """Planar wheel odometry with the yaw rate from a gyro: state Bundle(SE2, Rn.of(1) gyro bias).

    ``twist`` is (v_x, v_y, ω_gyro) (or the ROS 6-vector whose angular z is the gyro's rate) and ``cov`` the
    odometry's twist covariance (3x3 or ROS 6x6), of which only the linear block is used: the rotation's noise is
    the gyro's density ``gyro_noise_density`` (rad/s/√Hz), its bias a random walk of ``gyro_bias_density``
    (rad/s²/√Hz). u = (v dt, (ω_gyro − b) dt), W = (S_v·s, N_g² dt, N_b² dt), ∂u_θ/∂δb = −dt (s: the twist noise
    model's scale, :func:`~lie_estimation.filter.process.noise_scale`).
    """

    def __init__(self, gyro_noise_density: float = 1e-3, gyro_bias_density: float = 1e-5) -> None:
        self.gyro_noise_density = float(_density("gyro_noise_density", gyro_noise_density)[0])
        self.gyro_bias_density = float(_density("gyro_bias_density", gyro_bias_density)[0])

    def increment(self, X: Any, twist: Any, cov: Any, dt: float, *, noise: str = "density",
                  interval: Optional[float] = None) -> Increment:
        if not (isinstance(X, Bundle) and type(X).types == (SE2, _R1)):
            raise TypeError("GyroOdometryModel needs a Bundle(SE2, Rn.of(1)) state (gyro_odometry_state)")
        v, S = twist_to_tangent(SE2, twist, cov)
        b = float(X.elements[1].params[0])
        u = np.array([v[0] * dt, v[1] * dt, (v[2] - b) * dt, 0.0])
        W = np.zeros((4, 4))
        W[:2, :2] = S[:2, :2] * noise_scale(noise, dt, interval)
        W[2, 2] = self.gyro_noise_density ** 2 * dt
        W[3, 3] = self.gyro_bias_density ** 2 * dt
        du_dx = np.zeros((4, 4))
        du_dx[2, 3] = -dt
        return Increment(u, W, du_dx)


def imu_filter_parts(group: type, params: Any, X0: Any, P0: np.ndarray,
                     alignment: Optional["StaticAlignment"] = None) -> tuple:
    """(X0, P0, process model) of ``params.imu_model`` from the pose prior (the filter assembly's branch).

    ``imu``: X0 an SE3 and P0 (6, 6) over (ρ, θ) become the SE23 at rest with ``imu_velocity_sigma`` on ν, and the
    bias priors; with a :class:`StaticAlignment` its roll, pitch (X0's yaw kept) and gyro bias replace the prior's,
    with their σ (the velocity σ then the noise's). ``gyro_odometry``: the SE2 pose with the gyro bias prior."""
    if params.imu_model == "imu":
        if group is not SE3:
            raise ValueError(f"imu_model imu needs mode se3, the filter is {group.__name__}")
        R0 = X0.rotation
        P0 = np.array(P0, dtype=np.float64)
        bg, bg_sigma, v_sigma = np.zeros(3), params.imu_gyro_bias_sigma, float(params.imu_velocity_sigma)
        if alignment is not None:
            R0 = SO3.from_rpy(alignment.roll, alignment.pitch, R0.to_rpy()[2])
            # roll and pitch (world x, y axes) get the alignment's σ; in the body tangent that is R0ᵀ diag R0
            Rm = R0.matrix()
            S = np.diag([alignment.tilt_sigma ** 2, alignment.tilt_sigma ** 2, P0[5, 5]])
            P0[3:, 3:], P0[:3, 3:], P0[3:, :3] = Rm.T @ S @ Rm, 0.0, 0.0
            bg, bg_sigma, v_sigma = alignment.gyro_bias, alignment.gyro_bias_sigma, 0.01
        E = SE23.from_parts(R0, X0.translation, np.zeros(3))
        P = np.zeros((9, 9))
        idx = [0, 1, 2, 6, 7, 8]
        P[np.ix_(idx, idx)] = P0
        P[3:6, 3:6] = np.eye(3) * v_sigma ** 2
        X, P = imu_state(E, P, bg_sigma, params.imu_accel_bias_sigma, gyro_bias=bg)
        extrinsic = None if params.imu_extrinsic is None else SE3(np.asarray(params.imu_extrinsic, dtype=np.float64))
        model: Any = ImuModel(params.imu_gyro_noise_density, params.imu_accel_noise_density,
                              params.imu_gyro_bias_density, params.imu_accel_bias_density,
                              gravity=params.imu_gravity, extrinsic=extrinsic)
        return X, P, model
    if params.imu_model == "gyro_odometry":
        if group is not SE2:
            raise ValueError(f"imu_model gyro_odometry needs mode se2, the filter is {group.__name__}")
        X, P = gyro_odometry_state(X0, P0, params.imu_gyro_bias_sigma)
        return X, P, GyroOdometryModel(params.imu_gyro_noise_density, params.imu_gyro_bias_density)
    raise ValueError(f"imu_model must be one of imu, gyro_odometry, got {params.imu_model!r}")


class StaticAlignment(NamedTuple):
    """Roll and pitch of base_link in ``map`` (rad), the gyro bias (IMU frame, rad/s) and their standard
    deviations, from a stationary interval of ``n`` readings over ``duration`` seconds."""

    roll: float
    pitch: float
    gyro_bias: np.ndarray
    tilt_sigma: float
    gyro_bias_sigma: float
    n: int
    duration: float


def static_alignment(stamps_ns: np.ndarray, readings: np.ndarray, model: ImuModel, *, window: float = 1.0,
                     gyro_threshold: float = 0.02, accel_threshold: float = 0.3,
                     accel_bias_sigma: float = 0.1) -> Optional[StaticAlignment]:
    """Roll, pitch and gyro bias from the readings of the first ``window`` seconds, if the robot was stationary
    then (None otherwise).

    Stationary: the standard deviation of every gyro component at most ``gyro_threshold`` (rad/s), that of the
    specific force's magnitude at most ``accel_threshold`` (m/s²), each plus 1.5 times the spread the model's
    white noise gives one reading (N/√dt), and the mean magnitude within ``accel_threshold`` of ‖g‖. At rest the mean specific force in base_link is Rᵀ(0, 0, ‖g‖)
    (R = Rz(ψ)Ry(θ)Rx(φ)), so roll φ = atan2(f_y, f_z) and pitch θ = atan2(−f_x, √(f_y² + f_z²)); yaw is not
    observable. The gyro bias is the mean rate (the earth's rotation, 7e-5 rad/s, is not removed). An accelerometer
    bias b_a tilts the estimate by ~b_a/‖g‖, so the tilt's σ is ``accel_bias_sigma``/‖g‖ (with the noise's); the
    bias's σ is the gyro density over √duration.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    r = np.asarray(readings, dtype=np.float64)
    if len(stamps) < 2:
        return None
    sel = stamps - stamps[0] <= int(window * 1e9)
    duration = (stamps[sel][-1] - stamps[0]) * 1e-9
    if duration < 0.5 * window or sel.sum() < 10:
        return None
    acc, gyr = r[sel, :3], r[sel, 3:]
    g = float(np.linalg.norm(model.gravity))
    dt = duration / max(int(sel.sum()) - 1, 1)
    # the spread the white noise alone gives one reading (N/√dt), on top of the thresholds of motion
    s_g = float(np.max(model.gyro_noise_density)) / np.sqrt(dt)
    s_a = float(np.max(model.accel_noise_density)) / np.sqrt(dt)
    norm = np.linalg.norm(acc, axis=1)
    if (np.max(gyr.std(axis=0)) > gyro_threshold + 1.5 * s_g or norm.std() > accel_threshold + 1.5 * s_a
            or abs(norm.mean() - g) > accel_threshold):
        return None
    f = model._R_bi @ acc.mean(axis=0)
    roll = float(np.arctan2(f[1], f[2]))
    pitch = float(np.arctan2(-f[0], np.hypot(f[1], f[2])))
    n = int(sel.sum())
    noise = float(np.max(model.accel_noise_density)) / np.sqrt(duration) / g
    tilt = float(np.hypot(accel_bias_sigma / g, noise))
    bias_sigma = float(np.max(model.gyro_noise_density)) / np.sqrt(duration)
    return StaticAlignment(roll, pitch, gyr.mean(axis=0), tilt, bias_sigma, n, duration)
