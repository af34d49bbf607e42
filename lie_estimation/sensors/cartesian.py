"""The Cartesian landmark model y = (X·S)⁻¹·b (paper eq. 95) and the observation it is built on.

The measurement is the landmark's position in the sensor frame, through an optional static sensor extrinsic S (the
sensor's pose in the body frame). Its Jacobian with respect to the local error of X is the chain rule of the
library's right Jacobians (paper eqs. 41a, 62, 65, 77), H = J^{Y⁻¹·b}_{Y⁻¹} · J^{Y⁻¹}_{Y} · J^{X·S}_{X} with
Y = X·S, never a formula written out per group. :func:`observe` is that chain; the other models (polar, stereo,
calibrated) compose their measurement functions with it. Readings arrive in the ``cartesian`` PointCloud2 field set
(:mod:`lie_estimation.io.clouds`).
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from .base import LandmarkModelBase, register_landmark_model

__all__ = ["CartesianLandmarkModel", "observe", "pose_of"]


def pose_of(X: LieGroup, block: int) -> tuple[LieGroup, int]:
    """The pose block of a state (a Bundle's element ``block``, or X itself) and its tangent offset."""
    if isinstance(X, Bundle):
        elements = X.elements
        if not 0 <= block < len(elements):
            raise ValueError(f"pose_block {block} out of range for {type(X).__name__}")
        return elements[block], sum(t.DoF for t in type(X).types[:block])
    return X, 0


def observe(X: LieGroup, b: Any, extrinsic: Optional[LieGroup] = None) -> tuple[np.ndarray, np.ndarray]:
    """y = (X·S)⁻¹·b and H = ∂y/∂δx (local error of X), for a pose X (SE2/SE3) and points b (..., dim).

    Batches broadcast as in the library (one pose, many landmarks: y (k, dim), H (k, dim, DoF)).
    """
    Y, J_Y_X = (X, None) if extrinsic is None else X.compose(extrinsic, jacobians=True)[:2]
    Yi, J_Yi_Y = Y.inverse(jacobians=True)
    y, J_y_Yi, _ = Yi.act(b, jacobians=True)
    H = J_y_Yi @ J_Yi_Y
    if J_Y_X is not None:
        H = H @ J_Y_X
    return y, H


@register_landmark_model("cartesian")
class CartesianLandmarkModel(LandmarkModelBase):
    """The measurement of a known landmark's position in the sensor frame, y = (X·S)⁻¹·b + n (eq. 95).

    ``extrinsic`` is the sensor's pose S in the body frame (None: the sensor is the body frame). For a Bundle
    state (pose with bias, say) the pose is block ``pose_block`` and H has zeros in the other blocks' columns.
    """

    def __init__(self, extrinsic: Optional[LieGroup] = None, pose_block: int = 0) -> None:
        if extrinsic is not None and (not isinstance(extrinsic, LieGroup) or extrinsic.shape != ()):
            raise TypeError("extrinsic must be a single group element (the sensor pose in the body frame)")
        self.extrinsic = extrinsic
        self.pose_block = int(pose_block)

    @classmethod
    def from_params(cls, group: type, params: Any, landmark_map: Any, extrinsic: Optional[LieGroup]
                    ) -> "CartesianLandmarkModel":
        """The model in the sensor frame ``extrinsic`` (None: the body frame) for the filter assembly."""
        return cls(extrinsic)

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ, H): the expected measurement of the landmark at ``b`` and its Jacobian (dim, X.DoF)."""
        pose, offset = pose_of(X, self.pose_block)
        if self.extrinsic is not None and type(self.extrinsic) is not type(pose):
            raise TypeError(f"extrinsic is a {type(self.extrinsic).__name__}, the pose a {type(pose).__name__}")
        y, Hp = observe(pose, b, self.extrinsic)
        if pose is X:
            return y, Hp
        H = np.zeros(Hp.shape[:-1] + (X.DoF,))
        H[..., offset:offset + pose.DoF] = Hp
        return y, H
