"""Process models: how a twist measurement moves the state, as plug-ins registered by name.

A process model turns a body twist held for dt into an :class:`Increment` (u, W, ∂u/∂δx) for the current estimate;
the ESKF applies it as X̂ ← X̂ ⊕ u (paper eqs. 99-100). Models are registered by name
(:func:`register_process_model`) so that the filter assembly (:mod:`lie_estimation.filter.assembly`) and, later, new
sensors (an IMU) choose one by name: a new model is one file with a registered class (docs/architecture.md,
"Adding a process model"). The names here: ``"twist"`` (:class:`BodyTwistModel`) and ``"biased_twist"``
(:class:`BiasedTwistModel`); :mod:`lie_estimation.filter.calibration` and :mod:`lie_estimation.filter.sensor_offset`
register theirs.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional, Protocol, runtime_checkable

import numpy as np

from ..io.registry import Registry
from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..lie.so2 import SO2
from ..lie.so3 import SO3

__all__ = [
    "NOISE_MODELS", "Increment", "ProcessModel", "BodyTwistModel", "BiasedTwistModel", "twist_to_tangent",
    "noise_scale", "pose_block_of", "register_process_model", "process_model_class", "process_model_names",
]

NOISE_MODELS = ("density", "sample")
"""How a twist covariance becomes the covariance W of u = twist·dt (``docs/eskf.md``):

* ``"density"``: the covariance is the power spectral density Σ of white noise on the twist, so u, the integral of
  the twist over dt, has Var(u) = Σ·dt (paper eq. 93). Splitting an interval into pieces gives the same total.
* ``"sample"``: the covariance is that of the measured average twist over the odometry interval Δ, one error for the
  whole interval, so Var(u) = Σ·dt² for dt = Δ. A piece dt of the interval gets Σ·dt·Δ, so that the pieces of one
  interval add up to Σ·Δ² (the within-interval correlation is not representable by independent noise).
"""


class Increment(NamedTuple):
    """What a process model supplies for one prediction X̂ ← X̂ ⊕ u.

    ``u`` (DoF,) is the motion in the state's tangent, ``W`` (DoF, DoF) the covariance of its noise, and ``du_dx``
    (DoF, DoF) or None the Jacobian of u with respect to the local state error, for models whose increment depends
    on the state (a bias that is subtracted from the measured twist, for instance).
    """

    u: np.ndarray
    W: np.ndarray
    du_dx: Optional[np.ndarray] = None


@runtime_checkable
class ProcessModel(Protocol):
    """A motion model: turns a twist measurement over dt into an :class:`Increment` for the current estimate."""

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        ...


# ----------------------------------------------------------------------------------------------------------------
# The registry
# ----------------------------------------------------------------------------------------------------------------
_PROCESS_MODELS = Registry("process model")


def register_process_model(name: str) -> Callable[[type], type]:
    """Class decorator: register a process model under ``name`` (its ``name`` attribute is set to it)."""
    return _PROCESS_MODELS.class_decorator(name, ("increment",))


def process_model_names() -> tuple[str, ...]:
    """The registered process-model names, sorted."""
    return _PROCESS_MODELS.names()


def process_model_class(name: str) -> type:
    """The process model registered as ``name``; ValueError naming the known ones otherwise."""
    return _PROCESS_MODELS.get(name)


# ----------------------------------------------------------------------------------------------------------------
# Twists
# ----------------------------------------------------------------------------------------------------------------
_ROS_TWIST_INDICES = {SE2: (0, 1, 5), SE3: (0, 1, 2, 3, 4, 5), SO2: (5,), SO3: (3, 4, 5)}
"""Entries of the ROS twist (vx, vy, vz, ωx, ωy, ωz) that make each group's tangent vector; ROS's (linear, angular)
order is already the paper's (ρ, θ)."""


