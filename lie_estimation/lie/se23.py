"""SE_2(3): extended poses (rotation, velocity, position), stored as (x, y, z, qx, qy, qz, qw, vx, vy, vz) (manif's
coefficient order); tangent (ρ, ν, θ), the order issue 17 fixes (translational blocks first, as SE(3)'s (ρ, θ)).
manif's own SE_2_3Tangent is ordered (ρ, θ, ν): a vector converts by swapping the last two 3-blocks.

The group is SO(3) ⋉ (R³ × R³): an element acts on the pair (t, v) with one rotation, so every closed form is the
one of SE(3) (paper appendix D, eqs. 169-182) with the translation block repeated for the velocity. The matrix is

    | R  v  t |
    | 0  1  0 |
    | 0  0  1 |

so that Exp(ρ, ν, θ) = (V(θ)ρ, Exp(θ), V(θ)ν) with V = Jl of SO(3) (eq. 174), and the Jacobians are SE(3)'s with a
second Q block (eq. 180). The kernels of SE(3) (``q_block``, ``cross``) and SO(3) are reused as they are.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from .base import ArrayLike, LieGroup
from .checks import as_float_array, check_finite, first_bad_index
from .kernels import as_array, as_matrix, c_cos, c_cot, c_sin, evaluate, sinc_half
from .so2 import check_rotation_matrix, normalize_unit
from .so3 import (SO3, canonical_quaternion, half_angle, jacobian_terms, log_half_angle, quaternion_from_matrix,
                  quaternion_product, rotate, rotation_matrix)
from .se3 import cross, q_block

__all__ = ["SE23"]


def _v_apply(c2, a, wx, wy, wz, rx, ry, rz):
    """V(θ)ρ = ρ + c2 θ×ρ + a θ×(θ×ρ), eq. (174), with the coefficients of SE(3)'s Exp."""
    cx, cy, cz = cross(wx, wy, wz, rx, ry, rz)
    dx, dy, dz = cross(wx, wy, wz, cx, cy, cz)
    return rx + c2 * cx + a * dx, ry + c2 * cy + a * dy, rz + c2 * cz + a * dz


def _v_inv_apply(c, wx, wy, wz, x, y, z):
    """V⁻¹(θ)t = t - ½ θ×t + c θ×(θ×t), eq. (146)."""
    cx, cy, cz = cross(wx, wy, wz, x, y, z)
    dx, dy, dz = cross(wx, wy, wz, cx, cy, cz)
    return x - 0.5 * cx + c * dx, y - 0.5 * cy + c * dy, z - 0.5 * cz + c * dz


def _exp(m, rx, ry, rz, nx, ny, nz, wx, wy, wz):
    """Exp(ρ, ν, θ) = (V(θ)ρ, Exp(θ), V(θ)ν): eq. (172) twice, one set of trigonometric terms."""
    t, sh, ch = half_angle(m, wx, wy, wz)
    sc = sinc_half(m, t, sh)
    k = 0.5 * sc
    c2 = k * sc  # (1 - cos t)/t²
    a = c_sin(m, t, 2.0 * sh * ch)
    return (_v_apply(c2, a, wx, wy, wz, rx, ry, rz) + (k * wx, k * wy, k * wz, ch)
            + _v_apply(c2, a, wx, wy, wz, nx, ny, nz))


def _log(m, x, y, z, qx, qy, qz, qw, vx, vy, vz):
    """Log: θ = Log(q), ρ = V⁻¹(θ)t, ν = V⁻¹(θ)v, eq. (173) twice."""
    (wx, wy, wz), (t, sh, ch) = log_half_angle(m, qx, qy, qz, qw)
    c = c_cot(m, t, sh, ch)
    return _v_inv_apply(c, wx, wy, wz, x, y, z) + _v_inv_apply(c, wx, wy, wz, vx, vy, vz) + (wx, wy, wz)


