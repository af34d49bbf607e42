"""Speed of the live node against bare rclpy peers on the same machine, measured in the same run.

Targets (from the project's issue):

1. Sustained input rate: the node takes at least 0.8x the odometry rate that a bare rclpy subscriber doing
   nothing takes without loss (same message type nav_msgs/Odometry, same QoS: the node's default input QoS,
   best effort, keep-last 100). Each is fed for 2 s at a fixed rate by a publisher in this process (sleeping
   between millisecond bursts, so that it does not take one of the two cores from the receiver under test);
   a rate passes when every message sent was received (node: ``odometry_received`` in /diagnostics; peer: its
   own count). The rate is ramped up until a step loses messages (one retry), then bisected (one retry too).
   The node publishes its pose and odometry for every message, as deployed: a consumer process (``--peer
   consumer``) takes both, so that the cost of receiving them does not fall on this process, the publisher.
   The target's peer is spun by rclpy's default SingleThreadedExecutor (what ``rclpy.spin`` does); the node spins
   its default ``executor: events`` (rclpy's C++ EventsExecutor), so an info row also gives a bare subscriber on
   the EventsExecutor, to show how much of the margin is the executor.
   Also: no loss at 200 Hz odometry + 20 Hz landmarks for 10 s (sent vs the node's diagnostics counters).
2. Latency from a landmark message to the corrected pose, end to end from this process (send, then the pose
   with the landmark's stamp arrives), p50 and p99, against a bare rclpy node that republishes every
   PointCloud2 it receives (same input QoS, reliable output like the node's): node p99 <= 2x peer p99.
   Samples of the two alternate, so load from elsewhere hits both alike.

3. Soak (:func:`soak`): 2 kHz odometry + 100 Hz landmark clouds (each at the stamp of an odometry message) for
   60 s, published by this process into the node (its own process) with each executor, the node's outputs taken
   by a consumer process that also times each cloud -> corrected pose (the pose with the cloud's stamp; stamps
   are the wall-clock send times, so receipt - stamp is the latency). Reported: offered and processed rates per
   topic, the node's RSS after a 2-s warm-up and at the end, latency p50/p99. Target (default executor): zero
   landmark readings lost (every cloud sent is received, none dropped as too late or rejected) and RSS growth
   < 5 MiB. Odometry the node could not keep up with is shed (``odometry_coalesced``, or lost in the keep-last
   queue: offered - received), as docs/node.md says.

The node runs with its defaults (``python -m localisation.node``, wall clock) plus the SE(2) bag's map and a
0.1 s diagnostics period; the peers are this file run as ``--peer subscriber`` / ``subscriber-events`` / ``republisher`` / ``consumer``.
Called by ``bench/run.py`` through :func:`run`; ``python bench/bench_node.py`` runs it alone.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
RESULTS_PATH = BENCH_DIR / "results" / "node.json"
MAP = REPO / "bags" / "se2_circle_map.yaml"

TARGET_RATE_RATIO = 0.8
TARGET_P99_RATIO = 2.0
RAMP = (250, 500, 1000, 1500, 2000, 3000, 4000, 6000, 8000, 12000, 16000, 24000)
BISECT_STEPS = 3
STEP_SECONDS = 2.0
STEP_MIN_MESSAGES = 1000
MIXED_SECONDS = 10.0
LATENCY_SAMPLES = 400
PACING = 0.001
LATENCY_WARMUP = 20
SOAK_SECONDS = 60.0
SOAK_WARMUP = 2.0
SOAK_ODOM_RATE = 2000.0
SOAK_LANDMARK_EVERY = 20  # 100 Hz clouds at 2 kHz odometry
TARGET_RSS_GROWTH_MIB = 5.0
SOAK_RESULTS_PATH = BENCH_DIR / "results" / "node_soak.json"
NS = 1_000_000_000

for _p in (str(REPO), str(REPO / "test")):
    if _p not in sys.path:
        sys.path.insert(0, _p)


# ------------------------------------------------------------------------------------------------------------------
# The bare peers (run as their own processes)
# ------------------------------------------------------------------------------------------------------------------
def _input_qos() -> Any:
    """The node's default input QoS (``input_qos: sensor_data``, ``input_queue_depth: 100``)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def _output_qos() -> Any:
    """The node's output QoS (reliable, ``output_queue_depth: 100``)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def peer_main(kind: str) -> int:
    """``subscriber``: counts /bare/odom messages (and does nothing else), publishing the count on /bare/count
    every 50 ms, spun by rclpy's default SingleThreadedExecutor (what ``rclpy.spin`` uses): the target's peer.
    ``subscriber-events``: the same on /bare_events/*, spun by rclpy's EventsExecutor (the node's default
    executor), for information. ``republisher``: republishes every /bare/landmarks PointCloud2 on /bare/echo."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import UInt64

    rclpy.init()
    node = rclpy.create_node("bare_" + kind.replace("-", "_"))
    if kind in ("subscriber", "subscriber-events"):
        count = [0]
        prefix = "/bare" if kind == "subscriber" else "/bare_events"

        def on_odom(msg: Any) -> None:
            count[0] += 1

        node.create_subscription(Odometry, f"{prefix}/odom", on_odom, _input_qos())
        pub = node.create_publisher(UInt64, f"{prefix}/count", 10)
        node.create_timer(0.05, lambda: pub.publish(UInt64(data=count[0])))
    elif kind == "republisher":
        echo = node.create_publisher(PointCloud2, "/bare/echo", _output_qos())
        node.create_subscription(PointCloud2, "/bare/landmarks", echo.publish, _input_qos())
    elif kind == "soak-consumer":
        # The node's outputs, and the cloud -> corrected pose latency: the last pose bearing a cloud's stamp is
        # its correction (the odometry prediction at that stamp comes first); written to $SOAK_OUT at exit.
        from geometry_msgs.msg import PoseWithCovarianceStamped

        last_pose: dict = {}
        clouds: list = []

        def on_pose(data: bytes) -> None:
            last_pose[_stamp_of(data)] = time.time_ns()

        node.create_subscription(PoseWithCovarianceStamped, "/localisation/pose", on_pose, _output_qos(), raw=True)
        node.create_subscription(Odometry, "/localisation/odometry", lambda d: None, _output_qos(), raw=True)
        node.create_subscription(PointCloud2, "/landmarks", lambda d: clouds.append(_stamp_of(d)), _input_qos(),
                                 raw=True)

        def dump() -> None:
            lat = [last_pose[s] - s for s in clouds if s in last_pose]
            Path(os.environ["SOAK_OUT"]).write_text(json.dumps(
                {"clouds_seen": len(clouds), "poses_seen": len(last_pose), "latencies_ns": lat}))
    elif kind == "consumer":
        # What a robot stack does with the node's outputs: takes every pose and odometry message.
        from geometry_msgs.msg import PoseWithCovarianceStamped

        node.create_subscription(PoseWithCovarianceStamped, "/localisation/pose", lambda d: None, _output_qos(),
                                 raw=True)
        node.create_subscription(Odometry, "/localisation/odometry", lambda d: None, _output_qos(), raw=True)
    else:
        raise SystemExit(f"unknown peer {kind!r}")
    if kind in ("subscriber-events", "consumer", "soak-consumer"):
        from rclpy.experimental import EventsExecutor

        executor = EventsExecutor()
    else:
        executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok():  # as the node's main loop (EventsExecutor.spin() never returns to Python in Jazzy)
            executor.spin_once(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if kind == "soak-consumer":
            dump()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ------------------------------------------------------------------------------------------------------------------
# Messages
# ------------------------------------------------------------------------------------------------------------------
class StampedTemplate:
    """A serialised message whose header stamp is rewritten in place (plain little-endian CDR: the stamp is the
    first field, bytes 4-12), so that messages can be sent at tens of kHz from Python."""

    def __init__(self, msg: Any) -> None:
        from rclpy.serialization import serialize_message

        self.buf = bytearray(serialize_message(msg))
        assert self.buf[:2] == b"\x00\x01", "expected little-endian plain CDR"

    def at(self, stamp_ns: int) -> bytes:
        sec, nanosec = divmod(stamp_ns, NS)
        struct.pack_into("<iI", self.buf, 4, sec, nanosec)
        return bytes(self.buf)


def _odometry_template() -> StampedTemplate:
    from lie_estimation.io.messages import MessageTypes, odometry_message

    cov = np.diag([0.01, 0.01, 0.01, 0.001, 0.001, 0.001])
    return StampedTemplate(odometry_message(1, np.zeros(6), cov, types=MessageTypes.rclpy()))


def _landmark_template(k: int = 5) -> StampedTemplate:
    """A reading of the k map landmarks nearest the origin, where the node's estimate stays (identity initial
    pose, zero twist): every point is accepted, so each message is a full correction."""
    from lie_estimation.sensors.landmarks import LandmarkMap
    from lie_estimation.io.clouds import landmark_cloud
    from lie_estimation.io.messages import MessageTypes

    m = LandmarkMap.from_yaml(MAP)
    ids, pos = np.asarray(m.ids), np.asarray(m.positions)
    near = np.argsort(np.linalg.norm(pos, axis=1))[:k]
    return StampedTemplate(landmark_cloud(ids[near], pos[near], sigma=0.05, stamp_ns=1, types=MessageTypes.rclpy()))


def _stamp_of(data: bytes) -> int:
    sec, nanosec = struct.unpack_from("<iI", data, 4)
    return sec * NS + nanosec


class Stamps:
    """Monotonic wall-clock stamps (ns), strictly increasing."""

    def __init__(self) -> None:
        self.last = 0

    def __call__(self) -> int:
        self.last = max(time.time_ns(), self.last + 1)
        return self.last


# ------------------------------------------------------------------------------------------------------------------
# Measurements
# ------------------------------------------------------------------------------------------------------------------
def _send_at_rate(publish: Callable[[int], None], rate: float, n: int) -> float:
    """Publish n messages paced at ``rate`` per second; returns the achieved rate.

    The messages due are sent, then the loop sleeps for at least ``PACING`` s (so above 1/PACING messages/s they
    go out in small bursts, a few per millisecond): a publisher spinning between messages would take a whole core
    of the two, and starve whichever receiver is under test.
    """
    t0 = time.perf_counter()
    sent = 0
    while sent < n:
        due = min(n, int((time.perf_counter() - t0) * rate) + 1)
        while sent < due:
            publish(sent)
            sent += 1
        if sent < n:
            wait = t0 + sent / rate - time.perf_counter()
            time.sleep(max(wait, PACING))
    elapsed = time.perf_counter() - t0
    return n / elapsed if elapsed > 0 else float("inf")


class Harness:
    """This process's side: publishers to the node and the peers, and the counters it reads back."""

    def __init__(self, session: Any, node_proc: Any) -> None:
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import UInt64

        from ros_player import DiagnosticsCollector, reliable_qos

        n = session.node
        self.session = session
        self.node_proc = node_proc
        self.odom = n.create_publisher(Odometry, "/odom", _input_qos())
        self.landmarks = n.create_publisher(PointCloud2, "/landmarks", _input_qos())
        self.bare_odom = n.create_publisher(Odometry, "/bare/odom", _input_qos())
        self.events_odom = n.create_publisher(Odometry, "/bare_events/odom", _input_qos())
        self.bare_landmarks = n.create_publisher(PointCloud2, "/bare/landmarks", _input_qos())
        self.diags = DiagnosticsCollector(n)
        self.bare_count = [0, 0.0]  # count, receipt time
        self.events_count = [0, 0.0]
        n.create_subscription(UInt64, "/bare/count", self._on_count, reliable_qos(10))
        n.create_subscription(UInt64, "/bare_events/count", self._on_events_count, reliable_qos(10))
        self.arrivals: list[tuple[str, float, int]] = []  # (source, receipt time, stamp)
        self._lock = threading.Lock()
        self.pose_sub = n.create_subscription(PoseWithCovarianceStamped, "/localisation/pose",
                                              lambda d: self._arrive("node", d), _output_qos(), raw=True)
        n.create_subscription(PointCloud2, "/bare/echo", lambda d: self._arrive("bare", d), _output_qos(), raw=True)
        self.stamps = Stamps()
        self.odom_msg = _odometry_template()
        self.landmark_msg = _landmark_template()

    def _on_count(self, msg: Any) -> None:
        self.bare_count = [int(msg.data), time.monotonic()]

    def _on_events_count(self, msg: Any) -> None:
        self.events_count = [int(msg.data), time.monotonic()]

    def _arrive(self, source: str, data: bytes) -> None:
        t = time.perf_counter()
        with self._lock:
            self.arrivals.append((source, t, _stamp_of(data)))

    # --- counters ------------------------------------------------------------------------------------------
    def node_counts(self, after: float, timeout: float = 10.0) -> dict:
        """The node's diagnostics values from a status received after monotonic time ``after``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.diags._lock:
                hist = list(self.diags.history[-5:])
            for t, name, _, _, values in reversed(hist):
                if t > after and name.startswith("localisation"):
                    return values
            time.sleep(0.02)
        raise TimeoutError("no /diagnostics from the node")

    def node_received(self, settle: float = 0.3) -> int:
        """odometry_received once it has stopped changing (the node has drained its queue)."""
        last = None
        while True:
            v = int(self.node_counts(time.monotonic() + settle)["odometry_received"])
            if v == last:
                return v
            last = v

    def bare_received(self, settle: float = 0.3, counter: str = "bare_count") -> int:
        last = None
        while True:
            time.sleep(settle)
            deadline = time.monotonic() + 5
            while getattr(self, counter)[1] < time.monotonic() - 0.2:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no count from the bare subscriber ({counter})")
                time.sleep(0.01)
            v = getattr(self, counter)[0]
            if v == last:
                return v
            last = v

    # --- (1) sustained rate --------------------------------------------------------------------------------
    def step(self, target: str, rate: float) -> tuple[bool, float, int, int]:
        """Feed ``target`` ('node', 'bare' or 'bare_events') odometry at ``rate``; (lossless, achieved rate, sent,
        lost)."""
        pub = {"node": self.odom, "bare": self.bare_odom, "bare_events": self.events_odom}[target]
        count = {"node": self.node_received, "bare": self.bare_received,
                 "bare_events": lambda: self.bare_received(counter="events_count")}[target]
        n = max(STEP_MIN_MESSAGES, int(rate * STEP_SECONDS))
        before = count()
        msg, stamps = self.odom_msg, self.stamps
        achieved = _send_at_rate(lambda i: pub.publish(msg.at(stamps())), rate, n)
        got = count() - before
        return got == n, achieved, n, n - got

    def max_rate(self, target: str, log: list) -> tuple[float, bool]:
        """Highest lossless rate of the ramp, refined by bisection; (rate, limited by the publisher)."""
        best, fail = 0.0, None
        for rate in RAMP:
            ok, achieved, n, lost = self.step(target, rate)
            if not ok:  # one retry: a single scheduling hiccup should not decide the result
                ok, achieved, n, lost = self.step(target, rate)
            log.append({"target": target, "rate": rate, "achieved": achieved, "sent": n, "lost": lost, "ok": ok})
            if not ok:
                fail = rate
                break
            best = rate
            if achieved < 0.9 * rate:  # the publisher cannot go faster: the receiver was never saturated
                return achieved, True
        if fail is None:
            return best, True
        lo, hi = best, fail
        for _ in range(BISECT_STEPS):
            mid = 0.5 * (lo + hi)
            ok, achieved, n, lost = self.step(target, mid)
            if not ok:  # the same one retry as on the ramp
                ok, achieved, n, lost = self.step(target, mid)
            log.append({"target": target, "rate": mid, "achieved": achieved, "sent": n, "lost": lost, "ok": ok})
            lo, hi = (mid, hi) if ok else (lo, mid)
        return lo, False

    def mixed(self, seconds: float = MIXED_SECONDS) -> dict:
        """200 Hz odometry + 20 Hz landmarks (each landmark at the latest odometry stamp) into the node."""
        before = self.node_counts(time.monotonic() + 0.2)
        sent = {"odometry": 0, "landmarks": 0}
        n = int(seconds * 200)
        last = [0]

        def publish(i: int) -> None:
            stamp = self.stamps()
            self.odom.publish(self.odom_msg.at(stamp))
            sent["odometry"] += 1
            last[0] = stamp
            if i % 10 == 9:
                self.landmarks.publish(self.landmark_msg.at(stamp))
                sent["landmarks"] += 1

        _send_at_rate(publish, 200.0, n)
        self.node_received()
        after = self.node_counts(time.monotonic() + 0.2)

        def delta(key: str) -> int:
            return int(after.get(key, 0)) - int(before.get(key, 0))

        return {
            "sent_odometry": sent["odometry"], "sent_landmarks": sent["landmarks"],
            "received_odometry": delta("odometry_received"), "received_landmarks": delta("landmark_messages_received"),
            "rejected": delta("rejected_total"), "dropped_too_late": delta("dropped_too_late"),
            "accepted_points": delta("landmarks_accepted"), "gated_points": delta("landmarks_gated"),
        }

    # --- (2) latency -------------------------------------------------------------------------------------------
    def _wait_arrival(self, source: str, stamp: int, after: float, timeout: float = 2.0) -> Optional[float]:
        deadline = time.perf_counter() + timeout
        while time.perf_counter() < deadline:
            with self._lock:
                for s, t, st in reversed(self.arrivals[-8:]):
                    if s == source and st == stamp and t > after:
                        return t
            time.sleep(0.00005)
        return None

    def latency(self, samples: int = LATENCY_SAMPLES) -> dict:
        """Alternate node and bare samples; returns latencies in seconds per side and the lost samples."""
        out: dict = {"node": [], "bare": [], "node_lost": 0, "bare_lost": 0}
        for i in range(samples + LATENCY_WARMUP):
            # node: odometry at S first (the landmark must not wait for covering odometry), then the landmark
            stamp = self.stamps()
            t_odom = time.perf_counter()
            self.odom.publish(self.odom_msg.at(stamp))
            self._wait_arrival("node", stamp, t_odom)
            data = self.landmark_msg.at(stamp)
            t0 = time.perf_counter()
            self.landmarks.publish(data)
            t1 = self._wait_arrival("node", stamp, t0)
            if i >= LATENCY_WARMUP:
                if t1 is None:
                    out["node_lost"] += 1
                else:
                    out["node"].append(t1 - t0)
            # bare republisher: the same bytes, the same path length
            stamp = self.stamps()
            data = self.landmark_msg.at(stamp)
            t0 = time.perf_counter()
            self.bare_landmarks.publish(data)
            t1 = self._wait_arrival("bare", stamp, t0)
            if i >= LATENCY_WARMUP:
                if t1 is None:
                    out["bare_lost"] += 1
                else:
                    out["bare"].append(t1 - t0)
            time.sleep(0.005)
            with self._lock:
                del self.arrivals[:-16]
        return out


# ------------------------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------------------------
def _pct(values: list, q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _table(rows: list[tuple]) -> str:
    header = ("metric", "node", "bare rclpy peer", "ratio", "target", "result")
    cells = [header] + [tuple(str(c) for c in r) for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cells[0], widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells[1:]]
    return "\n".join(lines)


def run(*, write_json: bool = True, soak: bool = True) -> dict:
    """Run every measurement, print the tables, write ``bench/results/node.json`` (and ``node_soak.json``);
    returns the results."""
    from ros_player import RosSession, domain_id_for, node_command, read_log, start_process, stop_process
    from ros_player import wait_until, write_params

    domain = domain_id_for("bench_node")
    logs = Path(tempfile.mkdtemp(prefix="bench_node."))
    params = write_params(logs / "params.yaml", mode="se2", landmark_map_file=str(MAP), diagnostics_period=0.1)
    me = [sys.executable, str(Path(__file__).resolve()), "--peer"]
    procs: dict = {}
    results: dict = {
        "python": platform.python_version(), "cpu": _cpu_model(), "cores": os.cpu_count(),
        "load_avg_1min_start": os.getloadavg()[0], "domain_id": domain,
        "node_parameters": {"mode": "se2", "landmark_map_file": str(MAP.relative_to(REPO)),
                            "diagnostics_period": 0.1, "rest": "defaults (docs/node.md)"},
    }
    try:
        procs["node"] = start_process(node_command(params), domain, logs, "node")
        procs["subscriber"] = start_process(me + ["subscriber"], domain, logs, "bare_subscriber")
        procs["subscriber_events"] = start_process(me + ["subscriber-events"], domain, logs, "bare_events")
        procs["republisher"] = start_process(me + ["republisher"], domain, logs, "bare_republisher")
        procs["consumer"] = start_process(me + ["consumer"], domain, logs, "consumer")
        with RosSession(domain, "bench_node") as session:
            h = Harness(session, procs["node"])
            wait_until(lambda: all(p.get_subscription_count() > 0 for p in
                                   (h.odom, h.landmarks, h.bare_odom, h.bare_landmarks, h.events_odom)), 30,
                       what="the node and the peers", alive=procs["node"])
            wait_until(lambda: h.bare_count[1] > 0 and h.events_count[1] > 0 and h.diags.count() > 0, 30,
                       what="first counters")
            time.sleep(0.5)  # the reliable outputs' matching, both ways

            print("bench_node: (2) latency landmark -> corrected pose ...", flush=True)
            lat = h.latency()
            # From here on the node's outputs go to the consumer process only, as in a robot stack: this process
            # is the publisher, and taking thousands of poses a second here would slow the publisher, not the node.
            session.node.destroy_subscription(h.pose_sub)
            wait_until(lambda: session.node.count_subscribers("/localisation/pose") == 1
                       and session.node.count_subscribers("/localisation/odometry") == 1, 10,
                       what="the consumer alone on the node's outputs")
            print("bench_node: (1) sustained odometry rate, ramp ...", flush=True)
            ramp: list = []
            bare_rate, bare_limited = h.max_rate("bare", ramp)
            node_rate, node_limited = h.max_rate("node", ramp)
            events_rate, events_limited = h.max_rate("bare_events", ramp)
            print("bench_node: (1b) 200 Hz odometry + 20 Hz landmarks ...", flush=True)
            mixed = h.mixed()
            alive = procs["node"].poll() is None
    finally:
        codes = {k: stop_process(p) for k, p in procs.items()}
        node_err = read_log(procs["node"])[1] if "node" in procs else ""

    node_p50, node_p99 = _pct(lat["node"], 50), _pct(lat["node"], 99)
    bare_p50, bare_p99 = _pct(lat["bare"], 50), _pct(lat["bare"], 99)
    rate_ratio = node_rate / bare_rate if bare_rate else float("nan")
    p99_ratio = node_p99 / bare_p99 if bare_p99 else float("nan")
    lossless = (mixed["received_odometry"] == mixed["sent_odometry"]
                and mixed["received_landmarks"] == mixed["sent_landmarks"])

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT MET"

    def rate_cell(rate: float, limited: bool) -> str:
        return f"{rate:.0f} msg/s" + (" (>=, publisher-bound)" if limited else "")

    rows = [
        ("max odometry rate without loss", rate_cell(node_rate, node_limited), rate_cell(bare_rate, bare_limited),
         f"{rate_ratio:.2f}", f">= {TARGET_RATE_RATIO}", verdict(rate_ratio >= TARGET_RATE_RATIO)),
        ("  bare peer on rclpy's EventsExecutor (info)", rate_cell(node_rate, node_limited),
         rate_cell(events_rate, events_limited), f"{node_rate / events_rate:.2f}" if events_rate else "nan", "-",
         "info"),
        ("200 Hz odom + 20 Hz landmarks, 10 s: received/sent",
         f"{mixed['received_odometry']}/{mixed['sent_odometry']} odom, "
         f"{mixed['received_landmarks']}/{mixed['sent_landmarks']} landmarks", "-", "-", "no loss",
         verdict(lossless)),
        ("landmark -> pose latency p50", f"{node_p50 * 1e3:.3f} ms", f"{bare_p50 * 1e3:.3f} ms",
         f"{node_p50 / bare_p50:.2f}" if bare_p50 else "nan", "-", "info"),
        ("landmark -> pose latency p99", f"{node_p99 * 1e3:.3f} ms", f"{bare_p99 * 1e3:.3f} ms",
         f"{p99_ratio:.2f}", f"<= {TARGET_P99_RATIO}", verdict(p99_ratio <= TARGET_P99_RATIO)),
    ]
    header = (f"bench_node: Python {results['python']}, {results['cpu']} ({results['cores']} cores), "
              f"load avg {os.getloadavg()[0]:.2f}; {len(lat['node'])} latency samples each "
              f"(lost: node {lat['node_lost']}, peer {lat['bare_lost']})")
    print(header)
    print(_table(rows))
    if not alive or codes.get("node") not in (0, None):
        print(f"WARNING: the node exited ({codes.get('node')}); its stderr ends:\n{node_err[-1500:]}")
    if mixed["rejected"] or mixed["dropped_too_late"]:
        print(f"note: in the mixed run the node rejected {mixed['rejected']} and dropped "
              f"{mixed['dropped_too_late']} messages as too late")
    met = sum(r[-1] == "met" for r in rows)
    missed = [r[0] for r in rows if r[-1] == "NOT MET"]
    print(f"targets met: {met} of {met + len(missed)}" + (f"; missed: {', '.join(missed)}" if missed else ""))

    results.update({
        "rate": {"node_max": node_rate, "node_publisher_bound": node_limited, "bare_max": bare_rate,
                 "bare_publisher_bound": bare_limited, "bare_events_max": events_rate,
                 "bare_events_publisher_bound": events_limited, "ratio": rate_ratio, "target": TARGET_RATE_RATIO,
                 "met": rate_ratio >= TARGET_RATE_RATIO, "steps": ramp},
        "mixed_200hz_20hz": dict(mixed, seconds=MIXED_SECONDS, lossless=lossless),
        "latency_s": {"node_p50": node_p50, "node_p99": node_p99, "bare_p50": bare_p50, "bare_p99": bare_p99,
                      "p99_ratio": p99_ratio, "target": TARGET_P99_RATIO, "met": p99_ratio <= TARGET_P99_RATIO,
                      "node_mean": statistics.fmean(lat["node"]) if lat["node"] else None,
                      "bare_mean": statistics.fmean(lat["bare"]) if lat["bare"] else None,
                      "samples": len(lat["node"]), "lost": {"node": lat["node_lost"], "bare": lat["bare_lost"]}},
        "node_exit": codes.get("node"), "load_avg_1min_end": os.getloadavg()[0], "logs": str(logs),
    })
    if write_json:
        RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
        RESULTS_PATH.write_text(json.dumps(results, indent=2, default=float) + "\n")
        print(f"wrote {RESULTS_PATH.relative_to(REPO)}")
    if soak:
        results["soak"] = run_soak(write_json=write_json)
    return results


def _rss_kib(pid: int) -> int:
    """VmRSS (KiB) of ``pid`` or of its largest descendant (the ROS wheels may re-exec python in a child)."""
    def rss(p: int) -> int:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        except OSError:
            pass
        return 0

    family, best = {pid}, rss(pid)
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int(Path(d, "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid in family:
                family.add(int(d.name))
                best = max(best, rss(int(d.name)))
    return best


def soak(executor: str = "events", seconds: float = SOAK_SECONDS, odom_rate: float = SOAK_ODOM_RATE) -> dict:
    """One soak of the node (executor ``events`` or ``single_threaded``); returns the figures (see the module
    docstring, item 3)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: F401 - type support loaded before timing
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2

    from ros_player import (DiagnosticsCollector, RosSession, domain_id_for, node_command, read_log,
                            start_process, stop_process, wait_until, write_params)

    domain = domain_id_for(f"bench_soak_{executor}")
    logs = Path(tempfile.mkdtemp(prefix=f"bench_soak_{executor}."))
    params = write_params(logs / "params.yaml", mode="se2", landmark_map_file=str(MAP), diagnostics_period=0.5,
                          executor=executor)
    consumer_out = logs / "consumer.json"
    me = [sys.executable, str(Path(__file__).resolve()), "--peer"]
    procs: dict = {}
    load_start = os.getloadavg()[0]
    try:
        procs["node"] = start_process(node_command(params), domain, logs, "node")
        procs["consumer"] = start_process(me + ["soak-consumer"], domain, logs, "consumer",
                                          extra_env={"SOAK_OUT": str(consumer_out)})
        with RosSession(domain, "bench_soak") as session:
            n = session.node
            odom = n.create_publisher(Odometry, "/odom", _input_qos())
            clouds = n.create_publisher(PointCloud2, "/landmarks", _input_qos())
            diags = DiagnosticsCollector(n)
            wait_until(lambda: odom.get_subscription_count() >= 1 and clouds.get_subscription_count() >= 2
                       and n.count_subscribers("/localisation/pose") >= 1 and diags.count() > 0, 60,
                       what="the node and the consumer", alive=procs["node"])
            time.sleep(1.0)  # the reliable outputs' matching, both ways
            odom_msg, cloud_msg, stamps = _odometry_template(), _landmark_template(), Stamps()

            def values_after(t: float) -> dict:
                deadline = time.monotonic() + 20
                while time.monotonic() < deadline:
                    with diags._lock:
                        hist = list(diags.history[-5:])
                    for ts, name, level, message, values in reversed(hist):
                        if ts > t and name.startswith("localisation"):
                            return dict(values, _level=level, _message=message)
                    time.sleep(0.02)
                raise TimeoutError("no /diagnostics from the node")

            sent = {"odometry": 0, "landmarks": 0}

            def publish(i: int) -> None:
                stamp = stamps()
                odom.publish(odom_msg.at(stamp))
                sent["odometry"] += 1
                if i % SOAK_LANDMARK_EVERY == SOAK_LANDMARK_EVERY - 1:
                    clouds.publish(cloud_msg.at(stamp))
                    sent["landmarks"] += 1

            before = values_after(time.monotonic())
            warm = int(SOAK_WARMUP * odom_rate)
            _send_at_rate(publish, odom_rate, warm)
            rss_start = _rss_kib(procs["node"].pid)
            # the node's RSS every second, from a thread: a leak grows steadily, a pool warming up does not
            rss_samples: list = []
            done = threading.Event()

            def sample() -> None:
                while not done.wait(1.0):
                    rss_samples.append(_rss_kib(procs["node"].pid))

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            levels: list = []
            t_start = time.perf_counter()
            total = int(seconds * odom_rate)
            try:
                _send_at_rate(lambda i: publish(i + warm), odom_rate, total)
            finally:
                done.set()
                sampler.join()
            elapsed = time.perf_counter() - t_start
            # every status during the soak (a WARN says the node shed odometry)
            with diags._lock:
                levels = [(lv, msg) for ts, name, lv, msg, _ in diags.history if name.startswith("localisation")]
            # the node has drained when its counters stop moving
            last = None
            while True:
                after = values_after(time.monotonic() + 0.6)
                key = (after["odometry_received"], after["landmark_messages_received"])
                if key == last:
                    break
                last = key
            rss_end = _rss_kib(procs["node"].pid)
            alive = procs["node"].poll() is None
    finally:
        codes = {k: stop_process(p, timeout=10) for k, p in procs.items()}
        node_err = read_log(procs["node"])[1] if "node" in procs else ""
    consumer = json.loads(consumer_out.read_text()) if consumer_out.is_file() else {"latencies_ns": []}

    def delta(key: str) -> int:
        return int(float(after.get(key, 0))) - int(float(before.get(key, 0)))

    lat = np.asarray(consumer["latencies_ns"], dtype=np.float64) * 1e-9
    span = elapsed + SOAK_WARMUP  # counts include the warm-up
    res = {
        "executor": executor, "seconds": seconds, "warmup_s": SOAK_WARMUP, "publish_s": elapsed,
        "sent_odometry": sent["odometry"], "sent_landmarks": sent["landmarks"],
        "received_odometry": delta("odometry_received"), "received_landmarks": delta("landmark_messages_received"),
        "odometry_coalesced": delta("odometry_coalesced"), "dropped_too_late": delta("dropped_too_late"),
        "rejected": delta("rejected_total"), "extrapolated": delta("extrapolated"),
        "middleware_lost_odometry": delta("odometry_lost"),
        "middleware_lost_landmarks": delta("landmark_messages_lost"),
        "accepted_points": delta("landmarks_accepted"), "gated_points": delta("landmarks_gated"),
        "offered_odometry_hz": sent["odometry"] / span, "offered_landmarks_hz": sent["landmarks"] / span,
        "rss_start_mib": rss_start / 1024, "rss_end_mib": rss_end / 1024,
        "rss_growth_mib": (rss_end - rss_start) / 1024,
        "rss_mid_mib": rss_samples[len(rss_samples) // 2] / 1024 if rss_samples else float("nan"),
        "rss_samples_mib": [v / 1024 for v in rss_samples],
        "latency_samples": int(lat.size), "clouds_seen_by_consumer": consumer.get("clouds_seen"),
        "latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else float("nan"),
        "warn_statuses": sum(1 for lv, _ in levels if lv == 1),
        "warn_messages": sorted({m for lv, m in levels if lv == 1})[:3],
        "load_avg_1min_start": load_start, "load_avg_1min_end": os.getloadavg()[0],
        "node_alive": alive, "node_exit": codes.get("node"), "logs": str(logs),
    }
    res["processed_odometry_hz"] = (res["received_odometry"] - res["odometry_coalesced"]) / span
    res["received_odometry_hz"] = res["received_odometry"] / span
    res["processed_landmarks_hz"] = (res["received_landmarks"] - res["dropped_too_late"]) / span
    res["landmarks_lost"] = (res["sent_landmarks"] - res["received_landmarks"]) + res["dropped_too_late"]
    res["met"] = (res["landmarks_lost"] == 0 and res["rejected"] == 0
                  and res["rss_growth_mib"] < TARGET_RSS_GROWTH_MIB and alive)
    if not alive:
        res["node_stderr_tail"] = node_err[-1500:]
    return res


def soak_table(results: list) -> str:
    """The soak rows, one per executor."""
    rows = []
    for r in results:
        rows.append((
            r["executor"],
            f"{r['offered_odometry_hz']:.0f} / {r['received_odometry_hz']:.0f} / {r['processed_odometry_hz']:.0f}",
            f"{r['odometry_coalesced']}",
            f"{r['offered_landmarks_hz']:.1f} / {r['processed_landmarks_hz']:.1f}",
            f"{r['landmarks_lost']} (too late {r['dropped_too_late']}, reported lost "
            f"{r['middleware_lost_landmarks']})",
            f"{r['rss_start_mib']:.1f} -> {r['rss_mid_mib']:.1f} -> {r['rss_end_mib']:.1f} "
            f"({r['rss_growth_mib']:+.1f})",
            f"{r['latency_p50_ms']:.2f} / {r['latency_p99_ms']:.2f} ({r['latency_samples']})",
            f"{r['load_avg_1min_start']:.1f}-{r['load_avg_1min_end']:.1f}",
            ("met" if r["met"] else "NOT MET") if r["executor"] == "events" else ("ok" if r["met"] else "lost"),
        ))
    header = ("executor", "odom Hz offered/taken/predicted", "coalesced", "clouds Hz offered/processed",
              "clouds lost", "RSS MiB start->mid->end", "cloud->pose ms p50/p99 (n)", "load avg", "target")
    cells = [header] + rows
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cells[0], widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


def run_soak(seconds: float = SOAK_SECONDS, executors: tuple = ("events", "single_threaded"),
             write_json: bool = True) -> list:
    """The soak with each executor; prints the table and writes ``bench/results/node_soak.json``."""
    results = []
    for ex in executors:
        print(f"bench_node: (3) soak, {SOAK_ODOM_RATE:.0f} Hz odometry + "
              f"{SOAK_ODOM_RATE / SOAK_LANDMARK_EVERY:.0f} Hz clouds, {seconds:.0f} s, executor {ex} ...", flush=True)
        results.append(soak(ex, seconds))
    print(f"bench_node soak: target (events): 0 clouds lost, RSS growth < {TARGET_RSS_GROWTH_MIB} MiB; "
          f"{os.cpu_count()} cores, {_cpu_model()}")
    print(soak_table(results))
    for r in results:
        if not r["node_alive"]:
            print(f"WARNING: the node ({r['executor']}) exited; stderr ends:\n{r.get('node_stderr_tail', '')}")
    if write_json:
        SOAK_RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
        SOAK_RESULTS_PATH.write_text(json.dumps(results, indent=2, default=float) + "\n")
        print(f"wrote {SOAK_RESULTS_PATH.relative_to(REPO)}")
    return results


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--peer", choices=("subscriber", "subscriber-events", "republisher", "consumer",
                                            "soak-consumer"), help="run a bare peer (internal)")
    parser.add_argument("--soak-only", action="store_true", help="run only the soak (3)")
    parser.add_argument("--soak-seconds", type=float, default=SOAK_SECONDS, help="soak duration (default 60)")
    parser.add_argument("--executor", action="append", choices=("events", "single_threaded"),
                        help="soak only this executor (repeatable; default both)")
    args = parser.parse_args(argv)
    if args.peer:
        return peer_main(args.peer)
    if args.soak_only:
        run_soak(args.soak_seconds, tuple(args.executor or ("events", "single_threaded")),
                 write_json=args.soak_seconds == SOAK_SECONDS and not args.executor)
    else:
        run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
