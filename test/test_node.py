"""The live localisation node, in one process: parameters, services, topics, time handling and robustness.

Each test starts a fresh node and a peer node (publishers, subscribers, service clients) in one rclpy context on
this session's own ROS domain, and drives both with one executor, step by step with timeouts: a test never
hangs. Reference estimates come from the offline pipeline (``replay.read_bag`` events through
``replay.make_filter``), so these tests show that the ROS layer adds nothing to, and loses nothing of, what the
filter computes. Replaying whole bags through a node in another process is ``test_node_replay.py``'s job.
"""

from __future__ import annotations

import functools
import math
import os
import py_compile
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
yaml = pytest.importorskip("yaml")

from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from lie_estimation import SE2, SE3, SO3  # noqa: E402
from lie_estimation.io import bagio  # noqa: E402
from lie_estimation.io import clouds, stereo_clouds  # noqa: E402
from lie_estimation.io import messages as M  # noqa: E402
from lie_estimation.lie.covariance import to_ros_covariance  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, initial_state, make_filter, read_bag  # noqa: E402
from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent  # noqa: E402

from localisation import params as node_params  # noqa: E402
from localisation.node import ParameterError, create_node, map_to_odom  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
BAG2, MAP2 = REPO / "bags" / "se2_circle.mcap", REPO / "bags" / "se2_circle_map.yaml"
BAG3, MAP3 = REPO / "bags" / "se3_figure8.mcap", REPO / "bags" / "se3_figure8_map.yaml"
# This session's own domain (other helpers' tests and parallel runs use others); loopback only.
DOMAIN = 1 + (os.getpid() * 37 + 11) % 100
TYPES = M.MessageTypes.rclpy()
SEC = 1_000_000_000
TIMEOUT = 30.0  # a bound on each wait, which ends as soon as its condition holds: generous for a loaded machine


@pytest.fixture(scope="module")
def context():
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    yield ctx
    rclpy.shutdown(context=ctx)


# ----------------------------------------------------------------------------------------------------------------
# Bag data and the offline reference
# ----------------------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def bag_prefix(bag: Path, seconds: float) -> tuple:
    """(topic, stamp_ns, raw CDR) of the odometry and landmark messages of the bag's first ``seconds``."""
    out = []
    with bagio.open_bag(bag) as b:
        t0 = None
        for r in b.raw([bagio.ODOM_TOPIC, bagio.LANDMARKS_TOPIC]):
            t0 = r.log_time_ns if t0 is None else t0
            if r.log_time_ns - t0 > seconds * SEC:
                break
            out.append((r.topic, r.log_time_ns, bytes(r.data)))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def bag_events(bag: Path, mapfile: Path, mode: str) -> tuple:
    """The offline pipeline's events and ground truth for the whole bag."""
    group = SE2 if mode == "se2" else SE3
    ev = read_bag(bag, LandmarkMap.from_yaml(mapfile), ReplayParams(mode=mode), group)
    return tuple(ev.events), ev.ground_truth


def reference(loc, events, X0=None, P0=None):
    """The timeline of the node's own configuration fed with ``events`` offline, and its estimates in order
    as (stamp, X, P), the revised ones left out (in-order input has none)."""
    cfg = loc.config
    tl = make_filter(cfg.group, cfg.replay_params, cfg.landmark_map, cfg.X0 if X0 is None else X0,
                     cfg.P0 if P0 is None else P0)
    est = [(e.stamp_ns, e.X, e.P) for e in tl.feed(events) if not e.revised]
    return tl, est


def assert_same_estimates(poses, ref, tol=1e-12):
    """Published poses (in order) against reference estimates (in order), stamp by stamp."""
    assert len(poses) == len(ref)
    for msg, (stamp, X, P) in zip(poses, ref):
        assert M.stamp_to_ns(msg.header.stamp) == stamp
        assert_pose_message(msg, X, P, tol=tol)


def gt_pose_param(mode: str) -> list:
    _, gt = bag_events(*((BAG2, MAP2) if mode == "se2" else (BAG3, MAP3)), mode)
    p = gt.poses[0].params
    return [float(p[0]), float(p[1]), math.atan2(p[3], p[2])] if mode == "se2" else [float(v) for v in p]


def pose_of(msg, group):
    return M.pose_from_message(msg, group).pose


# ----------------------------------------------------------------------------------------------------------------
# Harness: the node under test, a peer node, one executor
# ----------------------------------------------------------------------------------------------------------------
class Harness:
    serial = 0

    def __init__(self, context, lifecycle=False, connect=True, **params):
        # publish_tf off: tf2_ros is not installed here, and its absence (a WARN) is tested on its own
        base = dict(mode="se2", landmark_map_file=str(MAP2), max_future_stamp=0.0, diagnostics_period=0.2,
                    publish_tf=False)
        base.update(params)
        self.context = context
        self.node = create_node(lifecycle=lifecycle, context=context,
                                parameter_overrides=[Parameter(k, value=v) for k, v in base.items()])
        self.loc = self.node.localisation
        Harness.serial += 1
        self.peer = Node(f"test_peer_{Harness.serial}", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.poses, self.odometry, self.diagnostics = [], [], []
        self.peer.create_subscription(PoseWithCovarianceStamped, "/localisation/pose", self.poses.append, reliable)
        self.peer.create_subscription(Odometry, "/localisation/odometry", self.odometry.append, reliable)
        self.peer.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, reliable)
        sensor = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.pubs = {
            "odometry": self.peer.create_publisher(Odometry, "/odom", sensor),
            "landmarks": self.peer.create_publisher(PointCloud2, "/landmarks", sensor),
            "set_pose": self.peer.create_publisher(PoseWithCovarianceStamped, "/localisation/set_pose", 10),
            "initialpose": self.peer.create_publisher(PoseWithCovarianceStamped, "/initialpose", 10),
            "initial_pose_from_topic": self.peer.create_publisher(PoseStamped, "/ground_truth", sensor),
            "clock": self.peer.create_publisher(Clock, "/clock", 10),
        }
        self.reset_client = self.peer.create_client(Trigger, "/localisation/reset")
        self.enable_client = self.peer.create_client(SetBool, "/localisation/enable")
        if not lifecycle and connect:
            try:
                self.wait_connected()
            except BaseException:
                self.close()
                raise

    def wait_connected(self):
        self.spin_until(lambda: self.pubs["odometry"].get_subscription_count() > 0
                        and self.pubs["landmarks"].get_subscription_count() > 0
                        and self.pubs["set_pose"].get_subscription_count() > 0
                        and self.peer.count_publishers("/localisation/pose") > 0, "discovery")

    def spin_until(self, cond, what="condition", timeout=TIMEOUT):
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            self.executor.spin_once(timeout_sec=0.01)

    def spin_for(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def send(self, what, msg):
        """Publish one message (a message or raw CDR bytes) and wait until the node has taken it, and until
        everything it published in response has arrived."""
        n = self.loc.received[what]
        self.pubs[what].publish(msg)
        self.spin_until(lambda: self.loc.received[what] > n, f"the node to take a {what} message")
        self.spin_until(lambda: len(self.poses) >= self.loc.published, "the published poses")

    def feed(self, raw_messages):
        for topic, _, data in raw_messages:
            self.send("odometry" if topic == bagio.ODOM_TOPIC else "landmarks", data)

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=TIMEOUT)
        future = client.call_async(request)
        self.spin_until(future.done, "a service response")
        return future.result()

    def latest_diagnostics(self):
        # one generated after this call (an earlier one may still be in flight)
        after = self.node.get_clock().now().nanoseconds
        self.spin_until(lambda: self.diagnostics and M.stamp_to_ns(self.diagnostics[-1].header.stamp) >= after,
                        "a /diagnostics message")
        status = self.diagnostics[-1].status[0]
        return {kv.key: kv.value for kv in status.values}, status

    def close(self):
        if self.executor is None:
            return
        self.executor.shutdown(timeout_sec=1.0)
        self.executor = None
        self.node.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def harness(context):
    made = []

    def make(**kw):
        h = Harness(context, **kw)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def odom_msg(stamp_ns, twist=(1.0, 0.0, 0.0, 0.0, 0.0, 0.2), cov=None, pose=None):
    c = np.diag([0.04, 0.04, 1e-6, 1e-6, 1e-6, 0.01]) if cov is None else cov
    return M.odometry_message(stamp_ns, np.array(twist, dtype=float), c, pose=pose, types=TYPES)


