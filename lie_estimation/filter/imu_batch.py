"""The ``imu`` model's predictions for a run of IMU readings at once: what
:meth:`FastImuESKF.predict_batch <lie_estimation.filter.fast_imu.FastImuESKF.predict_batch>` computes when a
:class:`~lie_estimation.filter.timeline.Timeline` hands it the readings between two corrections.

The step is the lean one of :mod:`lie_estimation.filter.fast_imu` (read its docstring first): X̂⁺ = X̂ ∘ D and
P⁺ = A·blockdiag(P, S, N_walk)·Aᵀ. Between two corrections the biases do not change, so everything a step needs
except the rotation it starts from and P is a function of its own reading alone: ΔR = Exp(ω dt) (eq. 132),
Jr(ω dt) (eq. 143), Δv and the 9 varying rows of A. Those are computed for the whole run with the library's SO(3)
kernels on arrays (one numpy call per operation for all readings instead of one Python float operation per reading).
What stays sequential is what is sequential by nature:

* the rotation, a running quaternion product on Python floats (the lean step's ``quaternion_product``);
* the velocity and position, which given the rotations are running sums (``np.cumsum``);
* the covariance, two BLAS products per reading as in the lean step, with A of every reading built beforehand.

The numbers are the lean step's to rounding, not bit for bit: the running sums associate the additions
differently, and A is built block by block (ΔRᵀ by Rodrigues' formula, not from the quaternion) instead of by the
lean step's row map (``test/test_imu_batch.py`` compares both over long runs with landmark updates, state and
covariance, to 1e-12 relative). The random walk's dt is put into A (√dt on the bias rows' walk columns) so that
the augmented covariance is the same for every reading of the run. Its cost is a fixed ~60 numpy calls per run
plus the two products per reading: it pays from about 100 readings on (``MIN_BATCH`` in fast_imu.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..lie.kernels import SCALAR as _S
from ..lie.kernels import VECTOR as _V
from ..lie.kernels import c_sin, sinc_half
from ..lie.so3 import half_angle, quaternion_product

__all__ = ["propagate"]

_I3 = np.eye(3)
_SKEW = [1, 2, 3, 5, 6, 7]  # [θ]x's off-diagonal entries, row-major: −θ2, θ1, θ2, −θ0, −θ1, θ0
_SKEW_OF = [2, 1, 2, 0, 1, 0]
_SKEW_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])
_EYE = slice(9 * 27 + 9, 15 * 27, 28)  # the entries (9 + j, 9 + j) of A, flat
_WALK = slice(9 * 27 + 21, 15 * 27, 28)  # the entries (9 + j, 21 + j)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (broadcast): np.cross's arithmetic without its per-call set-up."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def propagate(x: tuple, P: np.ndarray, readings: np.ndarray, dts: np.ndarray, g: tuple, S: np.ndarray,
              walk: np.ndarray, density: bool) -> tuple[list, np.ndarray]:
    """The lean IMU step applied to each reading in turn, from the state ``x`` (the 16 parameters) and ``P``.

    ``readings`` (n, 6): (a, ω) as measured; ``dts`` (n,) seconds, > 0; ``g`` gravity in ``map``; ``S`` the
    reading noise block (6x6, Φ's bias order) and ``walk`` diag(N_bg², N_ba²) of the augmented covariance;
    ``density``: whether S is a density (its 1/dt then goes into A as 1/√dt, as in the lean step). Returns the n
    states (16-tuples) and their covariances (n, 15, 15), each after its reading.
    """
    n = len(dts)
    w = readings[:, 3:] - np.asarray(x[10:13])  # the biases removed (ImuModel.body_inputs)
    dtc = dts[:, None]
    dv = (readings[:, :3] - np.asarray(x[13:16])) * dtc  # Δv
    th = w * dtc
    th0, th1, th2 = th.T
    # ΔR = Exp(ω dt) (eq. 132) as a quaternion for the mean and by Rodrigues' formula for A, and Jr(ω dt)
    # (eq. 143), all from one set of the kernels' small-angle safe coefficients
    t_, sh, ch = half_angle(_V, th0, th1, th2)
    sc = sinc_half(_V, t_, sh)
    e = th * (0.5 * sc)[:, None]
    a2 = (0.5 * sc * sc)[:, None, None]  # (1 − cos θ)/θ²
    K = np.zeros((n, 9))
    K[:, _SKEW] = th[:, _SKEW_OF] * _SKEW_SIGN
    K = K.reshape(n, 3, 3)  # [θ]x
    K2 = th[:, :, None] * th[:, None, :] - (t_ * t_)[:, None, None] * _I3  # [θ]x² = θθᵀ − θ²I
    Dt = _I3 - (sc * ch)[:, None, None] * K + a2 * K2  # ΔRᵀ = Exp(−θ): sin θ/θ = sinc(θ/2)·cos(θ/2)
    Jr = _I3 - a2 * K + c_sin(_V, t_, 2.0 * sh * ch)[:, None, None] * K2
    # the rotation each reading starts from: the running product of the quaternions of ΔR (Python floats)
    q = x[3:7]
    starts = []
    for step in zip(*e.T.tolist(), ch.tolist()):
        starts.append(q)
        q = quaternion_product(_S, *q, *step)
    Q = np.array(starts + [q])  # (n + 1, 4): the starts, then the end
    qv, qw = Q[:-1, :3], Q[:-1, 3:]
    tq = 2.0 * _cross(qv, dv)
    r = dv + qw * tq + _cross(qv, tq)  # R Δv (eq. 136, as so3.rotate)
    gv = np.asarray(g)
    # v⁺ = v + RΔv + g dt and p⁺ = p + v dt + ½ RΔv dt + ½ g dt², the lean step's mean, as running sums
    vel = np.empty((n + 1, 3))
    vel[0] = x[7:10]
    np.cumsum(r + gv * dtc, axis=0, out=vel[1:])
    vel[1:] += vel[0]
    h = 0.5 * dtc
    pos = np.cumsum(vel[:-1] * dtc + h * r + (h * dtc) * gv, axis=0) + np.asarray(x[:3])
    states = np.empty((n, 16))
    states[:, :3] = pos
    states[:, 3:7] = Q[1:]
    states[:, 7:10] = vel[1:]
    states[:, 10:] = x[10:]
    # A = [Φ | B | walk] for every reading, block by block (fast_imu._row_maps lists the entries): with ΔRᵀ's
    # rows r_i, C's rows c_i = Δv × r_i and Jr, each block is one of them times a power of dt, and B's columns
    # (the noise of ω and of a) are Φ's bias columns times dt^-½ for a density
    C = _cross(dv[:, None, :], Dt)
    t1 = dts[:, None, None]
    rt = np.sqrt(dts)
    A = np.zeros((n, 15, 27))
    flat = A.reshape(n, 405)
    flat[:, _EYE] = 1.0  # the biases' rows: identity, and their random walk over dt
    flat[:, _WALK] = rt[:, None]
    A[:, 0:3, 0:3] = A[:, 3:6, 3:6] = A[:, 6:9, 6:9] = Dt
    np.multiply(Dt, t1, out=A[:, 0:3, 3:6])
    np.multiply(C, 0.5 * t1, out=A[:, 0:3, 6:9])
    np.multiply(Dt, -0.5 * t1 * t1, out=A[:, 0:3, 12:15])
    A[:, 3:6, 6:9] = C
    np.multiply(Dt, -t1, out=A[:, 3:6, 12:15])
    np.multiply(Jr, -t1, out=A[:, 6:9, 9:12])
    if density:
        np.divide(A[:, 0:9, 9:15], rt[:, None, None], out=A[:, 0:9, 15:21])
    else:
        A[:, 0:9, 15:21] = A[:, 0:9, 9:15]
    Pa = np.zeros((27, 27))
    Pa[15:21, 15:21] = S
    Pa[21:, 21:] = walk
    block = Pa[:15, :15]
    M = np.empty((15, 27))
    out = np.empty((n, 15, 15))
    p: Any = P
    for a, at, o in zip(A, A.transpose(0, 2, 1), out):  # the methods: no dispatch wrapper per product
        block[...] = p
        p = a.dot(Pa, out=M).dot(at, out=o)
    return [tuple(s) for s in states.tolist()], out
