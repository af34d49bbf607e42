"""Algebraic identities of the micro Lie theory paper and of manif's test suite, checked to 1e-10 on identity,
near-identity (1e-8) and random elements of every group, plus constructors, accessors, operators and immutability.

Where possible the expected value is computed independently of the library (matrix exponential, hand-built
rotation matrices, quaternion formulas) rather than from another library call.
"""

from __future__ import annotations

import numpy as np
import pytest

from lie_fixtures import (
    ALL_CASES,
    BUNDLE_CASES,
    CASE_SE3,
    CASE_SE23,
    CASE_SO2,
    CASE_SO3,
    ELEMENT_KINDS,
    MATRIX_CASES,
    TANGENT_KINDS,
    TOL,
    GroupCase,
    assert_close,
    assert_same_element,
    bundle_parts,
    expm,
    rng_for,
    skew,
)
from lie_estimation import SE2, SE3, SE23, SO2, SO3, Bundle, Rn

all_cases = pytest.mark.parametrize("case", ALL_CASES, ids=lambda c: c.name)
matrix_cases = pytest.mark.parametrize("case", MATRIX_CASES, ids=lambda c: c.name)
element_kinds = pytest.mark.parametrize("kind", ELEMENT_KINDS)
tangent_kinds = pytest.mark.parametrize("tkind", TANGENT_KINDS)
#: (kind of X, kind of Y) for two-element identities; each kind meets a random partner from both sides.
PAIRS = [("identity", "random"), ("near_identity", "random"), ("random", "random"), ("random", "near_identity"),
         ("random", "identity"), ("near_identity", "near_identity")]
pair_kinds = pytest.mark.parametrize("kx,ky", PAIRS)


def _pair(case: GroupCase, kx: str, ky: str, *key: object) -> tuple:
    rng = rng_for(case.name, kx, ky, *key)
    return case.elements(kx, rng), case.elements(ky, rng)


def _zero(case: GroupCase) -> np.ndarray:
    return np.zeros(case.dof)


# ----- exp / log ----------------------------------------------------------------------------------------------
@all_cases
@element_kinds
def test_exp_of_log_is_identity_map(case: GroupCase, kind: str) -> None:
    x = case.elements(kind, rng_for(case.name, kind, "explog"))
    assert_same_element(case, case.exp(x.log()), x, msg="Exp(Log X)")


@all_cases
@tangent_kinds
def test_log_of_exp_is_identity_map(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "logexp"), (), tkind)
    assert_close(case.exp(tau).log(), tau, msg=f"{case.name} Log(Exp tau)")


@all_cases
@tangent_kinds
def test_exp_tau_times_exp_minus_tau_is_identity(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "expneg"), (), tkind)
    assert_same_element(case, case.exp(tau).compose(case.exp(-tau)), case.identity(), msg="Exp(t)Exp(-t)")


@all_cases
@tangent_kinds
def test_exp_matches_matrix_exponential_of_hat(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "expm"), (), tkind)
    m = np.asarray(case.cls.exp(tau).matrix())
    assert_close(m, expm(np.asarray(case.cls.hat(tau))), msg=f"{case.name} Exp(tau).matrix() vs expm(hat tau)")


def test_rn_matrix_is_homogeneous_translation() -> None:
    tau = np.array([0.5, -2.0, 3.0])
    expected = np.eye(4)
    expected[:3, 3] = tau
    assert_close(Rn.of(3).exp(tau).matrix(), expected, msg="R3 matrix")
    assert_close(Rn.of(3).exp(tau).params, tau, msg="R3 Exp is the identity map")


def test_so3_exp_quaternion_convention() -> None:
    # Rotation by a about z is q = (0, 0, sin(a/2), cos(a/2)) in (qx, qy, qz, qw) order.
    a = 0.7
    q = np.asarray(SO3.exp(np.array([0.0, 0.0, a])).params)
    assert_close(q * np.sign(q[3]), [0.0, 0.0, np.sin(a / 2), np.cos(a / 2)], msg="SO3 Exp quaternion")


def test_so2_exp_parameters() -> None:
    a = -2.1
    assert_close(SO2.exp(np.array([a])).params, [np.cos(a), np.sin(a)], msg="SO2 Exp params")


