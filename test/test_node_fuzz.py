"""Robustness of the live node: 10 000 malformed or hostile messages, then a clean bag.

The node runs in its own process (wall clock, reliable inputs). This process sends, on /odom, /landmarks and
/initialpose, messages built with the rclpy message classes and each broken in one known way (NaN/Inf twists,
bad covariances, non-unit quaternions, every PointCloud2 layout error, zero/negative/NaN variances, stamps zero,
negative and in the future), raw garbage bytes, and valid but hostile ones (unknown landmark ids, outliers,
stamps in the past). A clean odometry message follows every few of them; waiting for its pose keeps every input
queue short, so delivery is lossless and each rejection can be counted exactly.

Then: the process is alive, every published pose is finite with a symmetric positive definite covariance, the
diagnostics counters equal what was sent reason by reason, the log stayed throttled, and a clean bag played
into the same node localises exactly as the offline replay does.
"""

from __future__ import annotations

import json
import math
import random
import sys
import time
from collections import Counter
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("rosbags")
pytest.importorskip("localisation.node")

from lie_estimation import SE2  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from lie_estimation.io.clouds import landmark_cloud
from lie_estimation.io.messages import MessageTypes, odometry_message, pose_with_covariance_stamped
from lie_estimation.eval.metrics import evaluate  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402