def twist_to_tangent(group: type, twist: Any, cov: Any) -> tuple[np.ndarray, np.ndarray]:
    """A body twist and its covariance as vectors of ``group``'s tangent: (v (DoF,), Σ (DoF, DoF)).

    ``twist`` is either the group's own tangent vector (DoF,) or the ROS 6-vector (vx, vy, vz, ωx, ωy, ωz), from
    which SE2 takes (vx, vy, ωz); ``cov`` is (DoF, DoF), or the ROS 6x6 (or its 36 row-major entries).
    """
    n = group.DoF
    v = np.asarray(twist, dtype=np.float64).reshape(-1)
    S = np.asarray(cov, dtype=np.float64)
    if S.shape == (36,):
        S = S.reshape(6, 6)
    idx = _ROS_TWIST_INDICES.get(group)
    if v.shape == (6,) and n != 6:
        if idx is None:
            raise ValueError(f"no ROS twist mapping for {group.__name__}; pass its tangent vector ({n},)")
        v = v[list(idx)]
    if v.shape != (n,):
        raise ValueError(f"twist for {group.__name__} must have {n} entries (or the 6 of a ROS twist), got {v.shape}")
    if S.shape == (6, 6) and n != 6:
        if idx is None:
            raise ValueError(f"no ROS twist mapping for {group.__name__}; pass a ({n}, {n}) covariance")
        S = S[np.ix_(idx, idx)]
    if S.shape != (n, n):
        raise ValueError(f"twist covariance for {group.__name__} must be ({n}, {n}) or ROS 6x6, got {S.shape}")
    return v, S


def noise_scale(noise: str, dt: float, interval: Optional[float]) -> float:
    """The factor s from a twist covariance Σ to that of u = twist·dt, W = Σ·s (:data:`NOISE_MODELS`)."""
    if noise == "density":
        return dt
    if noise == "sample":
        return dt * (dt if interval is None else float(interval))
    raise ValueError(f"noise must be one of {NOISE_MODELS}, got {noise!r}")


def pose_block_of(X: LieGroup, block: int) -> tuple[type, int]:
    """The pose's class and its offset in the state's tangent (the state itself unless it is a Bundle)."""
    if isinstance(X, Bundle):
        types = type(X).types
        if not 0 <= block < len(types):
            raise ValueError(f"pose_block {block} out of range for {type(X).__name__}")
        return types[block], sum(t.DoF for t in types[:block])
    return type(X), 0


@register_process_model("twist")
class BodyTwistModel:
    """The default process model: the pose moves by the body twist, u = twist·dt (paper eqs. 92-94).

    For a Bundle state the pose is block ``pose_block``; every other block stays constant and noise-free.
    """

    def __init__(self, pose_block: int = 0) -> None:
        self.pose_block = int(pose_block)

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        G, off = pose_block_of(X, self.pose_block)
        v, S = twist_to_tangent(G, twist, cov)
        n, k = X.DoF, G.DoF
        u = np.zeros(n)
        u[off:off + k] = v * dt
        W = np.zeros((n, n))
        W[off:off + k, off:off + k] = S * noise_scale(noise, dt, interval)
        return Increment(u, W)


@register_process_model("biased_twist")
class BiasedTwistModel:
    """Pose plus an additive twist bias: the state is ``Bundle(pose, Rn.of(pose DoF))``.

    The odometry measures twist_m = twist + b + n; the pose moves by u = (twist_m - b)·dt and the bias follows a
    random walk of power spectral density ``bias_density`` (scalar, per-axis vector or matrix; units of the twist
    squared per second). So u_b = 0 with Var = Q_b·dt, and ∂u/∂δb = -dt·I: the one non-zero block of ``du_dx``.
    """

    def __init__(self, bias_density: Any = 0.0, *, pose_block: int = 0, bias_block: int = 1) -> None:
        self.bias_density = np.asarray(bias_density, dtype=np.float64)
        self.pose_block = int(pose_block)
        self.bias_block = int(bias_block)

    def increment(
        self, X: LieGroup, twist: Any, cov: Any, dt: float, *, noise: str = "density", interval: Optional[float] = None
    ) -> Increment:
        if not isinstance(X, Bundle):
            raise TypeError("BiasedTwistModel needs a Bundle state (pose, bias)")
        G, po = pose_block_of(X, self.pose_block)
        B, bo = pose_block_of(X, self.bias_block)
        k = G.DoF
        if not issubclass(B, Rn) or B.DoF != k:
            raise ValueError(f"the bias block must be Rn.of({k}) for a {G.__name__} pose, got {B.__name__}")
        v, S = twist_to_tangent(G, twist, cov)
        b = X.elements[self.bias_block].params
        n = X.DoF
        u = np.zeros(n)
        u[po:po + k] = (v - b) * dt
        W = np.zeros((n, n))
        W[po:po + k, po:po + k] = S * noise_scale(noise, dt, interval)
        Q = self.bias_density
        Q = np.diag(np.broadcast_to(Q, (k,))) if Q.ndim < 2 else Q
        W[bo:bo + k, bo:bo + k] = Q * dt
        du_dx = np.zeros((n, n))
        du_dx[po:po + k, bo:bo + k] = -dt * np.eye(k)
        return Increment(u, W, du_dx)