# ----- inverse / identity / composition -------------------------------------------------------------------------
@all_cases
@element_kinds
def test_compose_with_inverse_is_identity(case: GroupCase, kind: str) -> None:
    x = case.elements(kind, rng_for(case.name, kind, "inv"))
    e = case.identity()
    assert_same_element(case, x.compose(x.inverse()), e, msg="X X^-1")
    assert_same_element(case, x.inverse().compose(x), e, msg="X^-1 X")
    assert_same_element(case, x.inverse().inverse(), x, msg="(X^-1)^-1")


@all_cases
@element_kinds
def test_identity_is_neutral(case: GroupCase, kind: str) -> None:
    x = case.elements(kind, rng_for(case.name, kind, "neutral"))
    e = case.identity()
    assert_same_element(case, e.compose(x), x, msg="E X")
    assert_same_element(case, x.compose(e), x, msg="X E")
    assert_same_element(case, e.inverse(), e, msg="E^-1")
    assert_close(e.log(), _zero(case), msg=f"{case.name} Log(E)")


@all_cases
def test_compose_is_associative(case: GroupCase) -> None:
    rng = rng_for(case.name, "assoc")
    x, y, z = (case.random(rng) for _ in range(3))
    assert_same_element(case, x.compose(y).compose(z), x.compose(y.compose(z)), msg="(XY)Z vs X(YZ)")


@all_cases
@pair_kinds
def test_between_is_inverse_then_compose(case: GroupCase, kx: str, ky: str) -> None:
    x, y = _pair(case, kx, ky, "between")
    assert_same_element(case, x.between(y), x.inverse().compose(y), msg="between")


# ----- adjoint --------------------------------------------------------------------------------------------------
@all_cases
@pair_kinds
def test_adjoint_is_homomorphism(case: GroupCase, kx: str, ky: str) -> None:
    x, y = _pair(case, kx, ky, "adhom")
    assert_close(np.asarray(x.adjoint()) @ np.asarray(y.adjoint()), x.compose(y).adjoint(),
                 msg=f"{case.name} Ad(X)Ad(Y) vs Ad(XY)")


@all_cases
@element_kinds
def test_adjoint_of_inverse_is_inverse_of_adjoint(case: GroupCase, kind: str) -> None:
    x = case.elements(kind, rng_for(case.name, kind, "adinv"))
    ad = np.asarray(x.adjoint())
    assert ad.shape == (case.dof, case.dof)
    assert_close(x.inverse().adjoint(), np.linalg.inv(ad), msg=f"{case.name} Ad(X^-1) vs Ad(X)^-1")


@all_cases
@element_kinds
def test_adjoint_matches_conjugation_of_hat(case: GroupCase, kind: str) -> None:
    # Paper eq. (30): (Ad_X tau)^ = X tau^ X^-1, computed with the matrix representation.
    rng = rng_for(case.name, kind, "adconj")
    x = case.elements(kind, rng)
    tau = case.random_tangent(rng)
    lhs = np.asarray(case.cls.hat(np.asarray(x.adjoint()) @ tau))
    m = np.asarray(x.matrix())
    assert_close(lhs, m @ np.asarray(case.cls.hat(tau)) @ np.linalg.inv(m), msg=f"{case.name} (Ad tau)^")


@all_cases
@element_kinds
@tangent_kinds
def test_right_plus_equals_adjoint_left_plus(case: GroupCase, kind: str, tkind: str) -> None:
    rng = rng_for(case.name, kind, tkind, "plusad")
    x = case.elements(kind, rng)
    tau = case.random_tangent(rng, (), tkind)
    assert_same_element(case, x.rplus(tau), x.lplus(np.asarray(x.adjoint()) @ tau), msg="X+tau vs (Ad tau)+X")


# ----- plus / minus -----------------------------------------------------------------------------------------------
@all_cases
@element_kinds
@tangent_kinds
def test_plus_definitions(case: GroupCase, kind: str, tkind: str) -> None:
    rng = rng_for(case.name, kind, tkind, "plusdef")
    x = case.elements(kind, rng)
    tau = case.random_tangent(rng, (), tkind)
    assert_same_element(case, x.rplus(tau), x.compose(case.exp(tau)), msg="rplus = X Exp(tau)")
    assert_same_element(case, x.lplus(tau), case.exp(tau).compose(x), msg="lplus = Exp(tau) X")


@all_cases
@pair_kinds
def test_minus_definitions(case: GroupCase, kx: str, ky: str) -> None:
    x, y = _pair(case, kx, ky, "minusdef")
    assert_close(x.rminus(y), y.inverse().compose(x).log(), msg=f"{case.name} rminus = Log(Y^-1 X)")
    assert_close(x.lminus(y), x.compose(y.inverse()).log(), msg=f"{case.name} lminus = Log(X Y^-1)")


