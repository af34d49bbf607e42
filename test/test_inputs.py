"""The inputs of the offline commands (replay, smooth): parameter and map files, maps that do not fit the bag,
runs that reject most of their input, bags without landmarks and recordings that were never closed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

pytest.importorskip("rosbags")
pytest.importorskip("scipy")

from lie_estimation.io import bagio  # noqa: E402
from lie_estimation.cli import main  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from lie_estimation.pipelines.replay import ParameterValueError, ReplayParams, replay  # noqa: E402
from lie_estimation.io.yamlio import YAMLInputError, load_yaml  # noqa: E402

BAGS = Path(__file__).resolve().parent.parent / "bags"
SE2_BAG, SE2_MAP = BAGS / "se2_circle.mcap", BAGS / "se2_circle_map.yaml"
SE3_BAG, SE3_MAP = BAGS / "se3_figure8.mcap", BAGS / "se3_figure8_map.yaml"
SE2_DR_ATE = 0.5443  # dead reckoning of the SE2 bag (test_replay.PINNED)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and "Traceback" not in err, err
    return err


# ----------------------------------------------------------------------------------------------------------------
# A map of the wrong dimension (issue 13 item 6)
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["replay", "smooth"])
@pytest.mark.parametrize("bag, mp, dims", [(SE3_BAG, SE2_MAP, ("2D", "3D")), (SE2_BAG, SE3_MAP, ("3D", "2D"))])
def test_a_map_of_another_dimension_than_the_clouds_is_a_usage_error(command, bag, mp, dims, capsys):
    assert main([command, str(bag), "--map", str(mp)]) == 2
    err = _one_line_error(capsys)
    assert mp.name in err and "/landmarks" in err and f"is {dims[0]}" in err and f"are {dims[1]}" in err, err


def test_an_explicit_mode_se2_still_reads_the_xy_of_3d_clouds(tmp_path):
    # documented in messages.landmarks_from_cloud: asked for explicitly, so not an error
    p = ReplayParams(mode="se2")
    from lie_estimation.pipelines.replay import bag_landmark_dimension, choose_group
    from lie_estimation.lie.se2 import SE2

    m = LandmarkMap.from_yaml(SE2_MAP)
    assert choose_group(p, m, SE2_MAP, bag_landmark_dimension(SE3_BAG, p), "/landmarks") is SE2


# ----------------------------------------------------------------------------------------------------------------
# ReplayParams validates every field as the node does (issue 13 item 7)
# ----------------------------------------------------------------------------------------------------------------
BAD_VALUES = [
    ("sensor_extrinsic", [0, 0, math.nan]),
    ("sensor_extrinsic", [0, 0, 0, 0, 0, 0, 2.0]),  # not a unit quaternion
    ("sensor_extrinsic", [0, 0]),
    ("initial_pose", [math.inf, 0, 0]),
    ("initial_pose", "origin"),
    ("initial_sigma", [0.1, 0.0, 0.1]),
    ("initial_sigma", math.nan),
    ("initial_sigma", [0.1, 0.1]),
    ("gate_probability", 0.0),
    ("gate_probability", 1.5),
    ("gate_probability", math.nan),
    ("gate_probability", "0.9"),
    ("lag", True),
    ("lag", -1.0),
    ("lag", math.nan),
    ("max_dt", 0.0),
    ("max_dt", "abc"),
    ("rpe_distance", math.inf),
    ("alignment", "best"),
    ("mode", "se4"),
    ("noise", None),
    ("odom_topic", ""),
    ("twist_covariance", [0.1] * 5),
    ("twist_covariance", [0.1] * 5 + [math.nan]),
    ("twist_covariance", ["a"] * 6),
    ("twist_variance_floor", [True] * 6),
    ("sensor_delay_sigma", -0.1),
    ("sensor_pose_tau", 0.0),
    ("stereo_camera", "wide"),
]


@pytest.mark.parametrize("name, value", BAD_VALUES, ids=[f"{n}={v!r}" for n, v in BAD_VALUES])
def test_every_bad_parameter_value_is_refused_naming_the_key(name, value):
    with pytest.raises(ParameterValueError) as info:
        ReplayParams(**{name: value})
    assert info.value.name == name and str(info.value).startswith(name), str(info.value)


def test_mode_constrains_the_pose_forms():
    ReplayParams(mode="se3", sensor_extrinsic=[0, 0, 0, 0, 0, 0, 1])
    with pytest.raises(ParameterValueError, match="sensor_extrinsic"):
        ReplayParams(mode="se3", sensor_extrinsic=[0, 0, 0])
    with pytest.raises(ParameterValueError, match="initial_pose"):
        ReplayParams(mode="se2", initial_pose=[0, 0, 0, 0, 0, 0, 1])


def test_nan_extrinsic_in_a_params_file_is_one_line_naming_file_line_and_key(tmp_path, capsys):
    params = tmp_path / "p.yaml"
    params.write_text("lag: 0.5\nsensor_extrinsic: [0, 0, .nan]\n")
    assert main(["replay", str(SE2_BAG), "--map", str(SE2_MAP), "--params", str(params)]) == 2
    err = _one_line_error(capsys)
    assert f"{params}, line 2 (key sensor_extrinsic)" in err and "finite" in err, err


# ----------------------------------------------------------------------------------------------------------------
# Parameter and map YAML (issue 13 item 9)
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, line, key, words", [
    ("lag: 0.5\nnoise: [sample\nmax_dt: 1\n", 2, "noise", "not valid YAML"),
    ("lag: 0.5\ninitial_pose: !!python/object/apply:os.system [echo hi]\n", 2, "initial_pose", "python/object"),
    ("lag: 0.5\nmax_dt: abc\n", 2, "max_dt", "must be a number"),
    ("lag: 0.5\ngate_probability: 0.9\nlag: 1\n", 3, "lag", "duplicate key"),
    ("max_dt: 0.1\ngate_probabilty: 0.99\n", 2, "gate_probabilty", "unknown parameter"),
    ("lag: yes please\n", 1, "lag", "must be a number"),
])
def test_params_file_errors_are_one_line_with_file_line_and_key(tmp_path, capsys, text, line, key, words):
    params = tmp_path / "params.yaml"
    params.write_text(text)
    for command in ("replay", "smooth"):
        assert main([command, str(SE2_BAG), "--map", str(SE2_MAP), "--params", str(params)]) == 2
        err = _one_line_error(capsys)
        assert f"{params}, line {line} (key {key})" in err and words in err, err


def test_python_tags_are_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    params = tmp_path / "params.yaml"
    params.write_text(f"lag: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(YAMLInputError):
        ReplayParams.from_yaml(params)
    assert not marker.exists()


def test_yaml_12_numbers_are_numbers(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("gate_probability: 1e-4\ntwist_variance_floor: [1e-6, 1E-6, 2.5e6, 1.5e+3, .5e3, -0e0]\n"
                      "lag: 5E-1\n")
    with pytest.raises(ParameterValueError, match="twist_variance_floor"):  # a quoted number is a string
        ReplayParams.from_dict({"twist_variance_floor": [1.0] * 5 + ["1e-6"]})
    p = ReplayParams.from_yaml(params)
    assert p.gate_probability == 1e-4 and p.lag == 0.5
    assert list(p.twist_variance_floor) == [1e-6, 1e-6, 2.5e6, 1.5e3, 500.0, 0.0]
    # what stays a string in YAML 1.2 stays a string
    data, _ = load_yaml(_write(tmp_path / "s.yaml", "a: 1e\nb: e5\nc: '1e-4'\nd: 1_000\n"))
    assert data == {"a": "1e", "b": "e5", "c": "1e-4", "d": 1000}


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_map_files_use_the_same_loader(tmp_path, capsys):
    m = LandmarkMap.from_yaml(_write(tmp_path / "m.yaml", "frame_id: map\nlandmarks:\n"
                                     "  - {id: 1, position: [1e-3, 2E2]}\n"))
    assert m.positions.tolist() == [[1e-3, 200.0]]
    bad = _write(tmp_path / "bad.yaml", "frame_id: map\nlandmarks:\n  - {id: 1, position: !!python/tuple [1, 2]}\n")
    with pytest.raises(YAMLInputError, match=r"bad.yaml, line \d+ \(key landmarks\)"):
        LandmarkMap.from_yaml(bad)
    dup = _write(tmp_path / "dup.yaml", "frame_id: map\nlandmarks:\n  - {id: 1, position: [1, 2], id: 2}\n")
    with pytest.raises(YAMLInputError, match="duplicate key 'id'"):
        LandmarkMap.from_yaml(dup)
    assert main(["replay", str(SE2_BAG), "--map", str(bad)]) == 2
    assert "bad.yaml, line 3 (key landmarks)" in _one_line_error(capsys)


def test_an_empty_map_file_names_no_python_argument(tmp_path, capsys):
    empty = _write(tmp_path / "empty.yaml", "frame_id: map\nlandmarks: []\n")
    assert main(["replay", str(SE2_BAG), "--map", str(empty)]) == 1
    err = _one_line_error(capsys)
    assert "no landmarks" in err and "dim=" not in err and "give no map" in err, err


# ----------------------------------------------------------------------------------------------------------------
# Most readings rejected (issue 13 item 8)
# ----------------------------------------------------------------------------------------------------------------
def test_a_run_rejecting_most_readings_says_so_first_and_fails(tmp_path, capsys):
    params = _write(tmp_path / "gate.yaml", "gate_probability: 0.5\n")  # a χ² gate at 50 %: half are gated
    args = ["replay", str(SE2_BAG), "--map", str(SE2_MAP), "--params", str(params)]
    assert main(args) == 3
    cap = capsys.readouterr()
    first = cap.out.splitlines()[0]
    assert first.startswith("error:") and "landmark readings rejected" in first and "gated" in first, first
    assert "max-rejected" in cap.err
    assert main(args + ["--max-rejected", "0.9"]) == 0
    assert not capsys.readouterr().out.startswith("error")
    assert main(args + ["--json"]) == 3
    data = json.loads(capsys.readouterr().out)
    assert data["status"] == "error" and data["notes"][0].startswith("error:")
    assert 0.5 < data["rejections"]["readings_rejected_fraction"] < 0.6


def test_zero_readings_accepted_is_always_an_error(tmp_path, capsys):
    params = _write(tmp_path / "gate.yaml", "gate_probability: 1e-9\n")
    assert main(["replay", str(SE2_BAG), "--map", str(SE2_MAP), "--params", str(params),
                 "--max-rejected", "1"]) == 3
    out = capsys.readouterr().out
    assert out.startswith("error: no landmark reading accepted"), out[:200]


@pytest.mark.parametrize("command", ["replay", "smooth"])
def test_a_bag_of_unreadable_clouds_fails_in_both_commands(tmp_path, capsys, command):
    bag = tmp_path / "broken_clouds.mcap"
    with bagio.open_bag(SE2_BAG) as src, bagio.BagWriter(bag) as w:
        for raw in src.raw():
            data = raw.data[:40] if raw.topic == bagio.LANDMARKS_TOPIC else raw.data  # cut short: malformed
            w.write_raw(raw.topic, raw.log_time_ns, data, raw.msgtype)
    assert main([command, str(bag), "--map", str(SE2_MAP), "--max-rejected", "1"]) == 3
    cap = capsys.readouterr()
    first = cap.out.splitlines()[0]
    assert first.startswith("error:") and ("no landmark reading accepted" in first or "none of the 600" in first)
    assert "error:" in cap.err


def test_the_bundled_bag_passes_the_default_threshold_and_fails_a_zero_one(capsys):
    assert main(["replay", str(SE2_BAG), "--map", str(SE2_MAP), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["status"] == "ok" and data["rejections"]["rejected_readings"]["gated"] > 0
    assert main(["replay", str(SE2_BAG), "--map", str(SE2_MAP), "--max-rejected", "0"]) == 3


def test_max_rejected_is_documented_with_the_exit_status(capsys):
    assert main(["replay", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--max-rejected FRACTION" in text and "exit status" in text and "3 the run finished" in text
    assert main(["replay", str(SE2_BAG), "--map", str(SE2_MAP), "--max-rejected", "2"]) == 2


# ----------------------------------------------------------------------------------------------------------------
# Dead reckoning: no landmarks, no map (issue 12 §6)
# ----------------------------------------------------------------------------------------------------------------
def _without_landmarks(tmp_path: Path) -> Path:
    out = tmp_path / "odom_only.mcap"
    with bagio.open_bag(SE2_BAG) as src, bagio.BagWriter(out) as w:
        for raw in src.raw([bagio.ODOM_TOPIC, bagio.GROUND_TRUTH_TOPIC]):
            w.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
    return out


@pytest.mark.parametrize("case", ["no map", "no landmark topic", "neither"])
def test_dead_reckoning_replay_reports_and_plots(tmp_path, capsys, case):
    bag = SE2_BAG if case == "no map" else _without_landmarks(tmp_path)
    args = ["replay", str(bag)] + (["--map", str(SE2_MAP)] if case == "no landmark topic" else [])
    plot, tum = tmp_path / "fig.png", tmp_path / "traj.txt"
    assert main(args + ["--plot", str(plot), "--tum", str(tum)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("dead reckoning:"), out[:300]
    assert plot.stat().st_size > 10_000 and len(tum.read_text().splitlines()) == 6001 + 1  # a header line
    r = replay(bag, SE2_MAP if case == "no landmark topic" else None)
    assert r.dead_reckoning_only and r.group.__name__ == ("SE2" if case != "neither" else "SE3")
    rep = r.report.to_dict()
    # the filter on odometry alone is the dead reckoning, scored against the ground truth
    assert rep["ate"]["position_rmse_m"] == pytest.approx(rep["dead_reckoning"]["ate_position_rmse_m"], abs=1e-6)
    assert rep["ate"]["position_rmse_m"] == pytest.approx(SE2_DR_ATE, abs=2e-4)


# ----------------------------------------------------------------------------------------------------------------
# A recording that was never closed (issue 13 item 14)
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def uncompressed(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "plain.mcap"
    with bagio.open_bag(SE2_BAG) as src, bagio.BagWriter(path, compression="none") as w:
        for raw in src.raw():
            w.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
    return path


@pytest.mark.parametrize("compressed", [True, False], ids=["zstd", "none"])
@pytest.mark.parametrize("fraction", [0.5, 0.99])
def test_a_truncated_mcap_is_read_up_to_the_cut_with_a_warning(tmp_path, uncompressed, compressed, fraction, caplog):
    src = SE2_BAG if compressed else uncompressed
    data = src.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with bagio.open_bag(src) as whole:
        everything = list(whole.raw())
    with bagio.open_bag(cut) as bag:
        got = list(bag.raw())
        assert bag.truncation is not None and "killed.mcap" in bag.truncation
        assert f"read {len(got)} messages" in bag.truncation
        assert f"of {cut.stat().st_size} bytes" in bag.truncation
        assert bag.message_count == len(got) == sum(t.count for t in bag.topics.values())
    assert "killed.mcap is incomplete" in caplog.text
    # what was read is exactly the start of the recording, in log-time order
    assert got == everything[: len(got)]
    # an uncompressed chunk gives every complete message before the cut; zstd loses at most its last block
    assert len(got) >= (0.9 if compressed else 0.98) * fraction * len(everything), (len(got), len(everything))


def test_replay_of_a_truncated_bag_says_so_first(tmp_path, capsys):
    data = SE2_BAG.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: int(len(data) * 0.99)])
    for command in ("replay", "smooth"):
        assert main([command, str(cut), "--map", str(SE2_MAP)]) == 0
        first = capsys.readouterr().out.splitlines()[0]
        assert first.startswith("warning:") and "incomplete" in first and "messages" in first, first
    early = tmp_path / "early.mcap"
    early.write_bytes(data[: len(data) // 100])  # nothing complete yet: a clear error, not a traceback
    assert main(["replay", str(early), "--map", str(SE2_MAP)]) == 1
    err = _one_line_error(capsys)
    assert "early.mcap" in err and "incomplete" in err


def test_junk_is_still_refused(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP" + b"x" * 100)
    with pytest.raises(ValueError, match="junk.mcap"):
        bagio.open_bag(junk)
