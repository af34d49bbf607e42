"""A landmark from one reading: the inverse observation (paper section V-D) that live mapping initialises a new
landmark with (:mod:`lie_estimation.filter.mapping`) and places an id-less reading in the tentative list by
(:mod:`lie_estimation.filter.association`).

Every built-in model (Cartesian, polar, stereo) measures a function of q = (X·S)⁻¹·b, so the landmark Jacobian
follows from the pose one: H_b = ∂y/∂b = −H_x[:, :d]·R_Xᵀ (:func:`landmark_jacobian`).
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ..lie.base import LieGroup
from ..sensors.polar import polar_to_cartesian
from ..sensors.stereo import triangulate
from .linalg import inverse_pd

__all__ = ["landmark_jacobian", "sensor_point", "initial_landmark", "tentative_point", "GN_ITERATIONS"]

GN_ITERATIONS = 3
"""Gauss-Newton steps refining the inverse observation (exact after one for the Cartesian model)."""


def landmark_jacobian(X: LieGroup, H_x: np.ndarray) -> np.ndarray:
    """∂y/∂b (m, d) of a measurement of q = (X·S)⁻¹·b from its pose Jacobian H_x (m, DoF): −H_x[:, :d]·R_Xᵀ
    (module docstring)."""
    d = X.dim
    R = X.rotation.matrix()
    return -H_x[:, :d] @ R.T


def sensor_point(model: Any, y: np.ndarray) -> np.ndarray:
    """A first guess of the landmark in the sensor frame from one reading of ``model`` (refined afterwards)."""
    field_set = getattr(model, "field_set", "cartesian")
    if field_set == "polar":
        q = polar_to_cartesian(y)[0]
        centre = getattr(model, "bearing_centre", None)
        return q if centre is None else q + np.asarray(centre, dtype=np.float64)
    if field_set == "stereo":
        return triangulate(y[None], model.camera, np.ones((1, 4)))[0][0]
    return np.array(y, dtype=np.float64)


def initial_landmark(model: Any, y: np.ndarray, R: np.ndarray, X: LieGroup, dim: int) -> Optional[tuple]:
    """(b, H_x, H_b, R⁻¹) at the refined inverse observation of ``y`` from pose X, or None when it fails."""
    S = getattr(model, "extrinsic", None)
    Y = X if S is None else X @ S
    q = sensor_point(model, y)
    if q.shape != (dim,) or not np.isfinite(q).all():
        return None
    b = Y.act(q)
    Ri = inverse_pd(R)
    if Ri is None:
        return None
    for _ in range(GN_ITERATIONS):  # exact after one step for the Cartesian model; refines the others
        y_pred, Hx = model.predict(X, b)
        Hb = landmark_jacobian(X, Hx)
        A = inverse_pd(Hb.T @ Ri @ Hb)
        if A is None:
            return None
        b = b + A @ Hb.T @ Ri @ model.innovation(y, y_pred)
    y_pred, Hx = model.predict(X, b)
    if not (np.isfinite(b).all() and np.isfinite(Hx).all()):
        return None
    return b, Hx, landmark_jacobian(X, Hx), Ri


def tentative_point(model: Any, y: np.ndarray, R: np.ndarray, X: LieGroup, pxx: np.ndarray,
                     dim: int) -> Optional[tuple]:
    """(b, C): the world point of an unassociated reading by the inverse observation and its covariance, the
    reading's and the pose's (G_x P_xx G_xᵀ + A), or None when it cannot be initialised."""
    init = initial_landmark(model, y, R, X, dim)
    A = None if init is None else inverse_pd(init[2].T @ init[3] @ init[2])
    if A is None:
        return None
    b, Hx, Hb, Ri = init
    Gx = -A @ Hb.T @ Ri @ Hx
    return b, Gx @ pxx @ Gx.T + A
