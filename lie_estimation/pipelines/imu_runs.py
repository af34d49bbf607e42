"""Filters run on the simulated IMU data of :mod:`.simulate_imu`: the 3D IMU + landmark ESKF and the 2D wheel-only
and gyro-aided wheel odometry ESKFs, each returning what the consistency and accuracy studies need.

Each run starts at the truth ⊕ (−δ), δ drawn from the prior P0, so that the initial error is a sample of what P0
claims (the NEES of a consistent filter is then χ²(DoF) from the first step on). ``scripts/imu_study.py`` runs them
over many seeds; the tests run a few short ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..filter.eskf import ESKF
from ..filter.factory import make_eskf
from ..filter.imu import GyroOdometryModel, ImuModel, gyro_odometry_state, imu_state
from ..lie.bundle import Bundle
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..sensors.landmarks import LandmarkMap
from .simulate_imu import Course2DRun, ImuRun, initial_error

__all__ = ["FilterRun", "run_imu_3d", "run_course_2d", "imu_prior"]


@dataclass
class FilterRun:
    """Per landmark epoch: NEES of the full state, of the pose block, the position and heading errors; the final
    estimate, its covariance and the true state (biases included), and the filter's counters."""

    nees: np.ndarray
    nees_pose: np.ndarray
    position_error: np.ndarray
    heading_error: np.ndarray
    final_error: np.ndarray
    final_sigma: np.ndarray
    stats: dict


def imu_prior(run: ImuRun) -> np.ndarray:
    """P0 (15, 15) of the 3D runs: 0.1 m, 0.1 m/s, 0.02 rad, and the simulator's bias spreads."""
    cfg = run.config
    P = np.diag(np.concatenate([np.full(3, 0.1 ** 2), np.full(3, 0.1 ** 2), np.full(3, 0.02 ** 2),
                                np.full(3, cfg.gyro_bias_sigma ** 2), np.full(3, cfg.accel_bias_sigma ** 2)]))
    return P


def _nees(e: np.ndarray, P: np.ndarray) -> float:
    return float(e @ np.linalg.solve(P, e))


def _landmarks(eskf: ESKF, run: Any, k: int, lmap: LandmarkMap) -> bool:
    """The landmark reading after step k, if there is one (then True: an epoch of the statistics)."""
    obs = run.observations.get(k)
    if obs is None:
        return False
    ids, pts = obs
    if len(ids):
        eskf.correct_landmarks(ids, pts, run.config.landmark_sigma, lmap)
    return True


def run_imu_3d(run: ImuRun, seed: int = 0, P0: np.ndarray | None = None) -> FilterRun:
    """The 3D IMU + landmark ESKF on ``run`` (prior :func:`imu_prior` unless ``P0`` (15, 15) is given)."""
    cfg = run.config
    rng = np.random.default_rng([seed, 17])
    P0 = imu_prior(run) if P0 is None else np.asarray(P0, dtype=np.float64)
    truth0, P0_pose = run.truth[0], P0[:9, :9]
    X_true0, _ = imu_state(truth0, P0_pose, cfg.gyro_bias_sigma, cfg.accel_bias_sigma, run.bias[0, :3],
                           run.bias[0, 3:])
    X0 = X_true0.rplus(-initial_error(rng, P0))
    model = ImuModel(cfg.gyro_noise_density, cfg.accel_noise_density, cfg.gyro_bias_density, cfg.accel_bias_density,
                     gravity=cfg.gravity)
    eskf = make_eskf(X0, P0, gate_probability=None, process_model=model)  # the lean IMU filter
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    dt = float(run.t[1] - run.t[0])
    R3 = Rn.of(3)
    out_nees, out_pose, out_pos, out_head = [], [], [], []
    for k in range(len(run.readings)):
        eskf.predict_twist(run.readings[k], None, dt)
        if not _landmarks(eskf, run, k + 1, lmap):
            continue
        X_true = Bundle(run.truth[k + 1], R3(run.bias[k + 1, :3]), R3(run.bias[k + 1, 3:]))
        e = X_true.rminus(eskf.X)
        P = eskf.P
        out_nees.append(_nees(e, P))
        out_pose.append(_nees(e[:9], P[:9, :9]))
        out_pos.append(float(np.linalg.norm(run.truth[k + 1].translation - eskf.X.elements[0].translation)))
        out_head.append(float(abs(e[8])))
    return FilterRun(np.array(out_nees), np.array(out_pose), np.array(out_pos), np.array(out_head), e,
                     np.sqrt(np.diag(eskf.P)), eskf.stats.as_dict())


def run_course_2d(run: Course2DRun, mode: str, seed: int = 0) -> FilterRun:
    """The 2D filter on ``run``: ``mode`` "wheel" (SE2, twist (v, 0, ω_wheel)) or "gyro" (gyro-aided odometry,
    Bundle(SE2, gyro bias), twist (v, 0, ω_gyro)); both with the same landmark readings and the same initial
    pose error."""
    if mode not in ("wheel", "gyro"):
        raise ValueError(f"mode must be 'wheel' or 'gyro', got {mode!r}")
    cfg = run.config
    rng = np.random.default_rng([seed, 23])
    P0_pose = np.diag([0.1 ** 2, 0.1 ** 2, 0.02 ** 2])
    d_pose = initial_error(rng, P0_pose)
    d_bias = cfg.gyro_bias_sigma * rng.standard_normal()
    dt = float(run.t[1] - run.t[0])
    twist_cov = np.diag([cfg.speed_sigma ** 2, cfg.speed_sigma ** 2, cfg.wheel_yaw_sigma ** 2])
    X_pose0 = run.truth[0].rplus(-d_pose)
    if mode == "wheel":
        eskf = make_eskf(X_pose0, P0_pose, gate_probability=None)
        rates = run.wheel
    else:
        X0, P0 = gyro_odometry_state(X_pose0, P0_pose, cfg.gyro_bias_sigma, run.gyro_bias[0] - d_bias)
        eskf = make_eskf(X0, P0, gate_probability=None,
                         process_model=GyroOdometryModel(cfg.gyro_noise_density, cfg.gyro_bias_density))
        rates = np.stack([run.wheel[:, 0], run.wheel[:, 1], run.gyro], -1)
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    out_nees, out_pose, out_pos, out_head = [], [], [], []
    R1 = Rn.of(1)
    for k in range(len(rates)):
        eskf.predict_twist(rates[k], twist_cov, dt)
        if not _landmarks(eskf, run, k + 1, lmap):
            continue
        truth = run.truth[k + 1]
        X_true = truth if mode == "wheel" else Bundle(truth, R1(run.gyro_bias[k + 1:k + 2]))
        e = X_true.rminus(eskf.X)
        P = np.asarray(eskf.P)
        pose = eskf.X if isinstance(eskf.X, SE2) else eskf.X.elements[0]
        out_nees.append(_nees(e, P))
        out_pose.append(_nees(e[:3], P[:3, :3]))
        out_pos.append(float(np.linalg.norm(truth.translation - pose.translation)))
        out_head.append(float(abs(e[2])))
    return FilterRun(np.array(out_nees), np.array(out_pose), np.array(out_pos), np.array(out_head), e,
                     np.sqrt(np.diag(eskf.P)), eskf.stats.as_dict())
