"""A time-correlated error of the sensor's pose as a filter state (coloured measurement noise by state augmentation).

A filter that treats each landmark reading's error as white and independent assumes that the errors of the
landmarks seen together average out, and that those of successive readings do too. An error of the *sensor's pose*
does neither: a camera whose orientation relative to the body frame is off by a degree moves every landmark of the
frame the same way, and the next frame's too while the error lasts. It is the measurement noise that is correlated
(coloured), and the textbook remedy (Bryson and Henrikson; Gelb, *Applied Optimal Estimation*, section 4.5) is to
put the correlated part into the state. Left white, n landmarks in view make the filter n times too sure of the
pose: its NEES grows with the number of landmarks in view, while the error does not shrink.

The sensor sees the body through an offset e ∈ R^DoF in the pose's tangent, on the body side:

    Y = X·Exp(e)            (the pose the landmark model sees; its extrinsic S then applies: (Y·S)⁻¹·b, ...)

and e follows a first-order Gauss-Markov process of stationary standard deviation σ (per axis) and time constant τ:

    e_{k+1} = a·e_k + w_k,   a = exp(−dt/τ),   w_k ~ N(0, σ²·(1 − a²))

so that Var(e) stays σ² and the correlation of e over a lag Δ is exp(−Δ/τ). τ → ∞ is a constant (unknown)
offset, τ → 0 a white error common to one reading's landmarks. An axis with σ = 0 is off (it stays 0).

The Jacobians are the chain rule of the library's right Jacobians (paper eqs. 41a, 80-81): a local error δx of the
pose gives X·Exp(δx)·Exp(e) = Y·Exp(Ad_{Exp(e)}⁻¹·δx), and e + δe gives Exp(e)·Exp(Jr(e)·δe) to first order, so
with H_Y the inner model's Jacobian in the pose's columns,

    H_pose = H_Y · Ad_{Exp(e)}⁻¹,    H_e = H_Y · Jr(e).

In the process, u_e = (a − 1)·e with ∂u_e/∂δe = (a − 1)·I, so that the ESKF's F = I + ∂u/∂δx is a·I on the block
(e is Euclidean) and W_e = σ²·(1 − a²)·I.

Both wrappers take an inner model (the process model and the landmark model the filter would have without the
offset) and add the block; the landmark half, :class:`~lie_estimation.sensors.sensor_offset.SensorPoseOffsetModel`, is
in ``sensors/``; ``lie_estimation.filter.assembly.make_filter`` builds both from ``sensor_pose_sigma`` and
``sensor_pose_tau``. This module needs numpy only (no ROS).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..sensors.sensor_offset import SensorPoseOffsetModel, offsets_of
from .process import Increment, register_process_model
from ..lie.rn import Rn

__all__ = ["GaussMarkovOffsetProcess", "SensorPoseOffsetModel", "augment_state"]  # the model: re-exported


def _check_sigma(sigma: Any, k: int) -> np.ndarray:
    s = np.asarray(sigma, dtype=np.float64).reshape(-1)
    if s.size == 1:
        s = np.full(k, s[0])
    if s.shape != (k,) or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ValueError(f"sensor pose sigma must be 1 or {k} numbers >= 0 (tangent order), got {sigma!r}")
    return s


def augment_state(X0: LieGroup, P0: Any, sigma: Any, pose_block: int = 0) -> tuple[Bundle, np.ndarray, int]:
    """(Bundle(..., Rn.of(DoF) offset), P0 with the block diag(σ²) added, the offset's block index).

    ``X0`` is the pose, or a Bundle whose block ``pose_block`` is the pose; the offset starts at 0 with its
    stationary covariance.
    """
    elements = list(X0.elements) if isinstance(X0, Bundle) else [X0]
    if not 0 <= pose_block < len(elements):
        raise ValueError(f"pose_block {pose_block} out of range")
    k = elements[pose_block].DoF
    s = _check_sigma(sigma, k)
    P0 = np.asarray(P0, dtype=np.float64)
    n = P0.shape[0]
    P = np.zeros((n + k, n + k))
    P[:n, :n] = P0
    P[n:, n:] = np.diag(s**2)
    return Bundle(*elements, Rn(np.zeros(k))), P, len(elements)


@register_process_model("sensor_pose_offset")
class GaussMarkovOffsetProcess:
    """The inner process model, plus the Gauss-Markov dynamics of the offset block (module docstring).

    ``inner`` has the :class:`~lie_estimation.filter.process.ProcessModel` interface and sees the whole state (it
    leaves the offset block alone: zero increment, zero noise). ``sigma`` (one number or the pose DoF) and ``tau`` [s, > 0]
    are the offset's stationary σ and time constant; ``block`` its index in the Bundle state.
    """

    def __init__(self, inner: Any, sigma: Any, tau: float, *, block: int) -> None:
        if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0):
            raise ValueError(f"sensor pose tau must be a time constant > 0 [s], got {tau!r}")
        s = np.asarray(sigma, dtype=np.float64).reshape(-1)
        _check_sigma(s, s.size)
        self.inner = inner
        self.sigma = s
        self.tau = float(tau)
        self.block = int(block)

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        inc = self.inner.increment(X, twist, cov, dt, noise=noise, interval=interval)
        o = int(offsets_of(X)[self.block])
        e = X.elements[self.block].params
        k = e.shape[0]
        s = self.sigma if self.sigma.size == k else _check_sigma(self.sigma, k)  # checked in __init__
        a = math.exp(-dt / self.tau)
        u = np.array(inc.u, dtype=np.float64)
        W = np.array(inc.W, dtype=np.float64)
        du_dx = np.zeros((X.DoF, X.DoF)) if inc.du_dx is None else np.array(inc.du_dx, dtype=np.float64)
        u[o:o + k] = (a - 1.0) * e
        W[o:o + k, o:o + k] = np.diag(s**2 * (1.0 - a * a))
        du_dx[o:o + k, o:o + k] = (a - 1.0) * np.eye(k)
        return Increment(u, W, du_dx)

    def __getattr__(self, name: str) -> Any:
        # what other models read from the motion model (last_twist, noise_block, ...) is the inner model's
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
