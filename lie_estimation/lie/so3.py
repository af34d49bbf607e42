"""SO(3): rotations of space, stored as unit quaternions (qx, qy, qz, qw) as in ROS. Paper appendix B."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from .kernels import as_array, as_matrix, block_form, c_cos, c_cot, c_sin, evaluate, sinc_half, sincos_half
from .base import ArrayLike, LieGroup
from .checks import as_float_array, check_finite
from .so2 import check_rotation_matrix, normalize_unit

__all__ = ["SO3"]


def half_angle(m, wx, wy, wz):
    """θ = |w|, sin(θ/2), cos(θ/2): the only transcendental calls most SO(3)/SE(3) kernels need."""
    t = m.sqrt(wx * wx + wy * wy + wz * wz)
    sh, ch = sincos_half(m, t)
    return t, sh, ch


def exp_quaternion(m, wx, wy, wz):
    """Exp(θu) = (u sin(θ/2), cos(θ/2)), eq. (132); sin(θ/2)/θ = ½ sinc(θ/2) keeps it exact near 0."""
    t, sh, ch = half_angle(m, wx, wy, wz)
    k = 0.5 * sinc_half(m, t, sh)
    return k * wx, k * wy, k * wz, ch


def log_half_angle(m, x, y, z, w):
    """Log(q) = 2 v atan2(|v|, w)/|v|, eq. (133), on the cover w >= 0 so that the angle is in [0, π].

    Returns the rotation vector and (θ, sin(θ/2), cos(θ/2)), which for a unit quaternion are |v| and |w|: SE(3)'s
    Log reuses them instead of calling sin and cos again.
    """
    n = m.sqrt(x * x + y * y + z * z)
    aw = m.abs(w)
    t = 2.0 * m.atan2(n, aw)
    # For n == 0 any finite factor will do, since it multiplies v = 0; atan2(n, |w|)/n is accurate for all n > 0.
    k = m.copysign(1.0, w) * t / (n + (n == 0.0))
    return (k * x, k * y, k * z), (t, n, aw)


def log_quaternion(m, x, y, z, w):
    return log_half_angle(m, x, y, z, w)[0]


def quaternion_product(m, x1, y1, z1, w1, x2, y2, z2, w2):
    """Hamilton product q1 q2 in (x, y, z, w) order."""
    return (
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    )


def conjugate(m, x, y, z, w):
    """q* = (-v, w), the inverse of a unit quaternion."""
    return -x, -y, -z, w


def rotate(m, x, y, z, w, px, py, pz):
    """q p q*, eq. (136), as p + w t + v × t with t = 2 v × p (15 multiplications)."""
    tx = 2.0 * (y * pz - z * py)
    ty = 2.0 * (z * px - x * pz)
    tz = 2.0 * (x * py - y * px)
    return (
        px + w * tx + y * tz - z * ty,
        py + w * ty + z * tx - x * tz,
        pz + w * tz + x * ty - y * tx,
    )


def rotation_matrix(m, x, y, z, w):
    """R(q), eq. (138), row-major, written with the unit-norm identity so that R is orthonormal to rounding.

    The factor 2 goes into one operand of each product (scaling by 2 is exact, so the result is bit for bit that
    of 2·(products)), which saves a third of the array operations in a batch.
    """
    x2, y2, z2 = x + x, y + y, z + z
    xx, yy, zz = x * x2, y * y2, z * z2
    xy, xz, yz = x * y2, x * z2, y * z2
    wx, wy, wz = w * x2, w * y2, w * z2
    return (
        1.0 - (yy + zz), xy - wz, xz + wy,
        xy + wz, 1.0 - (xx + zz), yz - wx,
        xz - wy, yz + wx, 1.0 - (xx + yy),
    )


def write_rotation(r: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
    """R(q) into the (3, 3, chunk) block r from the vector part v (3, chunk) and w (chunk,) of q: the products of
    rotation_matrix (x·2y, w·2x, ...), formed by broadcasting in two calls, each entry written into its place."""
    v2 = v + v
    P = v[:, None] * v2[None]  # P[i, j] = v_i·2v_j, bit for bit the kernel's products
    W = w * v2  # 2w·v_i
    for i, j, k in ((0, 1, 2), (1, 0, 2), (2, 0, 1)):
        np.add(P[j, j], P[k, k], out=r[i, i])
        np.subtract(1.0, r[i, i], out=r[i, i])
    for i, j, op, a, b in ((0, 1, np.subtract, P[0, 1], W[2]), (0, 2, np.add, P[0, 2], W[1]),
                           (1, 0, np.add, P[0, 1], W[2]), (1, 2, np.subtract, P[1, 2], W[0]),
                           (2, 0, np.subtract, P[0, 2], W[1]), (2, 1, np.add, P[1, 2], W[0])):
        op(a, b, out=r[i, j])


def matrix_rows(o: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """The (rows·cols, chunk) output block of a block form as a (rows, cols, chunk) view (never a copy)."""
    v = o.view()
    v.shape = (rows, cols, o.shape[-1])  # raises instead of copying, so writes into v always reach the result
    return v


@block_form(rotation_matrix, 9)
def _rotation_block(o, q):
    write_rotation(matrix_rows(o, 3, 3), q[:3], q[3])


def jacobian_terms(m, wx, wy, wz, sign, second):
    """I + sign·[θ]x + second·[θ]x², row-major, with [θ]x² = θθᵀ - θ²I (eqs. 143-146)."""
    t2 = wx * wx + wy * wy + wz * wz
    d = 1.0 - second * t2
    return (
        d + second * wx * wx, second * wx * wy - sign * wz, second * wx * wz + sign * wy,
        second * wx * wy + sign * wz, d + second * wy * wy, second * wy * wz - sign * wx,
        second * wx * wz - sign * wy, second * wy * wz + sign * wx, d + second * wz * wz,
    )


def _jr(m, wx, wy, wz):  # eq. (143)
    t, sh, ch = half_angle(m, wx, wy, wz)
    return jacobian_terms(m, wx, wy, wz, -c_cos(m, t, sh), c_sin(m, t, 2.0 * sh * ch))


def _jr_inv(m, wx, wy, wz):  # eq. (144)
    t, sh, ch = half_angle(m, wx, wy, wz)
    return jacobian_terms(m, wx, wy, wz, 0.5, c_cot(m, t, sh, ch))


def _act_jacobian(m, x, y, z, w, px, py, pz):  # eq. (150): -R [p]x
    r = rotation_matrix(m, x, y, z, w)
    out = []
    for i in range(3):
        r0, r1, r2 = r[3 * i], r[3 * i + 1], r[3 * i + 2]
        # row i of R [p]x is (r1 pz - r2 py, r2 px - r0 pz, r0 py - r1 px)
        out += [-(r1 * pz - r2 * py), -(r2 * px - r0 * pz), -(r0 * py - r1 * px)]
    return tuple(out)


def canonical_quaternion(q: np.ndarray) -> np.ndarray:
    """The one of ±q (..., 4) whose first nonzero component in the order (w, x, y, z) is positive: a unique
    representative of the rotation, for exact comparison and hashing."""
    key = q[..., [3, 0, 1, 2]]
    lead = np.take_along_axis(key, np.argmax(key != 0.0, axis=-1)[..., None], axis=-1)
    return np.where(lead < 0.0, -q, q)


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (x, y, z, w), w >= 0, by Shepperd's branch choice.

    Each of the four candidate formulas divides by the largest of 4w², 4x², 4y², 4z², which keeps the result
    accurate for every rotation (the trace formula alone fails near θ = π).
    """
    r = R
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    cand = np.stack(
        [tr, r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]], axis=-1
    )
    k = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    # w largest
    s = np.sqrt(np.maximum(1.0 + tr, 0.0)) * 2.0
    s_safe = np.where(s > 0, s, 1.0)
    qw = np.stack([(r[..., 2, 1] - r[..., 1, 2]) / s_safe, (r[..., 0, 2] - r[..., 2, 0]) / s_safe,
                   (r[..., 1, 0] - r[..., 0, 1]) / s_safe, 0.25 * s], axis=-1)
    qs = [qw]
    for i, (j, l) in enumerate([(1, 2), (2, 0), (0, 1)]):
        s = np.sqrt(np.maximum(1.0 + r[..., i, i] - r[..., j, j] - r[..., l, l], 0.0)) * 2.0
        s_safe = np.where(s > 0, s, 1.0)
        comp = [None, None, None]
        comp[i] = 0.25 * s
        comp[j] = (r[..., j, i] + r[..., i, j]) / s_safe
        comp[l] = (r[..., l, i] + r[..., i, l]) / s_safe
        wq = (r[..., l, j] - r[..., j, l]) / s_safe
        qs.append(np.stack(comp + [wq], axis=-1))
    for i, qi in enumerate(qs):
        sel = k == i
        q[sel] = qi[sel]
    q *= np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


