"""SE(3): rigid motions of space, stored as (x, y, z, qx, qy, qz, qw); tangent (ρ, θ). Paper appendix D."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from .kernels import VECTOR, as_array, as_matrix, block_form, c_cos, c_cot, c_quint, c_sin, evaluate, sinc_half
from .base import ArrayLike, LieGroup
from .checks import as_float_array, check_last_row
from .rigid_motion import RigidMotion
from .so2 import check_rotation_matrix, normalize_unit
from .so3 import (SO3, canonical_quaternion, half_angle, jacobian_terms, log_half_angle, matrix_rows,
                  quaternion_from_matrix, quaternion_product, rotate, rotation_matrix, write_rotation)

__all__ = ["SE3", "cross", "q_block"]


def cross(ax, ay, az, bx, by, bz):
    """a × b by components (the kernels' cross product; SE_2(3) reuses it)."""
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


def _exp(m, rx, ry, rz, wx, wy, wz):
    """Eq. (172): q = Exp(θ), t = V(θ)ρ with V = Jl(θ) of SO(3), eq. (174), as ρ + c2 θ×ρ + a θ×(θ×ρ)."""
    t, sh, ch = half_angle(m, wx, wy, wz)
    sc = sinc_half(m, t, sh)
    k = 0.5 * sc
    c2 = k * sc  # (1 - cos t)/t², as c_cos
    a = c_sin(m, t, 2.0 * sh * ch)
    cx, cy, cz = cross(wx, wy, wz, rx, ry, rz)
    dx, dy, dz = cross(wx, wy, wz, cx, cy, cz)
    return (
        rx + c2 * cx + a * dx, ry + c2 * cy + a * dy, rz + c2 * cz + a * dz,
        k * wx, k * wy, k * wz, ch,
    )


def _log(m, x, y, z, qx, qy, qz, qw):
    """Eq. (173): θ = Log(q), ρ = V⁻¹(θ) t = Jl⁻¹(θ) t = t - ½ θ×t + c θ×(θ×t), eq. (146)."""
    (wx, wy, wz), (t, sh, ch) = log_half_angle(m, qx, qy, qz, qw)
    c = c_cot(m, t, sh, ch)
    cx, cy, cz = cross(wx, wy, wz, x, y, z)
    dx, dy, dz = cross(wx, wy, wz, cx, cy, cz)
    return x - 0.5 * cx + c * dx, y - 0.5 * cy + c * dy, z - 0.5 * cz + c * dz, wx, wy, wz


@block_form(_log, 6)
def _log_block(o, p):
    # ρ written straight into the result, in _log's order: x - ½cx + c·dx with x - ½cx computed as x + (-½cx)
    (wx, wy, wz), (t, sh, ch) = log_half_angle(VECTOR, *p[3:])
    c = c_cot(VECTOR, t, sh, ch)
    cx, cy, cz = cross(wx, wy, wz, p[0], p[1], p[2])
    dx, dy, dz = cross(wx, wy, wz, cx, cy, cz)
    for i, (ci, di) in enumerate(((cx, dx), (cy, dy), (cz, dz))):
        np.multiply(-0.5, ci, out=o[i])
        o[i] += p[i]
        di *= c
        o[i] += di
    o[3], o[4], o[5] = wx, wy, wz


def _compose(m, x1, y1, z1, qx1, qy1, qz1, qw1, x2, y2, z2, qx2, qy2, qz2, qw2):  # eq. (171)
    px, py, pz = rotate(m, qx1, qy1, qz1, qw1, x2, y2, z2)
    return (x1 + px, y1 + py, z1 + pz) + quaternion_product(m, qx1, qy1, qz1, qw1, qx2, qy2, qz2, qw2)


def _inverse(m, x, y, z, qx, qy, qz, qw):  # eq. (170)
    px, py, pz = rotate(m, -qx, -qy, -qz, qw, x, y, z)
    return -px, -py, -pz, -qx, -qy, -qz, qw


def _act(m, x, y, z, qx, qy, qz, qw, px, py, pz):  # eq. (181)
    rx, ry, rz = rotate(m, qx, qy, qz, qw, px, py, pz)
    return x + rx, y + ry, z + rz


def _act_jacobian(m, x, y, z, qx, qy, qz, qw, px, py, pz):  # eq. (182): [R, -R[p]x]
    r = rotation_matrix(m, qx, qy, qz, qw)
    out = []
    for i in range(3):
        r0, r1, r2 = r[3 * i], r[3 * i + 1], r[3 * i + 2]
        out += [r0, r1, r2, r2 * py - r1 * pz, r0 * pz - r2 * px, r1 * px - r0 * py]
    return tuple(out)


def _upper_block_triangular(a, b):
    """[[A, B], [0, A]] row-major (36 entries) from the row-major 3x3 blocks A and B."""
    z = (0.0, 0.0, 0.0)
    return (
        a[0:3] + b[0:3] + a[3:6] + b[3:6] + a[6:9] + b[6:9]
        + z + a[0:3] + z + a[3:6] + z + a[6:9]
    )


def _adjoint(m, x, y, z, qx, qy, qz, qw):
    """Ad = [[R, [t]x R], [0, R]], eq. (175)."""
    r = rotation_matrix(m, qx, qy, qz, qw)
    # column j of [t]x R is t × (column j of R)
    tr = (
        y * r[6] - z * r[3], y * r[7] - z * r[4], y * r[8] - z * r[5],
        z * r[0] - x * r[6], z * r[1] - x * r[7], z * r[2] - x * r[8],
        x * r[3] - y * r[0], x * r[4] - y * r[1], x * r[5] - y * r[2],
    )
    return _upper_block_triangular(r, tr)


@block_form(_adjoint, 36)
def _adjoint_block(o, p):
    a = matrix_rows(o, 6, 6)
    r = a[0:3, 0:3]
    write_rotation(r, p[3:6], p[6])
    tmp = np.empty((3, a.shape[2]))  # reused by the three rows
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # row i of [t]x R is t_j R_k - t_k R_j, as in _adjoint
        np.multiply(p[j], r[k], out=a[i, 3:6])
        np.multiply(p[k], r[j], out=tmp)
        np.subtract(a[i, 3:6], tmp, out=a[i, 3:6])
    a[3:6, 3:6] = r
    a[3:6, 0:3] = 0.0


def q_block(m, rx, ry, rz, wx, wy, wz):
    """Q(ρ, θ) of eq. (180), row-major, in a form without 3x3 matrix products.

    With s = θ·ρ, the skew-matrix identities θ^ρ^ = ρθᵀ - sI, θ^ρ^θ^ = -s θ^,
    θ^θ^ρ^ + ρ^θ^θ^ - 3θ^ρ^θ^ = (θ×(θ×ρ))^ + s θ^ and θ^ρ^θ^θ^ + θ^θ^ρ^θ^ = -2 s θ^θ^ reduce eq. (180) to
    Q = ½ρ^ + a (ρθᵀ + θρᵀ - 2sI - sθ^) + b ((θ×(θ×ρ))^ + sθ^) - 2 c s (θθᵀ - θ²I), with
    a = (θ - sin θ)/θ³, b = (θ² + 2 cos θ - 2)/(2θ⁴) and c = (2θ - 3 sin θ + θ cos θ)/(2θ⁵) from ``c_quint``.
    """
    t, sh, ch = half_angle(m, wx, wy, wz)
    t2 = t * t
    c2 = c_cos(m, t, sh)
    a = c_sin(m, t, 2.0 * sh * ch)
    b, c = c_quint(m, t, a, c2)
    s = wx * rx + wy * ry + wz * rz
    cx, cy, cz = cross(wx, wy, wz, rx, ry, rz)
    ux, uy, uz = cross(wx, wy, wz, cx, cy, cz)  # θ×(θ×ρ)
    # skew part ½ρ^ - a s θ^ + b (u^ + s θ^), as the vector k of [k]x
    kx = 0.5 * rx + (b - a) * s * wx + b * ux
    ky = 0.5 * ry + (b - a) * s * wy + b * uy
    kz = 0.5 * rz + (b - a) * s * wz + b * uz
    # symmetric part: a (ρθᵀ + θρᵀ - 2sI) - 2cs (θθᵀ - θ²I)
    e = -2.0 * c * s
    d = -2.0 * a * s - e * t2
    sxx = 2.0 * a * rx * wx + e * wx * wx + d
    syy = 2.0 * a * ry * wy + e * wy * wy + d
    szz = 2.0 * a * rz * wz + e * wz * wz + d
    sxy = a * (rx * wy + wx * ry) + e * wx * wy
    sxz = a * (rx * wz + wx * rz) + e * wx * wz
    syz = a * (ry * wz + wy * rz) + e * wy * wz
    return (
        sxx, sxy - kz, sxz + ky,
        sxy + kz, syy, syz - kx,
        sxz - ky, syz + kx, szz,
    )


def _jr(m, rx, ry, rz, wx, wy, wz):
    """Blocks Jr(θ) and Q(-ρ, -θ) of Jr(ρ, θ) = Jl(-ρ, -θ) = [[Jr(θ), Q(-ρ, -θ)], [0, Jr(θ)]], eq. (179a)."""
    t, sh, ch = half_angle(m, wx, wy, wz)
    j = jacobian_terms(m, wx, wy, wz, -c_cos(m, t, sh), c_sin(m, t, 2.0 * sh * ch))
    return _upper_block_triangular(j, q_block(m, -rx, -ry, -rz, -wx, -wy, -wz))


def _jr_inv_parts(m, rx, ry, rz, wx, wy, wz):
    q = q_block(m, -rx, -ry, -rz, -wx, -wy, -wz)
    t, sh, ch = half_angle(m, wx, wy, wz)
    j = jacobian_terms(m, wx, wy, wz, 0.5, c_cot(m, t, sh, ch))
    return j + q


class SE3(RigidMotion, LieGroup):
    """Rigid motions of space. Parameters (x, y, z, qx, qy, qz, qw); tangent (ρx, ρy, ρz, θx, θy, θz)."""

    DoF: ClassVar[int] = 6
    dim: ClassVar[int] = 3
    _nparams: ClassVar[int] = 7
    __slots__ = ()
    _tuple_exp: ClassVar[bool] = True
    _rotation_group: ClassVar[type] = SO3  # rotation, translation, from_rotation_translation: RigidMotion's

    @classmethod
    def _normalize(cls, p: np.ndarray) -> np.ndarray:
        normalize_unit(p[..., 3:], "quaternion", cls.__name__)
        return p

    @classmethod
    def _canonical(cls, p: np.ndarray) -> np.ndarray:
        return np.concatenate([p[..., :3], canonical_quaternion(p[..., 3:])], axis=-1)

    @classmethod
    def _identity_params(cls) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        t = rng.standard_normal(shape + (3,))
        return np.concatenate([t, SO3._random_params(rng, shape)], axis=-1)

    @classmethod
    def _from_matrix_params(cls, M: np.ndarray) -> np.ndarray:
        if M.ndim < 2 or M.shape[-2:] != (4, 4):
            raise ValueError(f"SE3: homogeneous matrix must have shape (..., 4, 4), got {M.shape}")
        check_rotation_matrix(M[..., :3, :3], 3, cls.__name__)
        check_last_row(M, cls.__name__)
        return np.concatenate([M[..., :3, 3], quaternion_from_matrix(M[..., :3, :3])], axis=-1)

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:
        return evaluate(_exp, tau)

    def _log(self) -> np.ndarray:
        return as_array(evaluate(_log, self))

    def _compose(self, other: "SE3") -> np.ndarray:
        return evaluate(_compose, self, other)

    def _inverse(self) -> np.ndarray:
        return evaluate(_inverse, self)

    def _act(self, p: np.ndarray) -> np.ndarray:
        return as_array(evaluate(_act, self, p))

    def _act_jacobian(self, p: np.ndarray) -> np.ndarray:
        return as_matrix(evaluate(_act_jacobian, self, p), 3, 6)

    def _rotation_matrix(self) -> np.ndarray:
        return SO3._wrap(self.params[..., 3:])._rotation_matrix()

    def _matrix(self) -> np.ndarray:
        M = np.zeros(self.shape + (4, 4))
        M[..., :3, :3] = self._rotation_matrix()
        M[..., :3, 3] = self.params[..., :3]
        M[..., 3, 3] = 1.0
        return M

    def _adjoint(self) -> np.ndarray:
        return as_matrix(evaluate(_adjoint, self), 6, 6)

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:  # eq. (169)
        tau = as_float_array(tau, 6, "tangent vector")
        M = np.zeros(tau.shape[:-1] + (4, 4))
        M[..., :3, :3] = SO3.hat(tau[..., 3:])
        M[..., :3, 3] = tau[..., :3]
        return M

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        return np.concatenate([m[..., :3, 3], SO3.vee(m[..., :3, :3])], axis=-1)

    _jr_kernel = staticmethod(_jr)  # eq. (179a)

    @classmethod
    def jr_inv(cls, tau: ArrayLike) -> np.ndarray:
        """Jr⁻¹ = [[Jr⁻¹(θ), -Jr⁻¹(θ) Q Jr⁻¹(θ)], [0, Jr⁻¹(θ)]], eq. (179b) with (ρ, θ) -> (-ρ, -θ)."""
        parts = as_array(evaluate(_jr_inv_parts, as_float_array(tau, 6, "tangent vector")))
        Ji = parts[..., :9].reshape(parts.shape[:-1] + (3, 3))
        Q = parts[..., 9:].reshape(parts.shape[:-1] + (3, 3))
        out = np.zeros(parts.shape[:-1] + (6, 6))
        out[..., :3, :3] = Ji
        out[..., 3:, 3:] = Ji
        out[..., :3, 3:] = -(Ji @ Q @ Ji)
        return out

    def quaternion(self) -> np.ndarray:
        """The rotation's unit quaternion (..., 4) in ROS order (x, y, z, w)."""
        return np.array(self.params[..., 3:])

    @property
    def angle(self) -> np.ndarray:
        """Rotation angle in [0, π], shape ``X.shape``."""
        return self.rotation.angle


# The component kernels of Exp and Log, for other back ends (_math.evaluate_portable); assigned here because inside
# the class body the names _exp and _log are the methods.
SE3._exp_kernel = staticmethod(_exp)  # type: ignore[attr-defined]
SE3._log_kernel = staticmethod(_log)  # type: ignore[attr-defined]
