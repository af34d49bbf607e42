"""Independent high-precision (mpmath, ~40 digits) reference for SO2, SE2, SO3, SE3 and SE23.

Nothing here reuses the closed forms of ``lie_estimation``: the exponential is the generic
matrix exponential of the Lie-algebra matrix (``expm``), the Jacobians are the defining
power series in the small adjoint ``ad``, and their inverses come from matrix inversion.
Only the self-checks in ``test_precision.py`` use a closed form (Rodrigues), and only to
validate this module.

Tangent orders follow the library: SE2 (rho_x, rho_y, theta), SE3 (rho_x, rho_y, rho_z,
theta_x, theta_y, theta_z), SE23 (rho, nu, theta) with the 5x5 matrix [[R, v, t], [0, 1, 0], [0, 0, 1]].
"""

from __future__ import annotations

import functools
from typing import Dict, Sequence, Tuple

import mpmath
import numpy as np

DPS = 40
"""Working precision in decimal digits."""

# A private context keeps the global ``mpmath.mp`` precision untouched for other tests.
ctx = mpmath.MPContext()
ctx.dps = DPS

GROUPS: Tuple[str, ...] = ("SO2", "SE2", "SO3", "SE3", "SE23")
DOF: Dict[str, int] = {"SO2": 1, "SE2": 3, "SO3": 3, "SE3": 6, "SE23": 9}
MATRIX_SIZE: Dict[str, int] = {"SO2": 2, "SE2": 3, "SO3": 3, "SE3": 4, "SE23": 5}

# Series terms are dropped once they fall below this (absolute, in units of the running
# sum's scale); a few digits beyond DPS so the truncation is invisible at 40 digits.
_SERIES_EPS = ctx.mpf(10) ** (-(DPS + 5))
_MAX_SERIES_TERMS = 500

Mat = mpmath.matrices.matrices._matrix  # type of ctx.matrix instances, for annotations only


def _mp_vector(tau: Sequence[float], group: str) -> list:
    """Convert a float tangent vector to exact mpf values (float64 -> mpf is exact)."""
    values = [ctx.mpf(float(t)) for t in np.asarray(tau, dtype=np.float64).reshape(-1)]
    if len(values) != DOF[group]:
        raise ValueError(f"{group} tangent needs {DOF[group]} entries, got {len(values)}")
    return values


