"""The roll/pitch reference on simulated data: the 3D IMU filter over a run of :mod:`.simulate_imu` with sparse
landmarks, with or without the roll and pitch of a simulated AHRS (``imu_orientation_reference: roll_pitch``;
:mod:`lie_estimation.filter.imu_orientation`). ``test/test_imu_orientation.py`` runs one seed, the ``roll_pitch``
section of ``scripts/imu_study.py`` many.

The AHRS reports the true orientation of the IMU (at base_link) times Exp(n), n ~ N(0, σ² I) in its own frame, with
covariance σ² I, every ``every``-th reading; the filter starts at the truth ⊕ (−δ), δ drawn from its prior.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..filter.factory import make_eskf
from ..filter.imu import ImuModel
from ..filter.imu_orientation import correct_roll_pitch
from ..lie.bundle import Bundle
from ..lie.rn import Rn
from ..sensors.imu_orientation import RollPitchModel, roll_pitch_jacobian, roll_pitch_of
from ..sensors.landmarks import LandmarkMap
from .simulate_imu import ImuRun

__all__ = ["RollPitchRun", "run_roll_pitch"]


class RollPitchRun(NamedTuple):
    """Per IMU step: the roll/pitch error (N, 2) (truth minus estimate, rad) and its filter σ (N, 2); the
    landmark updates accepted and the roll/pitch updates accepted."""

    error: np.ndarray
    sigma: np.ndarray
    landmark_updates: int
    reference_updates: int

    @property
    def rms(self) -> float:
        """RMS of the roll and pitch errors over the run (rad)."""
        return float(np.sqrt(np.mean(np.square(self.error))))

    @property
    def within_3sigma(self) -> float:
        """Share of the errors within 3σ of the filter's covariance."""
        return float(np.mean(np.abs(self.error) <= 3.0 * self.sigma))


def run_roll_pitch(run: ImuRun, reference: bool, seed: int = 0, sigma: float = 0.01, every: int = 10) -> RollPitchRun:
    """The IMU filter over ``run`` with (``reference``) or without the AHRS's roll and pitch (module docstring)."""
    cfg = run.config
    rng = np.random.default_rng([seed, 170])
    R3 = Rn.of(3)
    model = ImuModel(cfg.gyro_noise_density, cfg.accel_noise_density, cfg.gyro_bias_density, cfg.accel_bias_density,
                     gravity=cfg.gravity)
    P0 = np.diag(np.r_[np.full(6, 0.01), np.full(3, 4e-4), np.full(3, cfg.gyro_bias_sigma ** 2),
                       np.full(3, cfg.accel_bias_sigma ** 2)])
    truth0 = Bundle(run.truth[0], R3(run.bias[0, :3]), R3(run.bias[0, 3:]))
    eskf = make_eskf(truth0.rplus(-np.linalg.cholesky(P0) @ rng.normal(size=15)), P0, process_model=model,
                     gate_probability=None)
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    rp = RollPitchModel()
    cov = np.eye(3) * sigma ** 2
    dt = float(run.t[1] - run.t[0])
    errors, sigmas, used = [], [], 0
    for k, reading in enumerate(run.readings):
        eskf.predict_twist(reading, None, dt)
        R_true = run.truth[k + 1].rotation
        if reference and k % every == every - 1:
            m, _ = rp.measurement(R_true.rplus(rng.normal(size=3) * sigma).quaternion(), cov)
            used += correct_roll_pitch(eskf, m, rp).accepted
        obs = run.observations.get(k + 1)
        if obs is not None and len(obs[0]):
            eskf.correct_landmarks(obs[0], obs[1], cfg.landmark_sigma, lmap)
        R_est = eskf.X.elements[0].rotation.matrix()
        errors.append(rp.innovation(roll_pitch_of(R_true.matrix()), roll_pitch_of(R_est)))
        H = roll_pitch_jacobian(R_est)
        sigmas.append(np.sqrt(np.diag(H @ eskf.P[6:9, 6:9] @ H.T)))
    return RollPitchRun(np.array(errors), np.array(sigmas), eskf.stats.accepted, used)