@all_cases
@pair_kinds
def test_plus_of_minus_recovers(case: GroupCase, kx: str, ky: str) -> None:
    x, y = _pair(case, kx, ky, "plusminus")
    assert_same_element(case, x.rplus(y.rminus(x)), y, msg="X + (Y - X)")
    assert_same_element(case, x.lplus(y.lminus(x)), y, msg="(Y -l X) +l X")


@all_cases
@element_kinds
def test_self_minus_is_zero(case: GroupCase, kind: str) -> None:
    x = case.elements(kind, rng_for(case.name, kind, "selfminus"))
    assert_close(x.rminus(x), _zero(case), msg=f"{case.name} X - X")
    assert_close(x.lminus(x), _zero(case), msg=f"{case.name} X -l X")


@all_cases
@element_kinds
@tangent_kinds
def test_minus_of_plus_recovers_tangent(case: GroupCase, kind: str, tkind: str) -> None:
    rng = rng_for(case.name, kind, tkind, "minusplus")
    x = case.elements(kind, rng)
    tau = case.random_tangent(rng, (), tkind)
    assert_close(x.rplus(tau).rminus(x), tau, msg=f"{case.name} (X + tau) - X")
    assert_close(x.lplus(tau).lminus(x), tau, msg=f"{case.name} (tau +l X) -l X")


# ----- interpolation ----------------------------------------------------------------------------------------------
@all_cases
@pair_kinds
def test_interpolate_endpoints_and_midpoint(case: GroupCase, kx: str, ky: str) -> None:
    x, y = _pair(case, kx, ky, "interp")
    assert_same_element(case, x.interpolate(y, 0.0), x, msg="interpolate t=0")
    assert_same_element(case, x.interpolate(y, 1.0), y, msg="interpolate t=1")
    mid = x.interpolate(y, 0.5)
    assert_same_element(case, mid, y.interpolate(x, 0.5), msg="midpoint symmetric")
    assert_close(mid.rminus(x), y.rminus(mid), msg=f"{case.name} midpoint equidistant")


# ----- Jacobian identities (tangent-space class methods) -----------------------------------------------------------
@all_cases
@tangent_kinds
def test_left_jacobian_is_adjoint_times_right(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "jlad"), (), tkind)
    g = case.cls
    assert_close(g.jl(tau), np.asarray(g.exp(tau).adjoint()) @ np.asarray(g.jr(tau)),
                 msg=f"{case.name} Jl vs Ad(Exp tau) Jr")


@all_cases
@tangent_kinds
def test_left_jacobian_is_right_of_negated(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "jlneg"), (), tkind)
    assert_close(case.cls.jl(tau), case.cls.jr(-tau), msg=f"{case.name} Jl(tau) vs Jr(-tau)")
    assert_close(case.cls.jl_inv(tau), case.cls.jr_inv(-tau), msg=f"{case.name} Jl^-1(tau) vs Jr^-1(-tau)")


@all_cases
@tangent_kinds
def test_jacobian_times_its_inverse_is_identity(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "jrinv"), (), tkind)
    g, eye = case.cls, np.eye(case.dof)
    assert_close(np.asarray(g.jr(tau)) @ np.asarray(g.jr_inv(tau)), eye, msg=f"{case.name} Jr Jr^-1")
    assert_close(np.asarray(g.jr_inv(tau)) @ np.asarray(g.jr(tau)), eye, msg=f"{case.name} Jr^-1 Jr")
    assert_close(np.asarray(g.jl(tau)) @ np.asarray(g.jl_inv(tau)), eye, msg=f"{case.name} Jl Jl^-1")


@all_cases
@tangent_kinds
def test_adjoint_of_exp_is_jl_times_jr_inverse(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "adexp"), (), tkind)
    g = case.cls
    assert_close(g.exp(tau).adjoint(), np.asarray(g.jl(tau)) @ np.asarray(g.jr_inv(tau)),
                 msg=f"{case.name} Ad(Exp tau) vs Jl Jr^-1")


@all_cases
def test_jacobians_at_zero_are_identity(case: GroupCase) -> None:
    g, z, eye = case.cls, _zero(case), np.eye(case.dof)
    for name in ("jr", "jl", "jr_inv", "jl_inv"):
        assert_close(getattr(g, name)(z), eye, msg=f"{case.name} {name}(0)")