def skew(v: Sequence) -> "Mat":
    """3x3 skew-symmetric matrix [v]x with [v]x w = v x w."""
    x, y, z = v
    return ctx.matrix([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def _unskew(M: "Mat") -> list:
    return [(M[2, 1] - M[1, 2]) / 2, (M[0, 2] - M[2, 0]) / 2, (M[1, 0] - M[0, 1]) / 2]


def _block(rows: Sequence[Sequence["Mat"]]) -> "Mat":
    """Assemble a block matrix from a grid of mpmath matrices."""
    heights = [blk.rows for blk in (r[0] for r in rows)]
    widths = [blk.cols for blk in rows[0]]
    out = ctx.matrix(sum(heights), sum(widths))
    r0 = 0
    for i, row in enumerate(rows):
        c0 = 0
        for j, blk in enumerate(row):
            for a in range(heights[i]):
                for b in range(widths[j]):
                    out[r0 + a, c0 + b] = blk[a, b]
            c0 += widths[j]
        r0 += heights[i]
    return out


def hat(group: str, tau: Sequence[float]) -> "Mat":
    """Lie-algebra matrix of ``tau``: so(2) 2x2, se(2) 3x3, so(3) 3x3, se(3) 4x4, se_2(3) 5x5."""
    return hat_mp(group, _mp_vector(tau, group))


def hat_mp(group: str, t: list) -> "Mat":
    """:func:`hat` of mpf values ``t`` (for differences finer than float64)."""
    if group == "SO2":
        th = t[0]
        return ctx.matrix([[0, -th], [th, 0]])
    if group == "SE2":
        rx, ry, th = t
        return ctx.matrix([[0, -th, rx], [th, 0, ry], [0, 0, 0]])
    if group == "SO3":
        return skew(t)
    if group == "SE3":
        out = ctx.matrix(4, 4)
        W = skew(t[3:])
        for i in range(3):
            for j in range(3):
                out[i, j] = W[i, j]
            out[i, 3] = t[i]
        return out
    if group == "SE23":
        out = ctx.matrix(5, 5)
        W = skew(t[6:])
        for i in range(3):
            for j in range(3):
                out[i, j] = W[i, j]
            out[i, 3] = t[3 + i]
            out[i, 4] = t[i]
        return out
    raise ValueError(f"unknown group {group!r}")


def vee(group: str, M: "Mat") -> list:
    """Inverse of :func:`hat` (antisymmetrises the rotation block, so it tolerates noise)."""
    if group == "SO2":
        return [(M[1, 0] - M[0, 1]) / 2]
    if group == "SE2":
        return [M[0, 2], M[1, 2], (M[1, 0] - M[0, 1]) / 2]
    if group == "SO3":
        return _unskew(M)
    if group == "SE3":
        R = ctx.matrix([[M[i, j] for j in range(3)] for i in range(3)])
        return [M[0, 3], M[1, 3], M[2, 3]] + _unskew(R)
    if group == "SE23":
        R = ctx.matrix([[M[i, j] for j in range(3)] for i in range(3)])
        return [M[0, 4], M[1, 4], M[2, 4], M[0, 3], M[1, 3], M[2, 3]] + _unskew(R)
    raise ValueError(f"unknown group {group!r}")


def exp_matrix(group: str, tau: Sequence[float]) -> "Mat":
    """Exp(tau) as the generic matrix exponential of hat(tau), at DPS digits."""
    return ctx.expm(hat(group, tau))


def exp_rodrigues(group: str, tau: Sequence[float]) -> "Mat":
    """Closed-form Exp, used only to validate :func:`exp_matrix`.

    The coefficients (1 - cos)/theta and (theta - sin)/theta^3 cancel catastrophically for
    tiny theta (about 24 digits lost at 1e-12), so they are evaluated at more than twice
    the working precision; tau itself is exact (float64), so that extra precision is real.
    """
    with ctx.workdps(3 * DPS):
        return _exp_rodrigues(group, tau)


def _exp_rodrigues(group: str, tau: Sequence[float]) -> "Mat":
    t = _mp_vector(tau, group)
    if group in ("SO2", "SE2"):
        th = t[-1]
        c, s = ctx.cos(th), ctx.sin(th)
        R = ctx.matrix([[c, -s], [s, c]])
        if group == "SO2":
            return R
        if th == 0:
            V = ctx.eye(2)
        else:
            a, b = s / th, (1 - c) / th
            V = ctx.matrix([[a, -b], [b, a]])
        p = V * ctx.matrix(t[:2])
        return ctx.matrix([[R[0, 0], R[0, 1], p[0]], [R[1, 0], R[1, 1], p[1]], [0, 0, 1]])
    w = t if group == "SO3" else t[-3:]
    th = ctx.sqrt(sum(x * x for x in w))
    K = skew(w)
    if th == 0:
        R, V = ctx.eye(3), ctx.eye(3)
    else:
        R = ctx.eye(3) + (ctx.sin(th) / th) * K + ((1 - ctx.cos(th)) / th**2) * K * K
        V = ctx.eye(3) + ((1 - ctx.cos(th)) / th**2) * K + ((th - ctx.sin(th)) / th**3) * K * K
    if group == "SO3":
        return R
    p = V * ctx.matrix(t[:3])
    if group == "SE23":
        v = V * ctx.matrix(t[3:6])
        out = ctx.eye(5)
        for i in range(3):
            for j in range(3):
                out[i, j] = R[i, j]
            out[i, 3] = v[i]
            out[i, 4] = p[i]
        return out
    out = ctx.eye(4)
    for i in range(3):
        for j in range(3):
            out[i, j] = R[i, j]
        out[i, 3] = p[i]
    return out


def ad(group: str, tau: Sequence[float]) -> "Mat":
    """Small adjoint ad(tau) (DoF x DoF), i.e. hat(ad(tau) s) = [hat(tau), hat(s)]."""
    t = _mp_vector(tau, group)
    if group == "SO2":
        return ctx.matrix([[0]])
    if group == "SE2":
        rx, ry, th = t
        return ctx.matrix([[0, -th, ry], [th, 0, -rx], [0, 0, 0]])
    if group == "SO3":
        return skew(t)
    if group == "SE3":
        Wr, Wt = skew(t[:3]), skew(t[3:])
        return _block([[Wt, Wr], [ctx.zeros(3, 3), Wt]])
    if group == "SE23":
        Wr, Wn, Wt, Z = skew(t[:3]), skew(t[3:6]), skew(t[6:]), ctx.zeros(3, 3)
        return _block([[Wt, Z, Wr], [Z, Wt, Wn], [Z, Z, Wt]])
    raise ValueError(f"unknown group {group!r}")


def _max_abs(M: "Mat") -> "mpmath.mpf":
    return max((abs(M[i, j]) for i in range(M.rows) for j in range(M.cols)), default=ctx.mpf(0))


def _jacobian_series(A: "Mat", sign: int) -> "Mat":
    """sum_k (sign*A)^k / (k+1)!, summed until terms drop below the working precision."""
    n = A.rows
    B = A if sign > 0 else -A
    total = ctx.eye(n)
    term = ctx.eye(n)  # holds B^k / (k+1)!
    for k in range(1, _MAX_SERIES_TERMS):
        term = term * B / (k + 1)
        total += term
        # Two consecutive tiny terms: ad is nilpotent-plus-rotation so one small term could
        # be an accident of cancellation, but the factorial makes the tail monotone after that.
        if _max_abs(term) < _SERIES_EPS and k > 2:
            nxt = term * B / (k + 2)
            if _max_abs(nxt) < _SERIES_EPS:
                return total + nxt
    raise RuntimeError("Jacobian series did not converge")


def jr(group: str, tau: Sequence[float]) -> "Mat":
    """Right Jacobian Jr(tau) = sum_k (-1)^k ad^k / (k+1)!."""
    return _jacobian_series(ad(group, tau), -1)


def jl(group: str, tau: Sequence[float]) -> "Mat":
    """Left Jacobian Jl(tau) = sum_k ad^k / (k+1)!."""
    return _jacobian_series(ad(group, tau), +1)


def jr_inv(group: str, tau: Sequence[float]) -> "Mat":
    """Inverse right Jacobian by high-precision matrix inversion."""
    return ctx.inverse(jr(group, tau))


def jl_inv(group: str, tau: Sequence[float]) -> "Mat":
    """Inverse left Jacobian by high-precision matrix inversion."""
    return ctx.inverse(jl(group, tau))


def big_adjoint(group: str, M: "Mat") -> "Mat":
    """Ad_X as a DoF x DoF matrix from the group matrix M: Ad_X s = vee(M hat(s) M^-1)."""
    n = DOF[group]
    Minv = ctx.inverse(M)
    out = ctx.matrix(n, n)
    for j in range(n):
        e = [0.0] * n
        e[j] = 1.0
        col = vee(group, M * hat(group, e) * Minv)
        for i in range(n):
            out[i, j] = col[i]
    return out


def quaternion_from_rotation(R: "Mat") -> list:
    """Unit quaternion (x, y, z, w) with w >= 0 from a 3x3 rotation matrix.

    Picks the numerically largest component first (Shepperd) so that near pi, where w -> 0,
    the remaining components come from well-conditioned quotients rather than a sqrt of a
    cancelling sum.
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = [tr, R[0, 0], R[1, 1], R[2, 2]]
    k = max(range(4), key=lambda i: cands[i])
    if k == 0:
        w = ctx.sqrt(1 + tr) / 2
        x = (R[2, 1] - R[1, 2]) / (4 * w)
        y = (R[0, 2] - R[2, 0]) / (4 * w)
        z = (R[1, 0] - R[0, 1]) / (4 * w)
    elif k == 1:
        x = ctx.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2]) / 2
        w = (R[2, 1] - R[1, 2]) / (4 * x)
        y = (R[0, 1] + R[1, 0]) / (4 * x)
        z = (R[0, 2] + R[2, 0]) / (4 * x)
    elif k == 2:
        y = ctx.sqrt(1 - R[0, 0] + R[1, 1] - R[2, 2]) / 2
        w = (R[0, 2] - R[2, 0]) / (4 * y)
        x = (R[0, 1] + R[1, 0]) / (4 * y)
        z = (R[1, 2] + R[2, 1]) / (4 * y)
    else:
        z = ctx.sqrt(1 - R[0, 0] - R[1, 1] + R[2, 2]) / 2
        w = (R[1, 0] - R[0, 1]) / (4 * z)
        x = (R[0, 2] + R[2, 0]) / (4 * z)
        y = (R[1, 2] + R[2, 1]) / (4 * z)
    q = [x, y, z, w]
    if w < 0:
        q = [-c for c in q]
    return q


def matrix_to_params(group: str, M: "Mat") -> list:
    """Library storage layout of the element with matrix M (SO3/SE3 quaternions with w >= 0)."""
    if group == "SO2":
        return [M[0, 0], M[1, 0]]
    if group == "SE2":
        return [M[0, 2], M[1, 2], M[0, 0], M[1, 0]]
    R = ctx.matrix([[M[i, j] for j in range(3)] for i in range(3)])
    q = quaternion_from_rotation(R)
    if group == "SO3":
        return q
    if group == "SE23":
        return [M[0, 4], M[1, 4], M[2, 4]] + q + [M[0, 3], M[1, 3], M[2, 3]]
    return [M[0, 3], M[1, 3], M[2, 3]] + q


def to_numpy(value) -> np.ndarray:
    """Round an mpmath matrix (-> 2-D array) or list of mpf (-> 1-D array) to float64."""
    if isinstance(value, Mat):
        return np.array(
            [[float(value[i, j]) for j in range(value.cols)] for i in range(value.rows)],
            dtype=np.float64,
        )
    return np.array([float(v) for v in value], dtype=np.float64)


@functools.lru_cache(maxsize=None)
def reference_values(group: str, tau: Tuple[float, ...]) -> Dict[str, np.ndarray]:
    """All reference quantities for one tangent vector, rounded to float64 and cached.

    ``tau`` must be a tuple (hashable); the float64 values are used exactly.
    Keys: ``matrix``, ``params``, ``jr``, ``jl``, ``jr_inv``, ``jl_inv``.
    """
    M = exp_matrix(group, tau)
    Jr, Jl = jr(group, tau), jl(group, tau)
    out = {
        "matrix": to_numpy(M),
        "params": to_numpy(matrix_to_params(group, M)),
        "jr": to_numpy(Jr),
        "jl": to_numpy(Jl),
        "jr_inv": to_numpy(ctx.inverse(Jr)),
        "jl_inv": to_numpy(ctx.inverse(Jl)),
    }
    for arr in out.values():
        arr.setflags(write=False)  # cached and shared between tests
    return out
