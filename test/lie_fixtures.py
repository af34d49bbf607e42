"""Shared helpers for the Lie-library tests.

Provides, per group under test, generators for identity, near-identity and random elements and tangent vectors, a
parameter-level element comparison that does not depend on the library's own maps, and a Richardson-extrapolated
central finite-difference Jacobian on manifolds (paper eq. (41a)).

Importing this module registers the hypothesis profile ``ci`` (derandomised) and loads it when the ``CI``
environment variable is set, so property tests are reproducible on CI and exploratory locally.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from hypothesis import settings

from lie_estimation import SE2, SE3, SE23, SO2, SO3, Bundle, Rn

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

#: Tolerance for algebraic identities (issue requirement).
TOL = 1e-10
#: Tolerance for analytic-vs-numerical Jacobians (issue requirement).
JAC_TOL = 1e-10
#: Norm of the tangent used to build near-identity elements.
NEAR = 1e-8
#: Rotation angles above this are treated as "at the cut locus" for tests whose numerics need a unique Log.
SAFE_ANGLE = np.pi - 0.05


@dataclass(frozen=True)
class GroupCase:
    """Description of one group under test, independent of the library's own introspection.

    ``rot_blocks``: tangent slices that are rotation vectors (their norm is an angle, bounded by pi for a unique
    Log). ``quat_blocks``: parameter slices holding a unit quaternion (compared up to sign). ``components`` is
    non-empty for bundles; ``dim`` is ``None`` when the manifold has no group action on points. ``cls`` is the
    library class (``Bundle.of(...)`` for bundles); elements of bundles are nevertheless built from their
    components, so the Bundle(values) constructor is exercised and Exp has a block-wise reference.
    """

    name: str
    kind: str  # "SO", "SE", "SE23" (extended pose: a 5x5 matrix acting on (p, 0, 1)), "Rn" or "Bundle"
    dof: int
    dim: int | None
    n_params: int
    cls: Any = None
    rot_blocks: tuple[slice, ...] = ()
    quat_blocks: tuple[slice, ...] = ()
    components: tuple["GroupCase", ...] = field(default=())

    @property
    def is_bundle(self) -> bool:
        return self.kind == "Bundle"

    def __repr__(self) -> str:  # keeps pytest ids readable
        return self.name

    # ----- construction -------------------------------------------------------------------------------------
    def identity(self, shape: tuple[int, ...] = ()) -> Any:
        """Identity element of batch shape ``shape``."""
        if self.is_bundle:
            return Bundle(*(c.identity(shape) for c in self.components))
        return self.cls.identity(shape)

    def random(self, rng: np.random.Generator, shape: tuple[int, ...] = ()) -> Any:
        """Random element drawn by the library's own sampler."""
        if self.is_bundle:
            return Bundle(*(c.random(rng, shape) for c in self.components))
        return self.cls.random(rng=rng, shape=shape)

    def exp(self, tau: np.ndarray) -> Any:
        """Exp of a tangent array (..., dof); for bundles block-wise, eq. (85)."""
        tau = np.asarray(tau, dtype=float)
        if self.is_bundle:
            return Bundle(*(c.exp(tau[..., s]) for c, s in zip(self.components, self.component_slices())))
        return self.cls.exp(tau)

    def from_params(self, params: np.ndarray) -> Any:
        """Element from a parameter array laid out as :meth:`params`."""
        params = np.asarray(params, dtype=float)
        if self.is_bundle:
            return Bundle(*(c.from_params(params[..., s]) for c, s in zip(self.components, self.param_slices())))
        return self.cls(params)

    # ----- introspection ------------------------------------------------------------------------------------
    def params(self, x: Any) -> np.ndarray:
        """Parameters of ``x`` (concatenated over components for bundles)."""
        if self.is_bundle:
            parts = bundle_parts(x)
            return np.concatenate([c.params(p) for c, p in zip(self.components, parts)], axis=-1)
        return np.asarray(x.params)

    def component_slices(self) -> list[slice]:
        out, start = [], 0
        for c in self.components:
            out.append(slice(start, start + c.dof))
            start += c.dof
        return out

    def param_slices(self) -> list[slice]:
        out, start = [], 0
        for c in self.components:
            out.append(slice(start, start + c.n_params))
            start += c.n_params
        return out

    def element_at(self, x: Any, idx: tuple[int, ...], batch_shape: tuple[int, ...] | None = None) -> Any:
        """Element ``idx`` of ``x`` after broadcasting ``x`` to ``batch_shape`` (default: its own shape)."""
        p = self.params(x)
        if batch_shape is not None:
            p = np.broadcast_to(p, tuple(batch_shape) + p.shape[-1:])
        return self.from_params(p[tuple(idx)])

    # ----- tangent vectors ----------------------------------------------------------------------------------
    def random_tangent(self, rng: np.random.Generator, shape: tuple[int, ...] = (), kind: str = "random",
                       max_angle: float = 3.0) -> np.ndarray:
        """Tangent vectors of ``kind``: "zero", "tiny" (norm 1e-8), "small" (norm 1e-3, where series/closed-form
        switch-overs lose digits), "random" (rotation angle < max_angle) or "near_pi" (rotation angle pi - 1e-6,
        random translation)."""
        shape = tuple(shape)
        if kind == "zero":
            return np.zeros(shape + (self.dof,))
        if kind in ("tiny", "small"):
            v = rng.standard_normal(shape + (self.dof,))
            return (NEAR if kind == "tiny" else 1e-3) * v / np.linalg.norm(v, axis=-1, keepdims=True)
        if kind not in ("random", "near_pi"):
            raise ValueError(kind)
        v = rng.standard_normal(shape + (self.dof,))
        for s in self.rot_blocks:
            block = v[..., s]
            direction = block / np.linalg.norm(block, axis=-1, keepdims=True)
            if kind == "random":
                angle = rng.uniform(0.05, max_angle, size=shape + (1,))
            else:
                angle = np.full(shape + (1,), np.pi - 1e-6)
            if block.shape[-1] == 1:
                direction = np.sign(block)
            v[..., s] = direction * angle
        return v

    def rotation_angles(self, tau: np.ndarray) -> np.ndarray:
        """Rotation angle of every rotation block of ``tau`` (..., n_blocks); empty for pure translations."""
        tau = np.asarray(tau)
        if not self.rot_blocks:
            return np.zeros(tau.shape[:-1] + (0,))
        return np.stack([np.linalg.norm(tau[..., s], axis=-1) for s in self.rot_blocks], axis=-1)

    def elements(self, kind: str, rng: np.random.Generator, shape: tuple[int, ...] = ()) -> Any:
        """Element of ``kind``: "identity", "near_identity" (Exp of a 1e-8 tangent), "small" (Exp of a 1e-3
        tangent) or "random"."""
        if kind == "identity":
            return self.identity(shape)
        if kind == "near_identity":
            return self.exp(self.random_tangent(rng, shape, "tiny"))
        if kind == "small":
            return self.exp(self.random_tangent(rng, shape, "small"))
        if kind == "random":
            return self.random(rng, shape)
        raise ValueError(kind)

    def random_safe(self, rng: np.random.Generator, shape: tuple[int, ...] = (), max_angle: float = SAFE_ANGLE - 0.2
                    ) -> Any:
        """Random element with rotation angles below ``max_angle``, so that Log (and finite differences of it) stay
        on one branch. Two such elements with max_angle < pi/2 have a relative rotation below pi as well."""
        return self.exp(self.random_tangent(rng, shape, "random", max_angle=max_angle))


