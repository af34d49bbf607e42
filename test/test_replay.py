"""`localisation replay`: the bundled bags' figures, outlier robustness, outputs and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("scipy")

from lie_estimation.io import bagio  # noqa: E402
from lie_estimation.cli import main  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402
from lie_estimation.pipelines.simulate import SimulationConfig, simulate  # noqa: E402
from lie_estimation.eval.trajectory import read_tum  # noqa: E402

BAGS = Path(__file__).resolve().parent.parent / "bags"
BUNDLED = {
    "se2": (BAGS / "se2_circle.mcap", BAGS / "se2_circle_map.yaml"),
    "se3": (BAGS / "se3_figure8.mcap", BAGS / "se3_figure8_map.yaml"),
}
# The bundled bags' figures with the default parameters started from the ground truth (deterministic: same bag,
# same code, same numbers; the default start, auto, covers the committed part only and dead-reckons from the
# commit). Changing the filter changes them; re-measure with `localisation replay BAG --map MAP --params P --json`,
# P holding `initial_pose: ground_truth`, and update.
PINNED = {
    "se2": {"ate": 0.01745, "dr_ate": 0.5443},
    "se3": {"ate": 0.0201, "dr_ate": 0.4579},
}


def _ate(report: dict) -> float:
    return report["ate"]["position_rmse_m"]


@pytest.fixture(scope="module", params=sorted(BUNDLED))
def bundled(request):
    bag, mp = BUNDLED[request.param]
    return request.param, replay(bag, mp, ReplayParams(initial_pose="ground_truth"))


def test_bundled_bags_beat_dead_reckoning_fivefold_and_match_pinned_figures(bundled):
    mode, r = bundled
    rep = r.report.to_dict()
    ate, dr = _ate(rep), rep["dead_reckoning"]["ate_position_rmse_m"]
    assert ate <= 0.2 * dr, (ate, dr)
    assert ate == pytest.approx(PINNED[mode]["ate"], abs=2e-4)
    assert dr == pytest.approx(PINNED[mode]["dr_ate"], abs=2e-4)
    # every ground-truth time is covered and the filter kept its inputs
    assert rep["samples"]["associated"] == rep["samples"]["ground_truth"] > 5000
    assert r.run.counters["invalid"] == 0 and r.bag.counts["malformed"] == 0


def test_bundled_bags_nis_is_consistent(bundled):
    _, r = bundled
    rep = r.report.to_dict()
    assert rep["nis"]["consistent"], rep["nis"]
    # NEES of one run: errors are correlated in time, so only a loose band is meaningful here; the 50-run
    # Monte Carlo check of the χ² interval is in test_consistency.py
    dof = r.group.DoF
    assert 0.7 * dof < rep["nees"]["mean"] < 1.3 * dof


def _simulated(tmp_path: Path, name: str, **kw) -> tuple[Path, Path]:
    sim = simulate(SimulationConfig(duration=30.0, seed=11, **kw))
    bag, mp = tmp_path / f"{name}.mcap", tmp_path / f"{name}_map.yaml"
    sim.write_bag(bag)
    sim.write_map(mp)
    return bag, mp


@pytest.mark.parametrize("group", ["se2", "se3"])
def test_five_percent_outliers_cost_at_most_twenty_percent_ate(tmp_path, group):
    clean = replay(*_simulated(tmp_path, "clean", group=group))
    dirty = replay(*_simulated(tmp_path, "dirty", group=group, outliers=0.05))
    a_clean = _ate(clean.report.to_dict())
    a_dirty = _ate(dirty.report.to_dict())
    assert dirty.run.counters["gated"] > 0.8 * 0.05 * dirty.run.counters["accepted"]
    assert a_dirty <= 1.2 * a_clean, (a_dirty, a_clean)
    # without the gate the outliers do real damage: the gate is what protects the estimate
    ungated = replay(*_simulated(tmp_path, "dirty2", group=group, outliers=0.05), params=ReplayParams(gate_probability=None))
    assert _ate(ungated.report.to_dict()) > 1.2 * a_clean


def test_cli_outputs(tmp_path, capsys):
    bag, mp = BUNDLED["se2"]
    out, tum, fig = tmp_path / "out.mcap", tmp_path / "traj.txt", tmp_path / "fig.png"
    assert main(["replay", str(bag), "--map", str(mp), "--output", str(out), "--tum", str(tum), "--plot", str(fig)]) == 0
    text = capsys.readouterr().out
    assert "ATE position RMSE" in text and "messages/s" in text and f"wrote plot: {fig}" in text
    with bagio.open_bag(out) as b:
        topics = b.topics
        assert topics[bagio.POSE_TOPIC].msgtype == bagio.POSE_WITH_COVARIANCE_STAMPED
        with bagio.open_bag(bag) as src:
            for name, info in src.topics.items():
                assert topics[name].count == info.count
        first = next(b.messages([bagio.POSE_TOPIC])).msg
        assert first.header.frame_id == "map"
        assert np.all(np.isfinite(first.pose.covariance))
    traj = read_tum(tum)
    assert len(traj) == topics[bagio.POSE_TOPIC].count
    assert fig.stat().st_size > 20_000
    assert main(["replay", str(bag), "--map", str(mp), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert _ate(data) == pytest.approx(PINNED["se2"]["ate"], abs=2e-4)


def test_clear_errors(tmp_path, capsys):
    bag, mp = BUNDLED["se2"]
    assert main(["replay", str(tmp_path / "nope.mcap"), "--map", str(mp)]) == 1
    assert "not found" in capsys.readouterr().err
    # a bag without the required topics names them
    sim = simulate(SimulationConfig(duration=2.0, seed=3))
    only_gt = tmp_path / "only_gt.mcap"
    with bagio.open_bag(bag) as src, bagio.BagWriter(only_gt) as w:
        for raw in src.raw([bagio.GROUND_TRUTH_TOPIC]):
            w.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
    assert main(["replay", str(only_gt), "--map", str(mp)]) == 1
    err = capsys.readouterr().err
    assert "/odom" in err and "not in the bag" in err and "/ground_truth" in err  # names what the bag has
    # a map missing ids the bag observes
    small_map = tmp_path / "small.yaml"
    small_map.write_text("frame_id: map\nlandmarks:\n  - {id: 0, position: [1.0, 2.0]}\n")
    assert main(["replay", str(bag), "--map", str(small_map)]) == 1
    assert "missing landmark id" in capsys.readouterr().err
    # bad parameters name the key
    params = tmp_path / "p.yaml"
    params.write_text("gate_probabilty: 0.99\n")
    assert main(["replay", str(bag), "--map", str(mp), "--params", str(params)]) == 2
    assert "gate_probabilty" in capsys.readouterr().err
    del sim


def test_rosbag2_directory_is_accepted(tmp_path):
    bag, mp = BUNDLED["se2"]
    d = tmp_path / "rosbag2_dir"
    with bagio.open_bag(bag) as src, bagio.BagWriter(d) as w:
        for raw in src.raw():
            w.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
    assert (d / "metadata.yaml").is_file()
    a = _ate(replay(d, mp).report.to_dict())
    assert a == pytest.approx(PINNED["se2"]["ate"], abs=2e-4)


def test_clouds_in_a_sensor_frame_need_the_extrinsic(tmp_path):
    import dataclasses

    bag, mp = BUNDLED["se2"]
    moved = tmp_path / "laser.mcap"
    with bagio.open_bag(bag) as src, bagio.BagWriter(moved) as w:
        for m in src.messages():
            msg = m.msg
            if m.topic == bagio.LANDMARKS_TOPIC:
                msg = dataclasses.replace(msg, header=dataclasses.replace(msg.header, frame_id="laser"))
            w.write(m.topic, m.log_time_ns, msg, m.msgtype)
    with pytest.raises(ValueError, match="laser.*sensor_extrinsic"):
        replay(moved, mp)
    # the identity extrinsic gives back the body-frame result exactly
    r = replay(moved, mp, ReplayParams(sensor_extrinsic=[0.0, 0.0, 0.0]))
    assert _ate(r.report.to_dict()) == pytest.approx(PINNED["se2"]["ate"], abs=2e-4)
