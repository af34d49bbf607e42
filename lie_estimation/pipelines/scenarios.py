"""The simulator's scenarios: the true trajectory of each, and the portable numerics they (and the simulator's
noise) run on.

Portable numerics: the same config must give the same numbers, to the bit, on every machine (the bundled bags are
compared byte for byte), so every transcendental function here comes from the PORTABLE back end of
``lie.kernels`` (mpmath) and the groups' Exp and Log run on it (``kernels.evaluate_portable``); the rest is IEEE
arithmetic and sqrt. :mod:`lie_estimation.pipelines.simulate` explains the whole scheme.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..lie.kernels import PORTABLE as _P
from ..lie.kernels import evaluate_portable
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..lie.so3 import SO3

__all__ = ["SCENARIOS", "norm", "portable_exp", "portable_log", "true_trajectory"]

SCENARIOS = ("circle", "figure8", "random_walk")


# ---------------------------------------------------------------------------------------------------------------
# Portable numerics (see the module docstring)
# ---------------------------------------------------------------------------------------------------------------
def portable_exp(G: type, tau: np.ndarray) -> Any:
    """G.exp(tau) computed on the PORTABLE back end."""
    return G._wrap(evaluate_portable(G._exp_kernel, tau))


def portable_log(X: Any) -> np.ndarray:
    """X.log() computed on the PORTABLE back end."""
    return evaluate_portable(type(X)._log_kernel, X)


def _map(f: Any, *arrays: np.ndarray) -> np.ndarray:
    """A scalar function of the PORTABLE back end over the elements of float arrays of one shape."""
    a = [np.asarray(x, dtype=np.float64) for x in arrays]
    return np.array([f(*v) for v in zip(*(x.ravel().tolist() for x in a))], dtype=np.float64).reshape(a[0].shape)


def _cos_sin(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cs = np.array([_P.cos_sin(v) for v in np.ravel(x).tolist()], dtype=np.float64).reshape(np.shape(x) + (2,))
    return cs[..., 0], cs[..., 1]


def norm(p: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (of size 2 or 3), summed in a fixed order."""
    sq = p[..., 0] * p[..., 0] + p[..., 1] * p[..., 1]
    if p.shape[-1] == 3:
        sq = sq + p[..., 2] * p[..., 2]
    return np.sqrt(sq)


# ---------------------------------------------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------------------------------------------
def _circle(G: type, t: np.ndarray, speed: float, radius: float, climb: float) -> Any:
    w = speed / radius
    xi = np.array([speed, 0.0, w]) if G is SE2 else np.array([speed, 0.0, climb, 0.0, 0.0, w])
    return portable_exp(G, t[:, None] * xi)


def _figure8(G: type, t: np.ndarray, speed: float, radius: float) -> Any:
    a = radius
    h = 0.2 * a if G is SE3 else 0.0

    def path(phi: np.ndarray) -> tuple[np.ndarray, ...]:
        # Lemniscate of Gerono turned by -45° so that it leaves the origin along +x; z rises and falls once a lap.
        c1, s1 = _cos_sin(phi)
        c2, s2 = _cos_sin(2 * phi)
        u, v = a * s1, 0.5 * a * s2
        du, dv = a * c1, a * c2
        c = math.sqrt(0.5)
        return c * (u + v), c * (v - u), h * (1 - c1), c * (du + dv), c * (dv - du), h * s1

    grid = np.linspace(0.0, 2 * np.pi, 4097)[:-1]
    _, _, _, dx, dy, dz = path(grid)
    phi_rate = speed / (math.fsum(np.sqrt(dx * dx + dy * dy + dz * dz).tolist()) / len(grid))
    x, y, z, dx, dy, dz = path(phi_rate * t)
    yaw = np.unwrap(_map(_P.atan2, dy, dx))
    if G is SE2:
        return SE2._wrap(np.stack([x, y, *_cos_sin(yaw)], axis=-1))
    horizontal = np.sqrt(dx * dx + dy * dy)
    speed = phi_rate * np.sqrt(dx * dx + dy * dy + dz * dz)
    pitch = -_map(_P.atan2, dz, horizontal)
    # Bank like a coordinated turn (exaggerated three times) so that all six twist components move.
    yaw_rate = np.gradient(yaw, t) if len(t) > 1 else np.zeros_like(t)
    roll = _map(_P.atan2, 3.0 * speed * yaw_rate, np.full_like(t, 9.81))

    def about(axis: int, angle: np.ndarray) -> SO3:
        c, s = _cos_sin(0.5 * angle)
        q = np.zeros(angle.shape + (4,))
        q[..., axis], q[..., 3] = s, c
        return SO3._wrap(q)

    # R = Rz(yaw)·Ry(pitch)·Rx(roll), as SO3.from_rpy, with portable half-angle sines and cosines
    R = about(2, yaw) @ about(1, pitch) @ about(0, roll)
    return SE3.from_rotation_translation(R, np.stack([x, y, z], axis=-1))


