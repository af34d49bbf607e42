"""Smoothing the bundled bags: accuracy against the ESKF, NEES, self-calibration of an injected bias, the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lie_estimation.landmarks import LandmarkMap
from lie_estimation.replay import ReplayParams, initial_state, read_bag, replay
from lie_estimation.se2 import SE2
from lie_estimation.smoothing import optimize
from lie_estimation.smoothing.bag import build_graph, pose_marginals, smooth_bag
from lie_estimation.timeline import OdometryEvent

BAGS = Path(__file__).resolve().parents[1] / "bags"
CASES = ["se2_circle", "se3_figure8"]


def _paths(name):
    return BAGS / f"{name}.mcap", BAGS / f"{name}_map.yaml"


@pytest.mark.parametrize("name", CASES)
def test_smoother_beats_the_filter_and_is_consistent(name):
    bag, lmap = _paths(name)
    s = smooth_bag(bag, lmap).report.to_dict()
    f = replay(bag, lmap).report.to_dict()
    assert s["samples"]["associated"] == f["samples"]["associated"]
    assert s["ate"]["position_rmse_m"] <= f["ate"]["position_rmse_m"]
    key = "heading_rmse_rad" if "heading_rmse_rad" in s["ate"] else "rotation_rmse_rad"
    assert s["ate"][key] <= f["ate"][key]
    # the smoothed covariances describe the errors: mean NEES within 10% of the DoF (the exact 95% interval
    # assumes independent samples; consecutive smoothed errors are strongly correlated)
    nees = s["nees"]
    assert abs(nees["mean"] - nees["expected"]) <= 0.1 * nees["expected"], nees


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


def _filter(events, lm, X0, P0):
    from lie_estimation.replay import make_filter, run_filter

    return run_filter(events, make_filter(SE2, ReplayParams(), lm, X0, P0)).estimates


def test_self_calibration_recovers_injected_twist_bias():
    # (v_x, v_y, ω) as in eq. (111). A 0.1 rad/s ω bias (half the circle's turn rate) sends both the ESKF and the
    # dead reckoning out of the landmark factors' basin on this bag, so LM stalls in a local minimum: see docs.
    bias = np.array([0.05, 0.0, 0.02])
    events, lm, X0, P0 = _events_with_bias("se2_circle", bias)
    init = _filter(events, lm, X0, P0)  # the ESKF's estimate as initial guess, as smooth_bag does with a map
    g, stamps, _ = build_graph(SE2, events, lm, X0, P0, calibrate=True, initial=init)
    res = optimize(g)
    assert res.converged
    from lie_estimation.smoothing import marginal_covariances

    c = g.value("c").params
    sig = np.sqrt(np.diag(marginal_covariances(g, ["c"])["c"]))
    assert np.all(np.abs(c - bias) < 3 * sig), (c, sig)
    # without calibration the same data fit much worse
    g2, _, _ = build_graph(SE2, events, lm, X0, P0, calibrate=False, initial=init)
    assert optimize(g2).chi2 > res.chi2 + 100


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