# ----- hat / vee ----------------------------------------------------------------------------------------------------
@all_cases
@tangent_kinds
def test_hat_vee_round_trip(case: GroupCase, tkind: str) -> None:
    tau = case.random_tangent(rng_for(case.name, tkind, "hatvee"), (), tkind)
    assert_close(case.cls.vee(case.cls.hat(tau)), tau, msg=f"{case.name} vee(hat tau)")


def test_hat_layouts() -> None:
    # The Lie-algebra layouts of appendices A-D, written out by hand.
    assert_close(SO2.hat(np.array([0.3])), [[0.0, -0.3], [0.3, 0.0]], msg="SO2 hat")
    assert_close(SE2.hat(np.array([1.0, 2.0, 0.3])), [[0.0, -0.3, 1.0], [0.3, 0.0, 2.0], [0.0, 0.0, 0.0]],
                 msg="SE2 hat")
    w = np.array([0.1, -0.2, 0.3])
    assert_close(SO3.hat(w), skew(w), msg="SO3 hat")
    se3 = np.zeros((4, 4))
    se3[:3, :3] = skew(w)
    se3[:3, 3] = [1.0, 2.0, 3.0]
    assert_close(SE3.hat(np.concatenate([[1.0, 2.0, 3.0], w])), se3, msg="SE3 hat")
    se23 = np.zeros((5, 5))  # manif's SE_2(3): tangent (ρ, ν, θ), ν in column 3, ρ in column 4
    se23[:3, :3] = skew(w)
    se23[:3, 3] = [4.0, 5.0, 6.0]
    se23[:3, 4] = [1.0, 2.0, 3.0]
    assert_close(SE23.hat(np.concatenate([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], w])), se23, msg="SE23 hat")


# ----- matrix representation and action -----------------------------------------------------------------------------
@matrix_cases
@element_kinds
def test_matrix_round_trip(case: GroupCase, kind: str) -> None:
    x = case.elements(kind, rng_for(case.name, kind, "matrix"))
    assert_same_element(case, case.cls.from_matrix(x.matrix()), x, msg="from_matrix(matrix())")


@all_cases
@pair_kinds
def test_matrix_of_composition_is_product(case: GroupCase, kx: str, ky: str) -> None:
    x, y = _pair(case, kx, ky, "matprod")
    mx, my = np.asarray(x.matrix()), np.asarray(y.matrix())
    assert_close(x.compose(y).matrix(), mx @ my, msg=f"{case.name} M(XY) vs M(X)M(Y)")
    assert_close(x.inverse().matrix(), np.linalg.inv(mx), msg=f"{case.name} M(X^-1) vs M(X)^-1")


@matrix_cases
@element_kinds
def test_matrix_structure(case: GroupCase, kind: str) -> None:
    x = case.elements(kind, rng_for(case.name, kind, "matstruct"))
    m = np.asarray(x.matrix())
    n = case.dim
    if case.kind == "SO":
        assert m.shape == (n, n)
        r = m
    elif case.kind == "SE23":
        assert m.shape == (n + 2, n + 2)
        assert_close(m[n:], np.eye(n + 2)[n:], msg=f"{case.name} last two rows")
        r = m[:n, :n]
    else:
        assert m.shape == (n + 1, n + 1)
        assert_close(m[n], np.eye(n + 1)[n], msg=f"{case.name} last row")
        r = m[:n, :n]
    assert_close(r.T @ r, np.eye(n), msg=f"{case.name} R^T R")
    assert abs(np.linalg.det(r) - 1.0) <= TOL


@matrix_cases
@element_kinds
def test_act_matches_homogeneous_matrix(case: GroupCase, kind: str) -> None:
    rng = rng_for(case.name, kind, "act")
    x = case.elements(kind, rng)
    p = rng.standard_normal((5, case.dim))
    m = np.asarray(x.matrix())
    if case.kind == "SO":
        expected = p @ m.T
    elif case.kind == "SE23":  # points are (p, 0, 1): the velocity column does not act on them
        ph = np.concatenate([p, np.zeros((5, 1)), np.ones((5, 1))], axis=-1)
        expected = (ph @ m.T)[:, : case.dim]
    else:
        ph = np.concatenate([p, np.ones((5, 1))], axis=-1)
        expected = (ph @ m.T)[:, : case.dim]
    assert_close(x.act(p), expected, msg=f"{case.name} act vs matrix")
    assert_close(x.act(p[0]), expected[0], msg=f"{case.name} act single point")