class SO3(LieGroup):
    """Rotations of space. Parameters: unit quaternion (qx, qy, qz, qw); tangent the rotation vector θu."""

    DoF: ClassVar[int] = 3
    dim: ClassVar[int] = 3
    _nparams: ClassVar[int] = 4
    __slots__ = ()
    _tuple_exp: ClassVar[bool] = True

    @classmethod
    def _normalize(cls, p: np.ndarray) -> np.ndarray:
        return normalize_unit(p, "quaternion", cls.__name__)

    @classmethod
    def _canonical(cls, p: np.ndarray) -> np.ndarray:
        return canonical_quaternion(p)

    @classmethod
    def _identity_params(cls) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, 1.0])

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        q = rng.standard_normal(shape + (4,))
        return q / np.linalg.norm(q, axis=-1, keepdims=True)

    @classmethod
    def _from_matrix_params(cls, M: np.ndarray) -> np.ndarray:
        check_rotation_matrix(M, 3, cls.__name__)
        return quaternion_from_matrix(M)

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:
        return evaluate(exp_quaternion, tau)

    def _log(self) -> np.ndarray:
        return as_array(evaluate(log_quaternion, self))

    def _compose(self, other: "SO3") -> np.ndarray:
        return evaluate(quaternion_product, self, other)

    def _inverse(self) -> np.ndarray:
        return evaluate(conjugate, self)

    def _act(self, p: np.ndarray) -> np.ndarray:
        return as_array(evaluate(rotate, self, p))

    def _act_jacobian(self, p: np.ndarray) -> np.ndarray:
        return as_matrix(evaluate(_act_jacobian, self, p), 3, 3)

    def _rotation_matrix(self) -> np.ndarray:
        return as_matrix(evaluate(rotation_matrix, self), 3, 3)

    _matrix = _rotation_matrix
    _adjoint = _rotation_matrix  # eq. (139)

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:
        """[θ]x, eq. (13)."""
        w = as_float_array(tau, 3, "tangent vector")
        z = np.zeros(w.shape[:-1])
        x, y, zz = w[..., 0], w[..., 1], w[..., 2]
        return np.stack([np.stack([z, -zz, y], -1), np.stack([zz, z, -x], -1), np.stack([-y, x, z], -1)], -2)

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        return np.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], axis=-1)

    _jr_kernel = staticmethod(_jr)  # eq. (163) / (143)
    _jr_inv_kernel = staticmethod(_jr_inv)

    @classmethod
    def from_quaternion(cls, xyzw: ArrayLike) -> "SO3":
        """From quaternions (..., 4) in ROS order (x, y, z, w); validated like the constructor."""
        return cls(xyzw)

    @classmethod
    def from_rpy(cls, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> "SO3":
        """R = Rz(yaw)·Ry(pitch)·Rx(roll), the fixed-axis roll-pitch-yaw of tf2 and REP-103."""
        r, p, y = np.broadcast_arrays(*(0.5 * np.asarray(v, dtype=np.float64) for v in (roll, pitch, yaw)))
        for v, name in ((r, "roll"), (p, "pitch"), (y, "yaw")):
            check_finite(v[..., None], f"from_rpy: {name}", cls)
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        q = np.stack(
            [
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
                cr * cp * cy + sr * sp * sy,
            ],
            axis=-1,
        )
        return cls._wrap(q)

    def to_rpy(self) -> np.ndarray:
        """(roll, pitch, yaw) with R = Rz(yaw)·Ry(pitch)·Rx(roll), pitch in [-π/2, π/2]; shape (..., 3)."""
        x, y, z, w = np.moveaxis(self.params, -1, 0)
        roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return np.stack([roll, pitch, yaw], axis=-1)

    def quaternion(self) -> np.ndarray:
        """The unit quaternion (..., 4) in ROS order (x, y, z, w)."""
        return np.array(self.params)

    @property
    def rotation(self) -> "SO3":
        return self

    @property
    def angle(self) -> np.ndarray:
        """Rotation angle in [0, π], shape ``X.shape``."""
        return np.linalg.norm(self._log(), axis=-1)
