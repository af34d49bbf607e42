"""Offline mapping (issue 16): ``localisation map`` writes a valid map with covariances and readings, refuses to
overwrite, keeps a partial map's gauge, reaches a small map error on a short simulation; and the loop closes: a
map built from one simulated run localises another run of the same world about as well as the true map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("yaml")

from lie_estimation import cli  # noqa: E402
from lie_estimation.eval.maps import map_error  # noqa: E402
from lie_estimation.io.map_estimates import read_map_estimates  # noqa: E402
from lie_estimation.lie.se2 import SE2  # noqa: E402
from lie_estimation.pipelines.mapping import map_bag  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402
from lie_estimation.pipelines.simulate import SimulationConfig, simulate  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402

# One world (a grid of landmarks in a fixed box does not depend on the seed), two drives of it.
WORLD = dict(scenario="circle", group="se2", duration=30.0, odom_rate=50.0, layout="grid", box=(-8, -8, 8, 8),
             grid_spacing=4.0)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("mapping")
    out = {}
    for name, seed in (("a", 1), ("b", 2)):
        sim = simulate(SimulationConfig(seed=seed, **WORLD))
        sim.write_bag(d / f"{name}.mcap")
        sim.write_map(d / f"{name}_map.yaml")
        out[name], out[name + "_map"] = d / f"{name}.mcap", d / f"{name}_map.yaml"
    out["dir"] = d
    return out


@pytest.fixture(scope="module")
def built(world):
    """The map of run a, built through the command line."""
    path = world["dir"] / "built.yaml"
    status = cli.main(["map", str(world["a"]), "--output", str(path), "--mode", "se2", "--reference",
                       str(world["a_map"])])
    assert status == 0
    return path


def test_the_map_command_writes_a_valid_map_with_covariances_and_readings(world, built, capsys):
    m = LandmarkMap.from_file(built)  # the localiser's reader takes the file (and ignores the extra keys)
    truth = LandmarkMap.from_file(world["a_map"])
    covs, counts = read_map_estimates(built)
    assert m.dim == 2 and m.frame_id == "map"
    seen = set(m.ids.tolist())
    assert seen <= set(truth.ids.tolist()) and len(seen) >= 0.8 * len(truth)
    assert set(covs) == seen and set(counts) == seen
    for j, C in covs.items():
        assert C.shape == (2, 2) and np.linalg.eigvalsh(C)[0] > 0
        assert counts[j] >= 1
    # the readings are those of the bag: the smoother's observation count
    res = map_bag(world["a"], mode="se2")
    assert sum(counts.values()) == res.smooth.report.counters["observations"]
    # the marginal σ describes the error: the aligned residuals are within a few σ (loose: a short run)
    e = map_error({j: m[j] for j in seen}, truth)
    assert e.rmse < 0.05
    sig = np.sqrt(np.mean([np.trace(C) for C in covs.values()]))
    assert e.rmse < 4 * sig + 0.01


def test_the_map_command_refuses_to_overwrite_and_to_write_over_an_input(world, built, capsys):
    before = built.read_bytes()
    assert cli.main(["map", str(world["a"]), "--output", str(built), "--mode", "se2"]) == 1
    assert "exists" in capsys.readouterr().err
    assert built.read_bytes() == before
    partial = world["dir"] / "partial_in.yaml"
    partial.write_text(world["a_map"].read_text())
    before = partial.read_bytes()
    for flags in ([], ["--force"]):
        status = cli.main(["map", str(world["a"]), "--output", str(partial), "--map", str(partial)] + flags)
        assert status == 1
        assert "is the input" in capsys.readouterr().err
        assert partial.read_bytes() == before
    # checked before the work: a missing reference is named, no output appears
    out = world["dir"] / "never.yaml"
    assert cli.main(["map", str(world["a"]), "--output", str(out), "--mode", "se2", "--reference",
                     str(world["dir"] / "nope.yaml")]) == 1
    assert not out.exists()


def test_a_partial_map_anchors_the_frame(world, tmp_path):
    truth = LandmarkMap.from_file(world["a_map"])
    # a partial map in another frame: the truth moved by a rigid motion, every third landmark
    T = SE2.exp(np.array([3.0, -2.0, 0.8]))
    keep = truth.ids[::3]
    moved = LandmarkMap.from_arrays(keep, T.act(truth.positions[::3]), frame_id="site")
    path = tmp_path / "partial.yaml"
    moved.to_yaml(path)
    out = tmp_path / "full.yaml"
    # identity start: the first pose is not known in the partial map's frame, the known landmarks say where it is
    params = tmp_path / "p.yaml"
    params.write_text("initial_pose: identity\n")
    assert cli.main(["map", str(world["a"]), "--output", str(out), "--map", str(path), "--params", str(params)]) == 0
    m = LandmarkMap.from_file(out)
    covs, _ = read_map_estimates(out)
    assert m.frame_id == "site"
    for j in keep.tolist():  # known landmarks kept exactly, without covariance
        assert np.array_equal(m[j], moved[j]) and j not in covs
    assert set(covs) == set(m.ids.tolist()) - set(keep.tolist())
    # the added landmarks are in the partial map's frame: small error without any alignment
    est = {j: m[j] for j in covs}
    e = map_error(est, {j: T.act(truth[j]) for j in truth.ids.tolist()}, "none")
    assert e.rmse < 0.05, e


def test_map_error_recovers_a_rigid_motion():
    rng = np.random.default_rng(3)
    b = rng.uniform(-10, 10, (12, 2))
    T = SE2.exp(np.array([1.0, 2.0, -2.5]))
    e = map_error(dict(enumerate(T.act(b))), dict(enumerate(b)))
    assert e.rmse < 1e-12 and e.common == 12
    assert np.allclose(e.transform.act(T.act(b)), b)
    with pytest.raises(ValueError, match="needs 2"):
        map_error({0: b[0]}, dict(enumerate(b)))


def test_bad_optional_keys_are_refused(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("frame_id: map\nlandmarks:\n- id: 1\n  position: [0.0, 1.0]\n  covariance: [1.0, 2.0, 2.0, 1.0]\n")
    assert len(LandmarkMap.from_file(p)) == 1  # the localiser does not look at it
    with pytest.raises(ValueError, match="positive definite"):
        read_map_estimates(p)
    p.write_text("frame_id: map\nlandmarks:\n- id: 1\n  position: [0.0, 1.0]\n  readings: -3\n")
    with pytest.raises(ValueError, match="non-negative integer"):
        read_map_estimates(p)


def test_relocalising_on_a_saved_map_closes_the_loop(world, built):
    """Map from run a, localise run b on it: the ATE after the se2 alignment (the saved map has its own frame,
    the first pose's, which differs from the world's by the map's error relative to the start) is within 1.2x of
    localising b on the true map."""
    p = ReplayParams(alignment="se2")
    on_built = replay(world["b"], built, p).report.ate_position
    on_truth = replay(world["b"], world["b_map"], p).report.ate_position
    assert on_built <= 1.2 * on_truth, (on_built, on_truth)


@pytest.mark.parametrize("group", ["se2", "se3"])
def test_a_map_in_the_first_poses_frame_is_moved_into_the_truths_before_matching(group):
    from lie_estimation.eval.maps import in_truth_frame, match_by_position
    from lie_estimation.eval.trajectory import Trajectory
    from lie_estimation.lie import GROUPS

    G = GROUPS[group]
    rng = np.random.default_rng(3)
    truth = G.exp(rng.normal(size=(20, G.DoF)))
    K = G.exp(np.array([2.0, -1.0, 0.8] if group == "se2" else [2.0, -1.0, 0.5, 0.3, -0.2, 0.8]))
    stamps = np.arange(20, dtype=np.int64) * 100_000_000
    gt, est = Trajectory(stamps, truth), Trajectory(stamps, K.inverse() @ truth)  # est in another frame
    survey = {j: rng.uniform(-5, 5, G.dim) for j in range(8)}
    mapped = {1_000_000_000 + j: K.inverse().act(b) for j, b in survey.items()}  # the same map, in est's frame
    moved = in_truth_frame(mapped, est, gt)
    assert match_by_position(moved, survey) == {1_000_000_000 + j: j for j in survey}
    assert all(np.allclose(moved[1_000_000_000 + j], b, atol=1e-9) for j, b in survey.items())
    assert len(match_by_position(mapped, survey)) < len(survey)  # unmoved, the frames disagree
    assert in_truth_frame(mapped, est, None) == mapped  # without ground truth: as they are
