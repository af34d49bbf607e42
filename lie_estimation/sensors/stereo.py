"""Native stereo measurement model: the pixel quadruple (ul, vl, ur, vr) of a known landmark seen by a rectified
stereo pair, y = π(S⁻¹·X⁻¹·b) + n.

Triangulating each pixel pair into a 3D point with a first-order covariance (``triangulate``) turns pixel noise
into a depth error that grows with z² and is far from Gaussian once the disparity is a few times its σ: the
covariance is then both wrong in size and in shape. Keeping the camera's own measurement, whose noise *is* the
stated pixel noise, avoids that. The Jacobian is the chain rule of two pieces (as the polar model of
``lie_estimation.sensors.polar``):

* p = (X·S)⁻¹·b and ∂p/∂δx from the library's right Jacobians (``landmarks.observe``: compose, inverse, act;
  paper eqs. 41a, 62, 65, 77);
* the rectified stereo projection π and its 4×3 Jacobian ∂π/∂p, written here once (it is not a group operation).

Camera conventions (optical frame, as ``sensor_msgs/CameraInfo``): z forward along the optical axis, x right,
y down; the right camera sits ``baseline`` metres along +x of the left one, with the same orientation:

    ul = fu·x/z + cu,  vl = fv·y/z + cv,  ur = fu·(x − b)/z + cu,  vr = vl.

Points with z ≤ ``min_depth`` (behind the camera, or with a non-positive predicted disparity fu·b/z) have no
projection: :meth:`StereoLandmarkModel.predict` returns NaN there, which the ESKF counts as an ``invalid``
correction, and the model counts it in :attr:`StereoLandmarkModel.rejections` under ``behind_camera``.

This module needs numpy only (no ROS).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional

import numpy as np

from ..lie.base import LieGroup
from .base import LandmarkModelBase, register_landmark_model
from .cartesian import observe, pose_of

__all__ = [
    "StereoCamera",
    "StereoLandmarkModel",
    "stereo_project",
    "triangulate",
    "MEASUREMENT_DIM",
    "CAMERA_KEYS",
]

MEASUREMENT_DIM = 4
"""(ul, vl, ur, vr)."""

CAMERA_KEYS = ("fu", "fv", "cu", "cv", "baseline")
"""The parameter keys of a rectified stereo pair (``stereo_camera`` in ReplayParams), as in CameraInfo's K and P."""


@dataclasses.dataclass(frozen=True)
class StereoCamera:
    """Intrinsics of a rectified stereo pair: focal lengths fu, fv and principal point cu, cv [px], baseline [m].

    Raises ValueError for a non-finite value, a focal length or baseline that is not > 0.
    """

    fu: float
    fv: float
    cu: float
    cv: float
    baseline: float

    def __post_init__(self) -> None:
        for k in CAMERA_KEYS:
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ValueError(f"stereo camera: {k} must be a finite number, got {v!r}")
            object.__setattr__(self, k, float(v))
        for k in ("fu", "fv", "baseline"):
            if not getattr(self, k) > 0.0:
                raise ValueError(f"stereo camera: {k} must be > 0, got {getattr(self, k)!r}")

    @classmethod
    def from_mapping(cls, data: Any, source: str = "stereo_camera") -> "StereoCamera":
        """From ``{fu: .., fv: .., cu: .., cv: .., baseline: ..}`` (a StereoCamera passes through unchanged)."""
        if isinstance(data, StereoCamera):
            return data
        if not isinstance(data, Mapping):
            raise ValueError(f"{source} must be a mapping with keys {', '.join(CAMERA_KEYS)}, got {data!r}")
        missing = [k for k in CAMERA_KEYS if k not in data]
        extra = sorted(set(data) - set(CAMERA_KEYS))
        if missing or extra:
            parts = ([f"missing {', '.join(missing)}"] if missing else []) + (
                [f"unknown {', '.join(map(str, extra))}"] if extra else [])
            raise ValueError(f"{source}: {'; '.join(parts)} (keys: {', '.join(CAMERA_KEYS)})")
        try:
            return cls(**{k: data[k] for k in CAMERA_KEYS})
        except ValueError as e:
            raise ValueError(f"{source}: {str(e).removeprefix('stereo camera: ')}") from None

    def to_dict(self) -> dict:
        """The parameter form (``stereo_camera`` in a params.yaml)."""
        return {k: getattr(self, k) for k in CAMERA_KEYS}


