"""The live node with an IMU (``imu_model``, localisation/imu.py, issue 17): a simulated IMU bag played into the
node (test/ros_player.py, /clock, paced by the node's poses) gives replay's trajectory on the same bag, the IMU
counters are right, a malformed Imu is counted and survived, ``~/set_pose`` keeps the velocity and the biases;
and at configure the node refuses what replay refuses.

One node process per live test, killed in a ``finally``; the module runs on its own ROS domain.
"""

from __future__ import annotations

import contextlib
from types import SimpleNamespace
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("rosbags")
pytest.importorskip("localisation.node")

import yaml  # noqa: E402

from lie_estimation.eval.metrics import evaluate  # noqa: E402
from lie_estimation.io.imu_cdr import ImuWriter  # noqa: E402
from lie_estimation.pipelines.imu_bag import map_dict, write_imu_bag  # noqa: E402
from lie_estimation.pipelines.params import ReplayParams  # noqa: E402
from lie_estimation.pipelines.replay import replay  # noqa: E402
from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_course_2d, simulate_imu_3d  # noqa: E402
from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent  # noqa: E402
from localisation import params as node_params  # noqa: E402
from localisation.imu import ImuInput  # noqa: E402

from ros_player import (LOSSLESS_DEPTH, POSE_TOPIC, REPO, PoseCollector, RosSession, as_int,  # noqa: E402
                        bag_initial_pose, domain_id_for, fresh_diagnostics, node_under_test, poses_to_trajectory,
                        reliable_qos, run_player, wait_for_poses, wait_until, write_params)

DOMAIN = domain_id_for(__name__)
START_TIMEOUT = 30.0
PLAY_TIMEOUT = 300.0  # a few seconds on an idle 2-core machine; a loaded one may be many times slower
CFG3 = ImuSimConfig(duration=3.0, imu_rate=100.0, landmark_rate=10.0, seed=2)
CFG2 = ImuSimConfig(duration=6.0, imu_rate=50.0, landmark_rate=2.0, max_landmarks=2, seed=3)
SIGMA3 = [0.1, 0.1, 0.1, 0.02, 0.02, 0.02]
SIGMA2 = [0.05, 0.05, 0.02]


def _imu_keys(cfg: ImuSimConfig, **kw) -> dict:
    """The IMU keys of the simulated sensor, the same for the node and for replay."""
    return dict(imu_gyro_noise_density=cfg.gyro_noise_density, imu_accel_noise_density=cfg.accel_noise_density,
                imu_gyro_bias_density=cfg.gyro_bias_density, imu_accel_bias_density=cfg.accel_bias_density,
                imu_gyro_bias_sigma=cfg.gyro_bias_sigma, imu_accel_bias_sigma=cfg.accel_bias_sigma, **kw)


@pytest.fixture(scope="module")
def ros() -> Iterator[tuple]:
    """(session, a /clock publisher of the test process to move the node's time on after a bag) on this module's
    domain."""
    from rosgraph_msgs.msg import Clock

    with RosSession(DOMAIN, "imu_test") as s:
        yield s, s.node.create_publisher(Clock, "/clock", reliable_qos(10))


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict:
    """mode -> (bag, map file, node parameters, offline replay result with the same parameters)."""
    root = tmp_path_factory.mktemp("imu_bags")
    out = {}
    for mode, run, keys in (
            ("se3", simulate_imu_3d(CFG3), _imu_keys(CFG3, imu_model="imu", imu_velocity_sigma=3.0,
                                                     initial_sigma=SIGMA3)),
            ("se2", simulate_course_2d(CFG2), _imu_keys(CFG2, imu_model="gyro_odometry", initial_sigma=SIGMA2))):
        bag, mp = root / f"{mode}.mcap", root / f"{mode}_map.yaml"
        write_imu_bag(run, bag)
        mp.write_text(yaml.safe_dump(map_dict(run)))
        init = bag_initial_pose(bag, mode)
        ref = replay(bag, mp, ReplayParams(mode=mode, initial_pose=init, **keys))
        out[mode] = (bag, mp, dict(mode=mode, initial_pose=init, **keys), ref)
    return out


