"""Uncertainty on Lie groups (paper section II-H): covariance frames, propagation, sampling, and the ROS mapping.

Conventions (``docs/conventions.md``): a covariance ``P`` of an element X̄ is the covariance of the *local*
tangent perturbation τ in X = X̄ ⊕ τ = X̄·Exp(τ), eq. (51-52), in the group's tangent order (ρ, θ).

ROS messages (geometry_msgs/PoseWithCovariance) instead carry the 6x6 covariance, row-major, of
(x, y, z, rot_x, rot_y, rot_z) where the position error is expressed in the parent frame and the rotation error is
a rotation about the parent's fixed axes: t = t̄ + δp, R = Exp(δφ)·R̄. To first order X̄·Exp(τ) has
δp = R̄ρ and δφ = R̄θ, so the mapping is the block-diagonal J = diag(R̄, R̄); in SE(2), (ρx, ρy, θ) map to
(x, y, rot_z) through diag(R̄₂, 1), and z, rot_x, rot_y are left with the variance ``planar_variance``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import LieGroup
from .se2 import SE2
from .se3 import SE3

__all__ = [
    "local_to_global",
    "global_to_local",
    "propagate",
    "sample",
    "to_ros_covariance",
    "from_ros_covariance",
    "ROS_SE2_INDICES",
]

ROS_SE2_INDICES = (0, 1, 5)
"""Rows/columns of the ROS 6x6 pose covariance that hold SE(2)'s (ρx, ρy, θ): x, y and rot_z."""


def _check_cov(X: LieGroup, P: Any, n: int) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim < 2 or P.shape[-2:] != (n, n):
        raise ValueError(f"covariance must have shape (..., {n}, {n}) for {type(X).__name__}, got {P.shape}")
    return P


def _sandwich(J: np.ndarray, P: np.ndarray) -> np.ndarray:
    return J @ P @ np.swapaxes(J, -1, -2)


def propagate(J: Any, P: Any) -> np.ndarray:
    """Σ_Y ≈ J Σ_X Jᵀ, eq. (55); J (..., m, n), P (..., n, n), batch axes broadcast."""
    J = np.asarray(J, dtype=np.float64)
    return _sandwich(J, np.asarray(P, dtype=np.float64))


def local_to_global(X: LieGroup, P: Any) -> np.ndarray:
    """Covariance of the global (left) perturbation from the local one: ᴱΣ = Ad_X ˣΣ Ad_Xᵀ, eq. (54)."""
    return _sandwich(X.adjoint(), _check_cov(X, P, X.DoF))


def global_to_local(X: LieGroup, P: Any) -> np.ndarray:
    """Inverse of :func:`local_to_global`: ˣΣ = Ad_X⁻¹ ᴱΣ Ad_X⁻ᵀ."""
    return _sandwich(X.inverse().adjoint(), _check_cov(X, P, X.DoF))


def sample(X: LieGroup, P: Any, rng: np.random.Generator | int | None = None, n: int | None = None) -> LieGroup:
    """Draw X̄ ⊕ τ with τ ~ N(0, P) (local perturbation, eq. 51).

    ``X`` is a single element; ``n`` samples are returned as a batch of shape (n,) (one element if n is None).
    """
    if X.shape:
        raise ValueError("sample() takes a single element X̄")
    P = _check_cov(X, P, X.DoF)
    rng = np.random.default_rng(rng)
    tau = rng.multivariate_normal(np.zeros(X.DoF), P, size=() if n is None else (n,), method="cholesky")
    return X.rplus(tau)


def _rotation_blocks(X: LieGroup) -> np.ndarray:
    """J = diag(R, R) (SE3) or diag(R₂, 1) (SE2), (..., DoF, DoF): local tangent -> ROS parent-frame errors."""
    R = X.rotation.matrix()
    J = np.zeros(X.shape + (X.DoF, X.DoF))
    if isinstance(X, SE3):
        J[..., :3, :3] = R
        J[..., 3:, 3:] = R
    elif isinstance(X, SE2):
        J[..., :2, :2] = R
        J[..., 2, 2] = 1.0
    else:
        raise TypeError(f"ROS pose covariances exist for SE2 and SE3, not {type(X).__name__}")
    return J


def to_ros_covariance(X: LieGroup, P: Any, planar_variance: float = 0.0) -> np.ndarray:
    """Tangent covariance of an SE2/SE3 estimate -> ROS 6x6 pose covariance (..., 6, 6).

    For SE2 the unobserved z, rot_x and rot_y get ``planar_variance`` on the diagonal (0 for a planar robot that
    is exactly on its plane; robot_localization users may prefer a large value meaning "unknown").
    """
    P = _check_cov(X, P, X.DoF)
    C = _sandwich(_rotation_blocks(X), P)
    if isinstance(X, SE3):
        return C
    out = np.zeros(C.shape[:-2] + (6, 6))
    idx = np.array(ROS_SE2_INDICES)
    out[..., idx[:, None], idx[None, :]] = C
    for k in (2, 3, 4):
        out[..., k, k] = planar_variance
    return out


def from_ros_covariance(X: LieGroup, C: Any) -> np.ndarray:
    """ROS 6x6 pose covariance (row-major as in the message, or (..., 6, 6)) -> tangent covariance of X."""
    C = np.asarray(C, dtype=np.float64)
    if C.shape[-1:] == (36,):
        C = C.reshape(C.shape[:-1] + (6, 6))
    if C.ndim < 2 or C.shape[-2:] != (6, 6):
        raise ValueError(f"ROS pose covariance must have 36 entries or shape (..., 6, 6), got {C.shape}")
    if isinstance(X, SE2):
        idx = np.array(ROS_SE2_INDICES)
        C = C[..., idx[:, None], idx[None, :]]
    Jt = np.swapaxes(_rotation_blocks(X), -1, -2)  # J is orthogonal: J⁻¹ = Jᵀ
    return _sandwich(Jt, C)
