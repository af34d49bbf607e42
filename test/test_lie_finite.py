"""Every way of making a group element from numbers refuses NaN and Inf as the constructor does (issue 12 §6,
issue 13 item 7): Exp, ⊕ (right and left, with and without Jacobians), the named constructors and from_matrix,
on single elements and batches, naming the batch index of the first bad element, without a numpy warning first."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from lie_fixtures import ALL_CASES, MATRIX_CASES, GroupCase, rng_for
from lie_estimation import SE2, SE3, SE23, SO2, SO3, Rn

BAD = [np.nan, np.inf, -np.inf]
SHAPES = [(), (3,), (2, 3)]
OPS = ["exp", "exp_jacobians", "rplus", "rplus_jacobians", "rplus_batch_of_one_tangent", "lplus", "add"]


def _bad_tangent(case: GroupCase, shape: tuple, component: int, bad: float) -> tuple[np.ndarray, tuple]:
    tau = case.random_tangent(rng_for(case.name, shape, component), shape, "random")
    index = tuple(s - 1 for s in shape)  # the last element: the message must find it, not the first
    tau[index + (component,)] = bad
    return tau, index


def _apply(case: GroupCase, op: str, tau: np.ndarray):
    G = case.cls
    if op == "exp":
        return G.exp(tau)
    if op == "exp_jacobians":
        return G.exp(tau, jacobians=True)
    X = case.random(rng_for(case.name, op), tau.shape[:-1])
    if op == "rplus":
        return X.rplus(tau)
    if op == "rplus_jacobians":
        return X.rplus(tau, jacobians=True)
    if op == "rplus_batch_of_one_tangent":  # one tangent applied to a batch
        return case.random(rng_for(case.name, op), (4,)).rplus(tau, jacobians=True)
    if op == "lplus":
        return X.lplus(tau, jacobians=True)
    return X + tau


@pytest.mark.parametrize("case", ALL_CASES, ids=lambda c: c.name)
@pytest.mark.parametrize("shape", SHAPES, ids=str)
@pytest.mark.parametrize("op", OPS)
@pytest.mark.parametrize("bad", BAD, ids=str)
def test_non_finite_tangents_are_refused_naming_the_index(case: GroupCase, shape: tuple, op: str, bad: float) -> None:
    if op == "rplus_batch_of_one_tangent" and shape:
        pytest.skip("one tangent only")
    for component in range(case.dof):
        tau, index = _bad_tangent(case, shape, component, bad)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # refused before numpy computes (and warns about) anything
            with pytest.raises(ValueError, match=re.escape(f"at batch index {index}")) as err:
                _apply(case, op, tau)
        assert "tangent vector contains NaN or Inf" in str(err.value), str(err.value)


@pytest.mark.parametrize("case", ALL_CASES, ids=lambda c: c.name)
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_finite_tangents_still_pass(case: GroupCase, shape: tuple) -> None:
    tau = case.random_tangent(rng_for(case.name, "ok", shape), shape, "random")
    for op in OPS:
        if op == "rplus_batch_of_one_tangent" and shape:
            continue
        out = _apply(case, op, tau)
        X = out[0] if isinstance(out, tuple) else out
        assert np.isfinite(case.params(X)).all(), op


def test_the_tangent_index_is_the_one_the_constructor_names() -> None:
    tau = np.zeros((2, 3, 6))
    tau[1, 0, 4] = np.nan
    p = SE3.identity((2, 3)).params.copy()
    p[1, 0, 4] = np.nan
    with pytest.raises(ValueError, match=re.escape("batch index (1, 0)")):
        SE3(p)
    with pytest.raises(ValueError, match=re.escape("SE3.exp: tangent vector contains NaN or Inf at batch index (1, 0)")):
        SE3.exp(tau)


def test_a_single_exp_that_overflows_is_refused() -> None:
    with pytest.raises(ValueError, match="overflows"):
        SE3.exp([1e300, 0.0, 0.0, 0.0, 0.0, 1e10])
    assert np.isfinite(SE3.exp([1e300, 0.0, 0.0, 0.0, 0.0, 0.0]).params).all()  # a huge sum alone is not an error


# ----- named constructors -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", BAD, ids=str)
@pytest.mark.parametrize("argument", [0, 1, 2])
def test_from_xytheta_and_from_rpy_refuse_non_finite_arguments(bad: float, argument: int) -> None:
    for ctor, names in ((SE2.from_xytheta, ("x", "y", "theta")), (SO3.from_rpy, ("roll", "pitch", "yaw"))):
        args = [0.1, 0.2, 0.3]
        args[argument] = bad
        with pytest.raises(ValueError, match=re.escape(f"{names[argument]} contains NaN or Inf at batch index ()")):
            ctor(*args)
        batch = [np.full(4, 0.1), 0.2, np.full(4, 0.3)]
        batch[argument] = np.array([0.1, 0.2, bad, 0.4])
        with pytest.raises(ValueError, match=re.escape(f"{names[argument]} contains NaN or Inf at batch index (2,)")):
            ctor(*batch)


@pytest.mark.parametrize("bad", BAD, ids=str)
def test_from_angle_and_from_rotation_translation_refuse_non_finite(bad: float) -> None:
    with pytest.raises(ValueError, match=re.escape("SO2.from_angle: theta contains NaN or Inf at batch index (1,)")):
        SO2.from_angle([0.0, bad])
    with pytest.raises(ValueError, match=re.escape("translation contains NaN or Inf at batch index ()")):
        SE2.from_rotation_translation(SO2.identity(), [0.0, bad])
    with pytest.raises(ValueError, match=re.escape("translation contains NaN or Inf at batch index (2,)")):
        SE3.from_rotation_translation(SO3.identity(), np.array([[0, 0, 0]] * 2 + [[0, bad, 0]]))
    message = "SE23.from_parts: velocity contains NaN or Inf at batch index (2,)"
    with pytest.raises(ValueError, match=re.escape(message)):
        SE23.from_parts(SO3.identity(), np.zeros(3), np.array([[0, 0, 0]] * 2 + [[0, bad, 0]]))


@pytest.mark.parametrize("case", MATRIX_CASES, ids=lambda c: c.name)
@pytest.mark.parametrize("bad", BAD, ids=str)
def test_from_matrix_refuses_non_finite_entries_anywhere(case: GroupCase, bad: float) -> None:
    M = case.random(rng_for(case.name, "matrix"), (3,)).matrix()
    for i in range(M.shape[-2]):
        for j in range(M.shape[-1]):
            N = M.copy()
            N[2, i, j] = bad
            with pytest.raises(ValueError, match=re.escape("(2,)")):
                case.cls.from_matrix(N)


@pytest.mark.parametrize("name,G,n", [("SE2", SE2, 3), ("SE3", SE3, 4), ("R2", Rn.of(2), 3)])
def test_from_matrix_checks_the_last_row(name: str, G, n: int) -> None:
    M = np.eye(n)
    M[-1, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        G.from_matrix(M)


def test_se23_from_matrix_checks_the_last_two_rows() -> None:
    for i, j in ((3, 0), (4, 3), (3, 3)):
        M = np.eye(5)
        M[i, j] += 0.5
        with pytest.raises(ValueError, match="last two rows"):
            SE23.from_matrix(M)
    with pytest.raises(ValueError, match="overflows"):
        SE23.exp([0.0, 0.0, 0.0, 1e300, 0.0, 0.0, 0.0, 0.0, 1e10])