def bundle_parts(x: Any) -> tuple[Any, ...]:
    """Component values of a bundle value."""
    return tuple(x.elements)


R1 = Rn.of(1)
R2 = Rn.of(2)
R3 = Rn.of(3)

CASE_SO2 = GroupCase("SO2", "SO", dof=1, dim=2, n_params=2, cls=SO2, rot_blocks=(slice(0, 1),))
CASE_SE2 = GroupCase("SE2", "SE", dof=3, dim=2, n_params=4, cls=SE2, rot_blocks=(slice(2, 3),))
CASE_SO3 = GroupCase("SO3", "SO", dof=3, dim=3, n_params=4, cls=SO3, rot_blocks=(slice(0, 3),),
                     quat_blocks=(slice(0, 4),))
CASE_SE3 = GroupCase("SE3", "SE", dof=6, dim=3, n_params=7, cls=SE3, rot_blocks=(slice(3, 6),),
                     quat_blocks=(slice(3, 7),))
CASE_SE23 = GroupCase("SE23", "SE23", dof=9, dim=3, n_params=10, cls=SE23, rot_blocks=(slice(6, 9),),
                      quat_blocks=(slice(3, 7),))
CASE_R3 = GroupCase("R3", "Rn", dof=3, dim=3, n_params=3, cls=R3)
CASE_R1 = GroupCase("R1", "Rn", dof=1, dim=1, n_params=1, cls=R1)
CASE_R2 = GroupCase("R2", "Rn", dof=2, dim=2, n_params=2, cls=R2)


