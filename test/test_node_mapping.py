"""Live mapping in the node (issue 16 §2): a mapping node fed a simulated bag maps it exactly as ``localisation
replay`` with ``mapping: true`` does, ``~/save_map`` writes that map (empty, partial, full) where
``map_output_file`` says and refuses clearly when it cannot, the map messages follow the map, the mapped landmarks
survive ``~/enable`` and ``~/set_pose`` and not ``~/reset``, and the parameters are checked.

The node runs in this process (``test_node``'s Harness and fixtures: a real rclpy node and a peer on a domain of
this process's own, one executor driven step by step); the bag's raw CDR messages are sent one at a time, each
waited for, so delivery is lossless and in the bag's order whatever the machine's load (no timing assertion).
"""

from __future__ import annotations


import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("rosbags")
pytest.importorskip("yaml")

from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from lie_estimation.eval.maps import map_error  # noqa: E402
from lie_estimation.filter.mapping import AUTO_ID_START, map_text  # noqa: E402
from lie_estimation.io import bagio  # noqa: E402
from lie_estimation.io import messages as M  # noqa: E402
from lie_estimation.io.map_estimates import read_map_estimates  # noqa: E402
from lie_estimation.lie.se2 import SE2  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, read_bag, replay  # noqa: E402
from lie_estimation.pipelines.simulate import IdlessSimulationConfig, SimulationConfig, simulate  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from localisation import params as node_params  # noqa: E402

from test_node import assert_pose_message, context, harness  # noqa: E402,F401 - the fixtures of test_node

