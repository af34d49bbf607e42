"""Factor types: each class holds a batch of factors of one kind and evaluates all of them at once.

A factor's residual r (m,) is whitened by the upper-triangular square root L of its information Ω = LᵀL
(paper eqs. 104-105): the solver sees L·r and L·J. Residuals and their Jacobians are written on the library's
batched operations with ``jacobians=True``, chained by the chain rule (eq. 41-58), so a batch of F factors costs a
few numpy calls whatever F is. Residuals, with Log the tangent-space error (eqs. 106-108, 111):

* :class:`PriorFactors`: r = X ⊖ X̄ = Log(X̄⁻¹X);
* :class:`MotionFactors`: r = Log(X_i⁻¹X_j) − u, u the measured tangent increment (twist·dt);
* :class:`BiasedMotionFactors`: r = Log(X_i⁻¹X_j) − (ũ − B·c), the increment corrected by a bias variable c ∈ Rⁿ
  through a known matrix B (eq. 111: B selects c_v, c_ω; for a twist bias B = dt·S);
* :class:`BetweenFactors`: r = Log(Z⁻¹X_i⁻¹X_j), the relative-pose edge of a pose graph (g2o);
* :class:`LandmarkFactors`: r = S⁻¹·X_i⁻¹·b_k − y, a landmark b_k ∈ Rᵈ seen at y in the sensor frame (S the
  sensor's pose in the body frame, identity by default);
* :class:`PolarLandmarkFactors`: r = polar(S⁻¹·X_i⁻¹·b_k) − y, the same seen as range, bearing (and elevation);
* :class:`StereoLandmarkFactors`: r = π(S⁻¹·X_i⁻¹·b_k) − y, the same seen as the pixels (ul, vl, ur, vr) of a
  rectified stereo pair (:mod:`lie_estimation.sensors.stereo`, the ESKF's stereo model uses the same π).
"""

from __future__ import annotations

from typing import Any, Hashable, Optional, Sequence

import numpy as np

from ..lie.base import LieGroup
from ..lie.rn import Rn
from ..lie.so2 import wrap_angle
from ..sensors.polar import cartesian_to_polar
from ..sensors.stereo import MEASUREMENT_DIM, StereoCamera, stereo_project
from .losses import Loss

__all__ = [
    "FactorBatch", "PriorFactors", "MotionFactors", "BiasedMotionFactors", "BetweenFactors", "LandmarkFactors",
    "PolarLandmarkFactors", "StereoLandmarkFactors", "sqrt_information", "sqrt_info_of",
]


def sqrt_information(information: Any = None, covariance: Any = None, sigma: Any = None, *, count: int,
                     m: int) -> np.ndarray:
    """Upper-triangular L (count, m, m) with LᵀL = Ω, from exactly one of: information (m, m) or (count, m, m),
    covariance (same shapes), or standard deviations (scalar, (m,), (count, m))."""
    given = [x is not None for x in (information, covariance, sigma)]
    if sum(given) != 1:
        raise ValueError("give exactly one of information, covariance or sigma")
    if sigma is not None:
        s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (count, m))
        if not np.all(s > 0) or not np.all(np.isfinite(s)):
            raise ValueError("sigmas must be finite and > 0")
        L = np.zeros((count, m, m))
        idx = np.arange(m)
        L[:, idx, idx] = 1.0 / s
        return L
    M = np.asarray(information if information is not None else covariance, dtype=np.float64)
    if M.shape[-2:] != (m, m):
        raise ValueError(f"{'information' if information is not None else 'covariance'} must be ({m}, {m}) "
                         f"or (n, {m}, {m}), got {M.shape}")
    M = np.broadcast_to(M, (count, m, m))
    M = 0.5 * (M + np.swapaxes(M, -1, -2))
    if covariance is not None:
        M = np.linalg.inv(M)
    try:
        C = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        raise ValueError("information/covariance matrices must be symmetric positive definite") from None
    return np.ascontiguousarray(np.swapaxes(C, -1, -2))


def _as_batch(group: type, value: Any, count: int, what: str) -> LieGroup:
    if not isinstance(value, LieGroup):
        value = group(np.asarray(value, dtype=np.float64))
    if type(value) is not group:
        raise TypeError(f"{what} must be {group.__name__}, got {type(value).__name__}")
    p = np.broadcast_to(value.params, (count, group._nparams))
    return group._wrap(np.array(p))


