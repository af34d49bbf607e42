"""Equality, hashing and closeness of group values (issue 12 §6): ``==`` is exact on the element (a quaternion and
its negation being one rotation), one bool for the whole value, consistent with ``hash``; ``isclose`` compares
element by element through the group, with numpy's broadcasting and defaults; ``allclose`` is its bool."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from lie_fixtures import ALL_CASES, GroupCase, rng_for
from lie_estimation import SE2, SE3, SO2, SO3, Bundle, Rn

all_cases = pytest.mark.parametrize("case", ALL_CASES, ids=lambda c: c.name)
SHAPES = [(), (3,), (2, 3)]
shapes = pytest.mark.parametrize("shape", SHAPES, ids=str)


def _flip_quaternions(case: GroupCase, p: np.ndarray, where=...) -> np.ndarray:
    p = np.array(p)
    for s in case.quat_blocks:
        block = p[..., s]
        block[where] *= -1.0
        p[..., s] = block
    return p


@all_cases
@shapes
def test_identity_equals_identity(case: GroupCase, shape: tuple) -> None:
    a, b = case.identity(shape), case.identity(shape)
    assert a == b and not (a != b)
    assert type(a == b) is bool
    assert hash(a) == hash(b)


@all_cases
@shapes
def test_a_value_equals_its_copies_and_not_its_neighbours(case: GroupCase, shape: tuple) -> None:
    X = case.random(rng_for(case.name, "eq", shape), shape)
    copies = [case.cls(np.array(case.params(X))), pickle.loads(pickle.dumps(X)), X.reshape(shape)]
    for Y in copies:
        assert X == Y and hash(X) == hash(Y)
    d = np.zeros(shape + (case.dof,))
    d[(0,) * len(shape) + (0,)] = 1e-12  # one element moved a little
    assert X != X + d
    assert X.allclose(X + d)
    assert len({X, *copies, X + d}) == 2


@all_cases
def test_values_of_other_shapes_or_groups_are_unequal(case: GroupCase) -> None:
    X = case.identity((3,))
    assert X != case.identity((1, 3)) and X != case.identity()
    assert X != SE2.identity((3,)) or case.cls is SE2
    assert X != 1 and X != "identity" and X != np.zeros(case.n_params)


@all_cases
@shapes
def test_a_quaternion_and_its_negation_are_one_element(case: GroupCase, shape: tuple) -> None:
    if not case.quat_blocks:
        pytest.skip("no quaternion")
    X = case.random(rng_for(case.name, "cover", shape), shape)
    Y = case.from_params(_flip_quaternions(case, case.params(X)))
    assert not np.array_equal(case.params(X), case.params(Y))
    assert X == Y and hash(X) == hash(Y)
    assert np.all(X.isclose(Y, rtol=0.0, atol=1e-12))


def test_negative_zero_hashes_like_zero() -> None:
    R2 = Rn.of(2)
    a, b = R2([0.0, -0.0]), R2([0.0, 0.0])
    assert a == b and hash(a) == hash(b)
    q = SO3([0.0, 0.0, -0.0, 1.0])
    assert q == SO3.identity() and hash(q) == hash(SO3.identity())


def test_the_constructor_keeps_computed_values_bit_for_bit() -> None:
    # renormalising what is already unit to rounding would change the last bits, and then G(X.params) != X
    for G in (SO2, SE2, SO3, SE3):
        X = G.exp(G.random(rng=1, shape=(1000,)).log() * 1.7)
        assert np.array_equal(G(X.params).params, X.params), G.__name__


# ----- isclose / allclose ---------------------------------------------------------------------------------------------
@all_cases
def test_isclose_is_element_wise_and_broadcasts(case: GroupCase) -> None:
    X = case.random(rng_for(case.name, "close"), (2, 3))
    d = np.zeros((2, 3, case.dof))
    d[1, 2] = 0.5  # one element far
    Y = X + d
    close = X.isclose(Y)
    assert isinstance(close, np.ndarray) and close.dtype == bool and close.shape == (2, 3)
    assert close.tolist() == [[True] * 3, [True, True, False]]
    assert not X.allclose(Y) and X.allclose(X) and type(X.allclose(X)) is bool
    # against one element: broadcast like numpy
    assert X.isclose(X[1, 2]).shape == (2, 3) and bool(X.isclose(X[1, 2])[1, 2])
    single = X[0, 0].isclose(Y[0, 0])
    assert isinstance(single, np.bool_) and single


def test_isclose_rotation_angle_against_atol_plus_rtol() -> None:
    for G, angle_axis in ((SO2, [1.0]), (SE2, [0.0, 0.0, 1.0]), (SO3, [0.0, 0.0, 1.0]), (SE3, [0, 0, 0, 0, 0, 1.0])):
        X = G.random(rng=3)
        e = np.asarray(angle_axis, dtype=float)
        assert X.isclose(X + 0.9e-6 * e, rtol=0.0, atol=1e-6), G.__name__
        assert not X.isclose(X + 1.1e-6 * e, rtol=0.0, atol=1e-6), G.__name__
        assert X.isclose(X + 1.9e-6 * e, rtol=1e-6, atol=1e-6), G.__name__  # an angle's scale is one radian


def test_isclose_translation_is_relative_and_does_not_loosen_the_rotation() -> None:
    far = SE3.from_rotation_translation(SO3.identity(), [1e6, 0.0, 0.0])
    moved = SE3.from_rotation_translation(SO3.identity(), [1e6 + 5.0, 0.0, 0.0])
    turned = SE3.from_rotation_translation(SO3.exp([0.0, 0.0, 1e-3]), [1e6, 0.0, 0.0])
    assert far.isclose(moved)  # 5 m in 1e6 m: within rtol = 1e-5
    assert not far.isclose(moved, rtol=1e-6)
    assert not far.isclose(turned)  # 1 mrad is 1 mrad wherever the pose is
    R2 = Rn.of(2)
    assert R2([1e6, 0.0]).isclose(R2([1e6 + 5.0, 0.0])) and not R2([0.0, 0.0]).isclose(R2([5e-8, 0.0]))
    B = Bundle.of(SE2, R2)
    a = Bundle(SE2.identity(), R2([1e6, 0.0]))
    b = Bundle(SE2.exp([0.0, 0.0, 1e-3]), R2([1e6, 0.0]))
    assert not a.isclose(b) and a.isclose(B(b.params)) == a.isclose(b)


def test_isclose_refuses_other_groups_and_negative_tolerances() -> None:
    with pytest.raises(TypeError):
        SE2.identity().isclose(SO2.identity())
    with pytest.raises(ValueError):
        SE2.identity().isclose(SE2.identity(), atol=-1.0)
