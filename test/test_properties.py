"""Property-based tests (hypothesis) of the Lie library over batch shapes and numpy broadcasting.

Properties: every operation's result and Jacobian shapes follow numpy broadcasting; Exp(Log X) = X, Log(Exp τ) = τ
(|θ| < pi) and X ⊕ (Y ⊖ X) = Y hold element-wise on batches mixing tiny (down to 1e-10), ordinary and near-pi
rotations; a batched call equals looping over its broadcast elements. Under the ``CI`` environment variable the
derandomised ``ci`` profile (registered in lie_fixtures) makes the examples reproducible.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import mutually_broadcastable_shapes

from lie_fixtures import ALL_CASES, MATRIX_CASES, TOL, GroupCase, assert_close, assert_same_element

PROPERTY_SETTINGS = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: Batched and per-element calls run the same formulas; only the vectorisation differs.
LOOP_TOL = 1e-12

all_cases = pytest.mark.parametrize("case", ALL_CASES, ids=lambda c: c.name)
matrix_cases = pytest.mark.parametrize("case", MATRIX_CASES, ids=lambda c: c.name)

batch_shapes = st.lists(st.integers(1, 4), min_size=0, max_size=2).map(tuple)
broadcast_pairs = mutually_broadcastable_shapes(num_shapes=2, min_dims=0, max_dims=2, min_side=1, max_side=4).map(
    lambda r: tuple(tuple(s) for s in r.input_shapes)
)
TANGENT_KINDS = ("zero", "tiny", "small", "random", "near_pi")


@st.composite
def tangents(draw: st.DrawFn, case: GroupCase, shape: tuple[int, ...]) -> np.ndarray:
    """Tangent vectors of batch ``shape``, each element independently zero, tiny (1e-10..1e-6), small, ordinary
    (angle < 3) or near pi (angle pi - 1e-6)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kinds = draw(st.lists(st.sampled_from(TANGENT_KINDS), min_size=1, max_size=len(TANGENT_KINDS), unique=True))
    tiny_norm = 10.0 ** draw(st.floats(-10.0, -6.0))
    candidates = []
    for kind in kinds:
        tau = case.random_tangent(rng, shape, kind)
        if kind == "tiny":
            tau = tau * (tiny_norm / np.linalg.norm(tau, axis=-1, keepdims=True))
        if kind == "near_pi":
            # Both orientations of the near-pi rotation, so SO2 sees +pi and -pi.
            tau = tau * np.where(rng.random(shape + (1,)) < 0.5, -1.0, 1.0)
        candidates.append(tau)
    choice = rng.integers(0, len(candidates), size=shape)
    return np.choose(choice[..., None], candidates) if shape else candidates[int(choice)]


@st.composite
def elements(draw: st.DrawFn, case: GroupCase, shape: tuple[int, ...]) -> Any:
    """Elements of batch ``shape``: the library's random sampler, or Exp of :func:`tangents`."""
    if draw(st.booleans()):
        return case.random(np.random.default_rng(draw(st.integers(0, 2**32 - 1))), shape)
    return case.exp(draw(tangents(case, shape)))


def _points(draw: st.DrawFn, shape: tuple[int, ...], dim: int) -> np.ndarray:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return 3.0 * rng.standard_normal(shape + (dim,))


# ----- shapes ---------------------------------------------------------------------------------------------------
@all_cases
@PROPERTY_SETTINGS
@given(data=st.data(), shapes=broadcast_pairs)
def test_result_and_jacobian_shapes_follow_broadcasting(case: GroupCase, data: st.DataObject, shapes: tuple) -> None:
    s1, s2 = shapes
    b = np.broadcast_shapes(s1, s2)
    d = case.dof
    x = data.draw(elements(case, s1), label="X")
    y = data.draw(elements(case, s2), label="Y")
    tau = data.draw(tangents(case, s2), label="tau")

    def check(name: str, out: tuple, result_shape: tuple, jac_shapes: list[tuple]) -> None:
        res, jacs = out[0], out[1:]
        got = res.shape if hasattr(res, "params") else np.shape(res)
        assert got == result_shape, f"{case.name} {name} {shapes}: result shape {got} != {result_shape}"
        assert [np.shape(j) for j in jacs] == jac_shapes, f"{case.name} {name} {shapes}: Jacobian shapes"

    check("inverse", x.inverse(jacobians=True), s1, [s1 + (d, d)])
    check("log", x.log(jacobians=True), s1 + (d,), [s1 + (d, d)])
    for name in ("compose", "between"):
        check(name, getattr(x, name)(y, jacobians=True), b, [b + (d, d)] * 2)
    for name in ("rminus", "lminus"):
        check(name, getattr(x, name)(y, jacobians=True), b + (d,), [b + (d, d)] * 2)
    for name in ("rplus", "lplus"):
        check(name, getattr(x, name)(tau, jacobians=True), b, [b + (d, d)] * 2)
    assert np.shape(x.adjoint()) == s1 + (d, d)
    assert x.interpolate(y, 0.25).shape == b
    if case.dim is not None:
        n = case.dim
        p = _points(data.draw, s2, n)
        check("act", x.act(p, jacobians=True), b + (n,), [b + (n, d), b + (n, n)])
        assert np.shape(x @ p) == b + (n,)
    g = case.cls
    t1 = data.draw(tangents(case, s1), label="tau1")
    check("exp", g.exp(t1, jacobians=True), s1, [s1 + (d, d)])
    for name in ("jr", "jl", "jr_inv", "jl_inv"):
        assert np.shape(getattr(g, name)(t1)) == s1 + (d, d), f"{case.name} {name}"
    assert np.shape(g.vee(g.hat(t1))) == s1 + (d,)
    m = np.asarray(x.matrix())
    assert m.shape[: len(s1)] == s1 and m.ndim == len(s1) + 2