def cloud(stamp_ns, ids, points, sigma=0.05, **kw):
    return clouds.landmark_cloud(ids, points, sigma=sigma, stamp_ns=stamp_ns, types=TYPES, **kw)


def assert_pose_message(msg, X, P, planar_variance=0.0, tol=1e-12):
    group = type(X)
    got = pose_of(msg, group)
    assert np.allclose(got.params, X.params, atol=tol, rtol=0), (got, X)
    expected = to_ros_covariance(X, P, planar_variance).reshape(36)
    assert np.allclose(np.asarray(msg.pose.covariance), expected, atol=tol, rtol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------------------------------
BAD_PARAMETERS = [
    (dict(mode="se4"), "mode", "se2, se3"),
    (dict(landmark_map_file="/nonexistent/map.yaml"), "landmark_map_file", "no such file"),
    (dict(lag=-1.0), "lag", "range"),
    (dict(lag=-2), "lag", "[0, 3600]"),
    (dict(lag="soon"), "lag", "number"),
    (dict(mode="se3"), "landmark_map_file", "2D"),
    (dict(odom_type="TwistStamped"), "twist_covariance", "TwistStamped"),
    (dict(odom_type="sensor_msgs/msg/Imu"), "odom_type", "one of"),
    (dict(twist_covariance=[0.1] * 5), "twist_covariance", "6 variances"),
    (dict(initial_pose=[1.0, 2.0]), "initial_pose", "[x, y, theta]"),
    (dict(initial_sigma=[0.1, -0.1, 0.1]), "initial_sigma", "> 0"),
    (dict(gate_probability=0.0), "gate_probability", "(0, 1]"),
    (dict(world_frame="odom"), "world_frame", "map_frame"),
    (dict(input_qos="fast"), "input_qos", "sensor_data, reliable"),
    (dict(executor="multi"), "executor", "events, single_threaded"),
    (dict(odom_topic="not a topic"), "odom_topic", "not a valid topic name"),
    (dict(landmark_map_file="", **{"landmarks.ids": [1, 2], "landmarks.positions": [1.0, 2.0, 3.0]}),
     "landmarks.positions", "2 numbers per id"),
    (dict(landmark_map_file=""), "landmark_map_file", "no landmark map"),
    (dict(landmark_model="stereo"), "stereo_camera", "fu fv cu cv baseline"),
    (dict(landmark_model="stereo", stereo_camera=[484.5, 484.5, 320.0, 240.0, 0.24]), "landmark_model", "3D"),
    (dict(mode="se3", landmark_map_file=str(MAP3), landmark_model="stereo",
          stereo_camera=[484.5, 484.5, 320.0, 240.0, 0.0]), "stereo_camera", "baseline"),
]


@pytest.mark.parametrize("overrides, name, fragment", BAD_PARAMETERS, ids=[b[1] + ":" + b[2] for b in BAD_PARAMETERS])
def test_invalid_parameters_are_refused_with_the_parameter_named(context, overrides, name, fragment):
    params = dict(mode="se2", landmark_map_file=str(MAP2))
    params.update(overrides)
    with pytest.raises(ParameterError) as info:
        create_node(lifecycle=False, context=context,
                    parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    assert info.value.name == name
    assert str(info.value).startswith(f"parameter '{name}': ")
    assert fragment in str(info.value)


@pytest.mark.parametrize("kind, expected", [("events", "EventsExecutor"), ("single_threaded", "SingleThreadedExecutor")])
def test_the_executor_parameter_picks_the_executor_main_spins(harness, kind, expected):
    from localisation.node import _make_executor, _retire

    node = harness(executor=kind).node
    executor = _make_executor(node)
    try:
        assert type(executor).__name__ == expected
    finally:
        _retire(executor, node)  # as main does: an EventsExecutor dropped here could abort this process


@pytest.mark.parametrize("kind, kept", [("events", True), ("single_threaded", False)])
def test_main_retires_the_executor_and_never_destroys_the_events_executor(harness, kind, kept):
    # rclpy's C++ EventsExecutor aborted the node in its destructor after a Ctrl-C: main keeps it for the process
    from localisation.node import _make_executor, _retire

    node = harness(executor=kind).node
    executor = _make_executor(node)
    before = sys.getrefcount(executor)
    _retire(executor, node)
    assert sys.getrefcount(executor) == before + kept


def test_an_executor_shutdown_error_is_logged_not_swallowed():
    from localisation.node import _retire

    class Failing:
        def shutdown(self):
            raise RuntimeError("rcl handle gone")

    class Log:
        def __init__(self):
            self.lines = []

        def warning(self, text):
            self.lines.append(text)

    log = Log()
    node = type("N", (), {"get_logger": lambda self: log})()
    _retire(Failing(), node)
    assert log.lines == ["executor shutdown: RuntimeError: rcl handle gone"]


def test_inline_map_and_integer_values_for_doubles_are_accepted(harness):
    h = harness(landmark_map_file="", lag=1, initial_pose=[1, 2, 0],
                **{"landmarks.ids": [3, 4], "landmarks.positions": [1.0, 2.0, 3.0, 4.0]})
    cfg = h.loc.config
    assert cfg.replay_params.lag == 1.0 and isinstance(cfg.replay_params.lag, float)
    assert cfg.landmark_map.ids.tolist() == [3, 4]
    assert cfg.landmark_map[4].tolist() == [3.0, 4.0]
    assert np.allclose(cfg.X0.params, [1.0, 2.0, 1.0, 0.0])


def test_every_parameter_is_declared_with_a_descriptor(harness):
    node = harness().node
    for spec in node_params.PARAMETERS:
        d = node.describe_parameter(spec.name)
        assert d.description == spec.description and d.read_only
        if spec.kind == "double" and spec.low is not None:
            assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (spec.low, spec.high)
        if spec.kind == "int":
            assert d.integer_range[0].from_value == spec.low


def test_config_file_and_docs_list_every_parameter_with_its_default():
    data = yaml.safe_load((REPO / "config" / "localisation.yaml").read_text())["localisation"]["ros__parameters"]

    def flatten(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flatten(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    values = dict(flatten(data))
    names = {s.name for s in node_params.PARAMETERS}
    assert set(values) == names | {"use_sim_time"}
    for spec in node_params.PARAMETERS:
        if spec.name != "landmark_map_file":
            assert values[spec.name] == spec.default, spec.name
    docs = (REPO / "docs" / "node.md").read_text()
    missing = [n for n in names if f"| `{n}` |" not in docs]
    assert not missing
    # the shipped file is a valid configuration as it stands, in any working directory: its map is the example
    # map as installed (the dev venv links share/localisation/maps to bags/, as setup.py installs them)
    assert values["landmark_map_file"] == "package://localisation/maps/se2_circle_map.yaml"
    values.pop("use_sim_time")
    cwd = os.getcwd()
    try:
        os.chdir("/")
        cfg = node_params.validate(values)
    finally:
        os.chdir(cwd)
    assert cfg.landmark_map.ids.tolist() == LandmarkMap.from_yaml(MAP2).ids.tolist()
    assert np.array_equal(cfg.landmark_map.positions, LandmarkMap.from_yaml(MAP2).positions)


def _run(args, timeout=60):
    env = dict(os.environ, AMENT_PREFIX_PATH=os.environ.get("AMENT_PREFIX_PATH", sys.prefix),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(DOMAIN),
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=env,
                          cwd=REPO, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("entry", [["-m", "localisation.node"], ["-m", "lie_estimation.cli", "node"]],
                         ids=["python -m localisation.node", "localisation node"])
def test_command_line_exits_2_naming_a_bad_parameter(entry):
    r = _run([*entry, "--ros-args", "--params-file", "config/localisation.yaml", "-p", "lag:=-3"])
    assert r.returncode == 2, r.stderr
    assert "parameter 'lag'" in r.stderr and "Traceback" not in r.stderr


def test_launch_file_compiles(tmp_path):
    # launch_ros has no wheel here: byte-compiling is what can be checked (plus the names it must use)
    src = REPO / "launch" / "localisation.launch.py"
    py_compile.compile(str(src), cfile=str(tmp_path / "launch.pyc"), doraise=True)
    text = src.read_text()
    assert "executable='node'" in text and "package='localisation'" in text and "generate_launch_description" in text


# ----------------------------------------------------------------------------------------------------------------
# Estimates and messages
# ----------------------------------------------------------------------------------------------------------------
def test_live_estimates_equal_the_offline_filter_and_use_the_ros_covariance(harness):
    raw = bag_prefix(BAG2, 1.0)
    h = harness(initial_pose=gt_pose_param("se2"))
    h.feed(raw)
    events, _ = bag_events(BAG2, MAP2, "se2")
    _, ref = reference(h.loc, events[: len(raw)])
    assert len(h.poses) == len(raw)  # one estimate per message (odometry and landmarks share stamps)
    assert_same_estimates(h.poses, ref)
    assert {p.header.frame_id for p in h.poses} == {"map"}
    h.spin_until(lambda: len(h.odometry) == len(h.poses), "~/odometry")
    last = h.odometry[-1]
    assert last.header.frame_id == "map" and last.child_frame_id == "base_link"
    assert np.array_equal(np.asarray(last.pose.covariance), np.asarray(h.poses[-1].pose.covariance))
    last_odom = bagio.decode_twist_cdr(next(d for t, _, d in reversed(raw) if t == bagio.ODOM_TOPIC))
    tw = last.twist.twist
    assert [tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z] == \
        last_odom.twist.tolist()
    assert np.array_equal(np.asarray(last.twist.covariance), last_odom.covariance.reshape(36))
    d, _ = h.latest_diagnostics()
    assert int(d["landmarks_accepted"]) > 0 and d["rejected_total"] == "0"


def test_se3_covariance_and_planar_variance(harness):
    raw = bag_prefix(BAG3, 0.3)
    h = harness(mode="se3", landmark_map_file=str(MAP3), initial_pose=gt_pose_param("se3"))
    h.feed(raw)
    events, _ = bag_events(BAG3, MAP3, "se3")
    _, ref = reference(h.loc, events[: len(raw)])
    assert_same_estimates(h.poses, ref)
    h.close()
    h2 = harness(planar_variance=0.25, global_localisation=False)  # the identity start: a pose on the first message
    h2.feed(bag_prefix(BAG2, 0.05))
    cov = np.asarray(h2.poses[-1].pose.covariance).reshape(6, 6)
    assert cov[2, 2] == cov[3, 3] == cov[4, 4] == 0.25


def test_raw_cdr_readers_agree_with_the_deserialised_messages():
    # The node decodes odometry from raw CDR like `localisation replay` does (bagio.TwistDecoder); these are the
    # numbers rclpy's deserialiser and messages.twist_from_message give, bit for bit.
    from localisation.node import odometry_pose_cdr

    decode = bagio.TwistDecoder(bagio.ODOMETRY)
    n = 0
    for topic, _, data in bag_prefix(BAG3, 0.5):
        if topic != bagio.ODOM_TOPIC:
            continue
        msg = deserialize_message(data, Odometry)
        a, b = decode(data), M.twist_from_message(msg)
        assert a.stamp_ns == b.stamp_ns and np.array_equal(a.twist, b.twist)
        assert np.array_equal(a.covariance, b.covariance)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        assert odometry_pose_cdr(data) == (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        n += 1
    assert n > 10


@pytest.mark.parametrize("frame, child", [("map", "base_link"), ("m", "b"), ("world_frame_x", "robot1/base")])
def test_output_bytes_are_rclpy_serialisations(frame, child):
    from localisation.node import RosCdrWriter as _CdrWriter

    rng = np.random.default_rng(len(frame) + len(child))
    pose_writer, odom_writer = _CdrWriter(PoseWithCovarianceStamped, frame), _CdrWriter(Odometry, frame, child)
    for _ in range(5):
        X = SE3.random(rng)
        A = rng.normal(size=(6, 6))
        P = A @ A.T
        stamp = int(rng.integers(0, 2**31)) * SEC + int(rng.integers(0, SEC))
        twist, tcov = rng.normal(size=6), rng.normal(size=36)
        ros = to_ros_covariance(X, P).reshape(36)
        want = M.pose_with_covariance_stamped(X, P, stamp, frame, types=TYPES)
        got = pose_writer.pose(stamp, tuple(X.params.tolist()), ros)
        # rclpy's serialiser leaves padding bytes uninitialised: compare lengths and decoded messages
        assert len(got) == len(serialize_message(want))
        assert deserialize_message(got, PoseWithCovarianceStamped) == want
        want = M.odometry_message(stamp, twist, tcov, pose=X, pose_covariance=P, frame_id=frame,
                                  child_frame_id=child, types=TYPES)
        odom_writer.set_twist(twist, tcov)
        got = odom_writer.pose(stamp, tuple(X.params.tolist()), ros)
        assert len(got) == len(serialize_message(want)) and deserialize_message(got, Odometry) == want


def test_map_to_odom_is_computed_at_the_estimate_stamp(harness):
    h = harness(initial_pose=gt_pose_param("se2"))
    sent = []

    class Broadcaster:
        def sendTransform(self, t):
            sent.append(t)

    h.loc.tf_broadcaster = Broadcaster()
    raw = bag_prefix(BAG2, 0.5)
    h.feed(raw)
    assert len(sent) == len(h.poses)
    odom = {}
    for topic, stamp, data in raw:
        if topic == bagio.ODOM_TOPIC:
            odom[stamp] = M.pose_from_message(deserialize_message(data, Odometry), SE3).pose
    checked = 0
    for t, pose in zip(sent, h.poses):
        stamp = M.stamp_to_ns(t.header.stamp)
        assert stamp == M.stamp_to_ns(pose.header.stamp)
        assert (t.header.frame_id, t.child_frame_id) == ("map", "odom")
        tr, q = t.transform.translation, t.transform.rotation
        T = SE3(np.array([tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w]))
        if stamp in odom:  # landmark estimates between odometry stamps use the interpolated odometry pose
            X = pose_of(pose, SE3)
            assert np.allclose((T @ odom[stamp]).params, X.params, atol=1e-12)
            checked += 1
    assert checked > 10
    O = SE3.random(np.random.default_rng(1))
    X = SE2.from_xytheta(1.0, -2.0, 0.7)
    assert np.allclose((map_to_odom(X, O) @ O).matrix(), SE3(np.array(
        [1.0, -2.0, 0.0, 0.0, 0.0, math.sin(0.35), math.cos(0.35)])).matrix(), atol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# Services and pose inputs
# ----------------------------------------------------------------------------------------------------------------
def test_reset_service_returns_to_the_initial_state(harness):
    raw = bag_prefix(BAG2, 0.5)
    h = harness(initial_pose=gt_pose_param("se2"))
    h.feed(raw)
    first = [serialize_message(p) for p in h.poses]
    r = h.call(h.reset_client, Trigger.Request())
    assert r.success and "reset" in r.message
    h.feed(raw)  # the same messages again: the same estimates, since the filter restarted from X0, P0
    assert [serialize_message(p) for p in h.poses[len(first):]] == first
    d, _ = h.latest_diagnostics()
    assert d["service_resets"] == "1" and d["time_jump_resets"] == "0"


def test_enable_disable(harness):
    raw = bag_prefix(BAG2, 0.6)
    h = harness(initial_pose=gt_pose_param("se2"))
    h.feed(raw[:20])
    before = h.poses[-1]
    r = h.call(h.enable_client, SetBool.Request(data=False))
    assert r.success and r.message == "disabled"
    n = len(h.poses)
    h.feed(raw[20:40])
    h.spin_for(0.05)
    assert len(h.poses) == n  # disabled: no output
    d, status = h.latest_diagnostics()
    assert d["ignored_disabled"] == "20" and d["enabled"] == "false" and status.level == b"\x01"
    assert h.call(h.enable_client, SetBool.Request(data=True)).message == "enabled"
    first_odom = next(i for i in range(40, len(raw)) if raw[i][0] == bagio.ODOM_TOPIC)
    h.feed(raw[first_odom: first_odom + 1])
    # the first odometry after enabling only restarts the clock: the gap is not integrated
    assert np.array_equal(pose_of(h.poses[-1], SE2).params, pose_of(before, SE2).params)
    h.feed(raw[first_odom + 1:])
    assert len(h.poses) > n + 1


def _pose_with_cov(X, P, stamp_ns=0, frame="map"):
    return M.pose_with_covariance_stamped(X, P, stamp_ns, frame, types=TYPES)


@pytest.mark.parametrize("topic", ["set_pose", "initialpose"])
def test_set_pose_reinitialises_the_filter(harness, topic):
    # the plain filter (identity start, no lost detection: the pose set is far off the bag's on purpose); with
    # global localisation, test_node_global.py
    h = harness(global_localisation=False)
    raw = bag_prefix(BAG2, 0.3)
    h.feed(raw[:5])
    X = SE2.from_xytheta(2.0, -1.0, 0.4)
    P = np.diag([0.2, 0.1, 0.05]) ** 2
    h.send(topic, _pose_with_cov(X, P, stamp_ns=raw[5][1]))
    assert_pose_message(h.poses[-1], X, P)  # published at once
    h.send(topic, _pose_with_cov(SE2.from_xytheta(9.0, 9.0, 0.0), P, frame="odom"))  # wrong frame: rejected
    h.feed(raw[5:])
    events, _ = bag_events(BAG2, MAP2, "se2")
    _, ref = reference(h.loc, events[5: len(raw)], X0=X, P0=P)
    assert_same_estimates(h.poses[-len(ref):], ref)
    d, _ = h.latest_diagnostics()
    assert d["rejected.wrong_frame"] == "1"


def test_initial_pose_from_topic_holds_inputs_until_the_first_pose(harness):
    h = harness(initial_pose_from_topic="/ground_truth")
    raw = bag_prefix(BAG2, 0.3)
    h.feed(raw[:3])
    assert h.poses == [] and h.loc.waiting_for_initial_pose
    d, status = h.latest_diagnostics()
    assert d["held_for_initial_pose"] == "3" and status.level == b"\x01"
    _, gt = bag_events(BAG2, MAP2, "se2")
    g = M.pose_stamped(gt.poses[0], int(gt.stamps[0]), types=TYPES)
    h.send("initial_pose_from_topic", g)
    h.spin_until(lambda: len(h.poses) == 3, "the held estimates")
    h.feed(raw[3:])
    # the same initial state as `localisation replay`'s default (initial_pose: ground_truth)
    X0, P0 = initial_state(SE2, ReplayParams(mode="se2"), gt)
    events, _ = bag_events(BAG2, MAP2, "se2")
    _, ref = reference(h.loc, events[: len(raw)], X0=X0, P0=P0)
    assert_same_estimates(h.poses, ref, tol=1e-9)


# ----------------------------------------------------------------------------------------------------------------
# Time
# ----------------------------------------------------------------------------------------------------------------
def test_late_and_out_of_order_landmarks(harness):
    h = harness(initial_pose=gt_pose_param("se2"))
    events, _ = bag_events(BAG2, MAP2, "se2")
    raw = bag_prefix(BAG2, 0.45)
    odo = [m for m in raw if m[0] == bagio.ODOM_TOPIC]
    lms = [m for m in raw if m[0] == bagio.LANDMARKS_TOPIC]
    assert len(lms) >= 4
    # every odometry first, then the landmark readings newest first: each arrives late (within the lag)
    h.feed(odo)
    h.feed(lms[::-1])
    tl, ref = reference(h.loc, events[: len(raw)])
    final = h.loc.timeline.eskf
    assert np.array_equal(final.X.params, tl.eskf.X.params) and np.array_equal(final.P, tl.eskf.P)
    stamps = [M.stamp_to_ns(p.header.stamp) for p in h.poses]
    assert stamps == sorted(stamps)  # default: ~/pose never goes back in time
    assert_pose_message(h.poses[-1], *ref[-1][1:])  # the revised latest estimate was republished
    d, _ = h.latest_diagnostics()
    assert int(d["late_reapplied"]) == len(lms) and d["dropped_too_late"] == "0"
    # a reading older than the lag is dropped and counted, and changes nothing
    X = final.X.params.copy()
    h.send("landmarks", cloud(odo[-1][1] - 2 * SEC, [0], [[1.0, 0.0]]))
    assert np.array_equal(h.loc.timeline.eskf.X.params, X)
    d, _ = h.latest_diagnostics()
    assert d["dropped_too_late"] == "1"


def test_publish_revisions_republishes_recomputed_estimates(harness):
    h = harness(initial_pose=gt_pose_param("se2"), publish_revisions=True)
    raw = bag_prefix(BAG2, 0.25)
    odo = [m for m in raw if m[0] == bagio.ODOM_TOPIC]
    lms = [m for m in raw if m[0] == bagio.LANDMARKS_TOPIC]
    h.feed(odo)
    n = len(h.poses)
    h.feed(lms[-1:])
    late = lms[-1][1]
    redone = [p for p in h.poses[n:]]
    # the late reading's own estimate and every later one, recomputed
    assert len(redone) == 1 + sum(1 for m in odo if m[1] > late)
    assert M.stamp_to_ns(redone[0].header.stamp) == late


def test_bag_loop_resets_the_filter(harness):
    raw = bag_prefix(BAG2, 0.8)
    h = harness(initial_pose=gt_pose_param("se2"))
    h.feed(raw)
    first = [serialize_message(p) for p in h.poses]
    h.feed(raw)  # the bag again: its stamps jump back by 0.8 s > lag
    d, _ = h.latest_diagnostics()
    assert d["time_jump_resets"] == "1"
    assert [serialize_message(p) for p in h.poses[len(first):]] == first


def test_publish_rate_predicts_to_now_without_touching_the_filter(harness):
    h = harness(initial_pose=[0.0, 0.0, 0.0], publish_rate=50.0, max_extrapolation=0.5, use_sim_time=True)
    t0 = 1_700_000_000 * SEC
    twist = (1.0, 0.0, 0.0, 0.0, 0.0, 0.5)
    clock = lambda t: h.pubs["clock"].publish(Clock(clock=M.time_message(t, types=TYPES)))  # noqa: E731
    clock(t0)
    for k in range(3):
        h.send("odometry", odom_msg(t0 + k * 10_000_000, twist))
    X, P = h.loc.timeline.eskf.X, h.loc.timeline.eskf.P.copy()
    t_latest = t0 + 20_000_000
    clock(t_latest + 200_000_000)
    h.spin_until(lambda: any(M.stamp_to_ns(p.header.stamp) == t_latest + 200_000_000 for p in h.poses),
                 "a predicted pose")
    msg = next(p for p in h.poses if M.stamp_to_ns(p.header.stamp) == t_latest + 200_000_000)
    expected = X.rplus(np.array([1.0, 0.0, 0.5]) * 0.2)  # the last twist held for 0.2 s
    assert np.allclose(pose_of(msg, SE2).params, expected.params, atol=1e-12)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert cov[0, 0] + cov[1, 1] > to_ros_covariance(X, P)[:2, :2].trace()  # uncertainty grew
    assert np.array_equal(h.loc.timeline.eskf.X.params, X.params)  # the filter itself did not move
    assert np.array_equal(h.loc.timeline.eskf.P, P)
    n = len(h.poses)
    clock(t_latest + 2 * SEC)  # beyond max_extrapolation: nothing published, counted
    h.spin_until(lambda: h.loc.ignored["stale_estimate"] > 0, "a stale estimate")
    assert all(M.stamp_to_ns(p.header.stamp) <= t_latest + 500_000_000 for p in h.poses[n:])


def test_a_lagging_sim_clock_does_not_reject_inputs_in_sequence(harness):
    """With use_sim_time the clock lags the inputs of a bag played fast (it moves only when /clock is taken): inputs
    that follow each other are accepted even when the newest is seconds past the clock; one far ahead of the clock
    and of every input is still rejected, and the clock jumping back forgets the newest input."""
    h = harness(initial_pose=[0.0, 0.0, 0.0], max_future_stamp=1.0, use_sim_time=True, log_throttle_period=60.0)
    t0 = 1_700_000_000 * SEC
    h.pubs["clock"].publish(Clock(clock=M.time_message(t0, types=TYPES)))
    h.spin_until(lambda: h.node.get_clock().now().nanoseconds == t0, "the sim clock")
    for k in range(31):  # 3 s of odometry at 10 Hz, the clock left at t0
        h.send("odometry", odom_msg(t0 + k * 100_000_000))
    assert h.loc.rejections["future_stamp"] == 0 and h.loc.timeline.time_ns == t0 + 3 * SEC
    h.send("odometry", odom_msg(t0 + 100 * SEC))  # far ahead of the clock and of the newest input
    assert h.loc.rejections["future_stamp"] == 1
    h.pubs["clock"].publish(Clock(clock=M.time_message(t0 - 10 * SEC, types=TYPES)))  # the bag again
    h.spin_until(lambda: h.node.get_clock().now().nanoseconds == t0 - 10 * SEC, "the clock to jump back")
    h.send("odometry", odom_msg(t0 + 2 * SEC))  # past the new clock by 12 s: the old newest input no longer counts
    assert h.loc.rejections["future_stamp"] == 2


# ----------------------------------------------------------------------------------------------------------------
# Robustness and diagnostics
# ----------------------------------------------------------------------------------------------------------------
def _cloud_with_fields(stamp_ns, fields, point_step, data, width=1):
    PF = PointField
    return PointCloud2(header=M.header_message(stamp_ns, "base_link", types=TYPES), height=1, width=width,
                       fields=[PF(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
                       is_bigendian=False, point_step=point_step, row_step=point_step * width,
                       data=bytes(data), is_dense=True)


def _zero_quaternion():
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = "map"
    msg.pose.pose.orientation.w = 0.0
    return msg


def test_malformed_messages_are_counted_and_the_state_is_kept(harness):
    h = harness(initial_pose=gt_pose_param("se2"), max_future_stamp=1.0, log_throttle_period=60.0)
    raw = bag_prefix(BAG2, 0.5)
    events, _ = bag_events(BAG2, MAP2, "se2")
    h.feed(raw[:30])
    now = h.node.get_clock().now().nanoseconds
    t = raw[29][1]
    bad = [
        ("odometry", odom_msg(t + 1, twist=(math.nan, 0, 0, 0, 0, 0)), "nonfinite_twist"),
        ("odometry", odom_msg(t + 2, cov=np.diag([0.1, -0.1, 0.1, 0.1, 0.1, 0.1])), "bad_covariance"),
        ("odometry", odom_msg(t + 2, cov=-np.eye(6)), "no_covariance"),  # -1 first: ROS for unknown
        ("odometry", odom_msg(t + 3, cov=np.full((6, 6), math.inf)), "bad_covariance"),
        ("odometry", odom_msg(0), "bad_stamp"),
        ("odometry", odom_msg(now + 100 * SEC), "future_stamp"),
        ("odometry", b"\x00\x01\x00\x00\x01", "bad_cdr"),
        ("landmarks", _cloud_with_fields(t + 4, [("x", 0, 8), ("y", 8, 8)], 16, bytes(16)), "missing_field"),
        ("landmarks", _cloud_with_fields(t + 5, [("x", 0, 8), ("y", 8, 8), ("id", 16, 6), ("sigma", 20, 8)], 24,
                                         bytes(24)), "point_step"),
        ("landmarks", cloud(t + 6, [1], [[math.nan, 0.0]], validate=False), "nonfinite_point"),
        ("landmarks", cloud(t + 7, [1], [[1.0, 0.0]], sigma=0.0, validate=False), "bad_variance"),
        ("landmarks", b"\x00\x01\x00\x00" + bytes(7), "bad_cdr"),
        ("set_pose", _zero_quaternion(), "bad_quaternion"),
    ]
    for what, msg, _ in bad:
        h.send(what, msg)
    # unknown landmark ids are not malformed: the filter skips and counts them
    unknown = cloud(t + 8, [4000], [[1.0, 0.0]])
    h.send("landmarks", unknown)
    h.feed(raw[30:])
    d, status = h.latest_diagnostics()
    expected = {}
    for _, _, reason in bad:
        expected[reason] = expected.get(reason, 0) + 1
    for reason, n in expected.items():
        assert d[f"rejected.{reason}"] == str(n), reason
    assert d["rejected_total"] == str(len(bad))
    assert d["rejected.odometry_total"] == "7" and d["rejected.landmarks_total"] == "5"
    assert d["rejected.set_pose_total"] == "1"
    assert d["landmarks_unknown_id"] == "1"
    for key in ("odometry_rate_hz", "landmarks_rate_hz", "publish_rate_hz", "dropped_too_late", "late_reapplied",
                "landmarks_gated", "covariance_trace", "mean_nis", "mean_nis_per_dof", "time_jump_resets"):
        assert key in d
    assert float(d["covariance_trace"]) == pytest.approx(np.trace(h.loc.timeline.eskf.P), rel=1e-5)
    assert status.name == "localisation: filter"
    assert status.level != b"\x02", status.message  # rejections in the window are a WARN, never an ERROR here
    # the state is that of the clean messages alone (and of the reading with an unknown id, a valid event)
    u = clouds.landmarks_from_cloud(unknown, 2)
    clean = list(events[:30]) + [LandmarkEvent(u.stamp_ns, u.ids, u.points, u.covariances)] + list(events[30:len(raw)])
    tl, _ = reference(h.loc, clean)
    assert np.array_equal(h.loc.timeline.eskf.X.params, tl.eskf.X.params)
    assert np.array_equal(h.loc.timeline.eskf.P, tl.eskf.P)


def test_diagnostics_mean_nis_matches_the_accepted_updates(harness):
    h = harness(initial_pose=gt_pose_param("se2"))
    raw = bag_prefix(BAG2, 0.6)
    h.feed(raw)
    events, _ = bag_events(BAG2, MAP2, "se2")
    cfg = h.loc.config
    tl = make_filter(cfg.group, cfg.replay_params, cfg.landmark_map, cfg.X0, cfg.P0)
    d2 = [c.d2 for e in tl.feed(events[: len(raw)]) for c in e.corrections if c.accepted and not e.revised]
    d, _ = h.latest_diagnostics()
    assert int(d["nis_samples"]) == len(d2) > 0
    assert float(d["mean_nis"]) == pytest.approx(np.mean(d2), rel=1e-5)
    assert float(d["mean_nis_per_dof"]) == pytest.approx(np.mean(d2) / 2, rel=1e-5)


class _RosoutLog:
    """The node's log messages as the peer receives them on /rosout."""

    def __init__(self, h):
        from rcl_interfaces.msg import Log

        self.messages = []
        # /rosout is transient local (depth 1000): warnings logged at configure time reach this late subscriber
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        h.peer.create_subscription(Log, "/rosout", self.messages.append, qos)

    def warnings(self, text):
        return [m.msg for m in self.messages if m.name == "localisation" and m.level == 30 and text in m.msg]


def test_all_zero_twist_covariance_warns_once_and_diagnostics_are_not_ok(harness):
    # A driver that sends an all-zero twist covariance (ROS for "unknown") with twist_covariance unset: every
    # message is rejected, nothing is published. Diagnostics must say so (ERROR, naming the parameter), and the
    # log must carry one warning naming twist_covariance, not one per message or per throttle period.
    # (diagnostics_period 0: the test calls diagnostics() itself, so that its window holds exactly these messages)
    h = harness(initial_pose=gt_pose_param("se2"), log_throttle_period=0.0, diagnostics_period=0.0)
    log = _RosoutLog(h)
    t0 = bag_prefix(BAG2, 0.1)[0][1]
    h.loc.diagnostics()
    n = 40
    for i in range(n):
        h.send("odometry", odom_msg(t0 + i * 10_000_000, cov=np.zeros((6, 6))))
    status = h.loc.diagnostics()
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == b"\x02", status.message
    assert f"all {n} of {n} odometry messages rejected" in status.message, status.message
    assert "no_covariance" in status.message and "twist_covariance" in status.message, status.message
    assert values["rejected.no_covariance"] == str(n) and float(values["rejected_rate_hz.odometry.no_covariance"]) > 0
    assert h.loc.published == 0 and values["poses_published"] == "0"
    h.spin_until(lambda: log.warnings("twist_covariance"), "the warning on /rosout")
    h.spin_for(0.3)
    assert len(log.warnings("twist_covariance")) == 1, log.warnings("")
    assert not log.warnings("rejected a odometry message")


def test_twist_covariance_parameter_cures_the_all_zero_covariance(harness):
    h = harness(initial_pose=gt_pose_param("se2"), twist_covariance=[0.01] * 6, diagnostics_period=0.0)
    t0 = bag_prefix(BAG2, 0.1)[0][1]
    h.loc.diagnostics()
    for i in range(20):
        h.send("odometry", odom_msg(t0 + i * 10_000_000, cov=np.zeros((6, 6))))
    status = h.loc.diagnostics()
    assert status.level == b"\x00" and status.message == "localising", status.message
    assert h.loc.published == 20 and h.loc.rejections["no_covariance"] == 0


def test_some_rejected_landmark_readings_are_a_warning_with_their_rate(harness):
    h = harness(initial_pose=gt_pose_param("se2"), log_throttle_period=60.0, diagnostics_period=0.0)
    raw = bag_prefix(BAG2, 1.0)
    h.loc.diagnostics()
    bad = 0
    for topic, stamp, data in raw:
        what = "odometry" if topic == bagio.ODOM_TOPIC else "landmarks"
        h.send(what, data)
        if what == "landmarks":  # after each reading, one in a frame the node cannot use
            h.send("landmarks", clouds.landmark_cloud([1], [[1.0, 0.0]], sigma=0.1, stamp_ns=stamp, frame_id="laser",
                                                 types=TYPES))
            bad += 1
    status = h.loc.diagnostics()
    values = {kv.key: kv.value for kv in status.values}
    assert bad > 0 and status.level == b"\x01", status.message
    assert f"{bad} of {2 * bad} landmarks messages rejected" in status.message, status.message
    assert "wrong_frame" in status.message
    assert float(values["rejected_rate_hz.landmarks.wrong_frame"]) > 0


def test_no_pose_for_pose_timeout_is_a_warning(harness):
    h = harness(initial_pose=gt_pose_param("se2"), pose_timeout=1.0, diagnostics_period=0.0)
    h.feed(bag_prefix(BAG2, 0.05))
    assert h.loc.published > 0
    h.loc.diagnostics()  # a window with poses in it
    first = h.loc.diagnostics()
    assert "no pose published" not in first.message, first.message
    h.spin_for(1.5)
    later = h.loc.diagnostics()
    assert later.level == b"\x01", later.message
    assert "no pose published for" in later.message and "pose_timeout" in later.message, later.message
    h2 = harness(initial_pose=gt_pose_param("se2"), pose_timeout=0.0, diagnostics_period=0.0)
    h2.spin_for(1.2)
    assert "no pose published" not in h2.loc.diagnostics().message


def test_covariance_past_max_position_sigma_warns_and_a_non_finite_one_is_an_error(harness):
    h = harness(initial_sigma=[1.0, 1.0, 0.1], max_position_sigma=1.2, diagnostics_period=0.0)
    status = h.loc.diagnostics()
    assert status.level == b"\x01" and "max_position_sigma" in status.message, status.message
    h2 = harness(initial_sigma=[1.0, 1.0, 0.1], max_position_sigma=0.0, diagnostics_period=0.0)
    assert "max_position_sigma" not in h2.loc.diagnostics().message
    eskf = h2.loc.timeline.eskf
    eskf._P = np.full_like(eskf.P, np.nan)
    status = h2.loc.diagnostics()
    assert status.level == b"\x02" and "not finite" in status.message, status.message


def test_publish_tf_without_tf2_ros_warns_and_require_tf_refuses(harness, monkeypatch):
    monkeypatch.setitem(sys.modules, "tf2_ros", None)  # `import tf2_ros` raises ImportError, as without tf2_ros_py
    h = harness(publish_tf=True, diagnostics_period=0.0)
    log = _RosoutLog(h)
    status = h.loc.diagnostics()
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == b"\x01" and "no TF map->odom" in status.message and "tf2_ros_py" in status.message
    assert values["tf_broadcast"] == "false" and h.loc.tf_broadcaster is None
    h.spin_until(lambda: log.warnings("publish_tf is true but tf2_ros cannot be imported"), "the warning")
    with pytest.raises(ParameterError, match="require_tf.*tf2_ros"):
        harness(publish_tf=True, require_tf=True)
    with pytest.raises(ParameterError, match="require_tf.*odom_type"):
        harness(publish_tf=True, require_tf=True, odom_type="TwistWithCovarianceStamped")
    h2 = harness(publish_tf=False, require_tf=True, diagnostics_period=0.0)  # nothing required when TF is off
    assert "TF" not in h2.loc.diagnostics().message


@pytest.mark.parametrize("durability", [DurabilityPolicy.TRANSIENT_LOCAL, DurabilityPolicy.VOLATILE],
                         ids=["transient_local", "volatile"])
def test_landmark_map_reaches_late_subscribers_as_a_cloud_rviz_draws(harness, durability):
    # RViz2's displays subscribe VOLATILE by default: they get the map only because it is republished
    # (map_republish_period); TRANSIENT_LOCAL subscribers get the latched copy at once.
    period = 0.3
    h = harness(map_republish_period=period)
    h.spin_for(0.2)
    late = Node("late_subscriber", context=h.context)
    h.executor.add_node(late)
    got_cloud, got_markers = [], []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=durability)
    late.create_subscription(PointCloud2, "/localisation/landmark_map", got_cloud.append, qos)
    late.create_subscription(MarkerArray, "/localisation/landmark_markers", got_markers.append, qos)
    try:
        h.spin_until(lambda: got_cloud and got_markers, "the map")
    finally:
        h.executor.remove_node(late)
        late.destroy_node()
    m = LandmarkMap.from_yaml(MAP2)
    c = got_cloud[0]
    assert c.header.frame_id == "map" and c.width == len(m)
    fields = {f.name: (f.offset, f.datatype, f.count) for f in c.fields}
    # rviz_default_plugins' XYZPCTransformer draws a cloud only when x is FLOAT32 (and y, z exist)
    assert [fields[a][1] for a in "xyz"] == [PointField.FLOAT32] * 3
    assert [fields[a + "64"][1] for a in "xyz"] == [PointField.FLOAT64] * 3 and fields["id"][1] == PointField.UINT32
    dtype = np.dtype({"names": list(fields), "offsets": [o for o, _, _ in fields.values()],
                      "formats": [{PointField.FLOAT32: "<f4", PointField.FLOAT64: "<f8", PointField.UINT32: "<u4"}[d]
                                  for _, d, _ in fields.values()], "itemsize": c.point_step})
    rec = np.frombuffer(bytes(c.data), dtype=dtype)
    assert rec["id"].tolist() == m.ids.tolist()
    assert np.array_equal(np.stack([rec["x64"], rec["y64"]], axis=1), m.positions) and not rec["z64"].any()
    assert np.array_equal(np.stack([rec["x"], rec["y"]], axis=1), m.positions.astype(np.float32))
    spheres = [mk for mk in got_markers[0].markers if mk.ns == "landmarks" and mk.points]
    assert len(spheres) == 1 and len(spheres[0].points) == len(m)
    labels = sorted(int(mk.text) for mk in got_markers[0].markers if mk.ns == "landmark_ids")
    assert labels == sorted(m.ids.tolist())


def test_map_is_published_once_with_map_republish_period_zero(harness):
    h = harness(map_republish_period=0.0)
    late = Node("late_volatile", context=h.context)
    h.executor.add_node(late)
    got = []
    late.create_subscription(PointCloud2, "/localisation/landmark_map", got.append,
                             QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                        durability=DurabilityPolicy.VOLATILE))
    try:
        h.spin_until(lambda: h.node.count_subscribers("/localisation/landmark_map") > 0, "discovery")
        h.spin_for(1.0)
    finally:
        h.executor.remove_node(late)
        late.destroy_node()
    assert not got  # published on activation only, before this subscriber existed


def test_inputs_default_to_sensor_data_qos(harness):
    h = harness()
    info = h.peer.get_subscriptions_info_by_topic("/odom")
    assert info and all(i.qos_profile.reliability == qos_profile_sensor_data.reliability for i in info)
    h.close()
    h2 = harness(input_qos="reliable", input_queue_depth=7, connect=False)  # the test publishers are best effort
    h2.spin_until(lambda: h2.peer.get_subscriptions_info_by_topic("/odom"), "the subscription")
    info = h2.peer.get_subscriptions_info_by_topic("/odom")
    assert all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in info)


# ----------------------------------------------------------------------------------------------------------------
# Lifecycle
# ----------------------------------------------------------------------------------------------------------------
def test_lifecycle_configure_activate_deactivate_cleanup(harness):
    h = harness(lifecycle=True, initial_pose=gt_pose_param("se2"))
    node = h.node
    assert h.loc.config is None and h.peer.count_publishers("/localisation/pose") == 0
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    h.wait_connected()
    raw = bag_prefix(BAG2, 0.2)
    h.send("odometry", raw[0][2])
    assert h.loc.ignored["inactive"] == 1 and h.poses == []
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    h.feed(raw[1:10])
    assert len(h.poses) == 9
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    h.feed(raw[10:12])
    assert len(h.poses) == 9 and h.loc.ignored["inactive"] == 3
    X = h.loc.timeline.eskf.X.params.copy()
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS  # state kept across deactivation
    assert np.array_equal(h.loc.timeline.eskf.X.params, X)
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
    h.spin_until(lambda: h.peer.count_publishers("/localisation/pose") == 0, "the publishers to go")
    assert h.loc.timeline is None


def test_lifecycle_configure_fails_on_a_bad_parameter(harness):
    h = harness(lifecycle=True, lag=-5)
    assert h.node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert h.loc.config is None


def test_repeated_warnings_are_throttled(harness):
    h = harness(log_throttle_period=60.0)
    said = []

    class Logger:
        def warning(self, text, **kw):
            said.append(text)

        info = error = warning

    h.node.get_logger = lambda: Logger()
    t = bag_prefix(BAG2, 0.05)[0][1]
    for k in range(20):
        h.send("odometry", odom_msg(t + k, twist=(math.inf, 0, 0, 0, 0, 0)))
    h.send("landmarks", cloud(t, [1], [[1.0, math.nan]], validate=False))
    assert h.loc.rejections["nonfinite_twist"] == 20 and h.loc.rejections["nonfinite_point"] == 1
    assert len(said) == 2  # one per kind of rejection within the period
    assert "nonfinite_twist" in said[0] and "nonfinite_point" in said[1]


def test_demo_replays_a_bag_into_the_node_and_scores_it(tmp_path):
    # `make demo` at ×10 (the default ×4 takes ~20 s): node in a subprocess, bag played with /clock. On a busy
    # machine it runs slower (reliable inputs, the player waits for the node), never less accurate: it once lost
    # messages under load (best-effort inputs) and applied readings ahead of their odometry (ATE 0.12 m, 1.4 m
    # with four busy loops on two cores). Another test session on the same ROS domain would feed the node its
    # own bag: the demo refuses (status 3) and we move to another domain.
    for attempt in range(3):
        r = _run(["scripts/demo.py", "--speed", "10", "--every", "2", "--output", str(tmp_path),
                  "--domain-id", str(1 + (DOMAIN + 37 * attempt) % 100)], timeout=900)
        if r.returncode != 3:
            break
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "ATE so far" in r.stdout and "ATE position RMSE" in r.stdout
    ate = float(next(line.split()[3] for line in r.stdout.splitlines() if line.startswith("ATE position RMSE")))
    assert ate < 0.05  # the offline replay of this bag reaches 0.018 m
    # every message reached the node in an order it could restore: the offline replay's estimates, to rounding
    line = next(line for line in r.stdout.splitlines() if line.startswith("live vs offline"))
    assert float(line.split("max difference ")[1].split()[0]) < 1e-9, line
    assert "no live pose" not in r.stdout and "stalls" not in r.stdout, r.stdout[-2000:]
    assert (tmp_path / "se2_circle_live.png").stat().st_size > 10_000


def test_twist_variance_floor_is_applied_as_replay_applies_it(harness):
    floor = [0.3, 0.2, 0.1, 0.1, 0.1, 0.05]
    raw = bag_prefix(BAG2, 0.4)
    h = harness(initial_pose=gt_pose_param("se2"), twist_variance_floor=floor)
    h.feed(raw)
    ev = read_bag(BAG2, LandmarkMap.from_yaml(MAP2), ReplayParams(mode="se2", twist_variance_floor=floor), SE2)
    _, ref = reference(h.loc, ev.events[: len(raw)])
    assert_same_estimates(h.poses, ref)
    _, unfloored = reference(h.loc, bag_events(BAG2, MAP2, "se2")[0][: len(raw)])
    assert not np.allclose(np.asarray(h.poses[-1].pose.covariance), to_ros_covariance(*unfloored[-1][1:]).reshape(36))


def test_clouds_of_the_wrong_frame_or_kind_are_rejected(harness):
    from lie_estimation.io.polar_clouds import polar_landmark_cloud

    t = bag_prefix(BAG2, 0.05)[0][1]
    polar = polar_landmark_cloud([1], [[2.0, 0.3]], [0.01, 0.001], stamp_ns=t, types=TYPES)
    h = harness(initial_pose=gt_pose_param("se2"))
    h.send("landmarks", clouds.landmark_cloud([1], [[1.0, 0.0]], sigma=0.05, stamp_ns=t, frame_id="camera",
                                              types=TYPES))
    h.send("landmarks", polar)
    assert h.loc.rejections["wrong_frame"] == 1 and h.loc.rejections["wrong_cloud_kind"] == 1
    assert h.poses == []
    h.close()
    h2 = harness(initial_pose=gt_pose_param("se2"), landmark_model="polar")
    h2.send("landmarks", cloud(t, [1], [[1.0, 0.0]]))
    assert h2.loc.rejections["wrong_cloud_kind"] == 1
    h2.send("landmarks", polar)  # the native range-bearing model takes it
    assert len(h2.poses) == 1 and sum(h2.loc.timeline.eskf.stats.as_dict()[k] for k in ("accepted", "gated")) == 1


def test_stereo_pixel_clouds_run_the_native_stereo_model(harness):
    from lie_estimation.sensors.stereo import StereoCamera, StereoLandmarkModel

    cam = StereoCamera(484.5, 484.5, 320.0, 240.0, 0.24)
    # camera looking along base_link x (optical z forward, x right, y down), 10 cm ahead
    S = SE3.from_rotation_translation(SO3.from_matrix(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])),
                                      [0.1, 0.0, 0.0])
    t = bag_prefix(BAG3, 0.05)[0][1]
    X0 = SE3(np.array(gt_pose_param("se3")))
    lm = LandmarkMap.from_yaml(MAP3)
    ids = [i for i in lm.ids.tolist() if StereoLandmarkModel(cam, S).predict(X0, lm[i])[0][2] > 0][:3]
    pixels = np.array([StereoLandmarkModel(cam, S).predict(X0, lm[i])[0] for i in ids]) + 0.5
    stereo = stereo_clouds.stereo_landmark_cloud(ids, pixels, [1.0, 1.0, 1.0, 1.0], stamp_ns=t, frame_id="camera",
                                                 types=TYPES)
    h = harness(mode="se3", landmark_map_file=str(MAP3), initial_pose=gt_pose_param("se3"), landmark_model="stereo",
                stereo_camera=[cam.fu, cam.fv, cam.cu, cam.cv, cam.baseline],
                sensor_extrinsic=[float(v) for v in S.params])
    h.send("landmarks", cloud(t, [1], [[1.0, 0.0, 0.0]], frame_id="camera"))
    assert h.loc.rejections["wrong_cloud_kind"] == 1
    h.send("landmarks", stereo)
    assert len(h.poses) == 1
    assert h.loc.timeline.eskf.stats.accepted == len(ids) >= 2


def test_a_reading_ahead_of_its_odometry_waits_for_it(harness):
    # DDS does not order messages across topics: here every landmark reading arrives just before the odometry
    # message it follows in the bag. The node restores the bag's order: the same estimates, none revised.
    raw = list(bag_prefix(BAG2, 0.6))
    swapped = list(raw)
    for i in range(1, len(swapped)):
        if swapped[i][0] == bagio.LANDMARKS_TOPIC and swapped[i - 1][0] == bagio.ODOM_TOPIC:
            swapped[i - 1], swapped[i] = swapped[i], swapped[i - 1]
    assert swapped != raw
    h = harness(initial_pose=gt_pose_param("se2"))
    h.feed(swapped)
    events, _ = bag_events(BAG2, MAP2, "se2")
    _, ref = reference(h.loc, events[: len(raw)])
    assert_same_estimates(h.poses, ref)
    d, _ = h.latest_diagnostics()
    assert d["late_reapplied"] == "0" and d["time_jump_resets"] == "0"


def test_odometry_queued_behind_a_fresh_reading_is_no_time_jump(harness):
    raw = bag_prefix(BAG2, 1.0)
    odo = [m for m in raw if m[0] == bagio.ODOM_TOPIC]
    lms = [m for m in raw if m[0] == bagio.LANDMARKS_TOPIC]
    h = harness(initial_pose=gt_pose_param("se2"))
    h.feed(odo[:10])
    h.feed(lms[-1:])  # a reading 0.9 s ahead of the odometry (lag 0.5 s): held, not applied
    assert h.loc.diagnostics().values and len(h.loc._early) == 1
    h.feed(odo[10:])
    d, _ = h.latest_diagnostics()
    assert d["time_jump_resets"] == "0" and d["waiting_for_odometry"] == "0"
    events, _ = bag_events(BAG2, MAP2, "se2")
    tl, _ = reference(h.loc, [e for e in events[: len(raw)] if type(e) is OdometryEvent or e.stamp_ns == lms[-1][1]])
    assert np.array_equal(h.loc.timeline.eskf.X.params, tl.eskf.X.params)