class FactorBatch:
    """A batch of F factors of one kind; subclasses define :meth:`evaluate`.

    ``keys`` lists, per argument, the F variable keys; ``groups`` the class each argument must have (None: any
    library group, the same for the whole batch). :class:`~lie_estimation.smoothing.graph.Graph.add` resolves the
    keys to indices.
    """

    dof: int  # residual size m
    groups: tuple

    def __init__(self, keys: Sequence[Sequence[Hashable]], sqrt_info: np.ndarray, loss: Optional[Loss]) -> None:
        self.keys = [list(k) for k in keys]
        n = {len(k) for k in self.keys}
        if len(n) != 1:
            raise ValueError(f"{type(self).__name__}: every argument needs the same number of keys, got {sorted(n)}")
        self.count = n.pop()
        self.sqrt_info = np.asarray(sqrt_info, dtype=np.float64)
        if self.sqrt_info.shape != (self.count, self.dof, self.dof):
            raise ValueError(f"{type(self).__name__}: sqrt_info must be ({self.count}, {self.dof}, {self.dof})")
        self.loss = loss

    def __len__(self) -> int:
        return self.count

    def evaluate(self, args: Sequence[LieGroup], jacobians: bool = False) -> Any:
        """Unwhitened residuals r (F, m) of the factors at the argument values (batches of F), and with
        ``jacobians`` the list of ∂r/∂X_a (F, m, DoF_a), one per argument (right Jacobians)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.count} factors)"


def sqrt_info_of(count: int, m: int, information: Any, covariance: Any, sigma: Any, sqrt_info: Any) -> np.ndarray:
    """A factor constructor's noise arguments as L (count, m, m): ``sqrt_info`` broadcast as given, else
    :func:`sqrt_information` of the one of information, covariance or sigma given."""
    if sqrt_info is not None:
        return np.array(np.broadcast_to(np.asarray(sqrt_info, dtype=np.float64), (count, m, m)))
    return sqrt_information(information, covariance, sigma, count=count, m=m)


class PriorFactors(FactorBatch):
    """r = Log(X̄⁻¹X) for each variable ``keys[f]`` of group ``group`` and its prior mean ``mean[f]``."""

    def __init__(self, group: type, keys: Sequence[Hashable], mean: Any, *, information: Any = None,
                 covariance: Any = None, sigma: Any = None, sqrt_info: Any = None, loss: Optional[Loss] = None) -> None:
        self.dof = group.DoF
        self.groups = (group,)
        F = len(keys)
        self.mean = _as_batch(group, mean, F, "prior mean")
        super().__init__([keys], sqrt_info_of(F, group.DoF, information, covariance, sigma, sqrt_info), loss)

    def evaluate(self, args, jacobians=False):
        (X,) = args
        if not jacobians:
            return X.rminus(self.mean)
        r, J, _ = X.rminus(self.mean, jacobians=True)
        return r, [J]


class BetweenFactors(FactorBatch):
    """r = Log(Z⁻¹·X_i⁻¹X_j): a relative-pose measurement Z of X_j in the frame of X_i (g2o EDGE_*)."""

    def __init__(self, group: type, keys_i: Sequence[Hashable], keys_j: Sequence[Hashable], measured: Any, *,
                 information: Any = None, covariance: Any = None, sigma: Any = None, sqrt_info: Any = None,
                 loss: Optional[Loss] = None) -> None:
        self.dof = group.DoF
        self.groups = (group, group)
        F = len(keys_i)
        self.measured = _as_batch(group, measured, F, "measurement")
        super().__init__([keys_i, keys_j], sqrt_info_of(F, group.DoF, information, covariance, sigma, sqrt_info), loss)

    def evaluate(self, args, jacobians=False):
        Xi, Xj = args
        if not jacobians:
            return Xi.between(Xj).rminus(self.measured)
        E, Ei, Ej = Xi.between(Xj, jacobians=True)
        r, Jr, _ = E.rminus(self.measured, jacobians=True)
        return r, [Jr @ Ei, Jr @ Ej]


class MotionFactors(FactorBatch):
    """r = Log(X_i⁻¹X_j) − u, u (F, DoF) the measured increment (e.g. body twist × dt), paper eq. (106)."""

    def __init__(self, group: type, keys_i: Sequence[Hashable], keys_j: Sequence[Hashable], increments: Any, *,
                 information: Any = None, covariance: Any = None, sigma: Any = None, sqrt_info: Any = None,
                 loss: Optional[Loss] = None) -> None:
        self.dof = group.DoF
        self.groups = (group, group)
        F = len(keys_i)
        self.increments = np.array(np.broadcast_to(np.asarray(increments, dtype=np.float64), (F, group.DoF)))
        super().__init__([keys_i, keys_j], sqrt_info_of(F, group.DoF, information, covariance, sigma, sqrt_info), loss)

    def _log(self, Xi, Xj, jacobians):
        if not jacobians:
            return Xi.between(Xj).log()
        E, Ei, Ej = Xi.between(Xj, jacobians=True)
        tau, Jl = E.log(jacobians=True)
        return tau, Jl @ Ei, Jl @ Ej

    def evaluate(self, args, jacobians=False):
        Xi, Xj = args
        if not jacobians:
            return self._log(Xi, Xj, False) - self.increments
        tau, Ji, Jj = self._log(Xi, Xj, True)
        return tau - self.increments, [Ji, Jj]


class BiasedMotionFactors(MotionFactors):
    """r = Log(X_i⁻¹X_j) − (ũ − B·c): the motion residual with a bias variable c ∈ Rⁿ (paper eq. 111).

    ``bias_map`` B is (DoF, n) or (F, DoF, n); eq. (111)'s SE(2) odometry with c = (c_v, c_ω) has B = [[1, 0],
    [0, 0], [0, 1]], and a twist bias integrated over dt has B = dt·I. ∂r/∂c = B.
    """

    def __init__(self, group: type, keys_i: Sequence[Hashable], keys_j: Sequence[Hashable],
                 bias_keys: Sequence[Hashable], increments: Any, bias_map: Any, **kw: Any) -> None:
        super().__init__(group, keys_i, keys_j, increments, **kw)
        B = np.asarray(bias_map, dtype=np.float64)
        if B.ndim not in (2, 3) or B.shape[-2] != group.DoF:
            raise ValueError(f"bias_map must be ({group.DoF}, n) or (F, {group.DoF}, n), got {B.shape}")
        self.bias_map = np.array(np.broadcast_to(B, (self.count,) + B.shape[-2:]))
        self.groups = (group, group, Rn.of(B.shape[-1]))
        if len(bias_keys) != self.count:
            raise ValueError("bias_keys must have one key per factor")
        self.keys.append(list(bias_keys))

    def evaluate(self, args, jacobians=False):
        Xi, Xj, c = args
        Bc = np.einsum("fij,fj->fi", self.bias_map, c.params)
        if not jacobians:
            return self._log(Xi, Xj, False) - self.increments + Bc
        tau, Ji, Jj = self._log(Xi, Xj, True)
        return tau - self.increments + Bc, [Ji, Jj, self.bias_map]


def _sensor_inverse(group: type, extrinsic: Any) -> Optional[tuple[LieGroup, np.ndarray]]:
    """(S⁻¹, its rotation R_Sᵀ = ∂(S⁻¹·q)/∂q) of a sensor pose S in the body frame, or None for the body frame."""
    if extrinsic is None:
        return None
    if not isinstance(extrinsic, LieGroup) or type(extrinsic) is not group or extrinsic.shape != ():
        raise TypeError(f"extrinsic must be a single {group.__name__} (the sensor pose in the body frame)")
    Sinv = extrinsic.inverse()
    return Sinv, np.ascontiguousarray(Sinv.matrix()[:group.dim, :group.dim])


def _observe(X: LieGroup, b: LieGroup, sensor: Optional[tuple], jacobians: bool) -> Any:
    """p = S⁻¹·X⁻¹·b (eqs. 107-108 with a sensor offset), and ∂p/∂X, ∂p/∂b by the chain rule (eqs. 41, 64-65)."""
    if not jacobians:
        q = X.inverse().act(b.params)
        return q if sensor is None else sensor[0].act(q)
    Xinv, J_inv = X.inverse(jacobians=True)
    q, J_X, J_b = Xinv.act(b.params, jacobians=True)
    J_X = J_X @ J_inv
    if sensor is None:
        return q, J_X, J_b
    Sinv, R = sensor
    return Sinv.act(q), R @ J_X, R @ J_b


class LandmarkFactors(FactorBatch):
    """r = S⁻¹·X_i⁻¹·b_k − y: landmark variable b_k (Rn.of(dim)) observed at y (F, dim) in the sensor frame.

    ``extrinsic`` S is the sensor pose in the body frame (a single element of ``group``); None (default) means the
    points are in the body frame of X_i.
    """

    def __init__(self, group: type, pose_keys: Sequence[Hashable], landmark_keys: Sequence[Hashable], points: Any, *,
                 information: Any = None, covariance: Any = None, sigma: Any = None, sqrt_info: Any = None,
                 loss: Optional[Loss] = None, extrinsic: Optional[LieGroup] = None) -> None:
        self.dof = group.dim
        self.groups = (group, Rn.of(group.dim))
        self.sensor = _sensor_inverse(group, extrinsic)
        F = len(pose_keys)
        self.points = np.array(np.broadcast_to(np.asarray(points, dtype=np.float64), (F, group.dim)))
        super().__init__([pose_keys, landmark_keys],
                         sqrt_info_of(F, group.dim, information, covariance, sigma, sqrt_info), loss)

    def evaluate(self, args, jacobians=False):
        X, b = args
        if not jacobians:
            return _observe(X, b, self.sensor, False) - self.points
        p, J_X, J_b = _observe(X, b, self.sensor, True)
        return p - self.points, [J_X, J_b]


class PolarLandmarkFactors(FactorBatch):
    """r = polar(S⁻¹·X_i⁻¹·b_k) − y, the bearing difference wrapped to [−π, π): range-bearing (SE2) or
    range-bearing-elevation (SE3) readings y (F, dim) of landmark b_k, as a laser or radar reports them.

    polar(p) = (|p|, atan2(p_y, p_x)[, atan2(p_z, hypot(p_x, p_y))]) is the sensor's own measurement function
    (:func:`lie_estimation.sensors.polar.cartesian_to_polar`, the ESKF's polar model uses the same), so its noise
    (range and angle variances) is used as given, with no linearised conversion to a Cartesian covariance. Its
    Jacobian multiplies ∂p/∂X, ∂p/∂b from the library's blocks (chain rule). Undefined at the sensor origin.
    """

    def __init__(self, group: type, pose_keys: Sequence[Hashable], landmark_keys: Sequence[Hashable],
                 measurements: Any, *, information: Any = None, covariance: Any = None, sigma: Any = None,
                 sqrt_info: Any = None, loss: Optional[Loss] = None, extrinsic: Optional[LieGroup] = None) -> None:
        self.dof = group.dim
        self.groups = (group, Rn.of(group.dim))
        self.sensor = _sensor_inverse(group, extrinsic)
        F = len(pose_keys)
        y = np.array(np.broadcast_to(np.asarray(measurements, dtype=np.float64), (F, group.dim)))
        if F and not np.all(y[:, 0] > 0):
            raise ValueError("ranges must be > 0")
        y[:, 1] = wrap_angle(y[:, 1])
        self.measurements = y
        super().__init__([pose_keys, landmark_keys],
                         sqrt_info_of(F, group.dim, information, covariance, sigma, sqrt_info), loss)

    def _residual(self, q: np.ndarray) -> np.ndarray:
        r = q - self.measurements
        r[:, 1] = wrap_angle(r[:, 1])
        return r

    def evaluate(self, args, jacobians=False):
        X, b = args
        if not jacobians:
            return self._residual(cartesian_to_polar(_observe(X, b, self.sensor, False))[0])
        p, J_X, J_b = _observe(X, b, self.sensor, True)
        q, Jq = cartesian_to_polar(p)
        return self._residual(q), [Jq @ J_X, Jq @ J_b]


class StereoLandmarkFactors(FactorBatch):
    """r = π(S⁻¹·X_i⁻¹·b_k) − y: stereo pixel readings y (F, 4) = (ul, vl, ur, vr) of landmark b_k (SE3 only).

    π is the rectified stereo projection of ``camera`` (:func:`lie_estimation.sensors.stereo.stereo_project`), S the
    left camera's pose in the body frame. The residual is whitened by the pixel noise as given; its Jacobians are
    ∂π/∂p times ∂p/∂X, ∂p/∂b from the library's blocks (chain rule), as in the ESKF's
    :class:`~lie_estimation.sensors.stereo.StereoLandmarkModel`. A point at z ≤ ``min_depth`` has no projection: its
    residual is NaN, which the solver's step test rejects (a step that would put a landmark behind the camera).
    """

    def __init__(self, group: type, pose_keys: Sequence[Hashable], landmark_keys: Sequence[Hashable],
                 measurements: Any, camera: Any, *, information: Any = None, covariance: Any = None,
                 sigma: Any = None, sqrt_info: Any = None, loss: Optional[Loss] = None,
                 extrinsic: Optional[LieGroup] = None, min_depth: float = 1e-3) -> None:
        if group.dim != 3:
            raise TypeError(f"stereo factors need 3D poses, got {group.__name__}")
        self.dof = MEASUREMENT_DIM
        self.groups = (group, Rn.of(3))
        self.camera = StereoCamera.from_mapping(camera)
        self.min_depth = float(min_depth)
        self.sensor = _sensor_inverse(group, extrinsic)
        F = len(pose_keys)
        self.measurements = np.array(np.broadcast_to(np.asarray(measurements, dtype=np.float64), (F, self.dof)))
        if not np.all(np.isfinite(self.measurements)):
            raise ValueError("stereo measurements must be finite")
        super().__init__([pose_keys, landmark_keys],
                         sqrt_info_of(F, self.dof, information, covariance, sigma, sqrt_info), loss)

    def evaluate(self, args, jacobians=False):
        X, b = args
        if not jacobians:
            y = stereo_project(_observe(X, b, self.sensor, False), self.camera, self.min_depth)[0]
            return y - self.measurements
        p, J_X, J_b = _observe(X, b, self.sensor, True)
        y, Jp, _ = stereo_project(p, self.camera, self.min_depth)
        return y - self.measurements, [Jp @ J_X, Jp @ J_b]