@contextlib.contextmanager
def live_node(session: RosSession, tmp_path: Path, params: dict, map_file: Path) -> Iterator[tuple]:
    """The node with ``params``; yields (process, pose collector, diagnostics collector) once its pose output has
    matched our subscriber; the process is killed on the way out."""
    full = dict(landmark_map_file=str(map_file), use_sim_time=True, input_qos="reliable", input_queue_depth=1000,
                output_queue_depth=LOSSLESS_DEPTH, publish_tf=False, diagnostics_period=0.5)
    full.update(params)
    pfile = write_params(tmp_path / "params.yaml", **full)
    with node_under_test(session, pfile, DOMAIN, tmp_path, START_TIMEOUT) as running:
        yield running


def play(tmp_path: Path, bag: Path, topics: list) -> dict:
    """The player on ``bag``, one IMU or landmark message in flight (each is answered by a pose; the odometry of
    gyro_odometry is not), paced by the node's poses (waiting up to 30 s for each: a loaded machine is slower, the
    order must not change); returns its summary."""
    return run_player([bag, "--topics", *topics, "--rate", "0", "--follow", POSE_TOPIC, "--follow-topics", "/imu",
                       "/landmarks", "--window", "1", "--wait-subscribers", *topics], DOMAIN,
                      tmp_path, PLAY_TIMEOUT)


def _raw_publisher(session: RosSession, msgtype: type, topic: str):
    pub = session.node.create_publisher(msgtype, topic, reliable_qos(100))
    wait_until(lambda: pub.get_subscription_count() > 0, START_TIMEOUT, what=f"the node's {topic} subscription")
    return pub


