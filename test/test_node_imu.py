"""The live node with an IMU (``imu_model``, localisation/imu.py, issue 17): a simulated IMU bag played into the
node (test/ros_player.py, /clock, paced by the node's poses) gives replay's trajectory on the same bag, the IMU
counters are right, a malformed Imu is counted and survived, ``~/set_pose`` keeps the velocity and the biases;
and at configure the node refuses what replay refuses.

One node process per live test, killed in a ``finally``; the module runs on its own ROS domain.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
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
from localisation import params as node_params  # noqa: E402

from ros_player import (  # noqa: E402
    POSE_TOPIC,
    REPO,
    DiagnosticsCollector,
    PoseCollector,
    RosSession,
    as_int,
    bag_initial_pose,
    domain_id_for,
    fresh_diagnostics,
    node_command,
    poses_to_trajectory,
    read_log,
    reliable_qos,
    start_process,
    stop_process,
    wait_until,
    write_params,
)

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
def session() -> Iterator[RosSession]:
    with RosSession(DOMAIN, "imu_test") as s:
        yield s


@pytest.fixture(scope="module")
def clock(session: RosSession):
    from rosgraph_msgs.msg import Clock

    return session.node.create_publisher(Clock, "/clock", reliable_qos(10))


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
                output_queue_depth=1000, publish_tf=False, diagnostics_period=0.5)
    full.update(params)
    pfile = write_params(tmp_path / "params.yaml", **full)
    poses = PoseCollector(session.node, POSE_TOPIC)
    diags = DiagnosticsCollector(session.node)
    proc = None
    try:
        proc = start_process(node_command(pfile), DOMAIN, tmp_path, "node")
        wait_until(lambda: poses.publisher_count() > 0, START_TIMEOUT, what=f"the node's {POSE_TOPIC}", alive=proc)
        yield proc, poses, diags
        assert proc.poll() is None, f"node exited with {proc.returncode}:\n{read_log(proc)[1][-3000:]}"
    finally:
        code = stop_process(proc)
        session.node.destroy_subscription(poses.subscription)
        session.node.destroy_subscription(diags.subscription)
        if proc is not None:
            sys.stderr.write(f"--- node stderr (exit {code}), last lines ---\n{read_log(proc)[1][-2000:]}\n")


def play(tmp_path: Path, bag: Path, topics: list) -> dict:
    """The player on ``bag``, one IMU or landmark message in flight (each is answered by a pose; the odometry of
    gyro_odometry is not), paced by the node's poses; returns its summary."""
    cmd = [sys.executable, str(REPO / "test" / "ros_player.py"), str(bag), "--topics", *topics,
           "--rate", "0", "--follow", POSE_TOPIC, "--follow-topics", "/imu", "/landmarks", "--window", "1",
           "--wait-subscribers", *topics]
    proc = start_process(cmd, DOMAIN, tmp_path, "player")
    try:
        proc.wait(PLAY_TIMEOUT)
    finally:
        code = stop_process(proc)
    out, err = read_log(proc)
    assert code == 0, f"player failed ({code}):\n{err[-3000:]}"
    return json.loads(out.strip().splitlines()[-1])


def wait_for_poses(poses: PoseCollector, n: int, proc, quiet: float = 20.0) -> None:
    """Wait for ``n`` poses as long as they keep coming (a loaded machine is slower, never gives fewer)."""
    seen = [len(poses), time.monotonic()]

    def arrived() -> bool:
        count = len(poses)
        if count > seen[0]:
            seen[:] = [count, time.monotonic()]
        elif time.monotonic() - seen[1] > quiet:
            raise AssertionError(f"the node published {count} poses, expected {n} (none for {quiet:.0f} s)")
        return count >= n

    wait_until(arrived, 3600, what=f"{n} poses", alive=proc)


def _raw_publisher(session: RosSession, msgtype: type, topic: str):
    pub = session.node.create_publisher(msgtype, topic, reliable_qos(100))
    wait_until(lambda: pub.get_subscription_count() > 0, START_TIMEOUT, what=f"the node's {topic} subscription")
    return pub