def _ou(rng: np.random.Generator, n: int, dt: float, tau: float) -> np.ndarray:
    """(n, 5) independent unit-variance Ornstein-Uhlenbeck channels with correlation time tau, sampled every dt."""
    a = _P.exp(-dt / tau)
    s = math.sqrt(1 - a * a)
    e = rng.standard_normal((n, 5))
    out = np.empty_like(e)
    x = e[0]
    for k in range(n):
        x = a * x + s * e[k] if k else x
        out[k] = x
    return out


def _random_walk(G: type, t: np.ndarray, rng: np.random.Generator, speed: float, radius: float,
                 odom_rate: float) -> Any:
    n = len(t)
    dt = 1.0 / odom_rate
    ou = _ou(rng, n, dt, tau=2.0)
    w_scale = speed / radius
    params = np.empty((n, G.identity().params.shape[-1]))
    X = G.identity()
    for k in range(n):
        params[k] = X.params
        p = X.translation.tolist()
        if G is SE2:
            heading = _P.atan2(float(X.params[3]), float(X.params[2]))
        else:
            R = X.rotation.matrix().tolist()
            heading = _P.atan2(R[1][0], R[0][0])
        d = math.sqrt(p[0] * p[0] + p[1] * p[1])
        # Steer back towards the start once outside the radius, harder the further out.
        home = 0.0
        if d > radius:
            err = math.remainder(_P.atan2(-p[1], -p[0]) - heading, 2 * math.pi)  # exact: wrapped to [-π, π]
            home = 2.0 * w_scale * err * min(1.0, (d - radius) / radius)
        v = speed * (1.0 + 0.3 * ou[k, 0])
        w = w_scale * ou[k, 1] + home
        if G is SE2:
            xi = np.array([v, 0.0, w])
        else:
            roll = _P.atan2(R[2][1], R[2][2])
            pitch = -_P.atan2(R[2][0], math.sqrt(R[2][1] * R[2][1] + R[2][2] * R[2][2]))
            vz = -0.5 * p[2] + 0.2 * speed * ou[k, 2]
            xi = np.array([v, 0.0, vz, -2.0 * roll + 0.2 * ou[k, 3], -2.0 * pitch + 0.2 * ou[k, 4], w])
        X = X @ portable_exp(G, xi * dt)
    return G(params)


def true_trajectory(scenario: str, G: type, t: np.ndarray, rng: np.random.Generator, *, speed: float,
                    radius: float, climb: float, odom_rate: float) -> Any:
    """The true poses of ``scenario`` (one of SCENARIOS) at the times ``t`` (s from the start), a batch of ``G``.

    ``rng`` is the motion stream; only random_walk draws from it. ``radius`` is the circle's radius, the figure8's
    half-width and the random walk's soft boundary; ``climb`` the se3 circle's vertical speed.
    """
    if scenario == "circle":
        return _circle(G, t, speed, radius, climb)
    if scenario == "figure8":
        return _figure8(G, t, speed, radius)
    return _random_walk(G, t, rng, speed, radius, odom_rate)


def layout_box(config: Any, truth: Any) -> tuple[np.ndarray, np.ndarray]:
    """(mins, maxes) of the box the simulator lays its landmarks out in: the config's ``box`` (mins then maxes) if
    it has one, else the true path's bounding box grown by the config's ``margin`` on every side. The one rule, used
    by the simulator and by :func:`lie_estimation.pipelines.kidnap.baseline_config`, which must lay the landmarks out
    exactly as the kidnapped run did."""
    d = truth.translation.shape[-1]
    if config.box is not None:
        return np.array(config.box[:d], float), np.array(config.box[d:], float)
    p = truth.translation
    return p.min(axis=0) - config.margin, p.max(axis=0) + config.margin