def stereo_project(p: Any, camera: StereoCamera, min_depth: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(y (..., 4), J = ∂y/∂p (..., 4, 3), ok (...)) of points p (..., 3) in the left camera's optical frame.

    ``ok`` is False where z ≤ ``min_depth`` (no projection): y and J are NaN there.
    """
    p = np.asarray(p, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"points must have 3 coordinates, got shape {p.shape}")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    ok = z > min_depth
    zs = np.where(ok, z, np.nan)
    fu, fv, cu, cv, b = camera.fu, camera.fv, camera.cu, camera.cv, camera.baseline
    iz = 1.0 / zs
    ul = fu * x * iz + cu
    vl = fv * y * iz + cv
    ur = fu * (x - b) * iz + cu
    out = np.stack([ul, vl, ur, vl], axis=-1)
    zero = np.zeros_like(iz)
    du = np.stack([fu * iz, zero, -fu * x * iz * iz], axis=-1)
    dv = np.stack([zero, fv * iz, -fv * y * iz * iz], axis=-1)
    dr = np.stack([fu * iz, zero, -fu * (x - b) * iz * iz], axis=-1)
    J = np.stack([du, dv, dr, dv], axis=-2)
    return out, J, ok


def triangulate(pixels: Any, camera: StereoCamera, pixel_var: Any) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) in the left camera's optical frame from pixel quadruples (n, 4), and their first-order
    covariances J·diag(pixel_var)·Jᵀ (n, 3, 3), J = ∂(x, y, z)/∂(ul, vl, ur, vr); the rows v use v̄ = (vl + vr)/2.

    z = fu·b/d with the disparity d = ul − ur, x = (ul − cu)·b/d, y = (v̄ − cv)·fu·b/(fv·d). A disparity ≤ 0 gives
    non-finite rows (the caller drops them).
    """
    q = np.asarray(pixels, dtype=np.float64).reshape(-1, 4)
    fu, fv, cu, cv, base = camera.fu, camera.fv, camera.cu, camera.cv, camera.baseline
    ul, vl, ur, vr = q.T
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(ul - ur > 0.0, ul - ur, np.nan)
        vm = 0.5 * (vl + vr)
        k = fu * base / fv
        p = np.stack([(ul - cu) * base / d, (vm - cv) * k / d, fu * base / d], axis=1)
        d2 = d * d
        J = np.zeros((len(q), 3, 4))
        J[:, 0, 0] = base / d - (ul - cu) * base / d2
        J[:, 0, 2] = (ul - cu) * base / d2
        J[:, 1, 0] = -(vm - cv) * k / d2
        J[:, 1, 2] = (vm - cv) * k / d2
        J[:, 1, 1] = J[:, 1, 3] = 0.5 * k / d
        J[:, 2, 0] = -fu * base / d2
        J[:, 2, 2] = fu * base / d2
    var = np.broadcast_to(np.asarray(pixel_var, dtype=np.float64), (len(q), 4))
    C = J @ (var[:, :, None] * np.swapaxes(J, 1, 2))
    return p, C


@register_landmark_model("stereo")
class StereoLandmarkModel(LandmarkModelBase):
    """y = π((X·S)⁻¹·b) + n, H = ∂π/∂p · ∂p/∂δx (``predict`` is the ESKF's landmark-model interface).

    ``camera`` the intrinsics (a :class:`StereoCamera` or its mapping), ``extrinsic`` the left camera's pose S in
    the body frame (optical axes; None: the body frame is the camera frame), ``pose_block`` the pose in a Bundle
    state (H has zeros in the other blocks' columns). Predictions for points at z ≤ ``min_depth`` are NaN and
    counted in :attr:`rejections` (``behind_camera``).
    """

    measurement_dim = MEASUREMENT_DIM
    field_set = "stereo"

    def __init__(self, camera: Any, extrinsic: Optional[LieGroup] = None, pose_block: int = 0,
                 min_depth: float = 1e-3) -> None:
        self.camera = StereoCamera.from_mapping(camera)
        if extrinsic is not None and (not isinstance(extrinsic, LieGroup) or extrinsic.shape != ()):
            raise TypeError("extrinsic must be a single group element (the camera pose in the body frame)")
        if extrinsic is not None and extrinsic.dim != 3:
            raise TypeError(f"a stereo camera needs a 3D pose, got {type(extrinsic).__name__}")
        if not (math.isfinite(min_depth) and min_depth >= 0.0):
            raise ValueError(f"min_depth must be a finite number >= 0, got {min_depth!r}")
        self.extrinsic = extrinsic
        self.pose_block = int(pose_block)
        self.min_depth = float(min_depth)
        self.rejections: dict[str, int] = {"behind_camera": 0}

    @classmethod
    def from_params(cls, group: type, params: Any, landmark_map: Any, extrinsic: Optional[LieGroup]
                    ) -> "StereoLandmarkModel":
        """The model of ``params.stereo_camera`` with the left camera at ``extrinsic``, for the filter assembly."""
        if params.stereo_camera is None:
            raise ValueError("stereo pixel clouds (ul, vl, ur, vr fields) need stereo_camera {fu, fv, cu, cv, "
                             "baseline} in the parameters (docs/bag_schema.md)")
        if group.dim != 3:
            raise ValueError("stereo pixel clouds need an SE3 filter (a 3D map)")
        return cls(params.stereo_camera, extrinsic)

    def project(self, p: Any) -> tuple[np.ndarray, np.ndarray]:
        """(π(p), ∂π/∂p) of camera-frame points, NaN (and counted) where there is no projection."""
        y, J, ok = stereo_project(p, self.camera, self.min_depth)
        bad = int(np.size(ok) - np.count_nonzero(ok))
        if bad:
            self.rejections["behind_camera"] += bad
        return y, J

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ (4,), H (4, X.DoF)) of the landmark at ``b`` (3,) (batches of b broadcast: (k, 4), (k, 4, DoF))."""
        pose, offset = pose_of(X, self.pose_block)
        if pose.dim != 3:
            raise TypeError(f"the stereo model needs an SE3 pose, got {type(pose).__name__}")
        if self.extrinsic is not None and type(self.extrinsic) is not type(pose):
            raise TypeError(f"extrinsic is a {type(self.extrinsic).__name__}, the pose a {type(pose).__name__}")
        p, Hp = observe(pose, b, self.extrinsic)
        y, Jp = self.project(p)
        Hs = Jp @ Hp
        if pose is X:
            return y, Hs
        H = np.zeros(Hs.shape[:-1] + (X.DoF,))
        H[..., offset:offset + pose.DoF] = Hs
        return y, H