@pytest.mark.parametrize("mode", ["se3", "se2"])
def test_live_imu_estimates_follow_the_offline_replay(ros, bags, tmp_path, mode):
    from sensor_msgs.msg import Imu

    session, clock = ros

    bag, mp, params, off = bags[mode]
    ref = off.run.estimates
    topics = ["/imu", "/landmarks"] + (["/odom"] if mode == "se2" else [])
    odometry = PoseCollector(session.node, "/localisation/odometry", "nav_msgs/msg/Odometry")
    with live_node(session, tmp_path, params, mp) as (proc, poses, diags):
        wait_until(lambda: odometry.publisher_count() > 0, START_TIMEOUT, what="~/odometry", alive=proc)
        stats = play(tmp_path, bag, topics)
        assert stats["stalls"] == 0, stats
        wait_for_poses(poses, len(ref), proc)
        sent = stats["sent"]
        counts = fresh_diagnostics(
            diags, lambda v: as_int(v, "imu_received") == sent["/imu"]
            and as_int(v, "landmark_messages_received") == sent["/landmarks"], 30, clock=clock,
            clock_from_ns=int(ref.stamps[-1]), alive=proc)
        live = poses_to_trajectory(poses.poses().last_per_stamp(), mode)
        # after the bag: malformed messages (truncated, NaN, saturated) and an old reading are counted, not fatal
        pub = _raw_publisher(session, Imu, "/imu")
        w, t_end = ImuWriter(), int(ref.stamps[-1])
        for data in (w.message(t_end + 10**7, [0, 0, 0], [0, 0, 9.8])[:-16], b"\x00\x01\x00\x00" + bytes(8),
                     w.message(t_end + 2 * 10**7, [np.nan, 0, 0], [0, 0, 9.8]),
                     w.message(t_end + 3 * 10**7, [0, 0, 50.0], [0, 0, 9.8]),
                     w.message(t_end - 10**6, [0, 0, 0], [0, 0, 9.8])):
            pub.publish(data)
        after = fresh_diagnostics(diags, lambda v: as_int(v, "imu_received") == sent["/imu"] + 5, 30, clock=clock,
                                  clock_from_ns=int(ref.stamps[-1]) + 10**9, alive=proc)
        session.node.destroy_publisher(pub)
        last_odom = odometry.messages()[-1]
        session.node.destroy_subscription(odometry.subscription)
        if mode == "se3":
            set_pose_and_check(session, clock, proc, poses, diags, after, int(ref.stamps[-1]))

    # lossless and every IMU reading used, as replay used them
    assert sent["/imu"] == off.bag.counts["imu"] == as_int(counts, "imu_accepted")
    for key in ("rejected_total", "dropped_too_late", "time_jump_resets", "imu_gaps", "imu_clock_jumps"):
        assert as_int(counts, key) == 0, (key, counts)
    assert counts["imu_model"] == params["imu_model"]
    assert float(counts["imu_clock_offset_s"]) == 0.0
    assert as_int(counts, "landmarks_accepted") == off.run.counters["accepted"]
    # the same trajectory: every offline stamp published, the same poses and covariances (measured: 1e-16)
    np.testing.assert_array_equal(live.stamps, ref.stamps)
    assert np.abs(live.poses.rminus(ref.poses)).max() < 1e-9
    assert np.abs(live.covariances - ref.covariances).max() < 1e-9
    rep = evaluate(live, off.bag.ground_truth, max_dt=off.params.max_dt)
    assert rep.ate_position == pytest.approx(off.report.ate_position, rel=1e-9)
    assert rep.ate_rotation == pytest.approx(off.report.ate_rotation, rel=1e-9)
    assert rep.ate_position < (0.1 if mode == "se3" else 0.3)
    # the bad messages after the bag: counted by reason, and the node still runs (live_node checks it)
    assert as_int(after, "rejected.malformed_imu") == 3, after
    assert as_int(after, "rejected.imu_saturated") == 1, after
    assert as_int(after, "rejected.imu_out_of_order") == 1, after
    assert as_int(after, "imu_accepted") == sent["/imu"]
    # ~/odometry's twist is the state's: imu, the velocity in the body frame, close to the true speed;
    # gyro_odometry, the wheel speed and the gyro's yaw rate minus the bias estimate
    tw = last_odom.twist
    speed = np.linalg.norm([tw.twist.linear.x, tw.twist.linear.y, tw.twist.linear.z])
    C = np.diag(np.reshape(tw.covariance, (6, 6)))
    if mode == "se3":
        assert speed == pytest.approx(float(after["velocity_mps"]), rel=1e-3)
        gt = off.bag.ground_truth  # the true speed, from the last two ground-truth poses
        true_speed = np.linalg.norm(gt.poses[-1].translation - gt.poses[-2].translation) / (
            1e-9 * (gt.stamps[-1] - gt.stamps[-2]))
        assert speed == pytest.approx(true_speed, rel=0.1)
        assert np.all(C > 0)
    else:
        assert C[0] > 0 and C[5] > float(after["gyro_bias_sigma"]) ** 2
        assert speed > 0.3 and abs(tw.twist.angular.z) < 1.0