def _bundle_case(name: str, *components: GroupCase) -> GroupCase:
    rot, quat, t0, p0 = [], [], 0, 0
    for c in components:
        rot += [slice(s.start + t0, s.stop + t0) for s in c.rot_blocks]
        quat += [slice(s.start + p0, s.stop + p0) for s in c.quat_blocks]
        t0 += c.dof
        p0 += c.n_params
    return GroupCase(name, "Bundle", dof=t0, dim=None, n_params=p0, cls=Bundle.of(*(c.cls for c in components)),
                     rot_blocks=tuple(rot),
                     quat_blocks=tuple(quat), components=tuple(components))


CASE_B_SE2_R2 = _bundle_case("Bundle(SE2,R2)", CASE_SE2, CASE_R2)
CASE_B_SE3_SO3 = _bundle_case("Bundle(SE3,SO3)", CASE_SE3, CASE_SO3)

#: Single groups (with from_matrix and a group action on points).
MATRIX_CASES = [CASE_SO2, CASE_SE2, CASE_SO3, CASE_SE3, CASE_SE23, CASE_R3, CASE_R1]
#: Bundles of paper section IV.
BUNDLE_CASES = [CASE_B_SE2_R2, CASE_B_SE3_SO3]
ALL_CASES = MATRIX_CASES + BUNDLE_CASES
ELEMENT_KINDS = ["identity", "near_identity", "random"]
TANGENT_KINDS = ["zero", "tiny", "small", "random"]


def rng_for(*keys: Any) -> np.random.Generator:
    """Deterministic generator keyed by test parameters (stable across runs, distinct across cases)."""
    seed = 0
    for k in keys:
        for ch in str(k):
            seed = (seed * 131 + ord(ch)) % (2**32)
    return np.random.default_rng(seed)


