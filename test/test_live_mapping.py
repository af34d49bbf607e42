"""Live mapping (issue 16 §2): the augmented landmark's covariance is the inverse observation's, a run with every
landmark known is the plain ESKF's, max_landmarks bounds the state, snapshots restore exactly, the live map is
about as good as the offline one, and ``replay --map-output`` writes it."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("yaml")

from lie_estimation import cli  # noqa: E402
from lie_estimation.eval.maps import map_error  # noqa: E402
from lie_estimation.filter.mapping import MappingFilter, landmark_jacobian  # noqa: E402
from lie_estimation.io.map_estimates import read_map_estimates  # noqa: E402
from lie_estimation.lie.se2 import SE2  # noqa: E402
from lie_estimation.lie.se3 import SE3  # noqa: E402
from lie_estimation.pipelines.mapping import map_bag  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402
from lie_estimation.pipelines.simulate import IdlessSimulationConfig, SimulationConfig, simulate  # noqa: E402
from lie_estimation.sensors.cartesian import CartesianLandmarkModel  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from lie_estimation.sensors.polar import PolarLandmarkModel, cartesian_to_polar  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("live")
    sim = simulate(SimulationConfig(scenario="circle", group="se2", duration=20.0, odom_rate=20.0, seed=5,
                                    layout="grid", box=(-8, -8, 8, 8), grid_spacing=4.0))
    sim.write_bag(d / "r.mcap")
    sim.write_map(d / "r_map.yaml")
    return d / "r.mcap", d / "r_map.yaml"


def _numeric_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, dtype=np.float64)
    return np.stack([(f(x + e) - f(x - e)) / (2 * eps) for e in np.eye(len(x)) * eps], axis=-1)


@pytest.mark.parametrize("group", [SE2, SE3])
@pytest.mark.parametrize("kind", ["cartesian", "polar"])
def test_a_new_landmark_gets_the_inverse_observation_covariance(group, kind):
    rng = np.random.default_rng(7)
    X = group.exp(rng.normal(size=group.DoF))
    S = group.exp(0.2 * rng.normal(size=group.DoF))
    model = CartesianLandmarkModel(S) if kind == "cartesian" else PolarLandmarkModel(S)
    A = rng.normal(size=(group.DoF, group.DoF))
    P0 = 0.01 * (A @ A.T) + 1e-3 * np.eye(group.DoF)
    d = group.dim
    q = np.array([3.0, -1.0, 0.5][:d])
    y = q if kind == "cartesian" else cartesian_to_polar(q)[0]
    R = np.diag([0.02, 0.01, 0.015][:d]) ** 2
    f = MappingFilter(X, P0, landmark_model=model, dim=d)
    (c,) = f.correct_landmarks([9], y[None], R[None], LandmarkMap({}, dim=d))
    assert c.reason == "added" and f.landmark_ids == (9,)

    def inverse(x_tangent, yy):  # b = (X ⊕ δx)·S·q(y), by the model's own prediction inverted numerically
        Xp = X.rplus(x_tangent)
        qq = yy if kind == "cartesian" else _polar_inverse(yy)
        return (Xp @ S).act(qq)

    assert np.allclose(f.landmarks[0], inverse(np.zeros(group.DoF), y), atol=1e-9)
    Gx = _numeric_jacobian(lambda t: inverse(t, y), np.zeros(group.DoF))
    Gy = _numeric_jacobian(lambda yy: inverse(np.zeros(group.DoF), yy), y)
    P = f.full_covariance()
    D = group.DoF
    assert np.allclose(P[D:, D:], Gx @ P0 @ Gx.T + Gy @ R @ Gy.T, rtol=1e-5, atol=1e-10)
    assert np.allclose(P[D:, :D], Gx @ P0, rtol=1e-5, atol=1e-10)
    # the landmark Jacobian of the update: −H_ρ R_Xᵀ, against differences of the model's prediction
    _, Hx = model.predict(X, f.landmarks[0])
    num = _numeric_jacobian(lambda b: model.predict(X, b)[0], f.landmarks[0])
    assert np.allclose(landmark_jacobian(X, Hx), num, atol=1e-6)


def _polar_inverse(y):
    from lie_estimation.sensors.polar import polar_to_cartesian

    return polar_to_cartesian(y)[0]


def test_with_every_landmark_known_it_is_the_plain_filter(run):
    bag, truth = run
    plain = replay(bag, truth, ReplayParams(initial_pose="ground_truth"))
    live = replay(bag, truth, ReplayParams(mapping=True))  # its default start falls back to ground_truth (mapping)
    assert live.report.counters["landmarks_in_state"] == 0 and live.report.counters["added"] == 0
    a, b = plain.run.estimates, live.run.estimates
    assert np.array_equal(a.stamps, b.stamps)
    assert np.allclose(a.poses.params, b.poses.params, atol=1e-9)
    assert np.allclose(a.covariances, b.covariances, atol=1e-12)


def test_max_landmarks_bounds_the_state_and_counts_the_refused(run):
    bag, _ = run
    r = replay(bag, None, ReplayParams(mapping=True, mode="se2", max_landmarks=4))
    c = r.report.counters
    assert c["landmarks_in_state"] == 4 and c["added"] == 4 and c["map_full"] > 0
    assert r.filter.full_covariance().shape == (3 + 2 * 4,) * 2
    assert c["accepted"] > 0  # it keeps localising on the four it has


def test_snapshots_restore_exactly():
    f = MappingFilter(SE2.identity(), np.eye(3) * 1e-4, dim=2)
    empty = LandmarkMap({}, dim=2)
    f.correct_landmarks([1, 2], np.array([[2.0, 0.5], [1.0, -1.0]]), 0.05, empty)
    s = f.save_state()
    before = (f.X.params.copy(), f.full_covariance().copy(), f.landmarks.copy(), f.counts)
    f.predict(np.array([0.1, 0.0, 0.05]), np.eye(3) * 1e-4)
    f.correct_landmarks([1, 3], np.array([[1.9, 0.4], [0.5, 0.5]]), 0.05, empty)
    assert len(f.landmark_ids) == 3
    f.restore_state(s)
    assert np.array_equal(f.X.params, before[0]) and np.array_equal(f.full_covariance(), before[1])
    assert np.array_equal(f.landmarks, before[2]) and f.counts == before[3] and f.landmark_ids == (1, 2)
    # a landmark re-added after the rewind goes where it belongs
    f.correct_landmarks([3], np.array([[0.5, 0.5]]), 0.05, empty)
    assert f.landmark_ids == (1, 2, 3) and f.full_covariance().shape == (9, 9)


def test_the_live_map_is_about_as_good_as_the_offline_one(run):
    bag, truth = run
    ref = LandmarkMap.from_file(truth)
    live = replay(bag, None, ReplayParams(mapping=True, mode="se2"))
    est = dict(zip(live.filter.landmark_ids, live.filter.landmarks))
    offline = map_bag(bag, ReplayParams(mode="se2"), reference=ref)
    e_live = map_error(est, ref)
    assert e_live.common == offline.error.common
    assert e_live.rmse <= 1.5 * offline.error.rmse, (e_live.rmse, offline.error.rmse)


def test_replay_map_output_writes_the_map_with_a_partial_map_fixed(run, tmp_path, capsys):
    bag, truth = run
    full = LandmarkMap.from_file(truth)
    part = LandmarkMap.from_arrays(full.ids[::2], full.positions[::2])
    part_path = tmp_path / "part.yaml"
    part.to_yaml(part_path)
    params = tmp_path / "p.yaml"
    params.write_text("mapping: true\nmapping_min_separation: 0.5\n")
    out = tmp_path / "out.yaml"
    assert cli.main(["replay", str(bag), "--map", str(part_path), "--params", str(params), "--map-output",
                     str(out)]) == 0
    m = LandmarkMap.from_file(out)
    covs, counts = read_map_estimates(out)
    for j in part.ids.tolist():
        assert np.array_equal(m[j], part[j]) and j not in covs
    assert covs and set(covs) == set(counts) == set(m.ids.tolist()) - set(part.ids.tolist())
    assert map_error({j: m[j] for j in covs}, full, "none").rmse < 0.1
    # refused: an existing output without --force; --map-output without mapping
    assert cli.main(["replay", str(bag), "--map", str(part_path), "--params", str(params), "--map-output",
                     str(out)]) == 1
    assert cli.main(["replay", str(bag), "--map", str(truth), "--map-output", str(tmp_path / "x.yaml")]) == 2
    assert "mapping: true" in capsys.readouterr().err
    with pytest.raises(ValueError, match="max_landmarks"):
        ReplayParams(mapping=True, max_landmarks=-1)
    with pytest.raises(ValueError, match="mapping"):
        ReplayParams(mapping="yes")


# ---------------------------------------------------------------------------------------------------------------
# Readings without ids (issue 16 §3)
# ---------------------------------------------------------------------------------------------------------------
def test_jcbb_rejects_pairings_that_are_only_individually_compatible():
    from lie_estimation.filter.association import jcbb

    # two readings, two landmarks; every pair passes the individual gate, and reading 0 is nearest to landmark 0
    # and so is reading 1: nearest neighbour would pair both with 0. Jointly, {0→0, 1→1} is inconsistent (say the
    # two corrections pull the pose apart) while {0→1, 1→0} is consistent.
    ind = np.array([[0.5, 1.0], [0.4, 1.2]])

    def joint(pairs):
        if set(pairs) >= {(0, 0), (1, 1)}:
            return 100.0
        return sum(ind[i, j] for i, j in pairs)

    assert jcbb(ind, joint, lambda n: 5.99 * n) == [1, 0]
    # nothing compatible: nothing paired
    assert jcbb(np.full((2, 2), np.inf), joint, lambda n: 5.99 * n) == [-1, -1]


def test_simulator_id_less_and_clutter_options_leave_the_true_readings_alone():
    base = dict(duration=5.0, odom_rate=50.0, seed=3)
    plain = simulate(SimulationConfig(**base))
    other = simulate(IdlessSimulationConfig(**base, clutter=0.2, no_ids=True))
    assert np.array_equal(plain.twists, other.twists)
    n = 0
    for a, b in zip(plain.readings, other.readings):
        k = len(a.ids)
        assert np.array_equal(a.ids, b.ids[:k]) and np.array_equal(a.points, b.points[:k])
        assert b.clutter == len(b.ids) - k and np.all(b.ids[k:] == 2**32 - 1)
        n += b.clutter
    assert n > 0


def test_id_less_readings_with_clutter_build_the_map_without_spurious_landmarks(tmp_path):
    from lie_estimation.filter.association import NO_ID

    world = dict(scenario="circle", group="se2", duration=12.0, odom_rate=20.0, seed=4, layout="grid",
                 box=(-8, -8, 8, 8), grid_spacing=4.0)
    ids_sim = simulate(SimulationConfig(**world))
    sim = simulate(IdlessSimulationConfig(**world, clutter=0.05, no_ids=True))
    ids_sim.write_bag(tmp_path / "ids.mcap")
    sim.write_bag(tmp_path / "noid.mcap")
    truth = LandmarkMap.from_arrays(sim.landmark_ids, sim.landmark_positions)
    p = ReplayParams(mapping=True, mode="se2", initial_sigma=1e-6)
    with_ids = replay(tmp_path / "ids.mcap", None, p)
    r = replay(tmp_path / "noid.mcap", None, p)
    f = r.filter
    assert sum(x.clutter for x in sim.readings) > 0
    assert len(f.landmark_ids) == len(with_ids.filter.landmark_ids)
    assert all(j >= 1_000_000_000 and j != NO_ID for j in f.landmark_ids)
    # every landmark of the map is a true one: each lies near a true landmark, none near another's match
    near = [int(np.argmin(np.linalg.norm(truth.positions - b, axis=1))) for b in f.landmarks]
    assert len(set(near)) == len(near)
    est = {int(truth.ids[k]): b for k, b in zip(near, f.landmarks)}
    assert map_error(est, truth, "none").rmse < 0.1
    # a promoted landmark is created at its first sighting (Timeline relabelling), the next ones associated to it:
    # the run is the run with ids, down to the one reading both gate
    assert r.report.counters["timeline_rewinds"] > 0
    assert r.report.counters["gated"] == with_ids.report.counters["gated"]
    assert r.report.ate_position <= 1.05 * with_ids.report.ate_position
    # offline: `localisation map` gives the id-less readings ids by one run of the live association, then smooths
    off_ids = map_bag(tmp_path / "ids.mcap", ReplayParams(mode="se2"), reference=truth)
    off = map_bag(tmp_path / "noid.mcap", ReplayParams(mode="se2"), reference=truth)
    assert len(off.ids) == len(off_ids.ids) and off.error.common == off_ids.error.common
    assert off.error.rmse <= 1.5 * off_ids.error.rmse, (off.error.rmse, off_ids.error.rmse)


def test_a_promoted_landmark_never_seen_again_is_removed_exactly_and_its_id_not_reused():
    from lie_estimation.filter.association import NO_ID, TENTATIVE_TIMEOUT

    f = MappingFilter(SE2.identity(), np.eye(3) * 1e-6, dim=2)
    empty = LandmarkMap({}, dim=2)
    true = np.array([[2.0, 0.0], [0.0, 2.0], [3.0, 3.0]])
    clutter = np.array([[-2.0, -2.0]])

    def message(points):
        f.correct_landmarks(np.full(len(points), NO_ID, dtype=np.uint32), points, 0.05, empty)

    for _ in range(3):  # three sightings of each: the true landmarks and a clutter point promoted together
        message(np.vstack([true, clutter]))
    ids = f.landmark_ids
    assert len(ids) == 4 and f.counts["promoted"] == 4
    gone = ids[int(np.argmin(np.linalg.norm(f.landmarks - clutter[0], axis=1)))]
    for _ in range(TENTATIVE_TIMEOUT):  # the true ones stay in view, the clutter is never seen again
        message(true)
    assert f.landmark_ids == ids and f.counts["pruned"] == 0
    before = f.full_covariance()
    keep = [k for k, j in enumerate(ids) if j != gone]
    cols = np.concatenate([np.arange(3)] + [3 + 2 * k + np.arange(2) for k in keep])
    message(np.array([[-6.0, 5.0]]))  # one message later: a far point (tentative only, no update)
    assert f.counts["pruned"] == 1 and gone not in f.landmark_ids and len(f.landmark_ids) == 3
    assert np.array_equal(f.full_covariance(), before[np.ix_(cols, cols)])  # marginalised out, nothing else moved
    for _ in range(2):
        message(np.array([[-6.0, 5.0]]))
    assert len(f.landmark_ids) == 4 and f.landmark_ids[-1] > gone  # a new landmark, a new id


def test_an_empty_map_file_says_its_dimension_and_seeds_a_mapping_replay(run, tmp_path):
    from lie_estimation.io.map_estimates import estimated_map_text

    text = estimated_map_text("map", [], np.zeros((0, 2)))
    assert "dim: 2" in text and "landmarks: []" in text
    empty = tmp_path / "empty.yaml"
    empty.write_text(text)
    m = LandmarkMap.from_yaml(empty)
    assert len(m) == 0 and m.dim == 2 and m.frame_id == "map"
    with pytest.raises(ValueError, match="no landmarks .*'dim: 2' or 'dim: 3'"):
        LandmarkMap.from_dict({"frame_id": "map", "landmarks": []})
    with pytest.raises(ValueError, match="an empty map's positions"):
        estimated_map_text("map", [], [])
    bag, _ = run
    r = replay(bag, empty, ReplayParams(mapping=True, mode="se2"))
    assert len(r.filter.landmark_ids) > 5 and r.landmark_map.dim == 2


def test_tentative_entries_are_assigned_jointly_not_reading_by_reading():
    from lie_estimation.filter.association import assign_tentative, fuse_tentative

    C = np.eye(2) * 0.01
    # entry 0 at x = 0, entry 1 at x = 0.3; reading a at 0.14 (nearest entry 0, by a hair), reading b at -0.1
    tentative = ((np.array([0.0, 0.0]), C, 1, 0, ((0, 0),)), (np.array([0.3, 0.0]), C, 1, 0, ((0, 1),)))
    pts = [(np.array([0.14, 0.0]), C), (np.array([-0.1, 0.0]), C)]
    # reading by reading, a would take entry 0 and push b out to a new entry; jointly, b takes 0 and a takes 1
    assert assign_tentative(tentative, 1, pts) == [1, 0]
    new, confirmed = fuse_tentative(tentative, 1, pts, [(1, 0), (1, 1)], [1, 0])
    assert confirmed == [None, None] and len(new) == 2 and [e[2] for e in new] == [2, 2]
    assert new[0][4] == ((0, 0), (1, 1)) and new[1][4] == ((0, 1), (1, 0))
    # an entry already seen in this message takes no second reading (the nearer reading gets the one left);
    # outside the gate, a new entry
    assert assign_tentative(tentative[:1] + ((tentative[1][0], C, 1, 1, ((1, 5),)),), 1, pts) == [-1, 0]
    assert assign_tentative(tentative, 1, [(np.array([5.0, 5.0]), C)]) == [-1]
