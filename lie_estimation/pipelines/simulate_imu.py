"""Simulated IMU data: a 3D figure-eight with real accelerations and a 2D course with turns and wheel slip.

This module has its own generator (``np.random.default_rng(seed)``) and touches nothing of
:mod:`lie_estimation.pipelines.simulate`, so the bundled bags and every draw of the existing simulator are unchanged.

3D (:func:`simulate_imu_3d`): the reference path is p(t) = (a sin ωt, b sin 2ωt, h + c sin 2ωt) (a figure-eight at
1-2 m/s, accelerations ~0.3-1 m/s²), yaw along the velocity, roll and pitch swaying by ~0.1 rad. The IMU samples at
``imu_rate``: for each sample k the true body rate is ω_k = Log(R_kᵀR_{k+1})/dt and the true specific force
a_k = R_kᵀ((v_{k+1} − v_k)/dt − g), so that the zero-order-hold strapdown step of
:class:`~lie_estimation.filter.imu.ImuModel` reproduces R and v exactly; the ground truth is that step applied to
the true inputs (its positions follow the reference path to the trapezoid rule's O(dt²)). Readings are
ω_m = ω + b_g + N_g/√dt·n, a_m = a + b_a + N_a/√dt·n (the densities of a datasheet), biases random walks of densities
N_bg, N_ba started from N(0, σ_b0²). Landmarks are Cartesian, y = R_kᵀ(b − p_k) + σ n, for the ``max_landmarks``
nearest within ``max_range``, at ``landmark_rate``.

2D (:func:`simulate_course_2d`): a course of straights and turns at ~1 m/s, wheel odometry (speed and the
differential-drive yaw rate) with noise and slip episodes in which the wheels over-report the speed and the yaw rate
(one wheel spins), a gyro with bias and noise, and 2D Cartesian landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..filter.imu import STANDARD_GRAVITY, imu_transition
from ..lie.se2 import SE2
from ..lie.se23 import SE23
from ..lie.so3 import SO3

__all__ = ["ImuSimConfig", "ImuRun", "Course2DRun", "simulate_imu_3d", "simulate_course_2d", "landmark_epochs",
           "simulate_manif_scenario", "MANIF_LANDMARKS"]

MANIF_LANDMARKS = np.array([[2.0, 0.0, 0.0], [3.0, -1.0, -1.0], [2.0, -1.0, 1.0], [2.0, 1.0, 1.0], [2.0, 1.0, -1.0]])
"""The five beacons of manif's se_2_3_localization example."""