from ros_player import (  # noqa: E402
    LOSSLESS_DEPTH,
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
BAG = REPO / "bags" / "se2_circle.mcap"
MAP = REPO / "bags" / "se2_circle_map.yaml"
N_HOSTILE = 10_000
CHUNK = 6  # hostile messages between two clean odometry messages; far below the node's /initialpose depth (POSE_COMMAND_DEPTH)
LOG_THROTTLE = 5.0
TYPES = MessageTypes.rclpy()
NS = 1_000_000_000
ODOM_COV = np.diag([0.01, 0.01, 0.01, 0.001, 0.001, 0.001])
PLANAR = [0, 1, 5]  # x, y, yaw rows of a ROS pose covariance


# ------------------------------------------------------------------------------------------------------------------
# Message factories: each returns (topic, CDR bytes, expected outcome) for a send time `now` (ns)
# ------------------------------------------------------------------------------------------------------------------
def _ser(msg: Any) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def _odom(stamp: int, twist=(0.0,) * 6, cov: Any = ODOM_COV) -> Any:
    return odometry_message(stamp, np.array(twist, dtype=float), cov, types=TYPES)


def _set_cov(msg: Any, cov: np.ndarray) -> Any:
    msg.twist.covariance = np.ascontiguousarray(cov, dtype=np.float64).reshape(36)
    return msg


def _stamp(msg: Any, stamp_ns: int) -> Any:
    sec, nanosec = divmod(stamp_ns, NS)
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(sec), int(nanosec)
    return msg


class Fuzzer:
    """Builds the hostile messages; ``expect`` counts the outcome each one must produce in the diagnostics."""

    def __init__(self, landmark_map: LandmarkMap, rng: random.Random) -> None:
        self.map = landmark_map
        self.rng = rng
        self.ids = np.asarray(landmark_map.ids)
        self.positions = np.asarray(landmark_map.positions)
        self.expect: Counter = Counter()
        self.sent: Counter = Counter()
        self.anchor = 0  # stamp of the last clean odometry
        self.hostile_sent = 0  # valid but hostile messages (not rejections)
        self.reset_stamp = 0  # stamp of the last odometry sent to force a reset
        self.kinds: Counter = Counter()  # (input, reason) -> rejections: one throttled warning each

    def reject(self, what: str, reason: str) -> None:
        """Expect one rejection of a ``what`` message (odometry, landmarks, initialpose) for ``reason``."""
        self.expect[f"rejected.{reason}"] += 1
        self.expect[f"rejected.{what}_total"] += 1
        self.kinds[(what, reason)] += 1

    # --- odometry --------------------------------------------------------------------------------------------
    def odometry(self, now: int) -> tuple[str, bytes, str]:
        r = self.rng
        kind = r.choice(["nan_twist", "inf_twist", "nan_cov", "inf_cov", "negative_cov", "asymmetric_cov",
                         "zero_cov", "unknown_cov", "zero_stamp", "negative_stamp", "future_stamp",
                         "far_future_stamp"])
        m = _odom(now)
        if kind == "nan_twist":
            m.twist.twist.linear.x = math.nan
            reason = "nonfinite_twist"
        elif kind == "inf_twist":
            m.twist.twist.angular.z = r.choice([math.inf, -math.inf])
            reason = "nonfinite_twist"
        elif kind in ("nan_cov", "inf_cov", "negative_cov", "asymmetric_cov"):
            c = ODOM_COV.copy()
            if kind == "nan_cov":
                c[r.randrange(6), r.randrange(6)] = math.nan
            elif kind == "inf_cov":
                c[r.randrange(6), r.randrange(6)] = math.inf
            elif kind == "negative_cov":
                k = r.randrange(6)
                c[k, k] = -r.uniform(1e-6, 10.0)
            else:
                c[0, 5] = 0.5
            _set_cov(m, c)
            reason = "bad_covariance"
        elif kind in ("zero_cov", "unknown_cov"):
            c = np.zeros((6, 6))
            if kind == "unknown_cov":
                c[0, 0] = -1.0  # the ROS convention for "unknown"; the node has no twist_covariance default
            _set_cov(m, c)
            reason = "no_covariance"
        elif kind == "zero_stamp":
            _stamp(m, 0)
            reason = "bad_stamp"
        elif kind == "negative_stamp":
            m.header.stamp.sec = -r.randrange(1, 2**31)
            reason = "bad_stamp"
        elif kind == "future_stamp":
            _stamp(m, now + int(r.uniform(5.0, 1e4) * NS))
            reason = "future_stamp"
        else:
            m.header.stamp.sec = 2**31 - 1
            reason = "future_stamp"
        self.reject("odometry", reason)
        return "/odom", _ser(m), reason

    # --- landmark clouds -------------------------------------------------------------------------------------
    def _cloud(self, stamp: int, k: int = 3, sigma: bool = False, ids: Any = None, points: Any = None) -> Any:
        idx = np.array([self.rng.randrange(len(self.ids)) for _ in range(k)])
        ids = self.ids[idx] if ids is None else ids
        pts = self.positions[idx] if points is None else points
        if sigma:
            return landmark_cloud(ids, pts, sigma=0.05, stamp_ns=stamp, types=TYPES, validate=False)
        cov = np.repeat((0.05**2 * np.eye(2))[None], k, axis=0)
        return landmark_cloud(ids, pts, cov, stamp_ns=stamp, types=TYPES, validate=False)

    def landmarks(self, now: int) -> tuple[str, bytes, str]:
        r = self.rng
        from sensor_msgs.msg import PointField

        kind = r.choice(["missing_id", "missing_cov", "int8_x", "float_id", "count", "point_step", "row_step",
                         "huge_width", "huge_both", "short_data", "big_endian", "duplicate", "overlap",
                         "nan_point", "inf_point", "zero_var", "negative_var", "nan_var", "not_pd", "nan_sigma",
                         "zero_sigma", "zero_stamp", "future_stamp"])
        sigma = kind in ("nan_sigma", "zero_sigma")
        m = self._cloud(now, k=r.randrange(1, 6), sigma=sigma)
        names = [f.name for f in m.fields]
        field = dict(zip(names, m.fields))
        data = np.frombuffer(bytes(m.data), dtype=np.uint8).copy()

        def set_data(values: np.ndarray) -> None:
            m.data = TYPES.uint8_sequence(values)

        def put(name: str, value: float, point: int = 0) -> None:
            off = point * m.point_step + field[name].offset
            data[off:off + 8] = np.frombuffer(np.float64(value).tobytes(), dtype=np.uint8)
            set_data(data)

        if kind == "missing_id":
            m.fields = [f for f in m.fields if f.name != "id"]
            reason = "missing_field"
        elif kind == "missing_cov":
            m.fields = [f for f in m.fields if not f.name.startswith("cov_")]
            reason = "missing_field"
        elif kind == "int8_x":
            field["x"].datatype = PointField.INT8
            reason = "bad_datatype"
        elif kind == "float_id":
            field["id"].datatype = PointField.FLOAT32
            reason = "bad_datatype"
        elif kind == "count":
            field[r.choice(["x", "y", "id"])].count = r.choice([0, 2, 7])
            reason = "bad_count"
        elif kind == "point_step":
            m.point_step = field["id"].offset + 2  # the last field sticks out of the point
            m.row_step = m.width * m.point_step
            set_data(np.zeros(m.row_step, dtype=np.uint8))
            reason = "point_step"
        elif kind == "row_step":
            m.row_step = m.width * m.point_step + r.choice([-1, 1, 8])
            reason = "row_step"
        elif kind == "huge_width":
            m.width = r.randrange(70_000, 2**32)
            m.row_step = (m.width * m.point_step) % 2**32
            reason = "too_many_points"
        elif kind == "huge_both":
            m.width = m.height = 2**32 - 1
            reason = "too_many_points"
        elif kind == "short_data":
            m.width = r.randrange(100, 60_000)
            m.row_step = m.width * m.point_step
            reason = "data_length"
        elif kind == "big_endian":
            m.is_bigendian = True
            reason = "big_endian"
        elif kind == "duplicate":
            m.fields = list(m.fields) + [PointField(name="x", offset=0, datatype=PointField.FLOAT64, count=1)]
            reason = "duplicate_field"
        elif kind == "overlap":
            field["y"].offset = field["x"].offset + 4
            reason = "field_overlap"
        elif kind in ("nan_point", "inf_point"):
            put(r.choice(["x", "y"]), math.nan if kind == "nan_point" else -math.inf)
            reason = "nonfinite_point"
        elif kind in ("zero_var", "negative_var", "nan_var"):
            put("cov_xx", {"zero_var": 0.0, "negative_var": -0.01, "nan_var": math.nan}[kind])
            reason = "bad_variance"
        elif kind == "not_pd":
            put("cov_xy", 1.0)  # |cov_xy| > sqrt(cov_xx cov_yy)
            reason = "not_psd"
        elif kind == "nan_sigma":
            put("sigma", math.nan)
            reason = "bad_variance"
        elif kind == "zero_sigma":
            put("sigma", r.choice([0.0, -0.1]))
            reason = "bad_variance"
        elif kind == "zero_stamp":
            _stamp(m, 0)
            reason = "bad_stamp"
        else:
            _stamp(m, now + int(r.uniform(5.0, 1e6) * NS))
            reason = "future_stamp"
        self.reject("landmarks", reason)
        return "/landmarks", _ser(m), reason

    # --- initial poses ---------------------------------------------------------------------------------------
    def initialpose(self, now: int) -> tuple[str, bytes, str]:
        r = self.rng
        kind = r.choice(["long_quaternion", "short_quaternion", "zero_quaternion", "nan_quaternion",
                         "nan_position", "inf_position", "nan_cov", "negative_cov", "not_psd_cov",
                         "zero_cov_bad_quaternion", "wrong_frame"])
        X = SE2.from_xytheta(r.uniform(-5, 5), r.uniform(-5, 5), r.uniform(-3, 3))
        m = pose_with_covariance_stamped(X, np.diag([0.1, 0.1, 0.05]), now, "map", types=TYPES,
                                         planar_variance=1.0)
        q = m.pose.pose.orientation
        cov = np.asarray(m.pose.covariance, dtype=np.float64).reshape(6, 6).copy()
        if kind in ("long_quaternion", "short_quaternion"):
            s = r.uniform(1.01, 100.0) if kind == "long_quaternion" else r.uniform(0.0, 0.99)
            q.x, q.y, q.z, q.w = q.x * s, q.y * s, q.z * s, q.w * s
            reason = "bad_quaternion"
        elif kind == "zero_quaternion":
            q.x = q.y = q.z = q.w = 0.0
            reason = "bad_quaternion"
        elif kind == "nan_quaternion":
            q.w = math.nan
            reason = "bad_quaternion"
        elif kind in ("nan_position", "inf_position"):
            m.pose.pose.position.y = math.nan if kind == "nan_position" else math.inf
            reason = "nonfinite_pose"
        elif kind == "nan_cov":
            cov[0, 0] = math.nan
            reason = "bad_covariance"
        elif kind == "negative_cov":
            cov[5, 5] = -0.1
            reason = "bad_covariance"
        elif kind == "not_psd_cov":
            cov[0, 1] = cov[1, 0] = 5.0
            reason = "bad_covariance"
        elif kind == "zero_cov_bad_quaternion":
            cov[:] = 0.0
            q.w = 3.0
            reason = "bad_quaternion"
        else:
            m.header.frame_id = r.choice(["odom", "base_link", "world", "\u00e9\u00e9"])
            reason = "wrong_frame"
        m.pose.covariance = np.ascontiguousarray(cov.reshape(36))
        self.reject("initialpose", reason)
        return "/initialpose", _ser(m), reason

    # --- garbage bytes ---------------------------------------------------------------------------------------
    def garbage(self, now: int) -> tuple[str, bytes, str]:
        """Bytes no deserialiser accepts: a valid message cut short, or a plain-CDR header and random bytes too
        short for the type. The encapsulation header is kept so that DDS delivers them to the node."""
        r = self.rng
        topic, what = r.choice([("/odom", "odometry"), ("/landmarks", "landmarks"), ("/initialpose", "initialpose")])
        if r.random() < 0.5:
            full = {"/odom": lambda: _ser(_odom(now)), "/landmarks": lambda: _ser(self._cloud(now)),
                    "/initialpose": lambda: _ser(pose_with_covariance_stamped(
                        SE2.identity(), np.eye(3) * 0.1, now, "map", types=TYPES))}[topic]()
            data = full[: r.randrange(0, len(full) - 16)]
            if len(data) < 4:
                data = b"\x00\x01\x00\x00"
        else:
            data = b"\x00\x01\x00\x00" + bytes(r.getrandbits(8) for _ in range(r.randrange(0, 40)))
        self.reject(what, "bad_cdr")
        return topic, data, "bad_cdr"

    # --- valid but hostile -----------------------------------------------------------------------------------
    def hostile(self, now: int) -> tuple[str, bytes, str]:
        r = self.rng
        kind = r.choice(["unknown_ids", "outliers", "past_landmarks", "past_odometry"])
        self.hostile_sent += 1
        if kind == "unknown_ids":
            k = r.randrange(1, 5)
            ids = np.array([r.randrange(10_000, 2**32) for _ in range(k)], dtype=np.uint64)
            m = self._cloud(self.anchor, k=k, ids=ids)
            self.expect["landmarks_unknown_id"] += k
            return "/landmarks", _ser(m), kind
        if kind == "outliers":
            k = r.randrange(1, 4)
            idx = np.array([r.randrange(len(self.ids)) for _ in range(k)])
            pts = self.positions[idx] + np.array([[r.choice([-1, 1]) * 60.0, 40.0]])  # tens of sigma away
            m = self._cloud(self.anchor, k=k, ids=self.ids[idx], points=pts)
            self.expect["landmarks_gated"] += k
            return "/landmarks", _ser(m), kind
        if kind == "past_landmarks":
            # Older than any reset below can take the filter back to, so always beyond the lag: dropped.
            m = self._cloud(self.anchor - int(r.uniform(20.0, 1e5) * NS))
            self.expect["dropped_too_late"] += 1
            return "/landmarks", _ser(m), kind
        # Older than the lag: the node takes it for a backwards jump (a looping bag) and resets. At most 10 s
        # back, so that the prediction over the gap to the next clean odometry keeps P small (outliers stay gated).
        self.reset_stamp = self.anchor - int(r.uniform(1.0, 10.0) * NS)
        m = _odom(self.reset_stamp)
        self.expect["time_jump_resets"] += 1
        self.expect["pose_after_reset"] += 1
        return "/odom", _ser(m), kind

    def next(self, now: int) -> tuple[str, bytes, str]:
        x = self.rng.random()
        if x < 0.30:
            out = self.landmarks(now)
        elif x < 0.50:
            out = self.odometry(now)
        elif x < 0.65:
            out = self.initialpose(now)
        elif x < 0.85:
            out = self.garbage(now)
        else:
            out = self.hostile(now)
        self.sent[out[0]] += 1
        return out


# ------------------------------------------------------------------------------------------------------------------
# The test
# ------------------------------------------------------------------------------------------------------------------
def _spd(C: np.ndarray) -> bool:
    return bool(np.allclose(C, C.T, rtol=0, atol=1e-12 * max(1.0, np.abs(C).max()))
                and np.linalg.eigvalsh(0.5 * (C + C.T)).min() > 0)


def test_hostile_messages_leave_the_node_alive_consistent_and_counted(tmp_path):
    init = bag_initial_pose(BAG, "se2")
    pfile = write_params(
        tmp_path / "params.yaml", mode="se2", landmark_map_file=str(MAP), initial_pose=init, input_qos="reliable",
        input_queue_depth=1000, output_queue_depth=LOSSLESS_DEPTH, publish_tf=False, diagnostics_period=0.25,
        log_throttle_period=LOG_THROTTLE,
        coalesce_odometry_after=0,  # the bag is paced by the node's poses and compared with the offline replay
    )
    landmark_map = LandmarkMap.from_yaml(MAP)
    fuzz = Fuzzer(landmark_map, random.Random(20240607))
    proc = None
    with RosSession(DOMAIN, "fuzz_test") as session:
        node = session.node
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import PointCloud2

        poses = PoseCollector(node, POSE_TOPIC)
        diags = DiagnosticsCollector(node)
        qos = reliable_qos(depth=1000)
        pubs = {"/odom": node.create_publisher(Odometry, "/odom", qos),
                "/landmarks": node.create_publisher(PointCloud2, "/landmarks", qos),
                "/initialpose": node.create_publisher(PoseWithCovarianceStamped, "/initialpose", qos)}
        try:
            proc = start_process(node_command(pfile), DOMAIN, tmp_path, "node")
            wait_until(lambda: poses.publisher_count() > 0 and all(p.get_subscription_count() for p in pubs.values()),
                       30, what="the node's topics", alive=proc)

            # --- the hostile stream, with a clean odometry message (and its pose) after every CHUNK ---------
            clean = 0
            last_stamp = 0
            t_fuzz = time.monotonic()
            in_chunk = 0
            # A first clean odometry message gives the hostile readings stamped "now" a time base. Discovery is
            # not symmetric: this publisher can see the node's subscription before the node's reader has matched
            # it, and a message sent in between never arrives. So clean odometry is sent until one is answered,
            # and the ones the node did receive are counted from its diagnostics (1 but for that race).
            for attempt in range(10):
                seen = len(poses)
                last_stamp = fuzz.anchor = time.time_ns()
                pubs["/odom"].publish(_ser(_odom(last_stamp)))
                try:
                    _wait_for_stamp(poses, seen, last_stamp, proc, timeout=3.0)
                    break
                except AssertionError:
                    if attempt == 9:
                        raise
            clean += 1
            t_answered = time.monotonic()  # a status produced after the answer counts every handshake message
            wait_until(lambda: any(ts > t_answered + 0.3 for ts, *_ in diags.history[-3:]), 20,
                       what="a fresh status", alive=proc)
            extra_clean = as_int(diags.latest("localisation")[3], "odometry_received") - 1
            seen = len(poses)
            for i in range(N_HOSTILE):
                now = max(time.time_ns(), last_stamp + 1_000_000)
                topic, data, kind = fuzz.next(now)
                pubs[topic].publish(data)
                in_chunk += 1
                # A reset ends the chunk, so that no chunk holds two (the second would discard a landmark
                # reading the first left waiting for odometry, and the counts would depend on timing).
                if in_chunk == CHUNK or kind == "past_odometry" or i == N_HOSTILE - 1:
                    in_chunk = 0
                    if kind == "past_odometry":  # the reset must be over before the next readings arrive
                        _wait_for_stamp(poses, seen, fuzz.reset_stamp, proc)
                    stamp = max(time.time_ns(), last_stamp + 1_000_000)
                    last_stamp = fuzz.anchor = stamp
                    # Clean odometry and an empty landmark reading, both at `stamp`: once both poses are out,
                    # every earlier message on either topic has been handled (each topic keeps its order).
                    pubs["/odom"].publish(_ser(_odom(stamp)))
                    pubs["/landmarks"].publish(_ser(landmark_cloud(
                        np.zeros(0, dtype=np.uint32), np.zeros((0, 2)), np.zeros((0, 2, 2)), stamp_ns=stamp,
                        types=TYPES)))
                    clean += 1
                    _wait_for_stamp(poses, seen, stamp, proc, count=2)
                    seen = len(poses)
            fuzz_time = time.monotonic() - t_fuzz

            assert proc.poll() is None, "the node died"
            sent_odom = fuzz.sent["/odom"] + clean + extra_clean
            sent_landmarks = fuzz.sent["/landmarks"] + clean - 1  # the first clean odometry came alone
            values = fresh_diagnostics(
                diags, lambda v: as_int(v, "odometry_received") == sent_odom
                and as_int(v, "landmark_messages_received") == sent_landmarks, 20, alive=proc)
            fuzz_poses = poses.poses()
            stderr = read_log(proc)[1].splitlines()

            # --- then a clean bag: the first odometry (2023) is older than the fuzz (now): a reset, then the
            # same run as offline ---------------------------------------------------------------------------
            poses.clear()
            player = start_process(
                [sys.executable, str(REPO / "test" / "ros_player.py"), str(BAG), "--topics", "/odom", "/landmarks",
                 "--rate", "0", "--follow", POSE_TOPIC, "--window", "1", "--wait-subscribers", "/odom",
                 "/landmarks"], DOMAIN, tmp_path, "player")
            try:
                player.wait(150)
            finally:
                pcode = stop_process(player)
            assert pcode == 0, read_log(player)[1][-3000:]
            stats = json.loads(read_log(player)[0].strip().splitlines()[-1])
            off = replay(BAG, MAP, ReplayParams(initial_pose=init))
            n_events = len(off.run.raw)
            wait_until(lambda: len(poses) >= n_events, 20, what=f"{n_events} poses of the clean bag", alive=proc)
            after = fresh_diagnostics(
                diags, lambda v: as_int(v, "odometry_received") == sent_odom + stats["sent"]["/odom"], 20,
                alive=proc)
            bag_poses = poses.poses()
            assert proc.poll() is None, "the node died during the clean bag"
        finally:
            code = stop_process(proc)
            if proc is not None:
                sys.stderr.write(f"--- node stderr (exit {code}), last lines ---\n{read_log(proc)[1][-3000:]}\n")

    # --- alive, and the state stayed sane ------------------------------------------------------------------
    assert code == 0, f"node exit status {code}"
    assert len(fuzz_poses) >= clean
    assert np.isfinite(fuzz_poses.params).all() and np.isfinite(fuzz_poses.covariances).all()
    np.testing.assert_allclose(np.linalg.norm(fuzz_poses.params[:, 3:], axis=1), 1.0, atol=1e-9)
    bad = [k for k, C in enumerate(fuzz_poses.covariances) if not _spd(C.reshape(6, 6)[np.ix_(PLANAR, PLANAR)])]
    assert not bad, f"{len(bad)} poses with a covariance that is not SPD, first {fuzz_poses.covariances[bad[0]]}"
    assert float(values["covariance_trace"]) > 0 and math.isfinite(float(values["covariance_trace"]))

    # --- every rejection counted, reason by reason -----------------------------------------------------------
    assert as_int(values, "odometry_received") == sent_odom
    assert as_int(values, "landmark_messages_received") == sent_landmarks
    expected_rejections = {k: v for k, v in fuzz.expect.items() if k.startswith("rejected.")}
    got = {k: as_int(values, k) for k in set(expected_rejections) | {k for k in values if k.startswith("rejected.")}}
    assert got == expected_rejections, {k: (got.get(k, 0), expected_rejections.get(k, 0))
                                        for k in sorted(set(got) | set(expected_rejections))
                                        if got.get(k, 0) != expected_rejections.get(k, 0)}
    n_rejected = sum(v for k, v in expected_rejections.items() if not k.endswith("_total"))
    assert as_int(values, "rejected_total") == n_rejected
    for key in ("landmarks_unknown_id", "dropped_too_late", "time_jump_resets"):
        assert as_int(values, key) == fuzz.expect[key], (key, values.get(key), fuzz.expect[key])
    assert as_int(values, "landmarks_gated") == fuzz.expect["landmarks_gated"]  # outliers tens of sigma away
    assert as_int(values, "landmarks_accepted") == 0
    assert n_rejected + fuzz.hostile_sent == N_HOSTILE

    # --- and it still localises: exactly the offline run, after one more reset ------------------------------
    assert as_int(after, "time_jump_resets") == fuzz.expect["time_jump_resets"] + 1
    live = poses_to_trajectory(bag_poses.last_per_stamp(), "se2")
    ref = off.run.estimates
    np.testing.assert_array_equal(live.stamps, ref.stamps)
    assert np.abs(live.poses.rminus(ref.poses)).max() <= 1e-9
    assert np.abs(live.covariances - ref.covariances).max() <= 1e-9
    rep = evaluate(live, off.bag.ground_truth, max_dt=off.params.max_dt, dead_reckoning=off.dead_reckoning)
    assert rep.ate_position == pytest.approx(off.report.ate_position, rel=1e-9)
    assert rep.ate_position <= 0.2 * rep.dead_reckoning_ate_position
    # --- throttled logs: at most one line per kind of warning per throttle period, not one per message -------
    kinds = sum(v > 0 for v in fuzz.kinds.values()) + 1  # + the time-jump warning
    periods = math.ceil(fuzz_time / LOG_THROTTLE) + 1
    logged = [line for line in stderr if line.startswith(("[WARN]", "[ERROR]", "[INFO]", "[DEBUG]", "[FATAL]"))]
    by_text = Counter(line.split("]: ", 1)[-1].split(" by ")[0][:40] for line in logged)
    assert len(logged) <= kinds * periods + 20, (
        f"{len(logged)} node log lines for {N_HOSTILE} hostile messages ({kinds} kinds of warning, "
        f"{fuzz_time:.1f} s, throttle {LOG_THROTTLE} s); most repeated: {by_text.most_common(3)}")
    # Lines the node does not write itself (the CDR deserialiser prints one for some undecodable messages)
    # count against the total: still far fewer than one per message.
    assert len(stderr) <= N_HOSTILE // 10, (
        f"{len(stderr)} stderr lines; most repeated: {Counter(stderr).most_common(2)}")



def _wait_for_stamp(poses: PoseCollector, start: int, stamp: int, proc: Any, count: int = 1,
                    timeout: float = 10.0) -> None:
    """Wait until ``count`` poses stamped ``stamp`` have arrived after index ``start``."""
    state = {"start": start, "seen": 0}

    def arrived() -> bool:
        new = poses.poses(state["start"])
        state["start"] += len(new)
        state["seen"] += int(np.count_nonzero(new.stamps == stamp))
        return state["seen"] >= count

    try:
        wait_until(arrived, timeout, interval=0.0005, what=f"the pose stamped {stamp}", alive=proc)
    except TimeoutError:
        late = poses.poses(start)
        raise AssertionError(
            f"the node stopped answering: {state['seen']} of {count} poses stamped {stamp}; it published "
            f"{len(late)} since, stamped {[int(t) - stamp for t in late.stamps]} ns from it") from None
