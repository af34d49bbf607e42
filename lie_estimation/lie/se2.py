"""SE(2): planar rigid motions, stored as (x, y, cos θ, sin θ); tangent (ρx, ρy, θ). Paper appendix C."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from .kernels import SCALAR, VECTOR, as_array, as_matrix, block_form, c_sin, evaluate
from .base import ArrayLike, LieGroup
from .checks import as_float_array, check_finite, check_last_row
from .rigid_motion import RigidMotion
from .so2 import SO2, check_rotation_matrix, normalize_unit

__all__ = ["SE2"]


def _ratio_series(x, v):
    return 0.5


def _ratio_direct(x, v):
    return v / x


def _trig(m, th):
    """cos θ, sin θ, A = sin θ/θ and D = (1 - cos θ)/θ² (eqs. 158, 163), all from v = tan(θ/2).

    One vectorised tan replaces a sin/cos pair; A = 2(v/θ)/(1+v²) and D = 2(v/θ)²/(1+v²) keep full relative
    accuracy down to θ → 0, where only θ = 0 itself needs the limit v/θ = 1/2.
    """
    v = m.tan(0.5 * th)
    v2 = v * v
    d = 1.0 + v2
    if m is SCALAR:  # the hot path of every SE2 filter step: the guard inline, without its two calls
        r = v / th if th != 0.0 else 0.5
    else:
        r = m.guard(th, th == 0.0, _ratio_series, _ratio_direct, v)
    return (1.0 - v2) / d, 2.0 * v / d, 2.0 * r / d, 2.0 * r * r / d


def _exp(m, rx, ry, th):  # eqs. (156, 158); B = (1 - cos θ)/θ = θ D
    c, s, A, D = _trig(m, th)
    B = th * D
    return A * rx - B * ry, B * rx + A * ry, c, s


def _half_cot_series(x, th, c, s):  # (θ/2) cot(θ/2) = 1 - θ²/12 - θ⁴/720 - ...
    x2 = x * x
    return 1.0 - x2 * (1.0 / 12.0 + x2 / 720.0)


def _half_cot_direct(x, th, c, s):
    # cot(θ/2) = (1 + cos θ)/sin θ = sin θ/(1 - cos θ): each form is free of cancellation on its own half circle.
    # Both run in the batch path, so the unused one is kept finite at θ = π (s = 0).
    if c >= 0.0:
        return 0.5 * th * ((1.0 + c) / s)
    return 0.5 * th * (s / (1.0 - c))


def _half_cot_direct_vector(x, th, c, s):
    return 0.5 * th * np.where(c >= 0.0, (1.0 + c) / (s + (s == 0.0)), s / (1.0 - c))


def _half_cot(m, th, c, s):
    """a = (θ/2) cot(θ/2) from θ, cos θ, sin θ without trigonometric calls."""
    t = m.abs(th)
    direct = _half_cot_direct_vector if m is VECTOR else _half_cot_direct
    return m.guard(t, t < 1e-4, _half_cot_series, direct, th, c, s)


def _log(m, x, y, c, s):  # eq. (157); V⁻¹ = [[a, θ/2], [-θ/2, a]] with a = (θ/2) cot(θ/2)
    th = m.atan2(s, c)
    h = 0.5 * th
    a = _half_cot(m, th, c, s)
    return a * x + h * y, -h * x + a * y, th


def _compose(m, x1, y1, c1, s1, x2, y2, c2, s2):  # eq. (155)
    return x1 + c1 * x2 - s1 * y2, y1 + s1 * x2 + c1 * y2, c1 * c2 - s1 * s2, s1 * c2 + c1 * s2


@block_form(_compose, 4)
def _compose_block(o, a, b):
    # Both halves of eq. (155) are c1·v + s1·v⊥ with v⊥ = (-v_y, v_x): v = t2 (plus t1) and v = (c2, s2). So a few
    # ufunc calls cover all four rows, adding in the component kernel's order (the tests hold them to the same bits).
    np.multiply(a[2], b, out=o)
    t = a[3] * b
    o[0] += a[0]
    o[0::2] -= t[1::2]
    t[0] += a[1]
    o[1::2] += t[0::2]


def _inverse(m, x, y, c, s):  # eq. (154)
    return -(c * x + s * y), s * x - c * y, c, -s


def _act(m, x, y, c, s, px, py):  # eq. (165)
    return x + c * px - s * py, y + s * px + c * py


def _act_jacobian(m, x, y, c, s, px, py):  # eq. (166): [R, R [1]x p]
    return c, -s, -(s * px + c * py), s, c, c * px - s * py


def _act_jacobians(m, x, y, c, s, px, py):
    """X·p and J_X of eq. (166) in one call, the same numbers as _act and _act_jacobian (each landmark update
    needs both, and a kernel call costs about as much as the arithmetic)."""
    return x + c * px - s * py, y + s * px + c * py, c, -s, -(s * px + c * py), s, c, c * px - s * py


def _adjoint(m, x, y, c, s):  # eq. (159)
    return c, -s, y, s, c, -x, 0.0, 0.0, 1.0


def _inverse_adjoint(m, x, y, c, s):  # Ad_X⁻¹ = Ad_{X⁻¹} (eq. 33): eq. (154) substituted into (159)
    return c, s, s * x - c * y, -s, c, c * x + s * y, 0.0, 0.0, 1.0


def _jr_parts(m, rx, ry, th):
    """Entries of Jr, eq. (163): [[A, B, ρx C - ρy D], [-B, A, ρx D + ρy C], [0, 0, 1]], C = (θ - sin θ)/θ²."""
    c, s, A, D = _trig(m, th)
    t = m.abs(th)
    C = th * c_sin(m, t, t * A)
    return A, th * D, rx * C - ry * D, rx * D + ry * C, c, s


def _jr(m, rx, ry, th):
    A, B, e1, e2, _, _ = _jr_parts(m, rx, ry, th)
    return A, B, e1, -B, A, e2, 0.0, 0.0, 1.0


def _jr_inv(m, rx, ry, th):
    # Jr = [[M, e], [0, 1]] with M = [[A, B], [-B, A]]; M⁻¹ = [[a, -θ/2], [θ/2, a]], a = (θ/2) cot(θ/2).
    A, B, e1, e2, c, s = _jr_parts(m, rx, ry, th)
    h = 0.5 * th
    a = _half_cot(m, th, c, s)
    return a, -h, -(a * e1 - h * e2), h, a, -(h * e1 + a * e2), 0.0, 0.0, 1.0


def _rplus_jacobians(m, x, y, c0, s0, u0, u1, u2):
    """X ⊕ u with its Jacobians Ad_{Exp(u)}⁻¹ and Jr(u) (eqs. 80-81), sharing one evaluation of the trig terms.

    Returns the 4 parameters of X∘Exp(u), then both 3x3 Jacobians row-major: the same numbers as the separate
    kernels, which it calls, at about half the cost (the hot path of every ESKF prediction).
    """
    c, s, A, D = _trig(m, u2)
    B = u2 * D
    t = m.abs(u2)
    C = u2 * c_sin(m, t, t * A)
    ex, ey = A * u0 - B * u1, B * u0 + A * u1
    return (*_compose(m, x, y, c0, s0, ex, ey, c, s), *_inverse_adjoint(m, ex, ey, c, s),
            A, B, u0 * C - u1 * D, -B, A, u0 * D + u1 * C, 0.0, 0.0, 1.0)


class SE2(RigidMotion, LieGroup):
    """Rigid motions of the plane. Parameters (x, y, cos θ, sin θ); tangent (ρx, ρy, θ)."""

    DoF: ClassVar[int] = 3
    dim: ClassVar[int] = 2
    _nparams: ClassVar[int] = 4
    __slots__ = ()
    _tuple_exp: ClassVar[bool] = True
    _rotation_group: ClassVar[type] = SO2  # rotation, translation, from_rotation_translation: RigidMotion's

    @classmethod
    def _normalize(cls, p: np.ndarray) -> np.ndarray:
        normalize_unit(p[..., 2:], "(cos, sin)", cls.__name__)
        return p

    @classmethod
    def _identity_params(cls) -> np.ndarray:
        return np.array([0.0, 0.0, 1.0, 0.0])

    @classmethod
    def _random_params(cls, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        th = rng.uniform(-np.pi, np.pi, shape)
        return np.stack([*np.moveaxis(rng.standard_normal(shape + (2,)), -1, 0), np.cos(th), np.sin(th)], -1)

    @classmethod
    def _from_matrix_params(cls, M: np.ndarray) -> np.ndarray:
        if M.ndim < 2 or M.shape[-2:] != (3, 3):
            raise ValueError(f"SE2: homogeneous matrix must have shape (..., 3, 3), got {M.shape}")
        check_rotation_matrix(M[..., :2, :2], 2, cls.__name__)
        check_last_row(M, cls.__name__)
        return np.stack([M[..., 0, 2], M[..., 1, 2], M[..., 0, 0], M[..., 1, 0]], axis=-1)

    @classmethod
    def _exp(cls, tau: np.ndarray) -> np.ndarray:
        return evaluate(_exp, tau)

    def _log(self) -> np.ndarray:
        return as_array(evaluate(_log, self))

    def _compose(self, other: "SE2") -> np.ndarray:
        return evaluate(_compose, self, other)

    def _inverse(self) -> np.ndarray:
        return evaluate(_inverse, self)

    def _rplus_jacobians(self, tau: np.ndarray) -> tuple:
        raw = evaluate(_rplus_jacobians, self, tau)
        return (raw[:4], as_matrix(raw[4:13], 3, 3), as_matrix(raw[13:], 3, 3)) if type(raw) is tuple else (
            raw[..., :4], as_matrix(raw[..., 4:13], 3, 3), as_matrix(raw[..., 13:], 3, 3))

    def _act(self, p: np.ndarray) -> np.ndarray:
        return as_array(evaluate(_act, self, p))

    def _act_jacobian(self, p: np.ndarray) -> np.ndarray:
        return as_matrix(evaluate(_act_jacobian, self, p), 2, 3)

    def _rotation_matrix(self) -> np.ndarray:
        return SO2._wrap(self.params[..., 2:])._rotation_matrix()

    def _matrix(self) -> np.ndarray:
        p = self.params
        M = np.zeros(self.shape + (3, 3))
        M[..., :2, :2] = self._rotation_matrix()
        M[..., 0, 2] = p[..., 0]
        M[..., 1, 2] = p[..., 1]
        M[..., 2, 2] = 1.0
        return M

    def _adjoint(self) -> np.ndarray:
        return as_matrix(evaluate(_adjoint, self), 3, 3)

    def _inverse_adjoint(self) -> np.ndarray:
        return as_matrix(evaluate(_inverse_adjoint, self), 3, 3)

    @classmethod
    def hat(cls, tau: ArrayLike) -> np.ndarray:  # eq. (153)
        tau = as_float_array(tau, 3, "tangent vector")
        M = np.zeros(tau.shape[:-1] + (3, 3))
        M[..., 0, 1] = -tau[..., 2]
        M[..., 1, 0] = tau[..., 2]
        M[..., 0, 2] = tau[..., 0]
        M[..., 1, 2] = tau[..., 1]
        return M

    @classmethod
    def vee(cls, m: ArrayLike) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        return np.stack([m[..., 0, 2], m[..., 1, 2], m[..., 1, 0]], axis=-1)

    _jr_kernel = staticmethod(_jr)  # eq. (163) / (143)
    _jr_inv_kernel = staticmethod(_jr_inv)

    @classmethod
    def from_xytheta(cls, x: ArrayLike, y: ArrayLike, theta: ArrayLike) -> "SE2":
        """From position and heading; the three arguments broadcast."""
        x, y, th = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, theta)))
        for v, name in ((x, "x"), (y, "y"), (th, "theta")):
            check_finite(v[..., None], f"from_xytheta: {name}", cls)
        return cls._wrap(np.stack([x, y, np.cos(th), np.sin(th)], axis=-1))

    @property
    def angle(self) -> np.ndarray:
        """Heading θ in (-π, π], shape ``X.shape``."""
        return np.arctan2(self.params[..., 3], self.params[..., 2])


# The component kernels of Exp and Log, for other back ends (_math.evaluate_portable); assigned here because inside
# the class body the names _exp and _log are the methods.
SE2._exp_kernel = staticmethod(_exp)  # type: ignore[attr-defined]
SE2._log_kernel = staticmethod(_log)  # type: ignore[attr-defined]