@dataclass(frozen=True)
class ImuSimConfig:
    """Parameters of the IMU simulations (SI units; noise densities per √Hz as on a datasheet)."""

    duration: float = 60.0
    imu_rate: float = 200.0
    landmark_rate: float = 10.0
    gyro_noise_density: float = 2e-3      # rad/s/√Hz
    accel_noise_density: float = 2e-2     # m/s²/√Hz
    gyro_bias_density: float = 2e-5       # rad/s²/√Hz
    accel_bias_density: float = 4e-4      # m/s³/√Hz
    gyro_bias_sigma: float = 5e-3         # rad/s, initial bias spread
    accel_bias_sigma: float = 5e-2        # m/s²
    gravity: float = STANDARD_GRAVITY
    landmark_sigma: float = 0.05          # m
    n_landmarks: int = 60
    max_range: float = 12.0
    max_landmarks: int = 6
    # 2D course
    speed_sigma: float = 0.05             # m/s/√Hz, wheel speed noise density
    wheel_yaw_sigma: float = 0.02         # rad/s/√Hz, wheel yaw-rate noise density
    slip_fraction: float = 0.15           # of the time, in episodes
    slip_speed: float = 0.25              # relative over-reported speed while slipping
    slip_yaw: float = 0.15                # rad/s of false yaw rate while slipping
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("duration", "imu_rate", "landmark_rate", "landmark_sigma", "max_range"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.imu_rate < self.landmark_rate:
            raise ValueError("imu_rate must be >= landmark_rate")


@dataclass
class ImuRun:
    """A 3D run: stamps t (N+1,), truth (SE23 (N+1,), biases (N+1, 6) as (b_g, b_a)), readings (N, 6) as
    (a, ω), landmarks (M, 3) and observations {k: (ids, points)} after step k."""

    t: np.ndarray
    truth: SE23
    bias: np.ndarray
    readings: np.ndarray
    landmarks: np.ndarray
    observations: dict
    config: ImuSimConfig


@dataclass
class Course2DRun:
    """A 2D run: stamps, truth SE2 (N+1,), wheel twists (N, 3) (v_x, v_y, ω_wheel), gyro z (N,), gyro bias (N+1,),
    landmarks (M, 2), observations {k: (ids, points)}, and the slip mask (N,)."""

    t: np.ndarray
    truth: SE2
    wheel: np.ndarray
    gyro: np.ndarray
    gyro_bias: np.ndarray
    landmarks: np.ndarray
    observations: dict
    slipping: np.ndarray
    config: ImuSimConfig


def landmark_epochs(cfg: ImuSimConfig, n: int) -> np.ndarray:
    """The IMU steps after which a landmark reading is taken."""
    every = max(1, int(round(cfg.imu_rate / cfg.landmark_rate)))
    return np.arange(every, n + 1, every)


def _figure_eight(t: np.ndarray) -> tuple:
    """Reference rotations (SO3 batch), positions and velocities of the 3D path at times t."""
    w = 2.0 * np.pi / 40.0
    a, b, c, h = 12.0, 6.0, 1.0, 2.0
    p = np.stack([a * np.sin(w * t), b * np.sin(2 * w * t), h + c * np.sin(2 * w * t)], -1)
    v = np.stack([a * w * np.cos(w * t), 2 * b * w * np.cos(2 * w * t), 2 * c * w * np.cos(2 * w * t)], -1)
    yaw = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    roll = 0.12 * np.sin(2.5 * w * t)
    pitch = 0.08 * np.sin(3.0 * w * t + 0.4)
    return SO3.from_rpy(roll, pitch, yaw), p, v


def _observe(rng: np.random.Generator, cfg: ImuSimConfig, R: np.ndarray, p: np.ndarray,
             landmarks: np.ndarray) -> tuple:
    d = np.linalg.norm(landmarks - p, axis=1)
    ids = np.argsort(d)[:cfg.max_landmarks]
    ids = np.sort(ids[d[ids] <= cfg.max_range])
    pts = (landmarks[ids] - p) @ R  # Rᵀ(b − p) row by row
    pts = pts + cfg.landmark_sigma * rng.standard_normal(pts.shape)
    return ids, pts


def _clock(cfg: ImuSimConfig) -> tuple:
    """The run's generator, IMU period, number of steps and stamps (n + 1)."""
    dt = 1.0 / cfg.imu_rate
    n = int(round(cfg.duration * cfg.imu_rate))
    return np.random.default_rng(cfg.seed), dt, n, np.arange(n + 1) * dt


def simulate_imu_3d(cfg: ImuSimConfig) -> ImuRun:
    """The 3D figure-eight run of the module docstring."""
    rng, dt, n, t = _clock(cfg)
    Rref, pref, vref = _figure_eight(t)
    g = np.array([0.0, 0.0, -cfg.gravity])
    Rm = Rref.matrix()
    omega = Rref[:-1].inverse().compose(Rref[1:]).log() / dt
    accel = np.einsum("kji,kj->ki", Rm[:-1], (vref[1:] - vref[:-1]) / dt - g)
    E = SE23.from_parts(Rref[0], pref[0], vref[0])
    truth = [E.params]
    for k in range(n):
        E = imu_transition(E, omega[k], accel[k], dt, g)[0]
        truth.append(E.params)
    truth_a = SE23(np.array(truth))
    bias = np.empty((n + 1, 6))
    bias[0] = np.concatenate([cfg.gyro_bias_sigma * rng.standard_normal(3),
                              cfg.accel_bias_sigma * rng.standard_normal(3)])
    steps = np.concatenate([np.full(3, cfg.gyro_bias_density), np.full(3, cfg.accel_bias_density)]) * np.sqrt(dt)
    bias[1:] = bias[0] + np.cumsum(steps * rng.standard_normal((n, 6)), axis=0)
    noise = np.concatenate([np.full(3, cfg.accel_noise_density), np.full(3, cfg.gyro_noise_density)]) / np.sqrt(dt)
    readings = np.concatenate([accel + bias[:-1, 3:], omega + bias[:-1, :3]], axis=1)
    readings += noise * rng.standard_normal((n, 6))
    lo, hi = pref.min(axis=0) - [4.0, 4.0, 2.0], pref.max(axis=0) + [4.0, 4.0, 3.0]
    landmarks = lo + (hi - lo) * rng.random((cfg.n_landmarks, 3))
    obs = {}
    P_truth, R_truth = truth_a.translation, truth_a.rotation.matrix()
    for k in landmark_epochs(cfg, n):
        obs[int(k)] = _observe(rng, cfg, R_truth[k], P_truth[k], landmarks)
    return ImuRun(t, truth_a, bias, readings, landmarks, obs, cfg)


def _course_rates(t: np.ndarray) -> tuple:
    """Speed and yaw rate of the 2D course: straights at 1 m/s and turns of ±0.4 rad/s, period 30 s."""
    phase = np.mod(t, 30.0)
    v = 1.0 + 0.2 * np.sin(2 * np.pi * t / 17.0)
    w = np.where((phase > 8.0) & (phase < 12.0), 0.4, 0.0) + np.where((phase > 20.0) & (phase < 26.0), -0.35, 0.0)
    w = w + 0.05 * np.sin(2 * np.pi * t / 7.0)
    return v, w


def simulate_course_2d(cfg: ImuSimConfig) -> Course2DRun:
    """The 2D course of the module docstring (rates sampled at ``imu_rate``; wheel odometry at the same stamps)."""
    rng, dt, n, t = _clock(cfg)
    v, w = _course_rates(t[:-1])
    tau = np.stack([v * dt, np.zeros(n), w * dt], -1)
    steps = SE2.exp(tau)
    X = SE2.identity()
    truth = [X.params]
    for k in range(n):
        X = X.compose(steps[k])
        truth.append(X.params)
    truth_a = SE2(np.array(truth))
    # slip episodes of 2-5 s covering about slip_fraction of the run
    slipping = np.zeros(n, dtype=bool)
    slip_sign = np.zeros(n)  # the side of the spinning wheel, per episode
    k = 0
    while cfg.slip_fraction > 0.0 and k < n:
        gap = rng.exponential(3.5 * (1.0 - cfg.slip_fraction) / cfg.slip_fraction)
        k += int(gap * cfg.imu_rate)
        length = int(rng.uniform(2.0, 5.0) * cfg.imu_rate)
        slipping[k:k + length] = True
        slip_sign[k:k + length] = 1.0 if rng.random() < 0.5 else -1.0
        k += length
    wheel = np.stack([v * (1.0 + cfg.slip_speed * slipping), np.zeros(n), w + cfg.slip_yaw * slip_sign], -1)
    wheel[:, 0] += cfg.speed_sigma / np.sqrt(dt) * rng.standard_normal(n)
    wheel[:, 2] += cfg.wheel_yaw_sigma / np.sqrt(dt) * rng.standard_normal(n)
    gyro_bias = np.empty(n + 1)
    gyro_bias[0] = cfg.gyro_bias_sigma * rng.standard_normal()
    gyro_bias[1:] = gyro_bias[0] + np.cumsum(cfg.gyro_bias_density * np.sqrt(dt) * rng.standard_normal(n))
    gyro = w + gyro_bias[:-1] + cfg.gyro_noise_density / np.sqrt(dt) * rng.standard_normal(n)
    p = truth_a.translation
    lo, hi = p.min(axis=0) - 5.0, p.max(axis=0) + 5.0
    landmarks = lo + (hi - lo) * rng.random((cfg.n_landmarks, 2))
    obs = {}
    R_truth = truth_a.rotation.matrix()
    for k in landmark_epochs(cfg, n):
        obs[int(k)] = _observe(rng, cfg, R_truth[k], p[k], landmarks)
    return Course2DRun(t, truth_a, wheel, gyro, gyro_bias, landmarks, obs, slipping, cfg)


def simulate_manif_scenario(seed: int = 0, duration: float = 10.0) -> ImuRun:
    """The scenario of manif's se_2_3_localization example: from rest at the identity, a constant body acceleration
    (0.1, 0.01, 0.1) m/s² and rate (0.01, 0.1, 0) rad/s for 10 s (``duration``) at 100 Hz, the five beacons of
    :data:`MANIF_LANDMARKS` all measured at every step with σ = 0.01 m, no biases. manif perturbs each increment
    (ω dt, a dt) by 0.01 per axis (uniform in ±0.01); here the readings get white noise of that size per step
    (Gaussian, σ = 0.01/dt, i.e. densities 0.1 rad/s/√Hz and 0.1 m/s²/√Hz), a little more than manif's."""
    cfg = ImuSimConfig(duration=duration, imu_rate=100.0, landmark_rate=100.0, gyro_noise_density=0.1,
                       accel_noise_density=0.1, gyro_bias_density=0.0, accel_bias_density=0.0,
                       gyro_bias_sigma=1e-9, accel_bias_sigma=1e-9, landmark_sigma=0.01,
                       n_landmarks=5, max_range=1e9, max_landmarks=5, seed=seed)
    rng, dt, n, t = _clock(cfg)
    g = np.array([0.0, 0.0, -cfg.gravity])
    alpha, omega = np.array([0.1, 0.01, 0.1]), np.array([0.01, 0.1, 0.0])
    E = SE23.identity()
    truth, readings = [E.params], []
    for _ in range(n):
        a_m = alpha - E.rotation.matrix().T @ g  # the specific force the IMU reads
        readings.append(np.concatenate([a_m, omega]))
        E = imu_transition(E, omega, a_m, dt, g)[0]
        truth.append(E.params)
    readings_a = np.array(readings) + np.r_[np.full(3, cfg.accel_noise_density),
                                            np.full(3, cfg.gyro_noise_density)] / np.sqrt(dt) * rng.standard_normal((n, 6))
    truth_a = SE23(np.array(truth))
    obs = {}
    for k in range(1, n + 1):
        R, p = truth_a[k].rotation.matrix(), truth_a[k].translation
        obs[k] = (np.arange(5), (MANIF_LANDMARKS - p) @ R + cfg.landmark_sigma * rng.standard_normal((5, 3)))
    return ImuRun(t, truth_a, np.zeros((n + 1, 6)), readings_a, MANIF_LANDMARKS.copy(), obs, cfg)


def initial_error(rng: np.random.Generator, P0: np.ndarray) -> np.ndarray:
    """A draw δ ~ N(0, P0) (zero where P0 is singular), for starting a filter at truth ⊕ (−δ)."""
    L = np.linalg.cholesky(P0 + 1e-300 * np.eye(P0.shape[0])) if np.all(np.diag(P0) > 0) else None
    if L is None:
        w, V = np.linalg.eigh(P0)
        return V @ (np.sqrt(np.maximum(w, 0.0)) * rng.standard_normal(P0.shape[0]))
    return L @ rng.standard_normal(P0.shape[0])


def imu_summary(run: Any) -> dict:
    """Counts of a run, for logs."""
    return {"steps": int(len(run.t) - 1), "landmark_epochs": len(run.observations),
            "landmarks": int(len(run.landmarks))}
