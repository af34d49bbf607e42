"""The sensor-pose offset as seen by a landmark model: Y = X·Exp(e) (the measurement half of the augmentation).

The state carries an offset e ∈ R^DoF of the sensor's pose in the pose's tangent, on the body side, and the inner
landmark model sees Y = X·Exp(e) (its extrinsic S then applies). The Jacobians are the chain rule of the library's
right Jacobians (paper eqs. 41a, 80-81): H_pose = H_Y · Ad_{Exp(e)}⁻¹, H_e = H_Y · Jr(e), with H_Y the inner model's
Jacobian in the pose's columns. Why the offset is a state, and its Gauss-Markov process (the other half):
:mod:`lie_estimation.filter.sensor_offset`.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from .base import LandmarkModelBase, register_landmark_model

__all__ = ["SensorPoseOffsetModel", "offsets_of"]


def offsets_of(X: LieGroup) -> np.ndarray:
    """The tangent offsets of a Bundle's blocks (and its DoF last)."""
    return np.cumsum([0] + [t.DoF for t in type(X).types])


@register_landmark_model("sensor_pose_offset")
class SensorPoseOffsetModel(LandmarkModelBase):
    """The inner landmark model, seeing the pose through the offset: Y = X·Exp(e) (module docstring).

    ``inner`` has the landmark-model interface (``predict(X, b) -> (ŷ, H)`` over the whole state) and takes the pose
    from block ``pose_block`` of the Bundle state; ``block`` is the offset's index. ``innovation`` and
    ``measurement_dim`` (and ``field_set``, ``valid``) are the inner model's.
    """

    from_params = LandmarkModelBase.from_params  # an augmentation: the filter assembly wraps the model it chose

    def __init__(self, inner: Any, *, block: int, pose_block: int = 0) -> None:
        self.inner = inner
        self.block = int(block)
        self.pose_block = int(pose_block)

    @property
    def field_set(self) -> str:  # type: ignore[override]
        """The inner model's field set."""
        return self.inner.field_set

    @property
    def measurement_dim(self) -> Optional[int]:  # type: ignore[override]
        """The inner model's measurement size."""
        return self.inner.measurement_dim

    def innovation(self, y: Any, y_pred: Any) -> np.ndarray:
        """The inner model's innovation."""
        return self.inner.innovation(y, y_pred)

    def valid(self, y: Any) -> bool:
        """The inner model's validity test."""
        return self.inner.valid(y)

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ, H (m, X.DoF)) of the landmark at ``b`` for the state X (a Bundle with the offset block)."""
        if not isinstance(X, Bundle):
            raise TypeError("SensorPoseOffsetModel needs a Bundle state (pose, ..., Rn offset)")
        elements = list(X.elements)
        pose = elements[self.pose_block]
        e = elements[self.block].params
        E, Je = type(pose).exp(e, jacobians=True)
        elements[self.pose_block] = pose @ E
        y, H = self.inner.predict(type(X)(*elements), b)
        offsets = offsets_of(X)
        po, k = int(offsets[self.pose_block]), pose.DoF
        o = int(offsets[self.block])
        HY = H[..., po:po + k]
        H = np.array(H, dtype=np.float64)
        H[..., o:o + k] = HY @ Je
        H[..., po:po + k] = HY @ E.inverse().adjoint()
        return y, H

    def __getattr__(self, name: str) -> Any:
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