@matrix_cases
def test_act_of_composition(case: GroupCase) -> None:
    rng = rng_for(case.name, "actcompose")
    x, y = case.random(rng), case.random(rng)
    p = rng.standard_normal(case.dim)
    assert_close(x.compose(y).act(p), x.act(y.act(p)), msg=f"{case.name} (XY).p vs X.(Y.p)")


def test_rn_act_translates() -> None:
    t = np.array([1.0, -2.0, 0.5])
    p = np.array([0.25, 4.0, -1.0])
    assert_close(Rn.of(3)(t).act(p), p + t, msg="R3 act")


# ----- operator forms ---------------------------------------------------------------------------------------------
@all_cases
def test_operator_forms(case: GroupCase) -> None:
    rng = rng_for(case.name, "operators")
    x, y = case.random(rng), case.random(rng)
    tau = case.random_tangent(rng)
    assert_same_element(case, x @ y, x.compose(y), msg="X @ Y")
    assert_same_element(case, x + tau, x.rplus(tau), msg="X + tau")
    assert_close(x - y, x.rminus(y), msg=f"{case.name} X - Y")
    if case.dim is not None:
        p = rng.standard_normal(case.dim)
        assert_close(x @ p, x.act(p), msg=f"{case.name} X @ p")
        pts = rng.standard_normal((4, case.dim))
        assert_close(x @ pts, x.act(pts), msg=f"{case.name} X @ points")


# ----- immutability -----------------------------------------------------------------------------------------------
@all_cases
def test_values_are_immutable(case: GroupCase) -> None:
    x = case.random(rng_for(case.name, "immutable"))
    before = case.params(x).copy()
    with pytest.raises(ValueError):
        x.params[..., 0] = 5.0
    with pytest.raises((AttributeError, TypeError)):
        x.params = before
    with pytest.raises((AttributeError, TypeError)):
        x.some_new_attribute = 1
    assert np.array_equal(case.params(x), before)


@all_cases
def test_constructor_copies_its_input(case: GroupCase) -> None:
    source = np.array(case.params(case.random(rng_for(case.name, "copy"))), dtype=float)
    x = case.cls(source)
    kept = case.params(x).copy()
    source[...] = 0.0
    assert np.array_equal(case.params(x), kept), "mutating the constructor argument changed the value"


# ----- constructor validation -------------------------------------------------------------------------------------
_UNIT_BLOCKS = {"SO2": (SO2, slice(0, 2)), "SE2": (SE2, slice(2, 4)), "SO3": (SO3, slice(0, 4)),
                "SE3": (SE3, slice(3, 7)), "SE23": (SE23, slice(3, 7))}
rot_cases = pytest.mark.parametrize("name", list(_UNIT_BLOCKS))


def _unit_params(name: str) -> np.ndarray:
    cls, s = _UNIT_BLOCKS[name]
    p = np.asarray(cls.random(rng=rng_for(name, "validate")).params, dtype=float).copy()
    return p


@rot_cases
def test_nearly_unit_rotation_is_normalised(name: str) -> None:
    cls, s = _UNIT_BLOCKS[name]
    p = _unit_params(name)
    p[s] *= 1.0 + 1e-7
    x = cls(p)
    q = np.asarray(x.params)[s]
    assert abs(np.linalg.norm(q) - 1.0) <= 1e-14, f"{name}: norm {np.linalg.norm(q)!r} not normalised"
    assert_close(q, p[s] / np.linalg.norm(p[s]), atol=1e-14, msg=f"{name} normalised direction")


@rot_cases
@pytest.mark.parametrize("factor", [1.1, 0.9, 0.0])
def test_non_unit_rotation_raises(name: str, factor: float) -> None:
    cls, s = _UNIT_BLOCKS[name]
    p = _unit_params(name)
    p[s] *= factor
    with pytest.raises(ValueError):
        cls(p)