# ----- comparisons -------------------------------------------------------------------------------------------
def canonical_params(case: GroupCase, params: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``params`` with each quaternion block sign-flipped to lie in the same hemisphere as ``reference``."""
    params = np.array(params, dtype=float, copy=True)
    for s in case.quat_blocks:
        sign = np.where(np.sum(params[..., s] * reference[..., s], axis=-1, keepdims=True) < 0, -1.0, 1.0)
        params[..., s] = params[..., s] * sign
    return params


def assert_same_element(case: GroupCase, actual: Any, expected: Any, atol: float = TOL, msg: str = "") -> None:
    """Assert two (batched) elements are equal as group elements: parameters equal up to quaternion sign."""
    a = case.params(actual)
    e = case.params(expected)
    assert a.shape == e.shape, f"{case.name} {msg}: params shape {a.shape} != {e.shape}"
    a = canonical_params(case, a, e)
    err = float(np.max(np.abs(a - e))) if a.size else 0.0
    assert err <= atol, f"{case.name} {msg}: max param error {err:.3e} > {atol:.0e}"


def assert_close(actual: Any, expected: Any, atol: float = TOL, msg: str = "") -> None:
    """Element-wise closeness with a message carrying the measured max error."""
    actual = np.asarray(actual, dtype=float)
    expected = np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape, f"{msg}: shape {actual.shape} != {expected.shape}"
    err = float(np.max(np.abs(actual - expected))) if actual.size else 0.0
    assert err <= atol, f"{msg}: max error {err:.3e} > {atol:.0e}"


# ----- numerical differentiation ------------------------------------------------------------------------------
class Vector:
    """Euclidean input/output space: ordinary differences."""

    def __init__(self, n: int) -> None:
        self.dof = n

    @staticmethod
    def plus(x: Any, d: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=float) + d

    @staticmethod
    def minus(a: Any, b: Any) -> np.ndarray:
        return np.asarray(a, dtype=float) - np.asarray(b, dtype=float)


class Manifold:
    """Manifold input/output space: right plus and right minus (eq. (41a))."""

    def __init__(self, dof: int) -> None:
        self.dof = dof

    @staticmethod
    def plus(x: Any, d: np.ndarray) -> Any:
        return x.rplus(d)

    @staticmethod
    def minus(a: Any, b: Any) -> np.ndarray:
        return np.asarray(a.rminus(b))


def numerical_jacobian(f: Callable[[Any], Any], x: Any, space_in: Vector | Manifold, space_out: Vector | Manifold,
                       h: float = 1e-3) -> np.ndarray:
    """Right Jacobian of ``f`` at unbatched ``x``: column i is (f(x ⊕ h e_i) ⊖ f(x ⊕ -h e_i)) / 2h, refined by one
    Richardson step (4 D(h/2) - D(h)) / 3.

    The central quotient is even in h, so its error is a series in h^2 and one extrapolation step leaves O(h^4).
    """

    def central(step: float) -> np.ndarray:
        cols = []
        for i in range(space_in.dof):
            e = np.zeros(space_in.dof)
            e[i] = step
            d = space_out.minus(f(space_in.plus(x, e)), f(space_in.plus(x, -e)))
            cols.append(np.asarray(d, dtype=float).reshape(-1) / (2.0 * step))
        return np.stack(cols, axis=-1)

    return (4.0 * central(h / 2.0) - central(h)) / 3.0


def space_of(case: GroupCase) -> Manifold:
    return Manifold(case.dof)


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series; an independent reference for Exp."""
    a = np.asarray(a, dtype=float)
    norm = max(float(np.max(np.sum(np.abs(a), axis=-1))), 1e-300)
    k = max(0, int(np.ceil(np.log2(norm))) + 1)
    b = a / (2.0**k)
    out = np.broadcast_to(np.eye(a.shape[-1]), a.shape).copy()
    term = out.copy()
    for n in range(1, 30):
        term = term @ b / n
        out = out + term
    for _ in range(k):
        out = out @ out
    return out


def skew(v: Sequence[float]) -> np.ndarray:
    """3x3 cross-product matrix, written independently of the library."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def model_jacobian(model: Any, X: Any, b: Any, eps: float = 1e-6) -> np.ndarray:
    """Central differences of a landmark model's prediction over the state's local perturbations: the H that
    ``model.predict(X, b)`` should return."""
    cols = []
    for i in range(X.DoF):
        d = np.zeros(X.DoF)
        d[i] = eps
        cols.append((model.predict(X + d, b)[0] - model.predict(X + (-d), b)[0]) / (2 * eps))
    return np.stack(cols, axis=-1)
