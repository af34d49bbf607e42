"""The shared pieces the restructuring of issue 14 gave one home each: the group checks (lie/checks.py), the
value side of an element (lie/value.py), the SE(n) accessors (lie/rigid_motion.py), the consistency tests
(eval/consistency.py, re-exported by eval/metrics.py) and the simulator's scenarios (pipelines/scenarios.py)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SO2, SO3
from lie_estimation.cli.replay import fraction
from lie_estimation.eval import consistency, metrics
from lie_estimation.lie.base import LieGroup
from lie_estimation.lie.checks import as_float_array, check_finite, check_last_row, first_bad_index
from lie_estimation.lie.rigid_motion import RigidMotion
from lie_estimation.lie.value import GroupValue
from lie_estimation.pipelines import scenarios, simulate


def test_checks_name_the_first_bad_batch_index():
    a = np.zeros((2, 3, 4))
    a[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"^SE2\.x contains NaN or Inf at batch index \(1, 2\)$"):
        check_finite(a, "x", SE2)
    check_finite(np.zeros((2, 4)), "x", SE2)  # returns when nothing is bad
    assert first_bad_index(np.array([False, False, True])) == (2,)
    assert first_bad_index(np.array(True)) == ()
    M = np.broadcast_to(np.eye(3), (2, 3, 3)).copy()
    M[1, 2, 2] = np.nan
    with pytest.raises(ValueError, match=r"at batch index \(1,\) is not \(0, 0, 1\)"):
        check_last_row(M, "SE2")
    with pytest.raises(ValueError, match=r"must have shape \(\.\.\., 3\), got \(2, 4\)"):
        as_float_array(np.zeros((2, 4)), 3, "tangent vector")


def test_every_group_is_a_value_and_the_rigid_motions_share_their_accessors():
    for G in (SO2, SE2, SO3, SE3):
        assert issubclass(G, LieGroup) and issubclass(G, GroupValue)
        assert not hasattr(G.identity(), "__dict__")  # slots only: values stay small and immutable
    for G, R, n in ((SE2, SO2, 2), (SE3, SO3, 3)):
        assert issubclass(G, RigidMotion) and G._rotation_group is R
        assert G.rotation is RigidMotion.rotation and G.from_rotation_translation.__func__ is \
            RigidMotion.from_rotation_translation.__func__
        X = G.random(7, (4,))
        assert np.array_equal(X.translation, X.params[..., :n]) and type(X.rotation) is R
        assert G.from_rotation_translation(X.rotation, X.translation) == X
        with pytest.raises(TypeError, match=f"R must be an {R.__name__}, got"):
            G.from_rotation_translation(SO3.identity() if R is SO2 else SO2.identity(), np.zeros(n))


def test_metrics_re_exports_the_consistency_tests():
    for name in consistency.__all__:
        if name in metrics.__all__:
            assert getattr(metrics, name) is getattr(consistency, name)
    assert {"nees", "nis", "chi2_mean_test", "nees_monte_carlo", "effective_sample_size"} <= set(metrics.__all__)


def test_simulate_keeps_its_public_names():
    assert simulate.SCENARIOS is scenarios.SCENARIOS
    for name in simulate.__all__:
        assert hasattr(simulate, name), name
    with pytest.raises(ValueError, match="scenario must be one of circle, figure8, random_walk"):
        simulate.SimulationConfig(scenario="spiral").validate()


def test_max_rejected_fraction():
    assert fraction("0.25") == 0.25
    for bad in ("1.5", "-0.1", "half"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a fraction in"):
            fraction(bad)