@pytest.mark.parametrize("name", list(_UNIT_BLOCKS) + ["R3"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_parameters_raise(name: str, bad: float) -> None:
    if name == "R3":
        cls, p = Rn.of(3), np.array([1.0, 2.0, 3.0])
    else:
        cls, p = _UNIT_BLOCKS[name][0], _unit_params(name)
    for i in range(p.shape[-1]):
        q = p.copy()
        q[i] = bad
        with pytest.raises(ValueError):
            cls(q)


def test_batched_constructor_validates_every_element() -> None:
    q = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    q[2] = [0.0, 0.0, 0.0, 1.1]
    with pytest.raises(ValueError):
        SO3(q)


def test_wrong_parameter_size_raises() -> None:
    with pytest.raises(ValueError):
        SO3(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError):
        SE2(np.array([0.0, 0.0, 1.0]))


# ----- named constructors and accessors -----------------------------------------------------------------------------
def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a Hamilton unit quaternion (x, y, z, w)."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (0.3, -0.2, 1.1), (-2.5, 1.2, 3.0), (1.0, np.pi / 2 - 1e-9, -0.4)])
def test_from_rpy_matches_rz_ry_rx(rpy: tuple[float, float, float]) -> None:
    roll, pitch, yaw = rpy
    assert_close(SO3.from_rpy(roll, pitch, yaw).matrix(), _rz(yaw) @ _ry(pitch) @ _rx(roll),
                 msg=f"from_rpy{rpy}")


def test_from_rpy_batched() -> None:
    rng = rng_for("rpy", "batch")
    r, p, y = rng.uniform(-3, 3, 4), rng.uniform(-1.5, 1.5, 4), rng.uniform(-3, 3, 4)
    m = np.asarray(SO3.from_rpy(r, p, y).matrix())
    assert m.shape == (4, 3, 3)
    for i in range(4):
        assert_close(m[i], _rz(y[i]) @ _ry(p[i]) @ _rx(r[i]), msg=f"from_rpy batch {i}")


@pytest.mark.parametrize("theta", [0.0, 0.4, -1.3, 3.0, -3.1])
def test_from_xytheta(theta: float) -> None:
    x = SE2.from_xytheta(1.5, -0.25, theta)
    assert_close(x.params, [1.5, -0.25, np.cos(theta), np.sin(theta)], msg="from_xytheta params")
    c, s = np.cos(theta), np.sin(theta)
    assert_close(x.matrix(), [[c, -s, 1.5], [s, c, -0.25], [0.0, 0.0, 1.0]], msg="from_xytheta matrix")
    assert_close(x.angle, theta, msg="SE2 angle")
    assert_close(x.translation, [1.5, -0.25], msg="SE2 translation")
    assert_close(x.rotation.angle, theta, msg="SE2 rotation angle")
    assert_close(SO2.exp(np.array([theta])).angle, theta, msg="SO2 angle")


def test_from_quaternion_follows_hamilton_xyzw() -> None:
    q = np.array([0.1, -0.4, 0.3, 0.85])
    q /= np.linalg.norm(q)
    r = SO3.from_quaternion(q)
    assert_close(r.matrix(), _quat_matrix(q), msg="from_quaternion matrix")
    got = np.asarray(r.quaternion())
    assert_close(got * np.sign(got[3]), q, msg="quaternion()")


@pytest.mark.parametrize("case", [CASE_SO3, CASE_SE3, CASE_SE23], ids=lambda c: c.name)
def test_quaternion_double_cover(case: GroupCase) -> None:
    rng = rng_for(case.name, "doublecover")
    for _ in range(5):
        x = case.random(rng)
        p = np.array(case.params(x), dtype=float)
        flipped = p.copy()
        flipped[case.quat_blocks[0]] *= -1.0
        y = case.cls(flipped)
        assert_close(y.log(), x.log(), msg=f"{case.name} Log(-q) vs Log(q)")
        assert_close(y.matrix(), x.matrix(), msg=f"{case.name} matrix(-q)")
        assert_close(y.rminus(x), _zero(case), msg=f"{case.name} (-q) - q")
        assert_close(y.adjoint(), x.adjoint(), msg=f"{case.name} Ad(-q)")


def test_quaternion_double_cover_near_pi() -> None:
    # At 179.9 degrees both signs of q are about equally "short"; Log must still pick the same rotation vector.
    axis = np.array([0.2, -0.5, 0.7])
    axis /= np.linalg.norm(axis)
    a = np.pi - 1e-3
    q = np.concatenate([np.sin(a / 2) * axis, [np.cos(a / 2)]])
    assert_close(SO3(-q).log(), SO3(q).log(), msg="SO3 Log(-q) near pi")
    assert_close(SO3(q).log(), a * axis, msg="SO3 Log near pi")


def test_from_rotation_translation_and_accessors() -> None:
    rng = rng_for("SE3", "rt")
    r = SO3.random(rng=rng)
    t = np.array([0.5, -1.0, 2.0])
    x = SE3.from_rotation_translation(r, t)
    m = np.eye(4)
    m[:3, :3] = np.asarray(r.matrix())
    m[:3, 3] = t
    assert_close(x.matrix(), m, msg="SE3.from_rotation_translation matrix")
    assert_close(x.translation, t, msg="SE3 translation")
    assert_same_element(CASE_SO3, x.rotation, r, msg="SE3 rotation")
    assert_close(np.abs(np.dot(np.asarray(x.quaternion()), np.asarray(r.params))), 1.0, msg="SE3 quaternion()")


def test_se23_from_parts_and_accessors() -> None:
    rng = rng_for("SE23", "parts")
    r = SO3.random(rng=rng)
    t, v = np.array([0.5, -1.0, 2.0]), np.array([3.0, 0.25, -0.75])
    x = SE23.from_parts(r, t, v)
    m = np.eye(5)
    m[:3, :3] = np.asarray(r.matrix())
    m[:3, 3] = v
    m[:3, 4] = t
    assert_close(x.matrix(), m, msg="SE23.from_parts matrix")
    assert_close(x.translation, t, msg="SE23 translation")
    assert_close(x.velocity, v, msg="SE23 velocity")
    assert_same_element(CASE_SO3, x.rotation, r, msg="SE23 rotation")
    assert_close(np.abs(np.dot(np.asarray(x.quaternion()), np.asarray(r.params))), 1.0, msg="SE23 quaternion()")
    # closeness covers the velocity: the same pose with another velocity is not close
    assert x.isclose(x) and not x.isclose(SE23.from_parts(r, t, v + 1e-3))
    with pytest.raises(ValueError, match="last two rows"):
        SE23.from_matrix(np.eye(5) + np.eye(5, k=1) * (np.arange(5) == 3)[:, None])


def test_se2_rotation_accessor() -> None:
    x = SE2.from_xytheta(0.0, 3.0, 0.9)
    assert_same_element(CASE_SO2, x.rotation, SO2.exp(np.array([0.9])), msg="SE2 rotation")


# ----- class constants, shapes, R^n ---------------------------------------------------------------------------------
@matrix_cases
def test_class_constants(case: GroupCase) -> None:
    assert case.cls.DoF == case.dof
    assert case.cls.dim == case.dim


@all_cases
def test_identity_and_random_shapes(case: GroupCase) -> None:
    assert case.cls.identity().shape == ()
    e = case.cls.identity((2, 3))
    assert e.shape == (2, 3)
    assert np.asarray(e.params).shape == (2, 3, case.n_params)
    assert np.asarray(e.params).dtype == np.float64
    r = case.cls.random(rng=rng_for(case.name, "shape"), shape=(4,))
    assert r.shape == (4,)
    assert np.asarray(r.log()).shape == (4, case.dof)


def test_random_is_reproducible_with_rng() -> None:
    a = SE3.random(rng=np.random.default_rng(7), shape=(3,))
    b = SE3.random(rng=np.random.default_rng(7), shape=(3,))
    assert np.array_equal(a.params, b.params)


def test_rn_picks_dimension_from_vector() -> None:
    v = Rn(np.array([1.0, 2.0, 3.0, 4.0]))
    assert v.DoF == 4
    assert_close(v.params, [1.0, 2.0, 3.0, 4.0], msg="Rn params")
    assert_close(v.compose(Rn.of(4)(np.ones(4))).params, [2.0, 3.0, 4.0, 5.0], msg="Rn compose is addition")
    assert_close(v.inverse().params, [-1.0, -2.0, -3.0, -4.0], msg="Rn inverse is negation")
    assert Rn.of(3).DoF == 3 and Rn.of(3).dim == 3


# ----- bundles ------------------------------------------------------------------------------------------------------
bundle_cases = pytest.mark.parametrize("case", BUNDLE_CASES, ids=lambda c: c.name)


@bundle_cases
def test_bundle_operations_are_block_wise(case: GroupCase) -> None:
    rng = rng_for(case.name, "blockwise")
    x, y = case.random(rng), case.random(rng)
    tau = case.random_tangent(rng)
    xs, ys = bundle_parts(x), bundle_parts(y)
    sl = case.component_slices()
    for c, xi, yi, parts in zip(case.components, xs, ys, range(len(xs))):
        s = sl[parts]
        assert_same_element(c, bundle_parts(x.compose(y))[parts], xi.compose(yi), msg=f"block {parts} compose")
        assert_same_element(c, bundle_parts(x.inverse())[parts], xi.inverse(), msg=f"block {parts} inverse")
        assert_same_element(c, bundle_parts(x.rplus(tau))[parts], xi.rplus(tau[s]), msg=f"block {parts} rplus")
        assert_close(np.asarray(x.rminus(y))[s], xi.rminus(yi), msg=f"{case.name} block {parts} rminus")
        assert_close(np.asarray(x.log())[s], xi.log(), msg=f"{case.name} block {parts} log")
    ad = np.asarray(x.adjoint())
    expected = np.zeros((case.dof, case.dof))
    for xi, s in zip(xs, sl):
        expected[s, s] = np.asarray(xi.adjoint())
    assert_close(ad, expected, msg=f"{case.name} adjoint block-diagonal")


def test_bundle_of_batched_components_has_broadcast_shape() -> None:
    b = Bundle(SE2.identity((3,)), Rn.of(2).identity((3,)))
    assert b.shape == (3,)
    assert np.asarray(b.log()).shape == (3, 5)


# ----- block forms: the batch fast path computes the component kernel's numbers, bit for bit ----------------------

def _kernels_with_block_form() -> list:
    import lie_estimation.lie.se2 as se2
    import lie_estimation.lie.se3 as se3
    import lie_estimation.lie.so3 as so3

    found = {id(k): k for mod in (se2, se3, so3) for k in vars(mod).values() if callable(k) and hasattr(k, "block")}
    return sorted(found.values(), key=lambda k: f"{k.__module__}.{k.__name__}")


BLOCK_KERNELS = _kernels_with_block_form()
BLOCK_GROUPS = {"lie_estimation.lie.se2": SE2, "lie_estimation.lie.se3": SE3, "lie_estimation.lie.so3": SO3}


def test_the_fast_batch_operations_have_block_forms() -> None:
    names = {f"{k.__module__}.{k.__name__}" for k in BLOCK_KERNELS}
    assert {"lie_estimation.lie.se2._compose", "lie_estimation.lie.se3._adjoint", "lie_estimation.lie.se3._log"} <= names


@pytest.mark.parametrize("kernel", BLOCK_KERNELS, ids=lambda k: f"{k.__module__.split('.')[-1]}.{k.__name__}")
@pytest.mark.parametrize("layout", ["component_major", "row_major", "shared_first", "shared_last", "empty"])
def test_block_form_equals_component_kernel_bit_for_bit(kernel, layout: str) -> None:
    from inspect import signature

    from lie_estimation.lie import kernels as _math

    G = BLOCK_GROUPS[kernel.__module__]
    arity = (len(signature(kernel).parameters) - 1) // G._nparams
    if arity == 1 and layout.startswith("shared"):
        pytest.skip("a one-operand kernel has no operand to share across a batch")
    n = 0 if layout == "empty" else 2 * _math.CHUNK + 37  # several chunks and a ragged last one
    rng = rng_for("block form", kernel.__name__, layout)
    ops = []
    for i in range(arity):
        p = G.random(rng, (n,)).params if G is not SE2 else G.exp(rng.normal(size=(n, 3))).params
        if layout == "row_major":
            p = np.ascontiguousarray(p)
        if (layout == "shared_first" and i == 0) or (layout == "shared_last" and i == arity - 1):
            p = p[0] if n else G.identity().params
        ops.append(p)
    got = _math.evaluate(kernel, *ops)
    block = kernel.block
    try:
        del kernel.block
        expected = _math.evaluate(kernel, *ops)
    finally:
        kernel.block = block
    assert got.shape == expected.shape == (n, kernel.outputs)
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("kind", ["identity", "near_identity", "random"])
def test_se2_fused_kernels_equal_their_parts_bit_for_bit(kind: str) -> None:
    import lie_estimation.lie.se2 as se2
    from lie_estimation.lie.kernels import SCALAR

    rng = rng_for("se2 fused kernels", kind)
    for _ in range(50):
        X = {"identity": SE2.identity(), "near_identity": SE2.exp(1e-8 * rng.normal(size=3)),
             "random": SE2.random(rng)}[kind]
        x = X.params.tolist()
        p = rng.normal(size=2).tolist()
        assert se2._act_jacobians(SCALAR, *x, *p) == se2._act(SCALAR, *x, *p) + se2._act_jacobian(SCALAR, *x, *p)
        assert se2._inverse_adjoint(SCALAR, *x) == se2._adjoint(SCALAR, *se2._inverse(SCALAR, *x))
        np.testing.assert_array_equal(X._inverse_adjoint(), X.inverse().adjoint())
    batch = SE2.random(rng, (7,))
    np.testing.assert_array_equal(batch._inverse_adjoint(), batch.inverse().adjoint())
