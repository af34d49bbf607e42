"""Multi-process test harness for the live node: a bag player, collectors, and helpers to run ROS processes.

* :class:`BagPlayer` publishes a bag's raw CDR bytes on its recorded topics (``Publisher.publish(bytes)``: nothing
  is deserialised, so the node receives exactly what was recorded) and ``/clock`` from the log times, paced at
  real time × ``rate``, or as fast as the receiver answers (``follow``: at most ``window`` messages ahead of the
  poses it publishes; with one in flight the receiver sees the bag's order across topics, which separate
  topics otherwise do not guarantee). It runs in-process (``play()`` blocks the calling thread; publishing
  needs no executor) or as its own process: ``python test/ros_player.py BAG ...`` (``--help``), which prints a
  JSON summary on stdout. (Pacing by DDS acknowledgements, ``ack_every``, exists but is slow across processes:
  Fast DDS acknowledges on its heartbeat period, up to seconds.)
* :class:`PoseCollector` and :class:`DiagnosticsCollector` subscribe in the test process; they store raw bytes
  in the callback and decode later, so a burst of output does not back up the DDS reader while Python works.
* Helpers for the node under test: :func:`node_command`, :func:`write_params`, :func:`bag_initial_pose`,
  :func:`poses_to_trajectory`, :func:`fresh_diagnostics`.
* :class:`RosSession` owns one rclpy context, node and executor thread on a chosen domain; :func:`ros_env`
  builds the environment of child processes (loopback discovery, domain id, ament prefix); :func:`domain_id_for`
  picks a domain id per test session; :func:`start_process` / :func:`stop_process` run a child with bounded
  waits and always kill it.

Only rclpy and the ROS message packages are needed (plus ``lie_estimation.io.bagio`` to read bags).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parent.parent
VENV = REPO / ".venv"

__all__ = [
    "REPO",
    "domain_id_for",
    "ros_env",
    "start_process",
    "stop_process",
    "RosSession",
    "reliable_qos",
    "msg_class",
    "BagPlayer",
    "PlayStats",
    "PoseCollector",
    "Poses",
    "DiagnosticsCollector",
    "wait_until",
    "read_log",
    "NODE_NAME",
    "POSE_TOPIC",
    "LOSSLESS_DEPTH",
    "node_command",
    "write_params",
    "bag_initial_pose",
    "poses_to_trajectory",
    "publish_clock",
    "fresh_diagnostics",
    "wait_for_poses",
    "node_under_test",
    "run_player",
    "as_int",
]


# ------------------------------------------------------------------------------------------------------------------
# Environment and processes
# ------------------------------------------------------------------------------------------------------------------
def domain_id_for(salt: str) -> int:
    """A ROS domain id in 1..100 for this process and ``salt`` (e.g. the test module's name).

    Loopback-only discovery does not separate concurrent test runs on one machine; the domain does. The pid
    separates concurrent pytest sessions, the salt the modules of one session.
    """
    return 1 + (os.getpid() * 31 + zlib.crc32(salt.encode())) % 100


def ros_env(domain_id: int, extra: Optional[Mapping[str, str]] = None) -> dict[str, str]:
    """The environment of a child ROS process: this one's, on ``domain_id``, discovery kept on loopback."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_STATIC_PEERS", None)
    prefix = os.environ.get("VIRTUAL_ENV") or (str(VENV) if VENV.is_dir() else sys.prefix)
    env.setdefault("AMENT_PREFIX_PATH", prefix)
    env["PYTHONUNBUFFERED"] = "1"
    pp = env.get("PYTHONPATH", "")
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + pp if pp else "")
    if extra:
        env.update(extra)
    return env


def start_process(
    args: Sequence[str], domain_id: int, log_dir: Path, name: str, extra_env: Optional[Mapping[str, str]] = None
) -> subprocess.Popen:
    """Start ``args`` on ``domain_id`` with stdout/stderr in ``log_dir/name.{out,err}`` (files, not pipes: a
    chatty child can never block on a full pipe). Stop it with :func:`stop_process`."""
    log_dir.mkdir(parents=True, exist_ok=True)
    out = open(log_dir / f"{name}.out", "wb")
    err = open(log_dir / f"{name}.err", "wb")
    try:
        proc = subprocess.Popen(
            list(args), env=ros_env(domain_id, extra_env), cwd=str(REPO), stdin=subprocess.DEVNULL,
            stdout=out, stderr=err, start_new_session=True,
        )
    finally:
        out.close()
        err.close()
    proc.log_paths = (log_dir / f"{name}.out", log_dir / f"{name}.err")  # type: ignore[attr-defined]
    return proc


