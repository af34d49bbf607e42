"""Every analytic Jacobian of the library against Richardson-extrapolated central finite differences.

Jacobians are right (local) Jacobians, paper eq. (41a): column i is (f(X ⊕ h e_i) ⊖ f(X)) / h, with ⊕ of the
domain and ⊖ of the codomain; vector inputs and outputs (act's point, log's tangent, tau of rplus) use ordinary
differences. Also checked: the primary result equals the call without Jacobians, Jacobian shapes (..., out, in),
broadcasting of batched calls, and batched Jacobians equal to per-element ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import pytest

from lie_fixtures import (
    ALL_CASES,
    BUNDLE_CASES,
    CASE_SE3,
    JAC_TOL,
    TANGENT_KINDS,
    GroupCase,
    Manifold,
    Vector,
    assert_close,
    assert_same_element,
    bundle_parts,
    numerical_jacobian,
    rng_for,
)

#: Primary results with and without jacobians=True come from the same formulas, so they must agree closely.
RESULT_TOL = 1e-13
KINDS = ["identity", "near_identity", "small", "random"]


@dataclass(frozen=True)
class Op:
    """One differentiable operation: how to call it, its argument spaces and how to draw its arguments."""

    name: str
    call: Callable[[GroupCase, list, bool], Any]
    inputs: Callable[[GroupCase], list]
    output: Callable[[GroupCase], Any]
    make_args: Callable[[GroupCase, str, np.random.Generator], list]
    needs_action: bool = False
    class_method: bool = False

    def __repr__(self) -> str:
        return self.name


_TAU_KIND = {"identity": "zero", "near_identity": "tiny", "small": "small", "random": "random"}


def _one(case: GroupCase, kind: str, rng: np.random.Generator) -> list:
    return [case.elements(kind, rng)]


def _one_safe(case: GroupCase, kind: str, rng: np.random.Generator) -> list:
    # Log is discontinuous at the cut locus (angle pi); differences must stay on one branch.
    return [case.random_safe(rng) if kind == "random" else case.elements(kind, rng)]


def _two(case: GroupCase, kind: str, rng: np.random.Generator) -> list:
    return [case.elements(kind, rng), case.elements(kind, rng)]


def _two_safe(case: GroupCase, kind: str, rng: np.random.Generator) -> list:
    # X = Y ⊕ τ with |θ| < pi keeps Log(Y⁻¹X) and Log(XY⁻¹) (conjugate, same angle) away from the cut.
    y = case.elements(kind, rng)
    tau = case.random_tangent(rng, (), "random", max_angle=2.8) if kind == "random" else \
        case.random_tangent(rng, (), _TAU_KIND[kind])
    return [y.rplus(tau), y]


def _element_and_tau(case: GroupCase, kind: str, rng: np.random.Generator) -> list:
    return [case.elements(kind, rng), case.random_tangent(rng, (), _TAU_KIND[kind])]


def _element_and_point(case: GroupCase, kind: str, rng: np.random.Generator) -> list:
    return [case.elements(kind, rng), 2.0 * rng.standard_normal(case.dim)]


def _tau(case: GroupCase, kind: str, rng: np.random.Generator) -> list:
    return [case.random_tangent(rng, (), _TAU_KIND[kind])]


def _m(case: GroupCase) -> Manifold:
    return Manifold(case.dof)


def _v(case: GroupCase) -> Vector:
    return Vector(case.dof)


OPS = [
    Op("inverse", lambda c, a, j: a[0].inverse(jacobians=j), lambda c: [_m(c)], _m, _one),
    Op("compose", lambda c, a, j: a[0].compose(a[1], jacobians=j), lambda c: [_m(c), _m(c)], _m, _two),
    Op("between", lambda c, a, j: a[0].between(a[1], jacobians=j), lambda c: [_m(c), _m(c)], _m, _two),
    Op("act", lambda c, a, j: a[0].act(a[1], jacobians=j), lambda c: [_m(c), Vector(c.dim)],
       lambda c: Vector(c.dim), _element_and_point, needs_action=True),
    Op("log", lambda c, a, j: a[0].log(jacobians=j), lambda c: [_m(c)], _v, _one_safe),
    Op("rplus", lambda c, a, j: a[0].rplus(a[1], jacobians=j), lambda c: [_m(c), _v(c)], _m, _element_and_tau),
    Op("lplus", lambda c, a, j: a[0].lplus(a[1], jacobians=j), lambda c: [_m(c), _v(c)], _m, _element_and_tau),
    Op("rminus", lambda c, a, j: a[0].rminus(a[1], jacobians=j), lambda c: [_m(c), _m(c)], _v, _two_safe),
    Op("lminus", lambda c, a, j: a[0].lminus(a[1], jacobians=j), lambda c: [_m(c), _m(c)], _v, _two_safe),
    Op("exp", lambda c, a, j: c.cls.exp(a[0], jacobians=j), lambda c: [_v(c)], _m, _tau, class_method=True),
]


def _applicable(case: GroupCase, op: Op) -> bool:
    if op.needs_action and case.dim is None:
        return False
    return True


CASE_OP = [pytest.param(c, o, id=f"{c.name}-{o.name}") for c in ALL_CASES for o in OPS if _applicable(c, o)]


def _assert_same_result(case: GroupCase, op: Op, got: Any, expected: Any) -> None:
    if isinstance(op.output(case), Manifold):
        assert_same_element(case, got, expected, atol=RESULT_TOL, msg=f"{op.name} result with jacobians")
    else:
        assert_close(got, expected, atol=RESULT_TOL, msg=f"{case.name} {op.name} result with jacobians")


def _replace(args: list, k: int, value: Any) -> list:
    out = list(args)
    out[k] = value
    return out


@pytest.mark.parametrize("case,op", CASE_OP)
@pytest.mark.parametrize("kind", KINDS)
def test_jacobians_match_finite_differences(case: GroupCase, op: Op, kind: str) -> None:
    args = op.make_args(case, kind, rng_for(case.name, op.name, kind, "fd"))
    out = op.call(case, args, True)
    assert isinstance(out, tuple) and len(out) == 1 + len(args), \
        f"{case.name} {op.name}: expected (result, {len(args)} Jacobians), got {type(out).__name__} of {len(out)}"
    result, jacs = out[0], out[1:]
    _assert_same_result(case, op, result, op.call(case, args, False))
    space_out = op.output(case)
    failures = []
    for k, (space_in, jac) in enumerate(zip(op.inputs(case), jacs)):
        jac = np.asarray(jac)
        assert jac.shape == (space_out.dof, space_in.dof), \
            f"{case.name} {op.name} J{k}: shape {jac.shape} != {(space_out.dof, space_in.dof)}"
        num = numerical_jacobian(lambda z: op.call(case, _replace(args, k, z), False), args[k], space_in, space_out)
        err = float(np.max(np.abs(jac - num)))
        if not err <= JAC_TOL:
            failures.append(f"J{k} (wrt arg {k}) max error {err:.3e}")
    assert not failures, f"{case.name} {op.name} [{kind}]: " + "; ".join(failures) + f" > {JAC_TOL:.0e}"


# ----- tangent-space Jacobians (class methods) ------------------------------------------------------------------
class LeftManifold(Manifold):
    """Codomain with the left minus, for left Jacobians (eq. (44))."""

    @staticmethod
    def minus(a: Any, b: Any) -> np.ndarray:
        return np.asarray(a.lminus(b))


@pytest.mark.parametrize("case", ALL_CASES, ids=lambda c: c.name)
@pytest.mark.parametrize("tkind", TANGENT_KINDS)
def test_jr_jl_and_inverses_match_finite_differences(case: GroupCase, tkind: str) -> None:
    g = case.cls
    tau = case.random_tangent(rng_for(case.name, tkind, "jrjl"), (), tkind)
    num_r = numerical_jacobian(g.exp, tau, Vector(case.dof), Manifold(case.dof))
    num_l = numerical_jacobian(g.exp, tau, Vector(case.dof), LeftManifold(case.dof))
    assert_close(g.jr(tau), num_r, atol=JAC_TOL, msg=f"{case.name} jr vs FD")
    assert_close(g.jl(tau), num_l, atol=JAC_TOL, msg=f"{case.name} jl vs FD")
    assert_close(g.jr_inv(tau), np.linalg.inv(num_r), atol=JAC_TOL, msg=f"{case.name} jr_inv vs inv(FD)")
    assert_close(g.jl_inv(tau), np.linalg.inv(num_l), atol=JAC_TOL, msg=f"{case.name} jl_inv vs inv(FD)")


def test_finite_difference_helper_is_accurate() -> None:
    # The reference itself must be good to well below JAC_TOL: check it on a function with a known derivative.
    f = lambda v: np.array([np.sin(v[0]) * v[1], np.exp(v[1])])  # noqa: E731
    x = np.array([0.7, -0.3])
    exact = np.array([[np.cos(0.7) * -0.3, np.sin(0.7)], [0.0, np.exp(-0.3)]])
    assert_close(numerical_jacobian(f, x, Vector(2), Vector(2)), exact, atol=1e-11, msg="FD helper")


# ----- bundles: Jacobians are block-diagonal with the components' Jacobians (eq. (89)) ---------------------------
bundle_cases = pytest.mark.parametrize("case", BUNDLE_CASES, ids=lambda c: c.name)


@bundle_cases
@pytest.mark.parametrize("opname", ["inverse", "compose", "between", "rplus", "lplus", "rminus", "lminus", "log"])
def test_bundle_jacobians_are_block_diagonal(case: GroupCase, opname: str) -> None:
    op = next(o for o in OPS if o.name == opname)
    args = op.make_args(case, "random", rng_for(case.name, opname, "block"))
    jacs = op.call(case, args, True)[1:]
    sl = case.component_slices()
    for k, jac in enumerate(jacs):
        expected = np.zeros((case.dof, case.dof))
        for i, (comp, s) in enumerate(zip(case.components, sl)):
            comp_args = [bundle_parts(a)[i] if not isinstance(a, np.ndarray) else a[s] for a in args]
            expected[s, s] = np.asarray(op.call(comp, comp_args, True)[1 + k])
        assert_close(jac, expected, atol=1e-12, msg=f"{case.name} {opname} J{k} vs component blocks")


# ----- batched calls ----------------------------------------------------------------------------------------------
def _batched_args(case: GroupCase, op: Op, shapes: list[tuple], rng: np.random.Generator) -> list:
    """Arguments of ``op`` with the given batch shapes; rotations stay off the cut locus where Log is involved."""
    out = []
    for space, shape in zip(op.inputs(case), shapes):
        if isinstance(space, Manifold):
            # Angles below 1.5 each keep every pair's relative rotation below pi, whatever the broadcasting.
            out.append(case.random_safe(rng, shape, max_angle=1.5) if op.name in ("log", "rminus", "lminus")
                       else case.random(rng, shape))
        elif op.name == "act":
            out.append(rng.standard_normal(shape + (case.dim,)))
        else:
            out.append(case.random_tangent(rng, shape, "random"))
    return out


def _element(case: GroupCase, space: Any, a: Any, idx: tuple, bshape: tuple) -> Any:
    if isinstance(space, Manifold):
        return case.element_at(a, idx, bshape)
    return np.broadcast_to(a, bshape + a.shape[-1:])[idx]


BATCH_SHAPES = {1: [((4,),), ((2, 3),)], 2: [((5,), ()), ((), (5,)), ((4, 1), (3,)), ((2, 3), (2, 3))]}


@pytest.mark.parametrize("case,op", CASE_OP)
def test_batched_jacobians_broadcast_and_match_per_element(case: GroupCase, op: Op) -> None:
    rng = rng_for(case.name, op.name, "batch")
    for shapes in BATCH_SHAPES[len(op.inputs(case))]:
        args = _batched_args(case, op, list(shapes), rng)
        bshape = np.broadcast_shapes(*shapes)
        out = op.call(case, args, True)
        result, jacs = out[0], out[1:]
        space_out = op.output(case)
        if isinstance(space_out, Manifold):
            assert result.shape == bshape, f"{case.name} {op.name} {shapes}: result shape {result.shape}"
        else:
            assert np.shape(result) == bshape + (space_out.dof,), \
                f"{case.name} {op.name} {shapes}: result shape {np.shape(result)}"
        for k, (space_in, jac) in enumerate(zip(op.inputs(case), jacs)):
            want = bshape + (space_out.dof, space_in.dof)
            assert np.shape(jac) == want, f"{case.name} {op.name} {shapes}: J{k} shape {np.shape(jac)} != {want}"
        for idx in np.ndindex(*bshape):
            single = [_element(case, s, a, idx, bshape) for s, a in zip(op.inputs(case), args)]
            ref = op.call(case, single, True)
            if isinstance(space_out, Manifold):
                assert_same_element(case, case.element_at(result, idx), ref[0], atol=1e-12,
                                    msg=f"{op.name} {shapes} result[{idx}]")
            else:
                assert_close(np.asarray(result)[idx], ref[0], atol=1e-12,
                             msg=f"{case.name} {op.name} {shapes} result[{idx}]")
            for k in range(len(jacs)):
                assert_close(np.asarray(jacs[k])[idx], ref[1 + k], atol=1e-12,
                             msg=f"{case.name} {op.name} {shapes} J{k}[{idx}]")


def test_compose_many_with_one_gives_stacked_jacobians() -> None:
    rng = rng_for("SE3", "compose51")
    x, y = CASE_SE3.random(rng, (5,)), CASE_SE3.random(rng)
    z, jx, jy = x.compose(y, jacobians=True)
    assert z.shape == (5,)
    assert np.shape(jx) == (5, 6, 6) and np.shape(jy) == (5, 6, 6)


def test_act_one_pose_on_many_points() -> None:
    rng = rng_for("SE3", "act1N")
    x = CASE_SE3.random(rng)
    p = rng.standard_normal((7, 3))
    q, jx, jp = x.act(p, jacobians=True)
    assert np.shape(q) == (7, 3) and np.shape(jx) == (7, 3, 6) and np.shape(jp) == (7, 3, 3)
    for i in range(7):
        qi, jxi, jpi = x.act(p[i], jacobians=True)
        assert_close(np.asarray(jx)[i], jxi, atol=1e-12, msg=f"act J_X[{i}]")
        assert_close(np.asarray(jp)[i], jpi, atol=1e-12, msg=f"act J_p[{i}]")