@pytest.mark.parametrize("mode", ["se3", "se2"])
def test_live_imu_estimates_follow_the_offline_replay(session, clock, bags, tmp_path, mode):
    from sensor_msgs.msg import Imu

    bag, mp, params, off = bags[mode]
    ref = off.run.estimates
    topics = ["/imu", "/landmarks"] + (["/odom"] if mode == "se2" else [])
    with live_node(session, tmp_path, params, mp) as (proc, poses, diags):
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

    # lossless and every IMU reading used, as replay used them
    assert sent["/imu"] == off.bag.counts["imu"] == as_int(counts, "imu_accepted")
    for key in ("rejected_total", "dropped_too_late", "time_jump_resets", "imu_gaps", "imu_clock_jumps"):
        assert as_int(counts, key) == 0, (key, counts)
    assert counts["imu_model"] == params["imu_model"]
    assert float(counts["imu_clock_offset_s"]) == 0.0
    assert as_int(counts, "landmarks_accepted") == off.run.counters["accepted"]
    # the same trajectory: every offline stamp published, the poses equal to the filter's rounding
    np.testing.assert_array_equal(live.stamps, ref.stamps)
    assert np.abs(live.poses.rminus(ref.poses)).max() < 1e-6
    assert np.abs(live.covariances - ref.covariances).max() < 1e-9
    rep = evaluate(live, off.bag.ground_truth, max_dt=off.params.max_dt)
    assert rep.ate_position == pytest.approx(off.report.ate_position, rel=1e-4)
    assert rep.ate_rotation == pytest.approx(off.report.ate_rotation, rel=1e-4)
    assert rep.ate_position < (0.1 if mode == "se3" else 0.3)
    # the bad messages after the bag: counted by reason, and the node still runs (live_node checks it)
    assert as_int(after, "rejected.malformed_imu") == 3, after
    assert as_int(after, "rejected.imu_saturated") == 1, after
    assert as_int(after, "rejected.imu_out_of_order") == 1, after
    assert as_int(after, "imu_accepted") == sent["/imu"]


def test_set_pose_keeps_the_velocity_and_the_biases(session, clock, bags, tmp_path):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    bag, mp, params, off = bags["se3"]
    odometry = PoseCollector(session.node, "/localisation/odometry", "nav_msgs/msg/Odometry")
    try:
        with live_node(session, tmp_path, params, mp) as (proc, poses, diags):
            wait_until(lambda: odometry.publisher_count() > 0, START_TIMEOUT, what="~/odometry", alive=proc)
            stats = play(tmp_path, bag, ["/imu", "/landmarks"])
            wait_for_poses(poses, len(off.run.estimates), proc)
            t_end = int(off.run.estimates.stamps[-1])
            before = fresh_diagnostics(
                diags, lambda v: as_int(v, "imu_received") == stats["sent"]["/imu"]
                and as_int(v, "landmark_messages_received") == stats["sent"]["/landmarks"], 30, clock=clock,
                clock_from_ns=t_end, alive=proc)
            last_odom = odometry.messages()[-1]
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
                                      clock=clock, clock_from_ns=t_end + 10**9, alive=proc)
            set_pose = poses.poses(n)
            session.node.destroy_publisher(pub)
    finally:
        session.node.destroy_subscription(odometry.subscription)
    assert np.allclose(set_pose.params[0], [1, 0, 0, 0, 0, 0, 1])
    np.testing.assert_allclose(set_pose.covariances[0].reshape(6, 6), np.eye(6) * 0.01, atol=1e-12)
    # the biases and the speed are the IMU's: kept through the new pose
    assert after["gyro_bias"] == before["gyro_bias"] and after["accel_bias"] == before["accel_bias"]
    assert float(after["velocity_mps"]) == pytest.approx(float(before["velocity_mps"]), rel=1e-9)
    assert float(before["velocity_mps"]) > 0.5  # the figure-eight moves: the kept speed is not the prior's zero
    # ~/odometry carries the state's velocity (body frame) while the bag played: close to the true speed
    od = last_odom
    speed = np.linalg.norm([od.twist.twist.linear.x, od.twist.twist.linear.y, od.twist.twist.linear.z])
    assert speed == pytest.approx(float(before["velocity_mps"]), rel=0.05)
    assert np.all(np.diag(np.reshape(od.twist.covariance, (6, 6))) > 0)


@pytest.mark.parametrize("changes, name, words", [
    (dict(mode="se2", imu_model="imu"), "imu_model", "se3"),
    (dict(mode="se3", imu_model="gyro_odometry"), "imu_model", "se2"),
    (dict(mode="se3", imu_model="imu", imu_gyro_noise_density=-1.0), "imu_gyro_noise_density", ">= 0"),
    (dict(mode="se3", imu_model="imu", imu_extrinsic=[0.0, 0.0]), "imu_extrinsic", ""),
    (dict(mode="se3", imu_model="imu", imu_static_alignment=True), "imu_static_alignment", "not supported"),
    (dict(mode="se3", imu_model="imu", imu_topic=""), "imu_topic", "topic"),
    (dict(mode="se3", imu_model="bicycle"), "imu_model", "one of"),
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
    if name not in ("imu_static_alignment", "imu_topic"):  # replay's own refusal of the same value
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
