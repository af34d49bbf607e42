"""Smoothing the bundled and simulated bags: accuracy against the ESKF, NEES (one run and Monte Carlo), the gauge
without a map, self-calibration of a large injected bias from the registered start, the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.eval.metrics import nees, nees_monte_carlo
from lie_estimation.pipelines.replay import ReplayParams, initial_state, read_bag, replay
from lie_estimation.lie.se2 import SE2
from lie_estimation.smoothing import optimize
from lie_estimation.pipelines.smooth import build_graph, pose_marginals, register_poses, smooth_bag
from lie_estimation.filter.timeline import OdometryEvent

BAGS = Path(__file__).resolve().parents[1] / "bags"
CASES = ["se2_circle", "se3_figure8"]


def _paths(name):
    return BAGS / f"{name}.mcap", BAGS / f"{name}_map.yaml"


@pytest.mark.parametrize("name", CASES)
def test_smoother_beats_the_filter_and_is_consistent(name):
    bag, lmap = _paths(name)
    s = smooth_bag(bag, lmap).report.to_dict()
    # the smoother's default start is the ground truth (it runs no global initialisation): the filter's too
    f = replay(bag, lmap, ReplayParams(initial_pose="ground_truth")).report.to_dict()
    assert s["samples"]["associated"] == f["samples"]["associated"]
    assert s["ate"]["position_rmse_m"] <= f["ate"]["position_rmse_m"]
    key = "heading_rmse_rad" if "heading_rmse_rad" in s["ate"] else "rotation_rmse_rad"
    assert s["ate"][key] <= f["ate"][key]
    # the smoothed covariances describe the errors: mean NEES within 10% of the DoF. The single-run 95% interval
    # of the report assumes 6001 independent samples; smoothed errors are correlated over seconds, and over 10
    # seeds the single-run mean spreads with σ 0.12 (SE2) / 0.27 (SE3), so 10% is about ±2.3σ. The rigorous check
    # is the Monte Carlo test below.
    test = s["nees"]
    assert abs(test["mean"] - test["expected"]) <= 0.1 * test["expected"], test


def _events_with_bias(name, bias):
    bag, lmap = _paths(name)
    lm = LandmarkMap.from_yaml(lmap)
    params = ReplayParams()
    ev = read_bag(bag, lm, params, SE2)
    out = []
    for e in ev.events:
        if isinstance(e, OdometryEvent):
            tw = np.array(e.twist, dtype=np.float64)
            tw[[0, 1, 5]] += bias
            e = OdometryEvent(e.stamp_ns, tw, e.covariance)
        out.append(e)
    X0, P0 = initial_state(SE2, params, ev.ground_truth)
    return out, lm, X0, P0


def test_self_calibration_recovers_a_large_injected_twist_bias():
    # (v_x, v_y, ω) as in eq. (111); ω off by half the circle's turn rate. Started from the filter's estimate (which
    # integrates the biased odometry) LM ended in a local minimum at χ² 5.1e5; started from the poses registered
    # on the landmarks, as smooth_bag does with a map, it converges to the bias (χ² 9440).
    bias = np.array([0.1, 0.05, -0.1])
    events, lm, X0, P0 = _events_with_bias("se2_circle", bias)
    anchors = register_poses(SE2, events, lm)
    g, stamps, _ = build_graph(SE2, events, lm, X0, P0, calibrate=True, anchors=anchors)
    res = optimize(g)
    assert res.converged
    from lie_estimation.smoothing import marginal_covariances

    c = g.value("c").params
    sig = np.sqrt(np.diag(marginal_covariances(g, ["c"])["c"]))
    assert np.all(np.abs(c - bias) < 3 * sig), (c, sig)
    # without calibration the same data fit much worse
    g2, _, _ = build_graph(SE2, events, lm, X0, P0, calibrate=False, anchors=anchors)
    assert optimize(g2).chi2 > res.chi2 + 100


def test_registered_poses_ignore_the_odometry():
    # the poses from the landmark readings alone are within a few σ of the truth however biased the odometry is
    events, lm, X0, P0 = _events_with_bias("se2_circle", np.array([0.3, 0.0, 0.2]))
    A = register_poses(SE2, events, lm)
    gt = read_bag(_paths("se2_circle")[0], lm, ReplayParams(), SE2).ground_truth
    j = np.searchsorted(gt.stamps, A.stamps)
    assert len(A) > 500 and np.array_equal(gt.stamps[j], A.stamps)
    e = gt.poses[j].rminus(A.poses)
    assert np.sqrt(np.mean(e[:, :2] ** 2)) < 0.1 and np.sqrt(np.mean(e[:, 2] ** 2)) < 0.03


def _monte_carlo_nees(tmp_path, scenario, group, mapless, seeds, duration=10.0):
    from lie_estimation.pipelines.simulate import SimulationConfig, simulate

    values = []
    for s in seeds:
        sim = simulate(SimulationConfig(scenario=scenario, group=group, duration=duration, seed=s))
        bag, lmap = tmp_path / f"{s}.mcap", tmp_path / f"{s}.yaml"
        sim.write_bag(bag)
        sim.write_map(lmap)
        est = smooth_bag(bag, None if mapless else lmap, mode=group).estimates
        i = np.searchsorted(sim.stamps_ns, est.stamps)
        assert np.array_equal(sim.stamps_ns[i], est.stamps)
        values.append(nees(est.poses, est.covariances, type(est.poses)(sim.truth.params[i])))
    return nees_monte_carlo(np.array(values), est.poses.DoF)


@pytest.mark.parametrize("scenario,group,mapless", [("figure8", "se3", False), ("circle", "se2", True)],
                         ids=["se3-known-map", "se2-unknown-landmarks"])
def test_smoother_marginals_are_consistent_over_monte_carlo_runs(tmp_path, scenario, group, mapless):
    # The rigorous test (docs/metrics.md): at each time the NEES averaged over M independent runs against the M-run
    # χ² interval. One run's time average is not: its samples are correlated (measured over 10 runs of the 60 s
    # figure-eight, the single-run mean NEES spreads with σ 0.27 around 6.03, i.e. ~170 independent samples, not
    # 6001). Without a map the poses are relative to the first one (the gauge); with the first pose's prior
    # spread along the trajectory instead, as before, the runs' NEES was 0.2-0.45 (under-confident).
    mc = _monte_carlo_nees(tmp_path, scenario, group, mapless, seeds=range(11, 17))
    assert mc.overall.consistent, mc.overall
    assert mc.fraction_inside >= 0.85, mc.fraction_inside


def test_pose_marginals_match_dense_inverse():
    events, lm, X0, P0 = _events_with_bias("se2_circle", np.zeros(3))
    events = [e for e in events if e.stamp_ns <= events[0].stamp_ns + 3_000_000_000]  # 3 s: a small graph
    g, stamps, _ = build_graph(SE2, events, None, X0, P0, calibrate=True)  # landmarks and bias estimated
    optimize(g)
    keys = [("x", i) for i in range(len(stamps))]
    from lie_estimation.smoothing.solver import Linearization

    lin = Linearization(g)
    data, _, _, _ = lin.linearize({G: np.array(g.params(G)) for G in g.groups})
    Sigma = np.linalg.inv(lin.matrix(data).toarray())
    got = pose_marginals(g, keys)
    G, idx = g.indices(keys)
    for k, c in enumerate(lin.cols[G][idx]):
        np.testing.assert_allclose(got[k], Sigma[c:c + 3, c:c + 3], rtol=1e-6, atol=1e-12)


def test_unknown_landmarks_are_mapped():
    bag, lmap = _paths("se2_circle")
    res = smooth_bag(bag, None, mode="se2")
    truth = LandmarkMap.from_yaml(lmap)
    assert len(res.landmarks) >= 20
    err = [np.linalg.norm(p - truth[j]) for j, p in res.landmarks.items()]
    assert max(err) < 0.15, max(err)


def test_cli_smooth(tmp_path, capsys):
    from lie_estimation.cli import main

    bag, lmap = _paths("se2_circle")
    tum = tmp_path / "t.txt"
    assert main(["smooth", str(bag), "--map", str(lmap), "--calibrate", "--tum", str(tum)]) == 0
    out = capsys.readouterr().out
    assert "ATE position RMSE" in out and "estimated twist bias" in out
    lines = [ln for ln in tum.read_text().splitlines() if not ln.startswith("#")]
    assert len(lines) == 6001
    assert main(["smooth", str(bag)]) == 2  # no map and no mode


def test_without_a_map_the_covariances_are_relative_to_the_first_pose():
    # every factor but x0's prior is invariant under a global transformation, so x0 ends exactly at the prior mean
    # and the reported covariances of x1.. are those of the graph with x0 held fixed (the dense inverse), x0's is P0
    from lie_estimation.pipelines.smooth import _anchored_marginals
    from lie_estimation.smoothing.solver import Linearization

    events, lm, X0, P0 = _events_with_bias("se2_circle", np.zeros(3))
    events = [e for e in events if e.stamp_ns <= events[0].stamp_ns + 3_000_000_000]
    g, stamps, _ = build_graph(SE2, events, None, X0, P0)
    optimize(g, relative_tolerance=1e-12, absolute_tolerance=1e-12)
    keys = [("x", i) for i in range(len(stamps))]
    np.testing.assert_allclose(g.value(keys[0]).rminus(X0), 0.0, atol=1e-9)
    got = _anchored_marginals(g, keys, P0)
    assert not g.fixed_mask(SE2)[0]  # restored
    np.testing.assert_allclose(got[0], P0)
    g.set_fixed(keys[0], True)
    lin = Linearization(g)
    data, _, _, _ = lin.linearize({G: np.array(g.params(G)) for G in g.groups})
    Sigma = np.linalg.inv(lin.matrix(data).toarray())
    G, idx = g.indices(keys)
    for k, c in enumerate(lin.cols[G][idx][1:], start=1):
        np.testing.assert_allclose(got[k], Sigma[c:c + 3, c:c + 3], rtol=1e-6, atol=1e-14)
    # and they are smaller than the world-frame marginals, which carry x0's prior along
    g.set_fixed(keys[0], False)
    world = pose_marginals(g, keys)
    assert np.all(np.trace(world[1:], axis1=1, axis2=2) > np.trace(got[1:], axis1=1, axis2=2))