# ----- identities hold element-wise on whole batches ------------------------------------------------------------
@all_cases
@PROPERTY_SETTINGS
@given(data=st.data(), shape=batch_shapes)
def test_exp_of_log_on_every_element(case: GroupCase, data: st.DataObject, shape: tuple) -> None:
    x = data.draw(elements(case, shape), label="X")
    assert_same_element(case, case.exp(x.log()), x, atol=TOL, msg=f"Exp(Log X) {shape}")


@all_cases
@PROPERTY_SETTINGS
@given(data=st.data(), shape=batch_shapes)
def test_log_of_exp_on_every_tangent(case: GroupCase, data: st.DataObject, shape: tuple) -> None:
    tau = data.draw(tangents(case, shape), label="tau")
    assert_close(case.exp(tau).log(), tau, atol=TOL, msg=f"{case.name} Log(Exp tau) {shape}")


@all_cases
@PROPERTY_SETTINGS
@given(data=st.data(), shapes=broadcast_pairs)
def test_plus_of_minus_recovers_on_every_pair(case: GroupCase, data: st.DataObject, shapes: tuple) -> None:
    x = data.draw(elements(case, shapes[0]), label="X")
    y = data.draw(elements(case, shapes[1]), label="Y")
    b = np.broadcast_shapes(*shapes)
    expected = case.from_params(np.broadcast_to(case.params(y), b + (case.n_params,)))
    assert_same_element(case, x.rplus(y.rminus(x)), expected, atol=TOL, msg=f"X + (Y - X) {shapes}")
    assert_same_element(case, x.lplus(y.lminus(x)), expected, atol=TOL, msg=f"(Y -l X) +l X {shapes}")


# ----- batched equals looped -------------------------------------------------------------------------------------
BINARY = ("compose", "between", "rminus", "lminus")
WITH_TAU = ("rplus", "lplus")
UNARY = ("inverse", "log")


def _pick(case: GroupCase, a: Any, idx: tuple, b: tuple) -> Any:
    if isinstance(a, np.ndarray):
        return np.broadcast_to(a, b + a.shape[-1:])[idx]
    return case.element_at(a, idx, b)


def _compare(case: GroupCase, got: Any, expected: Any, what: str) -> None:
    if hasattr(expected, "shape") and not isinstance(expected, np.ndarray):
        assert_same_element(case, got, expected, atol=LOOP_TOL, msg=what)
    else:
        assert_close(got, expected, atol=LOOP_TOL, msg=f"{case.name} {what}")


@all_cases
@PROPERTY_SETTINGS
@given(data=st.data(), shapes=broadcast_pairs,
       op=st.sampled_from(BINARY + WITH_TAU + UNARY + ("act", "exp", "adjoint", "interpolate")))
def test_batched_call_equals_loop_over_elements(case: GroupCase, data: st.DataObject, shapes: tuple, op: str
                                                ) -> None:
    s1, s2 = shapes
    if op == "act" and case.dim is None:
        return
    x = data.draw(elements(case, s1), label="X")
    if op in BINARY or op == "interpolate":
        args = [x, data.draw(elements(case, s2), label="Y")]
    elif op in WITH_TAU:
        args = [x, data.draw(tangents(case, s2), label="tau")]
    elif op == "act":
        args = [x, _points(data.draw, s2, case.dim)]
    elif op == "exp":
        args = [data.draw(tangents(case, s1), label="tau")]
    else:
        args = [x]

    def call(a: list) -> tuple:
        if op == "exp":
            return case.cls.exp(a[0], jacobians=True)
        if op == "adjoint":
            return (a[0].adjoint(),)
        if op == "interpolate":
            return (a[0].interpolate(a[1], 0.3),)
        out = getattr(a[0], op)(*a[1:], jacobians=True)
        return out

    b = np.broadcast_shapes(*[a.shape if not isinstance(a, np.ndarray) else a.shape[:-1] for a in args])
    batched = call(args)
    for idx in np.ndindex(*b):
        single = call([_pick(case, a, idx, b) for a in args])
        for k, (bat, one) in enumerate(zip(batched, single)):
            if k == 0 and not isinstance(one, np.ndarray):
                _compare(case, case.element_at(bat, idx), one, f"{op} {shapes} result[{idx}]")
            else:
                _compare(case, np.asarray(bat)[idx], one, f"{op} {shapes} output {k} [{idx}]")