SIGMA = [0.01, 0.01, 0.005]  # a small prior: the first pose defines the map frame (docs/mapping.md)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A short simulated SE(2) drive (ids on the readings), its true map, the raw messages and the offline replay
    with mapping from the same start."""
    d = tmp_path_factory.mktemp("nodemap")
    sim = simulate(SimulationConfig(scenario="circle", group="se2", duration=12.0, odom_rate=20.0, seed=3,
                                    layout="grid", box=(-8, -8, 8, 8), grid_spacing=4.0))
    bag, truth = d / "run.mcap", d / "run_map.yaml"
    sim.write_bag(bag)
    sim.write_map(truth)
    with bagio.open_bag(bag) as b:
        raw = [(r.topic, r.log_time_ns, bytes(r.data)) for r in b.raw([bagio.ODOM_TOPIC, bagio.LANDMARKS_TOPIC])]
    gt = read_bag(bag, LandmarkMap.from_yaml(truth), ReplayParams(mode="se2"), SE2).ground_truth
    p = gt.poses[0].params
    start = [float(p[0]), float(p[1]), float(np.arctan2(p[3], p[2]))]
    params = ReplayParams(mode="se2", mapping=True, initial_pose=start, initial_sigma=tuple(SIGMA))
    off = replay(bag, None, params)
    return dict(bag=bag, truth=truth, raw=raw, start=start, offline=off, dir=d)


def mapping_node(harness, world, **params):
    base = dict(mapping=True, landmark_map_file="", initial_pose=world["start"], initial_sigma=SIGMA,
                map_output_file=str(world["dir"] / "saved.yaml"))
    base.update(params)
    return harness(**base)


def save(h):
    client = h.peer.create_client(Trigger, "/localisation/save_map")
    return h.call(client, Trigger.Request())


def body(text):
    """The map text without its comment header."""
    return "\n".join(line for line in text.splitlines() if not line.startswith("#"))


def test_a_mapping_node_maps_a_bag_as_replay_does_and_saves_the_map(harness, world, tmp_path):
    out = tmp_path / "live_map.yaml"
    h = mapping_node(harness, world, map_output_file=str(out))
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    maps = []
    h.peer.create_subscription(PointCloud2, "/localisation/landmark_map", maps.append, latched)
    # nothing mapped yet: a valid EMPTY map, said so, which reads back and configures a mapping node
    r = save(h)
    assert r.success and "EMPTY" in r.message, r.message
    empty = LandmarkMap.from_yaml(out)
    assert len(empty) == 0 and empty.dim == 2 and empty.frame_id == "map"
    node_params.validate({**node_params.defaults(), "mapping": True, "landmark_map_file": str(out)})
    with pytest.raises(node_params.ParameterError, match="empty map: set mapping: true"):
        node_params.validate({**node_params.defaults(), "landmark_map_file": str(out)})

    h.feed(world["raw"])
    off = world["offline"]
    ref = off.run.estimates
    assert len(h.poses) == len(off.run.raw), "one pose per message, as the replay's estimates"
    last = {}
    for msg in h.poses:  # the last estimate of each stamp (a reading's update at an odometry stamp replaces it)
        last[M.stamp_to_ns(msg.header.stamp)] = msg
    assert sorted(last) == ref.stamps.tolist()
    for k, stamp in enumerate(ref.stamps.tolist()):
        assert_pose_message(last[stamp], ref.poses[k], ref.covariances[k], tol=1e-9)

    f, g = h.loc.mapping_filter, off.filter
    assert f.landmark_ids == g.landmark_ids and len(f.landmark_ids) >= 10
    np.testing.assert_allclose(f.landmarks, g.landmarks, atol=1e-9, rtol=0)
    values, _ = h.latest_diagnostics()
    assert int(values["landmarks_mapped"]) == len(g.landmark_ids) == int(values["mapping.added"])
    assert int(values["mapping.map_full"]) == 0 and int(values["map_landmarks"]) == len(g.landmark_ids)
    # the latched map follows the map (throttled: within a period or two, whatever the load)
    n = len(g.landmark_ids)
    h.spin_until(lambda: maps and maps[-1].width == n, f"~/landmark_map with the {n} mapped landmarks")

    r = save(h)
    assert r.success and f"{n} landmarks (0 known, {n} mapped)" in r.message, r.message
    text = out.read_text()
    assert body(text) == body(map_text(g, off.landmark_map))  # the map replay --map-output writes
    saved = LandmarkMap.from_yaml(out)
    covs, readings = read_map_estimates(out)
    assert sorted(covs) == sorted(readings) == sorted(saved.ids.tolist())
    assert min(readings.values()) >= 1
    truth = LandmarkMap.from_yaml(world["truth"])
    est = {int(j): saved[int(j)] for j in saved.ids.tolist()}
    err = map_error(est, truth, alignment="none")  # the map frame is the simulator's: the start was the truth's
    assert err.rmse < 0.1, err
    # and it is a map the node localises on
    cfg = node_params.validate({**node_params.defaults(), "landmark_map_file": str(out)})
    assert len(cfg.landmark_map) == n

    # ~/enable false -> true restarts the clock with the whole state: the map is kept as it is
    enable = h.peer.create_client(SetBool, "/localisation/enable")
    before = (h.loc.mapping_filter.landmark_ids, h.loc.mapping_filter.landmarks.copy())
    assert h.call(enable, SetBool.Request(data=False)).success
    assert h.call(enable, SetBool.Request(data=True)).success
    f = h.loc.mapping_filter
    assert f.landmark_ids == before[0]
    np.testing.assert_array_equal(f.landmarks, before[1])
    # ~/set_pose replaces the pose: the landmarks stay, with their own covariance, no longer tied to the old pose
    covs_before = f.landmark_covariances()
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = "map"
    msg.pose.pose.position.x, msg.pose.pose.position.y = 1.0, 2.0
    msg.pose.pose.orientation.w = 1.0
    n_before = h.loc.received["set_pose"]
    h.pubs["set_pose"].publish(msg)
    h.spin_until(lambda: h.loc.received["set_pose"] > n_before, "the pose to be set")
    f = h.loc.mapping_filter
    assert f.landmark_ids == before[0]
    np.testing.assert_array_equal(f.landmarks, before[1])
    np.testing.assert_allclose(f.landmark_covariances(), covs_before, atol=1e-15)
    np.testing.assert_allclose(f.X.params[:2], [1.0, 2.0])
    D = f.dof
    assert np.abs(f.full_covariance()[:D, D:]).max() == 0.0
    # ~/reset is a fresh start: the mapped landmarks are gone, the counters keep counting
    assert h.call(h.reset_client, Trigger.Request()).success
    assert h.loc.mapping_filter.landmark_ids == ()
    assert h.loc.mapping_counts()["added"] == n
    r = save(h)
    assert r.success and "EMPTY" in r.message, r.message


def test_save_map_refuses_clearly_and_the_node_runs_on(harness, world, tmp_path):
    h = mapping_node(harness, world, map_output_file="")
    r = save(h)
    assert not r.success and "map_output_file is not set" in r.message, r.message
    h.close()
    target = tmp_path / "not_yet" / "map.yaml"
    h = mapping_node(harness, world, map_output_file=str(target), max_landmarks=4, mapping_min_separation=5.0)
    r = save(h)
    assert not r.success and "does not exist" in r.message and str(target.parent) in r.message, r.message
    assert not target.exists()
    h.feed(world["raw"][:120])  # a few seconds: more than 4 landmarks in view
    values, _ = h.latest_diagnostics()
    assert int(values["landmarks_mapped"]) == 4 and int(values["mapping.map_full"]) > 0, values
    # the grid is 4 m apart: a new landmark beside one already mapped is closer than 5 m to it, counted and added
    assert 1 <= int(values["mapping.too_close"]) <= 3, values
    messages = " ".join(m.status[0].message for m in h.diagnostics)  # each WARN is in the period it happened
    assert "max_landmarks (4) reached" in messages and "closer than mapping_min_separation" in messages, messages
    target.parent.mkdir()
    r = save(h)  # the node ran on: once the directory is there, the save works
    assert r.success and "4 landmarks (0 known, 4 mapped)" in r.message, r.message
    assert len(LandmarkMap.from_yaml(target)) == 4


def test_a_partial_map_stays_fixed_and_is_replaced_only_when_named(harness, world, tmp_path):
    truth = LandmarkMap.from_yaml(world["truth"])
    keep = truth.ids.tolist()[::3]
    partial = tmp_path / "partial.yaml"
    partial.write_text("frame_id: map\nlandmarks:\n" + "".join(
        f"- {{id: {j}, position: [{float(truth[j][0])!r}, {float(truth[j][1])!r}]}}\n" for j in keep))
    original = partial.read_text()
    h = mapping_node(harness, world, landmark_map_file=str(partial), map_output_file=str(partial))
    h.feed(world["raw"][:200])
    f = h.loc.mapping_filter
    assert f.landmark_ids and not set(f.landmark_ids) & set(keep)  # the known ones are not estimated
    assert partial.read_text() == original  # nothing is written before ~/save_map
    r = save(h)
    assert r.success and f"({len(keep)} known, {len(f.landmark_ids)} mapped)" in r.message, r.message
    saved = LandmarkMap.from_yaml(partial)  # named explicitly: the input map is replaced, as asked
    covs, _ = read_map_estimates(partial)
    assert sorted(saved.ids.tolist()) == sorted(keep + list(f.landmark_ids))
    assert set(covs) == set(f.landmark_ids)  # the known landmarks carry no covariance
    for j in keep:
        np.testing.assert_array_equal(saved[j], truth[j])


def test_mapping_parameters_are_checked(tmp_path):
    base = {**node_params.defaults(), "mapping": True}
    cfg = node_params.validate(base)  # no map at all: an empty one, the identity start with a note
    assert len(cfg.landmark_map) == 0 and cfg.replay_params.mapping and "mapping: true" in cfg.start_note
    assert cfg.X0.params.tolist() == [0.0, 0.0, 1.0, 0.0]
    with pytest.raises(node_params.ParameterError, match="no landmark map"):
        node_params.validate(node_params.defaults())
    with pytest.raises(node_params.ParameterError, match="parameter 'global_localisation': mapping: true"):
        node_params.validate(base, given={"global_localisation"})
    for name, value, words in (("max_landmarks", -1, "must be an integer in"),
                               ("mapping_min_separation", -0.5, "a distance >= 0"),
                               ("map_output_file", "package://localisation/m.yaml", "not a package:// URL"),
                               ("map_output_file", str(tmp_path), "is a directory")):
        with pytest.raises(node_params.ParameterError, match=f"parameter '{name}'.*{words}") as err:
            node_params.validate({**base, name: value})
        assert err.value.name == name
    with pytest.raises(ValueError) as replay_err:  # the same words as --params
        ReplayParams(mapping=True, max_landmarks=-1)
    with pytest.raises(node_params.ParameterError) as node_err:
        node_params.validate({**base, "max_landmarks": -1})
    assert node_err.value.problem == replay_err.value.problem


def test_id_less_readings_with_clutter_are_associated_live_as_replay_does(harness, tmp_path):
    world = dict(scenario="circle", group="se2", duration=8.0, odom_rate=20.0, seed=4, layout="grid",
                 box=(-8, -8, 8, 8), grid_spacing=4.0)
    sim = simulate(IdlessSimulationConfig(**world, clutter=0.05, no_ids=True))
    sim.write_bag(tmp_path / "noid.mcap")
    with bagio.open_bag(tmp_path / "noid.mcap") as b:
        raw = [(r.topic, r.log_time_ns, bytes(r.data)) for r in b.raw([bagio.ODOM_TOPIC, bagio.LANDMARKS_TOPIC])]
    off = replay(tmp_path / "noid.mcap", None, ReplayParams(mode="se2", mapping=True, initial_pose="identity",
                                                           initial_sigma=tuple(SIGMA)))
    assert sum(x.clutter for x in sim.readings) > 0
    h = harness(mapping=True, landmark_map_file="", initial_sigma=SIGMA, global_localisation=False,
                map_output_file=str(tmp_path / "noid_map.yaml"))
    h.feed(raw)
    f, g = h.loc.mapping_filter, off.filter
    assert f.landmark_ids == g.landmark_ids and all(j >= AUTO_ID_START for j in f.landmark_ids)
    np.testing.assert_allclose(f.landmarks, g.landmarks, atol=1e-9, rtol=0)
    values, _ = h.latest_diagnostics()
    for key in ("associated", "tentative", "promoted"):
        assert int(values[f"mapping.{key}"]) == off.report.counters[key] > 0, key
    assert save(h).success
    assert sorted(LandmarkMap.from_yaml(tmp_path / "noid_map.yaml").ids.tolist()) == sorted(g.landmark_ids)
