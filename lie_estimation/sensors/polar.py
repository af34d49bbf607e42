"""Native polar landmark measurements: range-bearing (SE(2)) and range-bearing-elevation (SE(3)).

A laser scanner or a radar reports where a landmark is as a range and one or two angles in its own frame. The
model keeps that form, y = polar((X·S)⁻¹·b) + n, instead of converting each reading to a Cartesian point with a
linearised covariance (which is wrong far from the sensor, where the bearing noise makes the uncertainty a banana,
not an ellipse). The Jacobian is the chain rule of two pieces:

* p = (X·S)⁻¹·b and ∂p/∂δx from the library's right Jacobians (``landmarks.observe``: act, inverse, compose);
* the Cartesian → polar function of p and its 2×2 / 3×3 Jacobian, written here (it is not a group operation).

Conventions (sensor frame, x forward, y left, z up, as ROS sensor frames):

* range r = |p|;
* bearing β = atan2(p_y, p_x), positive to the left;
* elevation ε = atan2(p_z, hypot(p_x, p_y)), positive up, in [-π/2, π/2] (3D only).

Angle wrapping. The model reports the predicted bearing in the half-open interval [c - π, c + π) around
``bearing_centre`` c, and :meth:`PolarLandmarkModel.normalise` puts measured bearings in the same interval;
:meth:`PolarLandmarkModel.innovation`, which the ESKF calls (the LandmarkModel protocol), wraps the bearing
difference to [-π, π), so a landmark straight behind the sensor (a 360° scanner) is handled too.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..lie.so2 import wrap_angle
from .base import LandmarkModelBase, register_landmark_model
from .cartesian import observe, pose_of

__all__ = [
    "PolarLandmarkModel",
    "BiasedPolarLandmarkModel",
    "cartesian_to_polar",
    "polar_to_cartesian",
    "wrap_angle",
    "check_sensor_geometry",
]

def cartesian_to_polar(p: Any) -> tuple[np.ndarray, np.ndarray]:
    """(polar (..., n), J (..., n, n)) of points p (..., n) for n = 2 (range, bearing) or 3 (+ elevation).

    J = ∂polar/∂p. Undefined at the sensor origin (r = 0) and, in 3D, straight above or below it (the bearing
    of a point on the z axis): the result is then NaN, which the filter rejects as ``invalid``.
    """
    p = np.asarray(p, dtype=np.float64)
    n = p.shape[-1]
    if n not in (2, 3):
        raise ValueError(f"points must have 2 or 3 coordinates, got {p.shape}")
    x, y = p[..., 0], p[..., 1]
    rho2 = x * x + y * y
    with np.errstate(divide="ignore", invalid="ignore"):
        if n == 2:
            r = np.sqrt(rho2)
            out = np.stack([r, np.arctan2(y, x)], axis=-1)
            J = np.stack([
                np.stack([x / r, y / r], axis=-1),
                np.stack([-y / rho2, x / rho2], axis=-1),
            ], axis=-2)
        else:
            z = p[..., 2]
            rho = np.sqrt(rho2)
            r2 = rho2 + z * z
            r = np.sqrt(r2)
            out = np.stack([r, np.arctan2(y, x), np.arctan2(z, rho)], axis=-1)
            zero = np.zeros_like(x)
            J = np.stack([
                np.stack([x / r, y / r, z / r], axis=-1),
                np.stack([-y / rho2, x / rho2, zero], axis=-1),
                np.stack([-x * z / (r2 * rho), -y * z / (r2 * rho), rho / r2], axis=-1),
            ], axis=-2)
        bad = ~(r > 0.0) if n == 2 else ~(rho > 0.0)
    if np.any(bad):
        J = np.where(bad[..., None, None], np.nan, J)
    return out, J


def polar_to_cartesian(polar: Any) -> tuple[np.ndarray, np.ndarray]:
    """The inverse map: (p (..., n), J = ∂p/∂polar (..., n, n)) for (r, β) or (r, β, ε)."""
    q = np.asarray(polar, dtype=np.float64)
    n = q.shape[-1]
    if n == 2:
        r, b = q[..., 0], q[..., 1]
        c, s = np.cos(b), np.sin(b)
        p = np.stack([r * c, r * s], axis=-1)
        J = np.stack([np.stack([c, -r * s], axis=-1), np.stack([s, r * c], axis=-1)], axis=-2)
        return p, J
    if n == 3:
        r, b, e = q[..., 0], q[..., 1], q[..., 2]
        cb, sb, ce, se = np.cos(b), np.sin(b), np.cos(e), np.sin(e)
        p = np.stack([r * ce * cb, r * ce * sb, r * se], axis=-1)
        J = np.stack([
            np.stack([ce * cb, -r * ce * sb, -r * se * cb], axis=-1),
            np.stack([ce * sb, r * ce * cb, -r * se * sb], axis=-1),
            np.stack([se, np.zeros_like(r), r * ce], axis=-1),
        ], axis=-2)
        return p, J
    raise ValueError(f"polar coordinates must have 2 or 3 entries, got {q.shape}")


def check_sensor_geometry(extrinsic: Optional[LieGroup], bearing_centre: float) -> tuple[Optional[LieGroup], float]:
    """The sensor pose in the body frame (a single element, or None) and the bearing cut, validated."""
    if extrinsic is not None and (not isinstance(extrinsic, LieGroup) or extrinsic.shape != ()):
        raise TypeError("extrinsic must be a single group element (the sensor pose in the body frame)")
    if not math.isfinite(bearing_centre):
        raise ValueError("bearing_centre must be finite")
    return extrinsic, float(bearing_centre)


@register_landmark_model("polar")
class PolarLandmarkModel(LandmarkModelBase):
    """y = polar((X·S)⁻¹·b) + n, with H = J_polar · ∂p/∂δx (``predict`` is the ESKF's landmark-model interface).

    ``extrinsic`` is the sensor pose S in the body frame (None: the body frame); ``pose_block`` selects the pose
    in a Bundle state (H has zeros in the other blocks' columns); ``bearing_centre`` places the cut of the
    bearing interval (module docstring). Readings arrive in the ``polar`` field set (range, bearing[, elevation]).
    """

    field_set = "polar"

    def __init__(
        self, extrinsic: Optional[LieGroup] = None, pose_block: int = 0, bearing_centre: float = 0.0
    ) -> None:
        self.extrinsic, self.bearing_centre = check_sensor_geometry(extrinsic, bearing_centre)
        self.pose_block = int(pose_block)

    @classmethod
    def from_params(cls, group: type, params: Any, landmark_map: Any, extrinsic: Optional[LieGroup]
                    ) -> "PolarLandmarkModel":
        """The model in the sensor frame ``extrinsic`` for the filter assembly."""
        return cls(extrinsic)

    def _cartesian(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray, int]:
        pose, offset = pose_of(X, self.pose_block)
        if self.extrinsic is not None and type(self.extrinsic) is not type(pose):
            raise TypeError(f"extrinsic is a {type(self.extrinsic).__name__}, the pose a {type(pose).__name__}")
        p, Hp = observe(pose, np.asarray(b, dtype=np.float64), self.extrinsic)
        if pose is not X:
            H = np.zeros(Hp.shape[:-1] + (X.DoF,))
            H[..., offset:offset + pose.DoF] = Hp
            Hp = H
        return p, Hp, offset

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ, H): the expected (range, bearing[, elevation]) of the landmark at ``b`` and ∂ŷ/∂δx (n, X.DoF)."""
        p, Hp, _ = self._cartesian(X, b)
        y, Jq = cartesian_to_polar(p)
        y[..., 1] = wrap_angle(y[..., 1], self.bearing_centre)
        return y, Jq @ Hp

    def normalise(self, measurements: Any) -> np.ndarray:
        """Measured (range, bearing[, elevation]) rows with the bearing put in the model's interval."""
        y = np.array(measurements, dtype=np.float64)
        y[..., 1] = wrap_angle(y[..., 1], self.bearing_centre)
        return y

    @staticmethod
    def innovation(y: Any, y_pred: Any) -> np.ndarray:
        """y - ŷ with the bearing difference wrapped to [-π, π): the hook a filter should call for 360° sensors."""
        z = np.asarray(y, dtype=np.float64) - np.asarray(y_pred, dtype=np.float64)
        z[..., 1] = wrap_angle(z[..., 1])
        return z


@register_landmark_model("biased_polar")
class BiasedPolarLandmarkModel(PolarLandmarkModel):
    """The polar model with a constant range bias per landmark, estimated as part of the state (paper V-C).

    The state is a Bundle whose block ``pose_block`` is the pose and whose block ``bias_block`` is Rn.of(m): the
    range biases of the landmarks listed in ``index`` (map position tuple -> entry of the bias vector), so that
    y_r = |p| + β_j + n. The ESKF's interface passes the landmark's position, not its id, so the model looks the
    bias up by position (map positions are unique; ``index_from_map`` builds it). ``bearing_bias_block``, if given,
    is an Rn.of(m) block of bearing biases, one per landmark, in the same order.
    """

    def __init__(
        self,
        index: Mapping[tuple, int],
        extrinsic: Optional[LieGroup] = None,
        *,
        pose_block: int = 0,
        bias_block: int = 1,
        bearing_bias_block: Optional[int] = None,
        bearing_centre: float = 0.0,
    ) -> None:
        super().__init__(extrinsic, pose_block, bearing_centre)
        self.index = {tuple(float(v) for v in k): int(i) for k, i in index.items()}
        self.bias_block = int(bias_block)
        self.bearing_bias_block = None if bearing_bias_block is None else int(bearing_bias_block)

    from_params = LandmarkModelBase.from_params  # an augmentation: built with its index, not from the parameters

    @staticmethod
    def index_from_map(landmark_map: Any) -> dict:
        """Position tuple -> bias index, in the map's id order."""
        return {tuple(float(v) for v in landmark_map[i]): k for k, i in enumerate(landmark_map.ids.tolist())}

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ, H) for one landmark b (dim,): the polar prediction plus the landmark's bias, H with its column."""
        if not isinstance(X, Bundle):
            raise TypeError("BiasedPolarLandmarkModel needs a Bundle state (pose, biases)")
        key = tuple(float(v) for v in np.asarray(b, dtype=np.float64).reshape(-1))
        j = self.index.get(key)
        if j is None:
            raise KeyError(f"no bias state for the landmark at {key}")
        y, H = super().predict(X, b)
        types = type(X).types
        off = sum(t.DoF for t in types[:self.bias_block])
        y[0] += float(X.elements[self.bias_block].params[j])
        H[0, off + j] = 1.0
        if self.bearing_bias_block is not None:
            off_b = sum(t.DoF for t in types[:self.bearing_bias_block])
            y[1] = wrap_angle(y[1] + float(X.elements[self.bearing_bias_block].params[j]), self.bearing_centre)
            H[1, off_b + j] = 1.0
        return y, H