def set_pose_and_check(session: RosSession, clock, proc, poses, diags, before: dict, t_end: int) -> None:
    """~/set_pose on the node after the bag: the pose and covariance given are published, the velocity and the
    biases are kept (docs/node.md "IMU")."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    pub = _raw_publisher(session, PoseWithCovarianceStamped, "/localisation/set_pose")
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = "map"
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_end + 5 * 10**8, 10**9)
    msg.pose.pose.position.x, msg.pose.pose.orientation.w = 1.0, 1.0
    msg.pose.covariance = (np.eye(6) * 0.01).reshape(36).tolist()
    n = len(poses)
    pub.publish(msg)
    wait_until(lambda: len(poses) > n, 30, what="the pose set", alive=proc)
    # the new pose's position sigma, sqrt(3 x 0.01): the diagnostics after the pose was set
    after = fresh_diagnostics(diags, lambda v: abs(float(v["position_sigma_m"]) - 0.03 ** 0.5) < 1e-6, 30,
                              clock=clock, clock_from_ns=t_end + 2 * 10**9, alive=proc)
    set_pose = poses.poses(n)
    session.node.destroy_publisher(pub)
    assert np.allclose(set_pose.params[0], [1, 0, 0, 0, 0, 0, 1])
    np.testing.assert_allclose(set_pose.covariances[0].reshape(6, 6), np.eye(6) * 0.01, atol=1e-12)
    # the biases and the speed are the IMU's: kept through the new pose
    assert after["gyro_bias"] == before["gyro_bias"] and after["accel_bias"] == before["accel_bias"]
    assert float(after["velocity_mps"]) == pytest.approx(float(before["velocity_mps"]), rel=1e-9)
    assert float(before["velocity_mps"]) > 0.5  # the figure-eight moves: the kept speed is not the prior's zero


@pytest.mark.parametrize("changes, name, words", [
    (dict(mode="se2", imu_model="imu"), "imu_model", "se3"),
    (dict(mode="se3", imu_model="gyro_odometry"), "imu_model", "se2"),
    (dict(mode="se3", imu_model="imu", imu_gyro_noise_density=-1.0), "imu_gyro_noise_density", ">= 0"),
    (dict(mode="se3", imu_model="imu", imu_extrinsic=[0.0, 0.0]), "imu_extrinsic", "qx, qy, qz, qw"),
    (dict(mode="se3", imu_model="imu", imu_topic=""), "imu_topic", "topic"),
    (dict(mode="se3", imu_model="bicycle"), "imu_model", "one of"),
    (dict(mode="se3", imu_model="imu", mapping=True), "imu_model", "mapping"),
])
def test_configure_refuses_what_replay_refuses(changes, name, words):
    values = node_params.defaults()
    values["landmark_map_file"] = str(REPO / "bags" / ("se3_figure8_map.yaml" if changes["mode"] == "se3"
                                                       else "se2_circle_map.yaml"))
    values.update(changes)
    with pytest.raises(node_params.ParameterError, match=words) as err:
        node_params.validate(values)
    assert err.value.name == name
    replay_form = {k: v for k, v in changes.items() if k != "imu_topic"}
    if name != "imu_topic" and "mapping" not in changes:  # replay's own refusal of the same value
        with pytest.raises(ValueError):
            ReplayParams(**replay_form)


def test_global_localisation_is_refused_or_falls_back_with_an_imu():
    values = node_params.defaults()
    values.update(landmark_map_file=str(REPO / "bags" / "se3_figure8_map.yaml"), mode="se3", imu_model="imu")
    cfg = node_params.validate(values)
    assert cfg.replay_params.initial_pose == "identity" and "imu_model" in cfg.start_note
    with pytest.raises(node_params.ParameterError, match="not a pose alone") as err:
        node_params.validate(values, given={"global_localisation"})
    assert err.value.name == "global_localisation"


class _Inputs(ImuInput):
    """ImuInput on its own, with what Localisation gives it (a logger, the checks of InputHandling, counters)."""

    def __init__(self, **changes) -> None:
        import collections
        import logging

        values = node_params.defaults()
        values.update(landmark_map_file=str(REPO / "bags" / "se3_figure8_map.yaml"), mode="se3", imu_model="imu")
        values.update(changes)
        self.config = node_params.validate(values)
        self.node = type("N", (), {"get_logger": staticmethod(lambda: logging.getLogger("test_node_imu"))})()
        self.rejections, self.ignored, self.received = (collections.Counter() for _ in range(3))
        self.warnings: list = []
        self.timeline = type("T", (), {"lag_ns": int(self.config.replay_params.lag * 1e9)})()
        self._configure_imu(self.config)

    def _check_stamp(self, stamp_ns: int) -> None:
        pass

    def _warn(self, key: str, text: str) -> None:
        self.warnings.append(text)

    def feed(self, events: list) -> list:
        return [e for event in events for e in self._imu_route(event)]


def test_imu_gaps_and_clock_jumps_follow_replays_rules():
    from lie_estimation.io.messages import MessageError

    w, ms = ImuWriter(), 1_000_000
    node = _Inputs()
    cov = np.eye(3) * 1e-4
    samples = [node._on_imu(w.message(t * ms, [0, 0, 0.1], [0, 0, 9.8], cov, cov)) for t in (1010, 1020, 1030, 1530)]
    assert node.imu_counts["imu_gaps"] == 1 and node.imu_counts["imu"] == 4
    np.testing.assert_allclose(samples[3].covariance[3:, 3:], cov * (0.5 / 0.1) ** 2)  # (gap / imu_max_gap)²
    np.testing.assert_array_equal(samples[2].covariance[3:, 3:], cov)
    with pytest.raises(MessageError, match="imu_out_of_order"):
        node._on_imu(w.message(1529 * ms, [0, 0, 0.1], [0, 0, 9.8]))
    with pytest.raises(MessageError) as err:
        node._on_imu(w.message(1600 * ms, [0, 0, 0.1], [0, 0, 9.8])[:40])
    assert err.value.reason == "malformed_imu"
    node._on_imu(w.message(1 * ms, [0, 0, 0.1], [0, 0, 9.8]))  # more than 1 s back: a clock jump, accepted
    assert node.imu_counts["imu_clock_jumps"] == 1
    # no covariance in the message: the densities' per-reading variance at the median interval, inflated
    node = _Inputs()
    for t in (10, 20, 30, 40, 540):
        s = node._on_imu(w.message(t * ms, [0, 0, 0.1], [0, 0, 9.8]))
    np.testing.assert_allclose(np.diag(s.covariance)[3:], 1e-3 ** 2 / 0.01 * (0.5 / 0.1) ** 2)
    # readings missing between those received are estimated from the stamps (1 kHz, 3 then 10 readings lost)
    node = _Inputs()
    stamps = list(range(1000, 1200)) + list(range(1203, 1300)) + list(range(1310, 1400))
    for t in stamps:
        node._on_imu(w.message(t * ms, [0, 0, 0.1], [0, 0, 9.8]))
    assert node.imu_counts["imu_missing"] == 3 + 10
    # an IMU in another clock is reported once, with its offset
    node = _Inputs()
    node.feed([LandmarkEvent(5_000 * ms, [], np.zeros((0, 3)), np.zeros((0, 3, 3))),
               node._on_imu(w.message(2_000 * ms, [0, 0, 0], [0, 0, 9.8]))])
    assert node.imu_clock_offset == pytest.approx(-3.0)


def test_gyro_odometry_pairs_each_reading_with_its_odometry_whatever_the_arrival_order():
    w, ms = ImuWriter(), 1_000_000

    def odom(t: int, vx: float) -> OdometryEvent:
        return OdometryEvent(t * ms, np.array([vx, 0.0, 0.0, 0.0, 0.0, 0.3]), np.eye(6) * 1e-3)

    def run(order: str) -> list:
        node = _Inputs(mode="se2", landmark_map_file=str(REPO / "bags" / "se2_circle_map.yaml"),
                       imu_model="gyro_odometry")
        imu = [node._on_imu(w.message(t * ms, [0, 0, 0.1 * t], [0, 0, 9.8])) for t in (5, 10, 20, 30)]
        od = [odom(10, 1.0), odom(20, 2.0), odom(30, 3.0)]
        if order == "odometry first":
            out = node.feed([imu[0], od[0], imu[1], od[1], imu[2], od[2], imu[3]])
        else:  # each reading before the odometry of its stamp, as two topics may deliver them
            out = node.feed([imu[0], imu[1], od[0], imu[2], od[1], imu[3], od[2]])
        assert node.imu_counts["imu_before_odometry"] == 1  # the reading at 5 ms, before any odometry
        return [(e.stamp_ns, *np.asarray(e.twist).tolist()) for e in out]

    first, late = run("odometry first"), run("odometry late")
    assert first == late == [(10 * ms, 1.0, 0, 0, 0, 0, 1.0), (20 * ms, 2.0, 0, 0, 0, 0, 2.0),
                             (30 * ms, 3.0, 0, 0, 0, 0, 3.0)]


def test_static_alignment_in_the_node_is_replays(tmp_path):
    """imu_static_alignment: the node holds the first second, aligns on it as replay does and then runs the held
    readings: its final estimate is replay's (in-process node, the readings handed to its input callback)."""
    from rclpy.parameter import Parameter

    from lie_estimation.filter.imu import STANDARD_GRAVITY
    from lie_estimation.io import bagio
    from lie_estimation.io.imu_cdr import IMU
    from lie_estimation.lie.so3 import SO3
    from localisation.node import create_node

    rng = np.random.default_rng(10)
    dt, n = 0.01, 150
    R = SO3.from_rpy(0.1, -0.05, 0.0).matrix()
    acc = R.T @ np.array([0.0, 0.0, STANDARD_GRAVITY]) + 0.02 / np.sqrt(dt) * rng.standard_normal((n, 3))
    gyr = np.array([0.01, -0.02, 0.005]) + 1e-3 / np.sqrt(dt) * rng.standard_normal((n, 3))
    w = ImuWriter()
    data = [w.message(int((k + 1) * dt * 1e9), gyr[k], acc[k]) for k in range(n)]
    bag = tmp_path / "rest.mcap"
    with bagio.BagWriter(bag) as out:
        for k, d in enumerate(data):
            out.write_raw("/imu", int((k + 1) * dt * 1e9), d, IMU)
    keys = dict(imu_model="imu", imu_static_alignment=True, imu_accel_noise_density=0.02)
    off = replay(bag, None, ReplayParams(mode="se3", initial_pose="identity", **keys))
    with RosSession(DOMAIN, "imu_alignment") as s:
        params = dict(mode="se3", **{"landmarks.ids": [0], "landmarks.positions": [50.0, 0.0, 0.0]},
                      global_localisation=False, publish_tf=False, diagnostics_period=0.0, **keys)
        node = create_node(lifecycle=False, context=s.context,
                           parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        try:
            loc = node.localisation
            for d in data[:99]:  # within the first second: held, nothing estimated yet
                loc._on_input("imu", d)
            assert loc._imu_aligning and loc.timeline.time_ns is None and loc.published == 0
            for d in data[99:]:
                loc._on_input("imu", d)
            assert not loc._imu_aligning and loc._imu_alignment is not None
            X, P = loc.timeline.eskf.X, loc.timeline.eskf.P
            published = loc.published
            # imu: the odometry is no input of the filter, so one without covariance is no rejection
            from nav_msgs.msg import Odometry
            from rclpy.serialization import serialize_message

            odom = Odometry()
            odom.header.stamp.sec = 1
            loc._on_input("odometry", serialize_message(odom))
            assert loc.received["odometry"] == 1 and not loc.rejections
            # publish_rate > 0: the timer predicts the IMU state to now with the IMU model and the newest reading
            now = SimpleNamespace(nanoseconds=loc._latest.stamp_ns + 50_000_000)
            node.get_clock = lambda: SimpleNamespace(now=lambda: now)
            loc._on_publish_timer()
            assert loc.published == published + 1 and not loc.rejections and not loc.ignored["stale_estimate"]
            # ~/reset: back to the (aligned) prior, at rest
            loc.reset("test")
            E, bg, ba = loc.timeline.eskf.X.elements
            assert not E.velocity.any() and not ba.params.any()
            np.testing.assert_array_equal(bg.params, loc._imu_alignment.gyro_bias)
        finally:
            node.destroy_node()
    assert any(note.startswith("static alignment: roll ") for note in off.notes)
    ref = off.run.estimates
    assert published == len(ref)
    pose, Pp = loc._imu_pose_part(X, P)
    assert np.abs(pose.rminus(ref.poses[-1])).max() < 1e-9
    assert np.abs(Pp - ref.covariances[-1]).max() < 1e-12
    rpy = pose.rotation.to_rpy()
    assert abs(rpy[0] - 0.1) < 0.01 and abs(rpy[1] + 0.05) < 0.01


def test_roll_pitch_reference_in_the_node_is_replays(tmp_path):
    """imu_orientation_reference roll_pitch: the messages' roll and pitch correct the node's state as replay's
    (in-process node, the readings handed to its input callback); with none they are counted, not used."""
    from rclpy.parameter import Parameter

    from lie_estimation.filter.imu import STANDARD_GRAVITY
    from lie_estimation.io import bagio
    from lie_estimation.io.imu_cdr import IMU
    from lie_estimation.lie.so3 import SO3
    from localisation.node import create_node

    rng = np.random.default_rng(11)
    dt, n = 0.01, 120
    rot = SO3.from_rpy(0.1, -0.05, 0.3)
    acc = rot.matrix().T @ np.array([0.0, 0.0, STANDARD_GRAVITY]) + 0.02 / np.sqrt(dt) * rng.standard_normal((n, 3))
    gyr = 1e-3 / np.sqrt(dt) * rng.standard_normal((n, 3))
    w = ImuWriter()
    data = [w.message(int((k + 1) * dt * 1e9), gyr[k], acc[k], orientation=rot.params,
                      orientation_covariance=(np.eye(3) * 1e-4).ravel() if k % 2 else None) for k in range(n)]
    bag = tmp_path / "ahrs.mcap"
    with bagio.BagWriter(bag) as out:
        for k, d in enumerate(data):
            out.write_raw("/imu", int((k + 1) * dt * 1e9), d, IMU)
    keys = dict(imu_model="imu", imu_accel_noise_density=0.02, imu_orientation_reference="roll_pitch",
                initial_sigma=[0.1, 0.1, 0.1, 0.3, 0.3, 0.3])  # a level start 0.1 rad off: not gated away
    off = replay(bag, None, ReplayParams(mode="se3", initial_pose="identity", **keys))
    results = {}
    with RosSession(DOMAIN, "imu_roll_pitch") as s:
        for reference in ("roll_pitch", "none"):
            params = dict(mode="se3", **{"landmarks.ids": [0], "landmarks.positions": [50.0, 0.0, 0.0]},
                          global_localisation=False, publish_tf=False, diagnostics_period=0.0,
                          **{**keys, "imu_orientation_reference": reference})
            node = create_node(lifecycle=False, context=s.context,
                               parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
            try:
                loc = node.localisation
                for d in data:
                    loc._on_input("imu", d)
                values = dict(loc._imu_diagnostics(0.0))
                results[reference] = (loc._imu_pose_part(loc.timeline.eskf.X, loc.timeline.eskf.P), values)
            finally:
                node.destroy_node()
    (pose, Pp), values = results["roll_pitch"]
    assert values["imu_orientation_used"] == n // 2 and values["imu_orientation_no_covariance"] == n // 2
    assert values["orientation_accepted"] == off.run.counters["timeline_orientation_accepted"] > 0
    assert np.abs(pose.rminus(off.run.estimates.poses[-1])).max() < 1e-9
    assert np.abs(Pp - off.run.estimates.covariances[-1]).max() < 1e-12
    (plain, _), ignored = results["none"]
    assert ignored["imu_orientation_ignored"] == n and ignored["imu_orientation_used"] == 0
    # the reference holds roll and pitch; without it, the prior's level start is all there is
    err = [abs(np.asarray(p.rotation.to_rpy()[:2]) - [0.1, -0.05]).max() for p in (pose, plain)]
    assert err[0] < 0.02 < err[1]
