"""The calibrated landmark model: sensor position error, sensor delay and range biases as states (paper V-C).

The measurement half of the self-calibrating filter; the process half (``OdometryCalibrationModel``, which
supplies the twist the delay needs) and the augmented state are in :mod:`lie_estimation.filter.calibration`, whose
docstring explains the calibration. ``field_set`` names the readings' PointCloud2 field set: ``polar``, ``stereo``
(a projection such as :meth:`lie_estimation.sensors.stereo.StereoLandmarkModel.project`) or ``cartesian``.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..lie.so2 import wrap_angle
from .base import LandmarkModelBase, register_landmark_model
from .cartesian import observe
from .polar import cartesian_to_polar, check_sensor_geometry

__all__ = ["CalibratedPolarLandmarkModel"]


@register_landmark_model("calibrated")
class CalibratedPolarLandmarkModel(LandmarkModelBase):
    """Polar landmark model with an uncertain sensor position, a sensor delay and per-landmark range biases.

    y = polar((X_d·S)⁻¹·b − e) + (β_j, 0[, 0]) + n,   X_d = X ⊕ (−ξ·τ)

    (with ``polar=False``: y = (X_d·S)⁻¹·b − e + n, the Cartesian model of eq. 95 with the same extra states;
    no range biases; with ``projection`` π, a callable q -> (π(q), ∂π/∂q) such as
    :meth:`lie_estimation.sensors.stereo.StereoLandmarkModel.project`: y = π((X_d·S)⁻¹·b − e) + n, no range biases),
    where:

    * S is the nominal extrinsic (the mounting as stated) and e (dim,) the error of the sensor's position, in the
      sensor frame: block ``offset_block`` = ``Rn.of(dim)`` of the state;
    * τ [s] is the sensor's delay: the reading stamped t was taken at t − τ, where the robot was at X ⊕ (−ξ·τ)
      for the body twist ξ it is moving with (constant over τ, a fraction of the odometry interval), block
      ``delay_block`` = ``Rn.of(1)``. ξ is read from ``motion.last_twist`` (the pose-tangent twist of the latest
      prediction, which the timeline always makes up to the reading's stamp before applying it; zero before the
      first one): ``lie_estimation.filter.calibration.OdometryCalibrationModel`` provides it. If that model keeps
      the interval's twist error n in the state (``noise_block``), ξ = A·(ṽ − n̂) and H gets the column block ∂y/∂n = J_polar·H_q·Jr·A·τ, so
      that the filter knows the delayed pose and the predicted pose share that error;
    * β_j is the range bias of landmark j (block ``range_bias_block`` = ``Rn.of(m)``, looked up by the landmark's
      map position through ``index``, as :class:`~lie_estimation.sensors.polar.BiasedPolarLandmarkModel`).

    Any of the blocks may be None. H follows by the chain rule from the library's right Jacobians:
    with q = (X_d·S)⁻¹·b and H_q = ∂q/∂δx_d (``cartesian.observe``), X_d = X ⊕ τ_d giving
    ∂δx_d/∂δx = Ad_{Exp(τ_d)}⁻¹ and ∂δx_d/∂τ_d = Jr(τ_d) (eqs. 80-81):
    H = J_polar · [H_q·Ad_{Exp(τ_d)}⁻¹ (pose),  −I (e),  −H_q·Jr(τ_d)·ξ (τ)], plus 1 in the range row for β_j.
    The dependence of ξ on the odometry calibration is second order (δc·τ) and left out.

    Why a state for e: the pose reported is the body frame's, but what the landmarks locate is the sensor. A
    mounting offset known to a centimetre is a centimetre of error in the body pose that no amount of data removes
    unless the motion reveals it (with the odometry model's lever arm also in the state, only the
    sensor's position relative to the centre of rotation is observable; the split between the two stays at the
    priors). Leaving e out makes the filter claim to know the body pose better than the extrinsic is known.
    Why a state for τ: a delay turns into a pose error along the motion (v·τ forward, ω·τ in heading) that white
    noise cannot represent; the odometry makes it observable (the readings agree best with the motion at the
    right delay).
    """

    def __init__(
        self,
        extrinsic: Optional[LieGroup] = None,
        *,
        pose_block: int = 0,
        offset_block: Optional[int] = None,
        delay_block: Optional[int] = None,
        motion: Any = None,
        range_bias_block: Optional[int] = None,
        index: Optional[dict] = None,
        bearing_centre: float = 0.0,
        polar: bool = True,
        projection: Any = None,
        measurement_dim: Optional[int] = None,
        field_set: Optional[str] = None,
    ) -> None:
        self.extrinsic, bearing_centre = check_sensor_geometry(extrinsic, bearing_centre)
        self.pose_block = int(pose_block)
        self.offset_block = None if offset_block is None else int(offset_block)
        self.delay_block = None if delay_block is None else int(delay_block)
        if self.delay_block is not None and not hasattr(motion, "last_twist"):
            raise ValueError("delay_block needs the motion model (an object with last_twist), e.g. the process model")
        self.motion = motion
        self.range_bias_block = None if range_bias_block is None else int(range_bias_block)
        if self.range_bias_block is not None and index is None:
            raise ValueError("range_bias_block needs the landmark index (position tuple -> bias entry)")
        self.index = None if index is None else {tuple(float(v) for v in k): int(i) for k, i in index.items()}
        self.bearing_centre = float(bearing_centre)
        if projection is not None and not callable(projection):
            raise TypeError("projection must be a callable q -> (y, dy/dq)")
        if (projection is None) != (measurement_dim is None):
            raise ValueError("a projection needs its measurement_dim (numbers per landmark), and only a projection")
        self.projection = projection
        self.measurement_dim = None if measurement_dim is None else int(measurement_dim)
        self.polar = bool(polar) and projection is None
        if self.range_bias_block is not None and not self.polar:
            raise ValueError("range biases need the polar model")
        if field_set is None:  # what the readings are: a projection's (the stereo pixels), polar, or points
            field_set = "stereo" if projection is not None else "polar" if self.polar else "cartesian"
        self.field_set = field_set

    from_params = LandmarkModelBase.from_params  # an augmentation: the filter assembly builds it

    def predict(self, X: LieGroup, b: Any) -> tuple[np.ndarray, np.ndarray]:
        """(ŷ, H) for one landmark at ``b`` (dim,): H (dim, X.DoF) with the offset, delay and bias columns."""

        if not isinstance(X, Bundle):
            raise TypeError("CalibratedPolarLandmarkModel needs a Bundle state (pose, calibration blocks)")
        b = np.asarray(b, dtype=np.float64).reshape(-1)
        types = type(X).types
        offsets = np.cumsum([0] + [t.DoF for t in types])
        pose = X.elements[self.pose_block]
        po, k = int(offsets[self.pose_block]), pose.DoF
        xi = None
        nb = getattr(self.motion, "noise_block", None)
        A = getattr(self.motion, "last_matrix", None)
        if self.delay_block is not None:
            xi = getattr(self.motion, "last_twist", None)
            xi = np.zeros(k) if xi is None else np.asarray(xi, dtype=np.float64)
            if nb is not None and A is not None:  # the twist with the interval's error as now estimated
                xi = A @ (self.motion.last_measured - X.elements[nb].params)
            tau = -xi * float(X.elements[self.delay_block].params[0])
            pose, F, Gt = pose.rplus(tau, jacobians=True)
        q, Hq = observe(pose, b, self.extrinsic)
        dim = q.shape[-1]
        if self.offset_block is not None:
            if types[self.offset_block].DoF != dim:
                raise ValueError(f"the sensor-offset block must be Rn.of({dim})")
            q = q - X.elements[self.offset_block].params
        if self.projection is not None:
            y, Jq = self.projection(q)
        elif self.polar:
            y, Jq = cartesian_to_polar(q)
        else:  # the Cartesian point itself (eq. 95 with the extra states)
            y, Jq = q, np.eye(dim)
        H = np.zeros((y.shape[-1], X.DoF))
        if xi is None:
            H[:, po:po + k] = Jq @ Hq
        else:
            H[:, po:po + k] = Jq @ Hq @ F
            o = int(offsets[self.delay_block])
            JG = Jq @ Hq @ Gt
            H[:, o] = -(JG @ xi)
            if nb is not None and A is not None:  # ξ = A·(ṽ − n): ∂τ_d/∂n = A·τ
                o = int(offsets[nb])
                H[:, o:o + k] = JG @ A * float(X.elements[self.delay_block].params[0])
        if self.offset_block is not None:
            o = int(offsets[self.offset_block])
            H[:, o:o + dim] = -Jq
        if self.range_bias_block is not None:
            j = self.index.get(tuple(b.tolist()))
            if j is None:
                raise KeyError(f"no range-bias state for the landmark at {tuple(b.tolist())}")
            y[0] += float(X.elements[self.range_bias_block].params[j])
            H[0, int(offsets[self.range_bias_block]) + j] = 1.0
        if self.polar:
            y[1] = wrap_angle(y[1], self.bearing_centre)
        return y, H

    def innovation(self, y: Any, y_pred: Any) -> np.ndarray:
        """y − ŷ, with the bearing difference wrapped to [−π, π) in the polar model."""

        z = np.asarray(y, dtype=np.float64) - np.asarray(y_pred, dtype=np.float64)
        if self.polar:
            z[..., 1] = wrap_angle(z[..., 1])
        return z
