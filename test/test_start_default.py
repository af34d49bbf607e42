"""The default start (issue 15): ``initial_pose`` left out is ``auto`` where it can work, in ``localisation replay``
(the node's side is in test_node_global.py); where it cannot (a map too small for a fix, no map or no landmark
readings, live mapping, ``imu_model``) the default falls back to the old start and says so, and an explicit
``initial_pose: auto`` is an error at start-up naming the reason."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("rosbags")

from lie_estimation.cli import main  # noqa: E402
from lie_estimation.filter.auto_start import auto_unsupported, resolve_start  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402

BAGS = Path(__file__).resolve().parent.parent / "bags"
BAG2, MAP2 = BAGS / "se2_circle.mcap", BAGS / "se2_circle_map.yaml"


def test_replay_with_default_params_starts_auto_commits_and_says_so(capsys):
    assert ReplayParams().initial_pose is None  # "auto where possible"
    assert main(["replay", str(BAG2), "--map", str(MAP2), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    start = out["start"]
    assert start["start"] == "auto" and "fallback" not in start
    assert start["commit_time_s"] is not None and 0.0 <= start["commit_time_s"] < 5.0
    assert start["relocalisations"] == 0
    assert any(n.startswith("start: auto (global initialisation), committed") for n in out["notes"])
    assert not any("not possible" in n for n in out["notes"])
    assert out["ate"]["position_rmse_m"] < 0.05  # the committed run tracks (0.0175 m from the ground truth)


def _fallback(r, reason):
    assert r.start["start"] == "ground_truth" and reason in r.start["fallback"]
    note = next(n for n in r.notes if n.startswith("note: the default start (initial_pose auto) is not possible"))
    assert reason in note and note.endswith("initial_pose ground_truth instead")
    assert "start: ground_truth (the bag's first ground-truth pose)" in r.notes


def test_replay_default_without_map_or_readings_falls_back_to_ground_truth_and_explicit_auto_fails(tmp_path, capsys):
    _fallback(replay(BAG2, None, ReplayParams()), "no landmark map (dead reckoning)")
    with pytest.raises(ValueError, match="initial_pose: auto cannot start this run: no landmark map"):
        replay(BAG2, None, ReplayParams(initial_pose="auto"))
    # the command: a usage error (exit status 2), one line naming the parameter and the reason
    (tmp_path / "p.yaml").write_text("initial_pose: auto\n")
    assert main(["replay", str(BAG2), "--params", str(tmp_path / "p.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["localisation replay: error: initial_pose: auto cannot start this run: no landmark map (dead "
                   "reckoning): no readings to find the pose from; give initial_pose (ground_truth, identity or a "
                   "pose) instead"]
    # a map, but no landmark topic in the bag: dead reckoning too
    no_topic = ReplayParams(landmarks_topic="/no_such_topic")
    _fallback(replay(BAG2, MAP2, no_topic), "no landmark readings (dead reckoning)")
    with pytest.raises(ValueError, match="cannot start this run: no landmark readings"):
        replay(BAG2, MAP2, ReplayParams(landmarks_topic="/no_such_topic", initial_pose="auto"))


def test_replay_default_with_a_map_no_fix_can_come_from_falls_back_and_explicit_auto_fails(tmp_path):
    good = LandmarkMap.from_yaml(MAP2)
    # the bag's ids (so the map is accepted) all at one place: no pose can be fixed from them
    one_place = LandmarkMap(list(zip(good.ids, [good.positions[0]] * len(good))), dim=2)
    r = replay(BAG2, one_place, ReplayParams())
    _fallback(r, "all at one place")
    with pytest.raises(ValueError, match="initial_pose: auto cannot start this run: the map's .* all at one place"):
        replay(BAG2, one_place, ReplayParams(initial_pose="auto"))
    # a map of one landmark: the shortfall is named (refused before the bag is read, so before its unknown ids)
    single = LandmarkMap([(int(good.ids[0]), good.positions[0])], dim=2)
    with pytest.raises(ValueError, match="needs a map of at least 2 landmarks .* the map has 1"):
        replay(BAG2, single, ReplayParams(initial_pose="auto"))
    assert "at least 2 landmarks" in auto_unsupported(ReplayParams(), single, 2)


@pytest.mark.parametrize("given, reason", [
    (dict(mapping=True), "mapping: true builds the map during the run"),
    (dict(imu_model="imu", mode="se3"), "imu_model 'imu': the state is not a pose alone"),
])
def test_mapping_and_imu_default_falls_back_and_explicit_auto_fails(given, reason):
    mp = LandmarkMap.from_yaml(BAGS / "se3_figure8_map.yaml") if given.get("mode") == "se3" else \
        LandmarkMap.from_yaml(MAP2)
    dim = mp.dim
    start, note = resolve_start(ReplayParams(**given), mp, dim)
    assert start == "ground_truth" and reason in note and "initial_pose ground_truth instead" in note
    # the node's fallback word
    assert resolve_start(ReplayParams(**given), mp, dim, fallback="identity")[0] == "identity"
    # explicit: refused by replay before the bag is read
    bag = BAGS / ("se3_figure8.mcap" if dim == 3 else "se2_circle.mcap")
    with pytest.raises(ValueError, match="initial_pose: auto cannot start this run: " + reason.split(":")[0]):
        replay(bag, mp, ReplayParams(initial_pose="auto", **given))
    # every other start is taken as it is, without a note
    for value in ("ground_truth", "identity", [0.0, 0.0, 0.0] if dim == 2 else [0, 0, 0, 0, 0, 0, 1.0]):
        assert resolve_start(ReplayParams(initial_pose=value, **given), mp, dim) == (value, None)


@pytest.fixture(scope="module")
def never_commits(tmp_path_factory) -> tuple[Path, Path]:
    """A bag whose sensor (0.6 m range) never sees enough landmarks at once for a fix: auto never commits."""
    from lie_estimation.pipelines.simulate import SimulationConfig, simulate

    d = tmp_path_factory.mktemp("never")
    sim = simulate(SimulationConfig(duration=5.0, seed=3, range_max=0.6))
    sim.write_bag(d / "b.mcap")
    sim.write_map(d / "m.yaml")
    return d / "b.mcap", d / "m.yaml"


def test_a_start_that_never_commits_is_an_error_not_a_report_of_nothing(never_commits, capsys):
    """No pose estimated is not a result: replay exits 3 with an error line first (its outputs still written), and
    an experiment task of that bag fails with the reason instead of a row of n/a figures."""
    from lie_estimation.experiments.runner import run_task
    from lie_estimation.filter.auto_start import start_failure

    bag, lmap = never_commits
    r = replay(bag, lmap, ReplayParams())
    assert r.start["start"] == "auto" and r.start["commit_time_s"] is None and len(r.run.estimates) == 0
    why = start_failure(r.start)
    assert why is not None and why.startswith("the global initialisation never committed (")
    assert main(["replay", str(bag), "--map", str(lmap), "--json"]) == 3
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["status"] == "error" and out["notes"][0] == f"error: {why}"
    assert cap.err.strip() == f"localisation replay: error: {why}"
    # a run that did commit says nothing of the kind
    assert start_failure(replay(BAG2, MAP2, ReplayParams()).start) is None
    assert start_failure({"start": "ground_truth"}) is None
    # the experiment runner: the task fails, with the reason
    from lie_estimation.experiments.experiment import Source, Task

    rec = run_task(Task("k", "replay", {}, Source("never", bag=str(bag), map=str(lmap)), "default", {}))
    assert rec["status"] == "failed" and rec["error"] == f"RuntimeError: {why}"
