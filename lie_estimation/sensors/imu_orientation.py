"""The orientation of a ``sensor_msgs/Imu`` message as an absolute roll/pitch reference (issue 17; the option
``imu_orientation_reference: roll_pitch``, docs/eskf.md "IMU").

An IMU that fuses its own gyro and accelerometer (an AHRS) reports the orientation of ``imu_link`` in a
gravity-aligned frame of its own: its roll and pitch are absolute (gravity is the same vertical for it and for
``map``), its yaw is not (the AHRS's heading reference is not ``map``'s). So only roll and pitch are used:

    y = (φ, θ) of R_WB = R_WI R_BIᵀ,   R = Rz(ψ) Ry(θ) Rx(φ) (REP-103 roll-pitch-yaw, :meth:`SO3.to_rpy`)

with R_BI the IMU's mounting rotation (``imu_extrinsic``). Both come from the gravity direction in the body,
g = Rᵀ e_z = (−sin θ, cos θ sin φ, cos θ cos φ): φ = atan2(g_y, g_z), θ = atan2(−g_x, √(g_y² + g_z²)), which does
not depend on yaw. For the estimate R̂ ⊕ δθ = R̂ Exp(δθ) (the right, body-frame error of the filter's rotation
block), g(δθ) = Exp(−δθ) ĝ ≈ ĝ + [ĝ]× δθ, so

    H = ∂y/∂δθ = ∂(φ, θ)/∂g · [ĝ]×,   ∂φ/∂g = (0, g_z, −g_y)/(g_y² + g_z²),
    ∂θ/∂g = (−(g_y² + g_z²), g_x g_y, g_x g_z)/(√(g_y² + g_z²) |g|²)

(checked by finite differences in ``test/test_imu_orientation.py``). The message's orientation covariance Σ (3x3,
rad²) is read as that of a rotation-vector error of the IMU's orientation in its own frame, R_WI Exp(n): in the
body frame that is R_BI Σ R_BIᵀ, and the measurement's covariance is H_m R_BI Σ R_BIᵀ H_mᵀ with H_m the same
Jacobian at the measured orientation (for a level IMU at base_link, the roll/pitch block of Σ). A covariance with
−1 in element 0 means "no orientation" (REP-145): not used, counted; an all-zero one ("unknown") is not used
either unless ``imu_orientation_sigma`` gives a σ (rad) for roll and pitch. Near pitch ±90° roll is undefined:
a reading with cos θ below :data:`MIN_COS_PITCH` is not used (counted).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional

import numpy as np

__all__ = ["RollPitchModel", "RollPitchMeasurement", "roll_pitch_of", "roll_pitch_jacobian", "MIN_COS_PITCH",
           "ORIENTATION_REFERENCES"]

ORIENTATION_REFERENCES = ("none", "roll_pitch")
"""The values of ``imu_orientation_reference``: not used, or roll and pitch as absolute measurements."""

MIN_COS_PITCH = 0.05
"""cos θ below which (|pitch| > ~87°) roll is too ill-conditioned to be measured: the reading is not used."""


class RollPitchMeasurement(NamedTuple):
    """y = (roll, pitch) (rad) of base_link in ``map`` and its covariance R (2, 2)."""

    y: np.ndarray
    R: np.ndarray


def _gravity_row(R: np.ndarray) -> tuple:
    """g = Rᵀ e_z, the third row of R."""
    return float(R[2, 0]), float(R[2, 1]), float(R[2, 2])


def roll_pitch_of(R: np.ndarray) -> np.ndarray:
    """(roll, pitch) of the rotation matrix R, from its gravity direction (module docstring; = SO3.to_rpy's)."""
    gx, gy, gz = _gravity_row(R)
    return np.array([math.atan2(gy, gz), math.atan2(-gx, math.hypot(gy, gz))])


def roll_pitch_jacobian(R: np.ndarray) -> np.ndarray:
    """∂(roll, pitch)/∂δθ (2, 3) at R for R ⊕ δθ = R Exp(δθ) (module docstring)."""
    gx, gy, gz = _gravity_row(R)
    s2 = gy * gy + gz * gz
    s = math.sqrt(s2)
    n2 = gx * gx + s2
    dg = np.array([[0.0, gz / s2, -gy / s2], [-s / n2, gx * gy / (s * n2), gx * gz / (s * n2)]])
    skew = np.array([[0.0, -gz, gy], [gz, 0.0, -gx], [-gy, gx, 0.0]])
    return dg @ skew


class RollPitchModel:
    """Roll and pitch of the filter's rotation as a measurement (module docstring).

    ``rotation_columns``: the first of the three tangent columns of the rotation error in the filter's state (6 for
    the ``imu`` state Bundle(SE23, b_g, b_a), whose pose tangent is (ρ, ν, θ)); ``extrinsic_rotation``: R_BI (3, 3),
    the IMU's mounting rotation in base_link (None: identity); ``sigma``: σ (rad) of roll and pitch used when a
    message's orientation covariance is all zero (None: such a message is not used).
    """

    def __init__(self, rotation_columns: int = 6, extrinsic_rotation: Optional[np.ndarray] = None,
                 sigma: Optional[float] = None) -> None:
        self.rotation_columns = int(rotation_columns)
        Rbi = np.eye(3) if extrinsic_rotation is None else np.asarray(extrinsic_rotation, dtype=np.float64)
        if Rbi.shape != (3, 3) or not np.allclose(Rbi @ Rbi.T, np.eye(3), atol=1e-9):
            raise ValueError("extrinsic_rotation must be a 3x3 rotation matrix")
        self.extrinsic_rotation = Rbi
        if sigma is not None and not (math.isfinite(float(sigma)) and float(sigma) > 0.0):
            raise ValueError(f"sigma must be > 0 (rad) or None, got {sigma!r}")
        self.sigma = None if sigma is None else float(sigma)

    def measurement(self, quaternion: Any, covariance: Any) -> tuple[Optional[RollPitchMeasurement], str]:
        """The measurement from a message's orientation (x, y, z, w) of imu_link and its covariance (3x3 or 9),
        or (None, why not): ``not_provided`` (covariance[0] = −1 or no orientation), ``no_covariance`` (all zero
        and no ``sigma``), ``invalid`` (not finite, not a unit quaternion, a covariance that is not symmetric PSD)
        or ``near_vertical`` (|pitch| too close to 90°)."""
        if quaternion is None or covariance is None:
            return None, "not_provided"
        C = np.asarray(covariance, dtype=np.float64).reshape(3, 3)
        if C[0, 0] == -1.0:
            return None, "not_provided"
        q = np.asarray(quaternion, dtype=np.float64).reshape(4)
        if not (np.isfinite(q).all() and np.isfinite(C).all()) or abs(float(q @ q) - 1.0) > 1e-3:
            return None, "invalid"
        if not C.any():
            if self.sigma is None:
                return None, "no_covariance"
            C = None
        elif np.abs(C - C.T).max() > 1e-12 * np.abs(C).max() or np.linalg.eigvalsh(0.5 * (C + C.T))[0] < 0.0:
            return None, "invalid"
        x, y, z, w = q / math.sqrt(float(q @ q))
        R_wi = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        Rbi = self.extrinsic_rotation
        R_wb = R_wi @ Rbi.T
        if math.hypot(R_wb[2, 1], R_wb[2, 2]) < MIN_COS_PITCH:
            return None, "near_vertical"
        if C is None:
            R = np.eye(2) * self.sigma ** 2
        else:
            Hm = roll_pitch_jacobian(R_wb)
            R = Hm @ (Rbi @ C @ Rbi.T) @ Hm.T
            R = 0.5 * (R + R.T)
        return RollPitchMeasurement(roll_pitch_of(R_wb), R), "used"

    def rotation(self, X: Any) -> np.ndarray:
        """The rotation matrix of the filter's pose (block 0 of a Bundle, or X itself)."""
        pose = X.elements[0] if hasattr(X, "elements") else X
        return pose.rotation.matrix()

    def predict(self, X: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ (2,), H (2, DoF)) at the estimate X."""
        R = self.rotation(X)
        H = np.zeros((2, X.DoF))
        c = self.rotation_columns
        H[:, c:c + 3] = roll_pitch_jacobian(R)
        return roll_pitch_of(R), H

    @staticmethod
    def innovation(y: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
        """y − ŷ with the roll difference wrapped to (−π, π] (pitch lies in [−π/2, π/2])."""
        z = np.asarray(y, dtype=np.float64) - y_pred
        z[0] = math.remainder(float(z[0]), 2.0 * math.pi)
        return z
