"""The node with ``global_localisation`` (issue 15): initialising → tracking on the library's self-starting filter
(the estimates equal the offline ones of the same code path), nothing published before the commit, ~/reset back
to initialising, ~/set_pose overriding the search, a clear start-up error for a map too small."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from std_srvs.srv import Trigger  # noqa: E402

from lie_estimation import SE2  # noqa: E402
from lie_estimation.filter.auto_start import make_auto_filter  # noqa: E402

from localisation import params as node_params  # noqa: E402
from test_node import (BAG2, MAP2, assert_same_estimates, bag_events, bag_prefix, context,  # noqa: E402,F401
                       harness, _pose_with_cov)
from test_param_schema import _node_values  # noqa: E402


def test_node_initialises_from_readings_then_tracks(harness):  # noqa: F811
    h = harness(global_localisation=True)
    assert h.loc.auto_status == "initialising"
    raw = bag_prefix(BAG2, 1.0)
    first = next(i for i, r in enumerate(raw) if r[0] == "/landmarks")  # the first reading, not yet covered
    h.feed(raw[:first + 1])
    assert h.poses == []  # no made-up pose before the commit
    d, status = h.latest_diagnostics()
    assert d["localisation_status"] == "initialising" and status.level == b"\x01"
    assert int(d["init_readings_held"]) >= 1
    h.feed(raw[first + 1:])
    assert h.loc.auto_status == "tracking" and h.poses
    d, _ = h.latest_diagnostics()
    assert d["localisation_status"] == "tracking" and d["relocalisations"] == "0"
    # the same code path as `localisation replay` with initial_pose: auto
    cfg = h.loc.config
    tl = make_auto_filter(cfg.group, cfg.replay_params, cfg.landmark_map, cfg.landmark_model)
    events, _ = bag_events(BAG2, MAP2, "se2")
    ref = [(e.stamp_ns, e.X, e.P) for e in tl.feed(events[: len(raw)]) if not e.revised]
    assert_same_estimates(h.poses, ref, tol=1e-9)
    # ~/reset: initialising again; ~/set_pose: tracking from that pose at once
    assert h.call(h.reset_client, Trigger.Request()).success
    assert h.loc.auto_status == "initialising"
    X = SE2.from_xytheta(2.0, -1.0, 0.4)
    n = len(h.poses)
    h.send("set_pose", _pose_with_cov(X, np.diag([0.2, 0.1, 0.05]) ** 2, stamp_ns=raw[-1][1]))
    assert h.loc.auto_status == "tracking" and len(h.poses) == n + 1


def test_node_refuses_a_map_too_small_for_global_localisation():
    values = _node_values(global_localisation=True, landmark_map_file="", **{"landmarks.ids": [3],
                                                                             "landmarks.positions": [1.0, 2.0]})
    with pytest.raises(node_params.ParameterError) as err:
        node_params.validate(values)
    assert err.value.name == "global_localisation" and "at least 2 landmarks" in str(err.value)
    # with an initial pose the search is off and the small map is fine
    node_params.validate({**values, "initial_pose": [0.0, 0.0, 0.0]})