def stop_process(proc: Optional[subprocess.Popen], timeout: float = 5.0) -> Optional[int]:
    """SIGINT, then SIGKILL after ``timeout`` s, to the child's own process group; returns its exit code.

    The group is signalled because the ROS wheels re-exec python at start-up and may leave a child behind.
    """
    if proc is None:
        return None
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # also reaps stragglers of the group
    except ProcessLookupError:
        pass
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:  # pragma: no cover - a process that survives SIGKILL
        return None


def read_log(proc: subprocess.Popen) -> tuple[str, str]:
    """The (stdout, stderr) text a process started by :func:`start_process` has written so far."""
    out, err = proc.log_paths  # type: ignore[attr-defined]
    return (Path(out).read_text(errors="replace"), Path(err).read_text(errors="replace"))


def wait_until(predicate: Callable[[], Any], timeout: float, interval: float = 0.02,
               what: str = "condition", alive: Optional[subprocess.Popen] = None) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned); TimeoutError after ``timeout`` s.

    With ``alive``, fail early (RuntimeError) when that process has exited.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if alive is not None and alive.poll() is not None:
            raise RuntimeError(f"process exited with code {alive.returncode} while waiting for {what}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


# ------------------------------------------------------------------------------------------------------------------
# rclpy helpers
# ------------------------------------------------------------------------------------------------------------------
def msg_class(msgtype: str) -> type:
    """``"nav_msgs/msg/Odometry"`` -> the rclpy message class."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def reliable_qos(depth: int = 1000, keep_all: bool = False) -> Any:
    """Reliable, volatile QoS with a deep history (what lossless replay needs on both ends)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


class RosSession:
    """One rclpy context + node + executor thread on ``domain_id`` (None: ``ROS_DOMAIN_ID``); a context manager.

    Its own context (not rclpy's default one) keeps it independent of anything else the test process does.
    """

    def __init__(self, domain_id: Optional[int], name: str = "test_harness") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.domain_id = domain_id
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"spin-{name}", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down under the executor
                if self._stop.is_set() or not self.context.ok():
                    return
                raise

    def close(self) -> None:
        """Stop the executor thread, destroy the node, shut the context down; idempotent."""
        import rclpy

        self._stop.set()
        self._thread.join(timeout=5)
        try:
            self.executor.shutdown(timeout_sec=1)
            self.node.destroy_node()
        finally:
            if self.context.ok():
                rclpy.shutdown(context=self.context)

    def __enter__(self) -> "RosSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------------------------
# The bag player
# ------------------------------------------------------------------------------------------------------------------
FOLLOW_TIMEOUT = 30.0
"""Seconds the player waits for the answer to a message it follows before it carries on (a stall, counted). Long,
because a stall reorders what the receiver gets (the next messages go out with the last one unanswered) and a loaded
machine answers late, never wrongly: 2 s once stalled the live-equals-replay test in CI beside other load. A lost
message still ends the wait, 30 s later, and is counted."""


@dataclass
class PlayStats:
    """What :meth:`BagPlayer.play` sent: messages per topic, /clock messages, wall time, ack timeouts, and
    stalls (waits for answers that timed out)."""

    sent: dict = field(default_factory=dict)
    clock: int = 0
    wall_time: float = 0.0
    loops: int = 0
    ack_timeouts: int = 0
    stalls: int = 0

    def to_dict(self) -> dict:
        return {"sent": dict(self.sent), "clock": self.clock, "wall_time": self.wall_time, "loops": self.loops,
                "ack_timeouts": self.ack_timeouts, "stalls": self.stalls}


class BagPlayer:
    """Publishes a bag's messages, as recorded (raw CDR), on their topics, with ``/clock`` from the log times.

    Parameters
    ----------
    node:
        The rclpy node to create the publishers on.
    bag_path:
        A bag ``lie_estimation.io.bagio.open_bag`` reads. Its messages are loaded into memory once.
    topics:
        Recorded topics to play (default all).
    remap:
        Recorded topic -> topic to publish on.
    qos:
        QoS of the data publishers (default :func:`reliable_qos`).
    clock:
        Publish ``rosgraph_msgs/Clock`` on ``/clock`` (before each message whose log time is newer).
    """

    def __init__(
        self,
        node: Any,
        bag_path: str | os.PathLike,
        *,
        topics: Optional[Iterable[str]] = None,
        remap: Optional[Mapping[str, str]] = None,
        qos: Any = None,
        clock: bool = True,
    ) -> None:
        from lie_estimation.io import bagio

        self.node = node
        remap = dict(remap or {})
        with bagio.open_bag(bag_path) as bag:
            wanted = list(bag.topics) if topics is None else list(topics)
            missing = [t for t in wanted if t not in bag.topics]
            if missing:
                raise ValueError(f"{bag_path}: no topic(s) {missing} (it has {list(bag.topics)})")
            self.types = {t: bag.topics[t].msgtype for t in wanted}
            self.messages: list[tuple[str, int, bytes]] = [
                (r.topic, r.log_time_ns, bytes(r.data)) for r in bag.raw(wanted)
            ]
        qos = qos if qos is not None else reliable_qos()
        self.topic_names = {t: remap.get(t, t) for t in wanted}
        self.publishers = {
            t: node.create_publisher(msg_class(self.types[t]), self.topic_names[t], qos) for t in wanted
        }
        self._clock_pub = None
        if clock:
            from rosgraph_msgs.msg import Clock

            self._clock_pub = node.create_publisher(Clock, "/clock", reliable_qos(depth=10))

    @property
    def start_ns(self) -> int:
        return self.messages[0][1] if self.messages else 0

    def counts(self) -> dict[str, int]:
        """Messages per recorded topic in one pass."""
        out = {t: 0 for t in self.types}
        for t, _, _ in self.messages:
            out[t] += 1
        return out

    def wait_for_subscribers(
        self, topics: Optional[Iterable[str]] = None, count: int = 1, timeout: float = 15.0,
        alive: Optional[subprocess.Popen] = None,
    ) -> None:
        """Block until each of ``topics`` (recorded names; default all) has ``count`` matched subscriptions.

        A publisher's first messages are lost on a subscriber that has not matched yet, so replay waits here.
        """
        pubs = [self.publishers[t] for t in (self.types if topics is None else topics)]
        wait_until(lambda: all(p.get_subscription_count() >= count for p in pubs), timeout,
                   what=f"subscribers on {[p.topic_name for p in pubs]}", alive=alive)

    def _publish_clock(self, t_ns: int) -> None:
        publish_clock(self._clock_pub, t_ns)

    def play(
        self,
        rate: float = 10.0,
        loops: int = 1,
        ack_every: int = 0,
        ack_timeout: float = 5.0,
        after_each: Optional[Callable[[int, str, int], None]] = None,
        stop: Optional[threading.Event] = None,
        follow: Optional[Callable[[], int]] = None,
        follow_topics: Optional[Iterable[str]] = None,
        window: int = 20,
        follow_timeout: float = FOLLOW_TIMEOUT,
    ) -> PlayStats:
        """Publish every message ``loops`` times (each loop starts again at the first log time: a backwards jump).

        ``rate`` > 0 paces at real time × rate (log time differences divided by ``rate``); ``rate`` 0 sends as
        fast as possible. ``ack_every`` = k > 0 waits after every k-th message until every subscriber has
        acknowledged all sent so far (reliable QoS only; a timeout is counted, not raised). Across processes
        Fast DDS acknowledges on its heartbeat period (measured: 10 ms to 3 s per wait), and an acknowledged
        message has only reached the reader's history, not been processed: prefer ``follow``. ``after_each(index, topic, log_time_ns)`` runs after each
        message. ``stop`` ends the play early.

        Pacing by acknowledgement: with ``follow`` (a callable returning how many answers the receiver has sent so
        far, e.g. ``len(pose_collector)``), the player never runs more than ``window`` messages of
        ``follow_topics`` (default all) ahead of the answers, so a slow receiver gets the messages as fast as it
        takes them and its input queue never overflows. It expects one answer per message (the node publishes a
        pose per odometry and per landmark message); when no answer comes for ``follow_timeout`` s it carries on
        and counts a stall.
        """
        from rclpy.duration import Duration

        stats = PlayStats(sent={t: 0 for t in self.types})
        if not self.messages:
            return stats
        ack_dur = Duration(nanoseconds=int(ack_timeout * 1e9))
        t0 = time.monotonic()
        log0 = self.messages[0][1]
        elapsed_log = 0  # log time (ns) already played by earlier loops: the wall clock keeps advancing
        span = self.messages[-1][1] - log0
        counted = set(self.types if follow_topics is None else follow_topics)
        expected = follow() if follow is not None else 0  # answers once everything sent so far is answered
        i = 0
        for loop in range(loops):
            last_clock = None
            for topic, t_ns, data in self.messages:
                if stop is not None and stop.is_set():
                    stats.wall_time = time.monotonic() - t0
                    return stats
                if rate > 0:
                    target = t0 + (elapsed_log + t_ns - log0) * 1e-9 / rate
                    delay = target - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                if follow is not None and topic in counted:
                    if not self._wait_for_answers(follow, expected - window + 1, follow_timeout, stats):
                        expected = follow() + window - 1  # an answer that never came: do not wait for it again
                    expected += 1
                # After the wait: a clock that jumps back (next loop) must not overtake messages still in flight.
                if self._clock_pub is not None and t_ns != last_clock:
                    self._publish_clock(t_ns)
                    stats.clock += 1
                    last_clock = t_ns
                pub = self.publishers[topic]
                pub.publish(data)
                stats.sent[topic] += 1
                if ack_every and (i + 1) % ack_every == 0:
                    for p in self.publishers.values():
                        if not p.wait_for_all_acked(ack_dur):
                            stats.ack_timeouts += 1
                if after_each is not None:
                    after_each(i, topic, t_ns)
                i += 1
            stats.loops = loop + 1
            # The next loop restarts the log time; one recorded period (10 ms-ish) of pause keeps the pacing.
            elapsed_log += span + 10_000_000
        if follow is not None:
            self._wait_for_answers(follow, expected, follow_timeout, stats)
        stats.wall_time = time.monotonic() - t0
        return stats

    @staticmethod
    def _wait_for_answers(follow: Callable[[], int], target: int, timeout: float, stats: PlayStats) -> bool:
        """Wait until ``follow()`` reaches ``target``; False (a stall, counted) after ``timeout`` s without any
        new answer."""
        have = follow()
        if have >= target:
            return True
        deadline = time.monotonic() + timeout
        while True:
            time.sleep(0.0002)
            now_have = follow()
            if now_have >= target:
                return True
            if now_have != have:  # progress: the receiver is alive, keep waiting
                have = now_have
                deadline = time.monotonic() + timeout
            elif time.monotonic() > deadline:
                stats.stalls += 1
                return False


# ------------------------------------------------------------------------------------------------------------------
# Collectors
# ------------------------------------------------------------------------------------------------------------------
@dataclass
class Poses:
    """Decoded PoseWithCovarianceStamped messages in arrival order."""

    stamps: np.ndarray  # (n,) int64 ns
    params: np.ndarray  # (n, 7) x y z qx qy qz qw
    covariances: np.ndarray  # (n, 36) ROS order, row-major
    frames: list
    received: np.ndarray  # (n,) monotonic receipt times (s)

    def __len__(self) -> int:
        return len(self.stamps)

    def select(self, index: Any) -> "Poses":
        """The poses at ``index`` (a slice or an index array) of the arrival order."""
        idx = np.arange(len(self))[index]
        return Poses(self.stamps[idx], self.params[idx], self.covariances[idx], [self.frames[i] for i in idx],
                     self.received[idx])

    def last_per_stamp(self) -> "Poses":
        """One pose per stamp, the last one received (a revised estimate replaces the earlier one), by stamp."""
        if not len(self):
            return self
        order = np.argsort(self.stamps, kind="stable")
        s = self.stamps[order]
        last = np.concatenate([s[1:] != s[:-1], [True]])
        idx = order[last]
        return Poses(self.stamps[idx], self.params[idx], self.covariances[idx],
                     [self.frames[i] for i in idx], self.received[idx])


class PoseCollector:
    """Subscribes to a ``geometry_msgs/PoseWithCovarianceStamped`` (or ``nav_msgs/Odometry``) topic and keeps
    every message (raw bytes in the callback; :meth:`poses` decodes)."""

    def __init__(self, node: Any, topic: str, msgtype: str = "geometry_msgs/msg/PoseWithCovarianceStamped",
                 qos: Any = None) -> None:
        self._cls = msg_class(msgtype)
        self._lock = threading.Lock()
        self._raw: list[tuple[float, bytes]] = []
        self.topic = topic
        self.subscription = node.create_subscription(
            self._cls, topic, self._callback, qos if qos is not None else reliable_qos(depth=LOSSLESS_DEPTH),
            raw=True,
        )

    def _callback(self, data: bytes) -> None:
        t = time.monotonic()
        with self._lock:
            self._raw.append((t, data))

    def __len__(self) -> int:
        with self._lock:
            return len(self._raw)

    def clear(self) -> None:
        with self._lock:
            self._raw.clear()

    def publisher_count(self) -> int:
        return self.subscription.get_publisher_count() if hasattr(self.subscription, "get_publisher_count") else 0

    def messages(self, start: int = 0) -> list:
        """Deserialised messages received so far (from index ``start``)."""
        from rclpy.serialization import deserialize_message

        with self._lock:
            raw = self._raw[start:]
        return [deserialize_message(d, self._cls) for _, d in raw]

    def poses(self, start: int = 0) -> Poses:
        """The poses received so far, decoded (Odometry messages give their pose part)."""
        from rclpy.serialization import deserialize_message

        with self._lock:
            raw = self._raw[start:]
        n = len(raw)
        stamps = np.empty(n, dtype=np.int64)
        params = np.empty((n, 7))
        covs = np.empty((n, 36))
        frames = []
        received = np.empty(n)
        for k, (t, d) in enumerate(raw):
            m = deserialize_message(d, self._cls)
            pc = m.pose  # PoseWithCovariance in both message types
            p, q = pc.pose.position, pc.pose.orientation
            stamps[k] = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            params[k] = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
            covs[k] = np.asarray(pc.covariance, dtype=np.float64)
            frames.append(m.header.frame_id)
            received[k] = t
        return Poses(stamps, params, covs, frames, received)


class DiagnosticsCollector:
    """Subscribes to ``/diagnostics`` and keeps every status received, with its key/values as a dict."""

    def __init__(self, node: Any, topic: str = "/diagnostics") -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        self._lock = threading.Lock()
        self.history: list[tuple[float, str, int, str, dict]] = []  # (receipt time, name, level, message, values)
        self.subscription = node.create_subscription(DiagnosticArray, topic, self._callback, reliable_qos(depth=100))

    def _callback(self, msg: Any) -> None:
        t = time.monotonic()
        rows = []
        for s in msg.status:
            level = s.level if isinstance(s.level, int) else int.from_bytes(bytes(s.level), "little")
            rows.append((t, s.name, level, s.message, {kv.key: kv.value for kv in s.values}))
        with self._lock:
            self.history.extend(rows)

    def latest(self, name_contains: str = "") -> Optional[tuple[str, int, str, dict]]:
        """(name, level, message, values) of the newest status whose name contains ``name_contains``."""
        with self._lock:
            for t, name, level, message, values in reversed(self.history):
                if name_contains in name:
                    return name, level, message, values
        return None

    def count(self) -> int:
        with self._lock:
            return len(self.history)


# ------------------------------------------------------------------------------------------------------------------
# The node under test
# ------------------------------------------------------------------------------------------------------------------
NODE_NAME = "localisation"
POSE_TOPIC = f"/{NODE_NAME}/pose"
LOSSLESS_DEPTH = 20000
"""Keep-last depth, on both ends, of an output a test needs every message of (more than any run here publishes:
the bag loop's 2 x 6601 poses). The player paces the bag by its *own* subscription to the node's poses; nothing
waits for the test's collector, which shares the CPU with the node and the player and can fall thousands of
messages behind on a loaded machine. A reliable reader gets them all only while it is behind by less than the
writer's depth (the node's ``output_queue_depth``) and its own (:class:`PoseCollector`)."""
ODOMETRY_TOPIC = f"/{NODE_NAME}/odometry"


def node_command(params_file: str | os.PathLike, *extra: str) -> list[str]:
    """The command line starting the live node (``python -m localisation.node``) with a parameter file."""
    return [sys.executable, "-m", "localisation.node", "--ros-args", "--params-file", str(params_file), *extra]


def write_params(path: str | os.PathLike, **params: Any) -> Path:
    """A ROS 2 parameter file for the node: ``{localisation: {ros__parameters: params}}``."""
    import yaml

    path = Path(path)
    clean = {k: (list(map(float, v)) if isinstance(v, (list, tuple, np.ndarray)) else v) for k, v in params.items()}
    path.write_text(yaml.safe_dump({NODE_NAME: {"ros__parameters": clean}}, sort_keys=True))
    return path


def bag_initial_pose(bag_path: str | os.PathLike, mode: str) -> list[float]:
    """The first ground-truth pose of a bag in the node's ``initial_pose`` form ([x, y, θ] or 7 numbers).

    The offline replay's default starts there too; passing the same list to both keeps them on the same X0.
    """
    import math

    from lie_estimation.io import bagio

    with bagio.open_bag(bag_path) as bag:
        msg = next(bag.messages([bagio.GROUND_TRUTH_TOPIC])).msg
    p, q = msg.pose.position, msg.pose.orientation
    if mode == "se2":
        yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
        return [float(p.x), float(p.y), yaw]
    return [float(v) for v in (p.x, p.y, p.z, q.x, q.y, q.z, q.w)]


def poses_to_trajectory(poses: Poses, mode: str) -> Any:
    """Live poses (one per stamp, sorted) -> a ``lie_estimation`` Trajectory in the filter's group, covariances
    converted back from the ROS convention to the local tangent one."""
    from lie_estimation import SE2, SE3
    from lie_estimation.lie.covariance import from_ros_covariance
    from lie_estimation.eval.trajectory import Trajectory

    X3 = SE3(poses.params)
    if mode == "se2":
        yaw = 2.0 * np.arctan2(poses.params[:, 5], poses.params[:, 6])
        X = SE2.from_xytheta(poses.params[:, 0], poses.params[:, 1], yaw)
    else:
        X = X3
    P = from_ros_covariance(X, poses.covariances)
    return Trajectory(poses.stamps.copy(), X, P)


def publish_clock(publisher: Any, t_ns: int) -> None:
    """One rosgraph_msgs/Clock message at ``t_ns``."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    publisher.publish(Clock(clock=Time(sec=sec, nanosec=nanosec)))


def fresh_diagnostics(
    diagnostics: "DiagnosticsCollector", predicate: Callable[[dict], bool], timeout: float,
    clock: Any = None, clock_from_ns: int = 0, alive: Optional[subprocess.Popen] = None,
) -> dict:
    """Wait for a /diagnostics status of the node whose values satisfy ``predicate``; returns the values.

    With ``clock`` (a /clock publisher) the simulated time is advanced from ``clock_from_ns`` in steps of 1.1 s
    while waiting: a node on ``use_sim_time`` runs its diagnostics timer on that clock, which stops with the bag.
    """
    state = {"t": int(clock_from_ns), "last": None}

    def check() -> Any:
        if clock is not None:
            state["t"] += 1_100_000_000
            publish_clock(clock, state["t"])
        latest = diagnostics.latest(f"{NODE_NAME}:")
        if latest is None:
            return None
        state["last"] = latest[3]
        return latest[3] if predicate(latest[3]) else None

    try:
        return wait_until(check, timeout, interval=0.1, what="matching /diagnostics", alive=alive)
    except TimeoutError as err:
        raise TimeoutError(f"{err}; last values: {state['last']}") from None


@contextlib.contextmanager
def node_under_test(session: "RosSession", params_file: str | os.PathLike, domain_id: int, log_dir: Path,
                    start_timeout: float = 30.0) -> Iterator[tuple]:
    """Start the node (:func:`node_command`) and yield (process, pose collector, diagnostics collector) once its
    pose output has matched the session's subscriber; on the way out, whatever happened, the process is stopped,
    the collectors destroyed and the node's last stderr lines written to ours. A node that died while the block
    ran is an AssertionError."""
    poses = PoseCollector(session.node, POSE_TOPIC)
    diags = DiagnosticsCollector(session.node)
    proc = None
    try:
        proc = start_process(node_command(params_file), domain_id, log_dir, "node")
        wait_until(lambda: poses.publisher_count() > 0, start_timeout, what=f"the node's {POSE_TOPIC}", alive=proc)
        yield proc, poses, diags
        assert proc.poll() is None, f"node exited with {proc.returncode}:\n{read_log(proc)[1][-3000:]}"
    finally:
        code = stop_process(proc)
        session.node.destroy_subscription(poses.subscription)
        session.node.destroy_subscription(diags.subscription)
        if proc is not None:
            sys.stderr.write(f"--- node stderr (exit {code}), last lines ---\n{read_log(proc)[1][-2000:]}\n")


def run_player(args: Sequence[str], domain_id: int, log_dir: Path, timeout: float) -> dict:
    """Run this file as the player process with ``args`` (``main``'s) and return its JSON summary; its failure
    (exit status, or still running after ``timeout`` s) is an AssertionError with its stderr."""
    proc = start_process([sys.executable, str(Path(__file__).resolve()), *map(str, args)], domain_id, log_dir,
                         "player")
    try:
        proc.wait(timeout)
    finally:
        code = stop_process(proc)
    out, err = read_log(proc)
    assert code == 0, f"player failed ({code}):\n{err[-3000:]}"
    return json.loads(out.strip().splitlines()[-1])


def wait_for_poses(poses: "PoseCollector", n: int, proc: Optional[subprocess.Popen], quiet: float = 20.0) -> None:
    """Wait for ``n`` poses for as long as they keep coming: a loaded machine delivers them later, never fewer,
    so only ``quiet`` seconds without a new pose is a failure."""
    seen = [len(poses), time.monotonic()]

    def arrived() -> bool:
        count = len(poses)
        if count > seen[0]:
            seen[:] = [count, time.monotonic()]
        elif time.monotonic() - seen[1] > quiet:
            raise AssertionError(f"the node published {count} poses, expected {n} (none for {quiet:.0f} s)")
        return count >= n

    wait_until(arrived, 3600, what=f"{n} poses", alive=proc)


def as_int(values: Mapping[str, str], key: str) -> int:
    """An integer diagnostics value (0 when the key is absent: counters by reason appear on first use)."""
    return int(values.get(key, "0"))


# ------------------------------------------------------------------------------------------------------------------
# Command line: the player as its own process
# ------------------------------------------------------------------------------------------------------------------
def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description="Play a bag's raw messages into ROS 2, with /clock.")
    parser.add_argument("bag")
    parser.add_argument("--topics", nargs="*", default=None, help="recorded topics to play (default all)")
    parser.add_argument("--remap", nargs="*", default=(), metavar="FROM:=TO")
    parser.add_argument("--rate", type=float, default=10.0, help="real time x RATE; 0 = as fast as possible")
    parser.add_argument("--loops", type=int, default=1)
    parser.add_argument("--ack-every", type=int, default=0, metavar="K",
                        help="every K messages, wait until every subscriber acknowledged them")
    parser.add_argument("--follow", default=None, metavar="TOPIC",
                        help="pace by the answers on TOPIC (a PoseWithCovarianceStamped per message sent)")
    parser.add_argument("--follow-topics", nargs="*", default=None, metavar="TOPIC",
                        help="recorded topics whose messages are each answered on --follow (default all)")
    parser.add_argument("--window", type=int, default=20, help="messages in flight with --follow")
    parser.add_argument("--follow-timeout", type=float, default=FOLLOW_TIMEOUT,
                        help="seconds without an answer after which --follow carries on (counted as a stall; "
                             f"default {FOLLOW_TIMEOUT:g})")
    parser.add_argument("--no-clock", action="store_true")
    parser.add_argument("--wait-subscribers", nargs="*", default=None, metavar="TOPIC",
                        help="recorded topics that must have a subscriber before playing (default: none)")
    parser.add_argument("--wait-timeout", type=float, default=20.0)
    parser.add_argument("--linger", type=float, default=0.5,
                        help="seconds to keep publishers alive after the last message (reliable resends)")
    parser.add_argument("--domain-id", type=int, default=None)
    args = parser.parse_args(argv)

    from rclpy.duration import Duration

    with RosSession(args.domain_id, "bag_player") as session:
        remap = dict(r.split(":=", 1) for r in args.remap)
        player = BagPlayer(session.node, args.bag, topics=args.topics, remap=remap, clock=not args.no_clock)
        follow = None
        if args.follow:
            answers = PoseCollector(session.node, args.follow)
            follow = answers.__len__
            wait_until(lambda: answers.publisher_count() > 0, args.wait_timeout, what=f"a publisher on {args.follow}")
        if args.wait_subscribers is not None:
            player.wait_for_subscribers(args.wait_subscribers or None, timeout=args.wait_timeout)
        stats = player.play(rate=args.rate, loops=args.loops, ack_every=args.ack_every, follow=follow,
                            follow_topics=args.follow_topics, window=args.window, follow_timeout=args.follow_timeout)
        for p in player.publishers.values():
            p.wait_for_all_acked(Duration(seconds=args.linger))
        print(json.dumps(stats.to_dict()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