def _compose(m, x1, y1, z1, qx1, qy1, qz1, qw1, vx1, vy1, vz1, x2, y2, z2, qx2, qy2, qz2, qw2, vx2, vy2, vz2):
    """(t1 + R1 t2, q1 q2, v1 + R1 v2), the product of the 5x5 matrices."""
    px, py, pz = rotate(m, qx1, qy1, qz1, qw1, x2, y2, z2)
    ux, uy, uz = rotate(m, qx1, qy1, qz1, qw1, vx2, vy2, vz2)
    return ((x1 + px, y1 + py, z1 + pz) + quaternion_product(m, qx1, qy1, qz1, qw1, qx2, qy2, qz2, qw2)
            + (vx1 + ux, vy1 + uy, vz1 + uz))


def _inverse(m, x, y, z, qx, qy, qz, qw, vx, vy, vz):
    """(-Rᵀt, q*, -Rᵀv), as eq. (170)."""
    px, py, pz = rotate(m, -qx, -qy, -qz, qw, x, y, z)
    ux, uy, uz = rotate(m, -qx, -qy, -qz, qw, vx, vy, vz)
    return -px, -py, -pz, -qx, -qy, -qz, qw, -ux, -uy, -uz


def _act(m, x, y, z, qx, qy, qz, qw, vx, vy, vz, px, py, pz):
    """X·p = R p + t (the velocity does not act on points, as in manif)."""
    rx, ry, rz = rotate(m, qx, qy, qz, qw, px, py, pz)
    return x + rx, y + ry, z + rz


def _act_jacobian(m, x, y, z, qx, qy, qz, qw, vx, vy, vz, px, py, pz):
    """J_X of X·p: [R, 0, -R[p]x], eq. (182) with a zero block for ν."""
    r = rotation_matrix(m, qx, qy, qz, qw)
    out = []
    for i in range(3):
        r0, r1, r2 = r[3 * i], r[3 * i + 1], r[3 * i + 2]
        out += [r0, r1, r2, 0.0, 0.0, 0.0, r2 * py - r1 * pz, r0 * pz - r2 * px, r1 * px - r0 * py]
    return tuple(out)


def _skew_times(r, x, y, z):
    """[t]x R row-major from R row-major: column j of [t]x R is t × (column j of R)."""
    return (
        y * r[6] - z * r[3], y * r[7] - z * r[4], y * r[8] - z * r[5],
        z * r[0] - x * r[6], z * r[1] - x * r[7], z * r[2] - x * r[8],
        x * r[3] - y * r[0], x * r[4] - y * r[1], x * r[5] - y * r[2],
    )


def _block_upper(a, b, c):
    """[[A, 0, B], [0, A, C], [0, 0, A]] row-major (81 entries) from the row-major 3x3 blocks A, B, C."""
    z = (0.0, 0.0, 0.0)
    out: tuple = ()
    for i in range(3):
        out += a[3 * i:3 * i + 3] + z + b[3 * i:3 * i + 3]
    for i in range(3):
        out += z + a[3 * i:3 * i + 3] + c[3 * i:3 * i + 3]
    for i in range(3):
        out += z + z + a[3 * i:3 * i + 3]
    return out


def _adjoint(m, x, y, z, qx, qy, qz, qw, vx, vy, vz):
    """Ad = [[R, 0, [t]x R], [0, R, [v]x R], [0, 0, R]], eq. (175) with the velocity block."""
    r = rotation_matrix(m, qx, qy, qz, qw)
    return _block_upper(r, _skew_times(r, x, y, z), _skew_times(r, vx, vy, vz))


def _jr(m, rx, ry, rz, nx, ny, nz, wx, wy, wz):
    """Jr(ρ, ν, θ) = Jl(-ρ, -ν, -θ) = [[Jr(θ), 0, Q(-ρ, -θ)], [0, Jr(θ), Q(-ν, -θ)], [0, 0, Jr(θ)]], eq. (179a)."""
    t, sh, ch = half_angle(m, wx, wy, wz)
    j = jacobian_terms(m, wx, wy, wz, -c_cos(m, t, sh), c_sin(m, t, 2.0 * sh * ch))
    return _block_upper(j, q_block(m, -rx, -ry, -rz, -wx, -wy, -wz), q_block(m, -nx, -ny, -nz, -wx, -wy, -wz))


