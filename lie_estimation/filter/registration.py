"""Registration of landmark readings on the map: the pose X that maps the readings' points onto the landmarks.

Two solvers, one for the first guess and one for the answer:

* :func:`weighted_kabsch`: the rigid transform minimising Σ w_i ‖R·q_i + t − b_i‖² in closed form (SVD of the
  weighted cross-covariance; the determinant fix keeps R a rotation). It needs points, and scalar weights.
* :func:`gauss_newton`: the weighted least squares Σ e_iᵀ C_i⁻¹ e_i on the residuals e_i = p_i − X⁻¹·b_i (the
  Cartesian model, eq. 95, with its Jacobian [−I, [y]×] (eqs. 41a, 62, 65)), iterated with
  X ← X ⊕ δ (eq. 25); its information A = Σ H_iᵀ C_i⁻¹ H_i gives the covariance A⁻¹ of the local error, the
  estimate's own, not a constant. :func:`refine_on_model` does the same on a measurement model's own residuals
  (y ⊖ h(X·D_i, b_i), with the model's innovation and Jacobian), so that polar and stereo readings are weighted by
  their own noise, not by a linearised Cartesian one.

Readings in other forms reach the point solvers through :func:`point_form`, the model's inverse measurement
function: polar (range, bearing[, elevation]) → :func:`~lie_estimation.sensors.polar.polar_to_cartesian`, stereo
pixels → :func:`~lie_estimation.sensors.stereo.triangulate`, each with its first-order covariance; a plug-in model
may provide a ``to_point(y, R) -> (p, C)`` method for the same purpose.

The readings of a window taken at different times are first brought into one body frame by the odometry composed
between them, D_i (the body pose at reading i in the frame of the reference time): p_i = D_i·S·q_i (S the sensor
extrinsic), and the odometry's own uncertainty Σ_Di adds J Σ_Di Jᵀ to the point covariance (J = ∂(D_i·p)/∂δD_i),
so that old readings weigh less.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..lie.base import LieGroup
from ..sensors.polar import polar_to_cartesian
from ..sensors.stereo import triangulate

__all__ = ["weighted_kabsch", "kabsch_batch", "spread_batch", "point_form", "points_in_frame", "gauss_newton", "refine_on_model",
           "transform_from_rt", "spread"]


def weighted_kabsch(q: np.ndarray, b: np.ndarray, w: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising Σ w_i ‖R·q_i + t − b_i‖² over rotations R (d×d) and translations t, for points q, b (n, d).

    ``w`` (n,) are non-negative weights (None: equal). The solution is unique when the weighted points q are not
    all coincident (2D) or on one line (3D); callers check that with :func:`spread`.
    """
    q = np.asarray(q, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = q.shape[-1]
    w = np.full(len(q), 1.0 / len(q)) if w is None else np.asarray(w, dtype=np.float64) / np.sum(w)
    qm, bm = w @ q, w @ b
    U, _, Vt = np.linalg.svd(((q - qm) * w[:, None]).T @ (b - bm))
    D = np.eye(d)
    D[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ D @ U.T
    return R, bm - R @ qm


def kabsch_batch(q: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`weighted_kabsch` (equal weights) of many point sets at once: q, b (H, k, d) → R (H, d, d), t (H, d)."""
    qm, bm = q.mean(axis=1), b.mean(axis=1)
    U, _, Vt = np.linalg.svd(np.swapaxes(q - qm[:, None], 1, 2) @ (b - bm[:, None]))
    V, Ut = np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2)
    sign = np.sign(np.linalg.det(V @ Ut))
    V[..., -1] *= np.where(sign == 0, 1.0, sign)[:, None]
    R = V @ Ut
    return R, bm - np.einsum("hij,hj->hi", R, qm)


def spread_batch(points: np.ndarray) -> np.ndarray:
    """:func:`spread` (equal weights) of many point sets (H, k, d) at once."""
    d = points.shape[-1]
    c = points - points.mean(axis=1, keepdims=True)
    return np.linalg.svd(c, compute_uv=False)[:, d - 2] / np.sqrt(points.shape[1])


def spread(points: np.ndarray, w: Optional[np.ndarray] = None) -> float:
    """How far the points are from degenerate for a rigid fit: their RMS spread about the (weighted) centroid along
    the principal axis in 2D, along the second axis in 3D (0 when they coincide, in 3D when they are collinear)."""
    p = np.asarray(points, dtype=np.float64)
    d = p.shape[-1]
    if len(p) < 2:
        return 0.0
    w = np.full(len(p), 1.0 / len(p)) if w is None else np.asarray(w, dtype=np.float64) / np.sum(w)
    s = np.linalg.svd(p - w @ p, compute_uv=False)
    return float(s[d - 2]) / np.sqrt(len(p)) if len(s) > d - 2 else 0.0


def transform_from_rt(group: type, R: np.ndarray, t: np.ndarray) -> LieGroup:
    """The group element of rotation R and translation t (SE2 / SE3)."""
    d = R.shape[0]
    M = np.eye(d + 1)
    M[:d, :d], M[:d, d] = R, t
    return group.from_matrix(M)


def point_form(field_set: str, y: np.ndarray, C: np.ndarray, model: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Readings (k, m) with covariances (k, m, m) as sensor-frame points (k, dim) with first-order covariances,
    through the model's inverse measurement function: ``cartesian`` as they are, ``polar`` through
    polar_to_cartesian, ``stereo`` triangulated (``model.camera``, or ``model`` a camera); another model through its
    ``to_point(y, C)``. ValueError when the model has no point form."""
    y = np.asarray(y, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64)
    if field_set == "cartesian":
        return y, C
    if field_set == "polar":
        q, J = polar_to_cartesian(y)
        return q, J @ C @ np.swapaxes(J, -1, -2)
    if field_set == "stereo":
        camera = getattr(model, "camera", model)
        return triangulate(y, camera, np.diagonal(C, axis1=-2, axis2=-1))
    to_point = getattr(model, "to_point", None)
    if to_point is None:
        raise ValueError(f"the landmark model for the {field_set!r} field set has no point form (to_point): "
                         "its readings cannot be registered on the map")
    return to_point(y, C)


def _point_jacobian(group: type, p: np.ndarray) -> np.ndarray:
    """∂(Exp(δ)·p)/∂δ at δ = 0 for points p (n, d): [I, −[p]×] (3D) or [I, (−p_y, p_x)] (2D), (n, d, DoF)."""
    n, d = p.shape
    J = np.zeros((n, d, group.DoF))
    J[:, :, :d] = np.eye(d)
    if d == 2:
        J[:, 0, 2], J[:, 1, 2] = -p[:, 1], p[:, 0]
    else:
        x, y_, z = p[:, 0], p[:, 1], p[:, 2]
        J[:, 0, 4], J[:, 0, 5] = z, -y_
        J[:, 1, 3], J[:, 1, 5] = -z, x
        J[:, 2, 3], J[:, 2, 4] = y_, -x
    return J


def points_in_frame(D: LieGroup, q: np.ndarray, C: np.ndarray, Sigma_D: Optional[np.ndarray] = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame points q (n, d) with covariances C (n, d, d), taken at poses D (a batch (n,) of the group: the
    body at each reading in the reference frame), as reference-frame points D_i·q_i with covariances
    R_i C_i R_iᵀ + J_i Σ_Di J_iᵀ (``Sigma_D`` (n, DoF, DoF) the odometry's uncertainty of D_i, right error)."""
    p = D.act(q)
    Rm = D.matrix()[..., :-1, :-1]
    Cp = Rm @ C @ np.swapaxes(Rm, -1, -2)
    if Sigma_D is not None:
        J = Rm @ _point_jacobian(type(D), q)
        Cp = Cp + J @ Sigma_D @ np.swapaxes(J, -1, -2)
    return p, Cp


def gauss_newton(X: LieGroup, p: np.ndarray, C: np.ndarray, b: np.ndarray, iterations: int = 8,
                 tol: float = 1e-10) -> tuple[LieGroup, np.ndarray, np.ndarray]:
    """Minimise Σ e_iᵀ C_i⁻¹ e_i, e_i = p_i − X⁻¹·b_i, from X (p: body-frame points (n, d), C (n, d, d), b map
    points (n, d)). Returns (X, P = A⁻¹ the covariance of the local error, d2 (n,) each reading's e_iᵀ C_i⁻¹ e_i).

    P is infinite (inf on the diagonal) when A is singular (too few or degenerate points)."""
    W = np.linalg.inv(C)
    G = type(X)
    for _ in range(iterations):
        y, H = _inverse_action(G, X, b)
        e = p - y
        HtW = np.swapaxes(H, -1, -2) @ W
        A = np.sum(HtW @ H, axis=0)
        g = np.sum(HtW @ e[..., None], axis=0)[:, 0]
        try:
            delta = np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            break
        X = X.rplus(delta)
        if float(delta @ delta) < tol:
            break
    y, H = _inverse_action(G, X, b)
    e = p - y
    d2 = np.einsum("ni,nij,nj->n", e, W, e)
    A = np.sum(np.swapaxes(H, -1, -2) @ W @ H, axis=0)
    return X, _inverse_information(A), d2


def _inverse_action(G: type, X: LieGroup, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y = X⁻¹·b and ∂y/∂δx = [−I, [y]×] (3D) / [−I, (y_y, −y_x)] (2D) for a single pose X and points b (n, d):
    :func:`~lie_estimation.sensors.cartesian.observe` without an extrinsic, written on the matrix (the same
    numbers; this runs in the initialiser's inner loop)."""
    M = X.matrix()
    d = M.shape[0] - 1
    y = (b - M[:d, d]) @ M[:d, :d]
    return y, -_point_jacobian(G, y)


def _inverse_information(A: np.ndarray) -> np.ndarray:
    A = 0.5 * (A + A.T)
    if np.linalg.cond(A) > 1e12:
        return np.diag(np.full(A.shape[0], np.inf))
    P = np.linalg.inv(A)
    return 0.5 * (P + P.T)


def refine_on_model(X: LieGroup, model: Any, D: list, b: np.ndarray, y: np.ndarray, R: np.ndarray,
                    Sigma_D: Optional[np.ndarray] = None, iterations: int = 3
                    ) -> tuple[LieGroup, np.ndarray, np.ndarray]:
    """Gauss-Newton on the model's own residuals z_i = y_i ⊖ h(X·D_i, b_i) (``model.predict`` and
    ``model.innovation``, the filter's), for the pose X at the reference time.

    With the right perturbation X·Exp(δ)·D_i = X·D_i·Exp(Ad_{D_i⁻¹}·δ) the Jacobian is J_i = H_i·Ad_{D_i⁻¹}; the
    odometry's uncertainty Σ_Di of D_i enters the noise as R_i + H_i Σ_Di H_iᵀ. Returns (X, P = (Σ J_iᵀ R̃_i⁻¹
    J_i)⁻¹, d2 (n,)). ``D`` is a list of single elements (one per reading), ``y`` (n, m), ``R`` (n, m, m).
    """
    n = len(D)
    adj = [Di.inverse().adjoint() for Di in D]
    for it in range(iterations + 1):
        y_pred, H = _predict_each(model, X, D, b)
        z = np.asarray(model.innovation(y, y_pred), dtype=np.float64)
        Rt = R if Sigma_D is None else R + H @ Sigma_D @ np.swapaxes(H, -1, -2)
        W = np.linalg.inv(Rt)
        J = H @ np.stack(adj)
        JtW = np.swapaxes(J, -1, -2) @ W
        A = np.sum(JtW @ J, axis=0)
        g = np.sum(JtW @ z[..., None], axis=0)[:, 0]
        d2 = np.einsum("ni,nij,nj->n", z, W, z)
        if it == iterations or not np.all(np.isfinite(A)):
            break
        try:
            X = X.rplus(np.linalg.solve(A, g))
        except np.linalg.LinAlgError:
            break
    return X, _inverse_information(A), d2


def _predict_each(model: Any, X: LieGroup, D: list, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The model's predictions at the poses X·D_i of the landmarks b_i: one batched call when the model takes a
    batch of poses (the built-in ones do), one call each otherwise."""
    poses = X @ type(X)(np.stack([Di.params for Di in D]))
    try:
        y, H = model.predict(poses, b)
        if y.shape[0] == len(D) and H.shape[:2] == y.shape and H.ndim == 3:
            return y, H
    except (TypeError, ValueError, IndexError):
        pass
    out = [model.predict(X @ Di, bi) for Di, bi in zip(D, b)]
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])