def _jr_inv_parts(m, rx, ry, rz, nx, ny, nz, wx, wy, wz):
    t, sh, ch = half_angle(m, wx, wy, wz)
    j = jacobian_terms(m, wx, wy, wz, 0.5, c_cot(m, t, sh, ch))
    return j + q_block(m, -rx, -ry, -rz, -wx, -wy, -wz) + q_block(m, -nx, -ny, -nz, -wx, -wy, -wz)


class SE23(LieGroup):
    """Extended poses. Parameters (x, y, z, qx, qy, qz, qw, vx, vy, vz): position, orientation (ROS quaternion
    order), velocity, all in the parent frame; tangent (ρx, ρy, ρz, νx, νy, νz, θx, θy, θz)."""

    DoF: ClassVar[int] = 9
    dim: ClassVar[int] = 3
    _nparams: ClassVar[int] = 10
    __slots__ = ()
    _tuple_exp: ClassVar[bool] = True

    @classmethod
    def _normalize(cls, p: np.ndarray) -> np.ndarray:
        normalize_unit(p[..., 3:7], "quaternion", cls.__name__)
        return p

    @classmethod
    def _canonical(cls, p: np.ndarray) -> np.ndarray:
        return np.concatenate([p[..., :3], canonical_quaternion(p[..., 3:7]), p[..., 7:]], axis=-1)

    @classmethod
    def _identity_params(cls) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        t = rng.standard_normal(shape + (3,))
        q = SO3._random_params(rng, shape)
        v = rng.standard_normal(shape + (3,))
        return np.concatenate([t, q, v], axis=-1)

    @classmethod
    def _from_matrix_params(cls, M: np.ndarray) -> np.ndarray:
        if M.ndim < 2 or M.shape[-2:] != (5, 5):
            raise ValueError(f"SE23: matrix must have shape (..., 5, 5), got {M.shape}")
        check_rotation_matrix(M[..., :3, :3], 3, cls.__name__)
        bottom = np.array([[0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]])
        bad = ~(np.abs(M[..., 3:, :] - bottom) <= 1e-9).all(axis=(-2, -1))
        if np.any(bad):
            raise ValueError(f"SE23: last two rows of the matrix at batch index {first_bad_index(bad)} are not "
                             "(0, 0, 0, 1, 0), (0, 0, 0, 0, 1)")
        return np.concatenate([M[..., :3, 4], quaternion_from_matrix(M[..., :3, :3]), M[..., :3, 3]], axis=-1)

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:
        return evaluate(_exp, tau)

    def _log(self) -> np.ndarray:
        return as_array(evaluate(_log, self))

    def _compose(self, other: "SE23") -> np.ndarray:
        return evaluate(_compose, self, other)

    def _inverse(self) -> np.ndarray:
        return evaluate(_inverse, self)

    def _act(self, p: np.ndarray) -> np.ndarray:
        return as_array(evaluate(_act, self, p))

    def _act_jacobian(self, p: np.ndarray) -> np.ndarray:
        return as_matrix(evaluate(_act_jacobian, self, p), 3, 9)

    def _rotation_matrix(self) -> np.ndarray:
        return SO3._wrap(self.params[..., 3:7])._rotation_matrix()

    def _matrix(self) -> np.ndarray:
        M = np.zeros(self.shape + (5, 5))
        M[..., :3, :3] = self._rotation_matrix()
        M[..., :3, 3] = self.params[..., 7:]
        M[..., :3, 4] = self.params[..., :3]
        M[..., 3, 3] = 1.0
        M[..., 4, 4] = 1.0
        return M

    def _adjoint(self) -> np.ndarray:
        return as_matrix(evaluate(_adjoint, self), 9, 9)

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:
        """The 5x5 algebra matrix [[θ^, ν, ρ], [0, 0, 0], [0, 0, 0]], as eq. (169)."""
        tau = as_float_array(tau, 9, "tangent vector")
        M = np.zeros(tau.shape[:-1] + (5, 5))
        M[..., :3, :3] = SO3.hat(tau[..., 6:])
        M[..., :3, 3] = tau[..., 3:6]
        M[..., :3, 4] = tau[..., :3]
        return M

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        return np.concatenate([m[..., :3, 4], m[..., :3, 3], SO3.vee(m[..., :3, :3])], axis=-1)

    _jr_kernel = staticmethod(_jr)

    @classmethod
    def jr_inv(cls, tau: ArrayLike) -> np.ndarray:
        """Jr⁻¹ = [[J⁻¹, 0, -J⁻¹QρJ⁻¹], [0, J⁻¹, -J⁻¹QνJ⁻¹], [0, 0, J⁻¹]] with J = Jr(θ), eq. (179b) per block."""
        parts = as_array(evaluate(_jr_inv_parts, as_float_array(tau, 9, "tangent vector")))
        lead = parts.shape[:-1]
        Ji = parts[..., :9].reshape(lead + (3, 3))
        Qr = parts[..., 9:18].reshape(lead + (3, 3))
        Qn = parts[..., 18:].reshape(lead + (3, 3))
        out = np.zeros(lead + (9, 9))
        for i in range(3):
            out[..., 3 * i:3 * i + 3, 3 * i:3 * i + 3] = Ji
        out[..., :3, 6:] = -(Ji @ Qr @ Ji)
        out[..., 3:6, 6:] = -(Ji @ Qn @ Ji)
        return out

    # ----------------------------------------------------------------------------------------------------------
    # Parts
    # ----------------------------------------------------------------------------------------------------------
    @classmethod
    def from_parts(cls, R: SO3, t: ArrayLike, v: ArrayLike) -> "SE23":
        """From an SO(3) rotation, a position t (..., 3) and a velocity v (..., 3) in the parent frame; they
        broadcast."""
        if not isinstance(R, SO3):
            raise TypeError(f"R must be an SO3, got {type(R).__name__}")
        t = as_float_array(t, 3, "translation")
        v = as_float_array(v, 3, "velocity")
        check_finite(t, "from_parts: translation", cls)
        check_finite(v, "from_parts: velocity", cls)
        shape = np.broadcast_shapes(R.shape, t.shape[:-1], v.shape[:-1])
        parts = [np.broadcast_to(a, shape + a.shape[-1:]) for a in (t, R.params, v)]
        return cls._wrap(np.concatenate(parts, axis=-1))

    @property
    def rotation(self) -> SO3:
        """The orientation, an SO3 of the same batch shape."""
        return SO3._wrap(np.array(self.params[..., 3:7]))

    @property
    def translation(self) -> np.ndarray:
        """The position t (..., 3), in the parent frame."""
        return np.array(self.params[..., :3])

    @property
    def velocity(self) -> np.ndarray:
        """The velocity v (..., 3), in the parent frame."""
        return np.array(self.params[..., 7:])

    def quaternion(self) -> np.ndarray:
        """The orientation's unit quaternion (..., 4) in ROS order (x, y, z, w)."""
        return np.array(self.params[..., 3:7])

    @property
    def angle(self) -> np.ndarray:
        """Rotation angle in [0, π], shape ``X.shape``."""
        return self.rotation.angle

    def _isclose(self, other: "SE23", rtol: float, atol: float) -> np.ndarray:
        """Rotation and position as for SE(3), and the velocity like the position."""
        ok = super()._isclose(other, rtol, atol)
        va, vb = self.velocity, other.velocity
        gap = np.linalg.norm(vb - va, axis=-1)
        return ok & (gap <= atol + rtol * np.maximum(np.linalg.norm(va, axis=-1), np.linalg.norm(vb, axis=-1)))


SE23._exp_kernel = staticmethod(_exp)  # type: ignore[attr-defined]
SE23._log_kernel = staticmethod(_log)  # type: ignore[attr-defined]
