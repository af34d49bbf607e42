#!/usr/bin/env python3
"""``make demo``: the live localisation node on a bundled bag replayed in real time ×N, scored as it runs.

Starts the node (``python -m localisation.node``) in a subprocess with ``use_sim_time``, on a ROS domain of its
own and loopback discovery, then plays the bag into it from this process: the raw CDR messages of every topic
at their log times divided by ``--speed``, with ``/clock``. Nothing is lost on a busy machine, it only gets
slower: the inputs are reliable with a queue as deep as the bag, and the player waits whenever the node's newest
pose is more than ``--window`` seconds of bag time behind the message to send (a backlog longer than the node's
``lag`` would reach it out of order across topics: readings applied before the odometry they need, odometry
dropped as too late). The node takes its initial pose from the first
``/ground_truth`` message, as ``localisation replay`` does by default. While the bag plays, the accuracy of the
poses received on ``/localisation/pose`` so far is printed every few seconds; at the end come the metrics table
(``lie_estimation.eval.metrics``), the node's own diagnostics, a comparison with the offline replay of the same bag
(the same filter: they agree to rounding when every message arrived) and the path of the plot.

    python scripts/demo.py [--speed 4] [--bag bags/se2_circle.mcap] [--output build/demo]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
# rclpy finds its type support through the ament index under the venv prefix; keep DDS on loopback.
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("MPLBACKEND", "Agg")

SEC = 1_000_000_000
DOMAIN_IN_USE = 3
"""Exit status when another process talks on the chosen ROS domain (its messages would reach the node)."""


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speed", type=float, default=4.0, help="replay speed, × real time (default: 4)")
    ap.add_argument("--bag", type=Path, default=REPO / "bags" / "se2_circle.mcap", help="bag to replay")
    ap.add_argument("--map", type=Path, default=None, help="landmark map (default: the bag's <stem>_map.yaml)")
    ap.add_argument("--output", type=Path, default=REPO / "build" / "demo", help="directory for the plot")
    ap.add_argument("--every", type=float, default=3.0, help="wall seconds between live accuracy lines")
    ap.add_argument("--clock-rate", type=float, default=40.0,
                    help="/clock messages per second of bag time (default: 40, as ros2 bag play --clock)")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: one from the pid)")
    ap.add_argument("--window", type=float, default=0.2,
                    help="bag seconds the player may run ahead of the node's poses (default: 0.2, below the "
                         "node's lag of 0.5 s)")
    args = ap.parse_args(argv)
    if not args.speed > 0:
        ap.error("--speed must be > 0")
    if not args.window > 0:
        ap.error("--window must be > 0")
    if args.map is None:
        args.map = args.bag.with_name(args.bag.stem + "_map.yaml")
    for p in (args.bag, args.map):
        if not p.exists():
            ap.error(f"not found: {p}")
    if args.domain_id is None:
        args.domain_id = 1 + (os.getpid() * 53 + 29) % 100
    return args


def _stamp_ns(t) -> int:
    return t.sec * SEC + t.nanosec


def _score(poses: list, gt, group) -> tuple:
    """(n, position ATE, rotation ATE) of the poses received so far."""
    from lie_estimation.eval.metrics import evaluate
    from lie_estimation.eval.trajectory import Trajectory

    if not poses:
        return 0, None, None
    est = Trajectory.from_sequence([p[0] for p in poses], [p[1] for p in poses], [p[2] for p in poses],
                                   duplicates="last")
    r = evaluate(est, gt)
    return len(est), r.ate_position, r.ate_rotation


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    from lie_estimation.io import bagio
    from lie_estimation.sensors.landmarks import LandmarkMap

    landmark_map = LandmarkMap.from_yaml(args.map)
    with bagio.open_bag(args.bag) as bag:
        n_messages = sum(1 for _ in bag.raw())
    mode = "se2" if landmark_map.dim == 2 else "se3"
    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain_id),
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    node_cmd = [sys.executable, "-m", "localisation.node", "--ros-args",
                "-p", "use_sim_time:=true", "-p", f"mode:={mode}", "-p", f"landmark_map_file:={args.map}",
                "-p", "initial_pose_from_topic:=/ground_truth", "-p", "diagnostics_period:=1.0",
                # lossless inputs: a busy node falls behind, it must not drop what it has not read yet
                "-p", "input_qos:=reliable", "-p", f"input_queue_depth:={max(100, n_messages)}",
                # and it must not shed odometry either: the player waits for it, so being behind is not overload
                "-p", "coalesce_odometry_after:=0",
                # estimates recomputed after a reading that arrived late (behind newer odometry) are published
                # again, so the last pose per stamp is the filter's final word, as in the offline replay
                "-p", "publish_revisions:=true"]
    print(f"demo: starting the node on ROS domain {args.domain_id}: localisation node --ros-args "
          + " ".join(node_cmd[4:]), flush=True)
    node = subprocess.Popen(node_cmd, env=env, cwd=REPO, stdin=subprocess.DEVNULL)
    try:
        return _run(args, node, mode, landmark_map)
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
            try:
                node.wait(timeout=10)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait()


def _run(args: argparse.Namespace, node: subprocess.Popen, mode: str, landmark_map) -> int:
    """Play the bag into the running node and collect its poses; then the summary."""
    import math

    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    from lie_estimation.io import bagio
    from lie_estimation.lie.covariance import from_ros_covariance
    from lie_estimation.io.messages import MessageTypes, pose_from_message, time_message
    from lie_estimation.pipelines.replay import ReplayParams, replay

    # The offline run of the same bag gives the ground truth and the reference the live poses must match.
    t_offline = time.perf_counter()
    offline = replay(args.bag, landmark_map, ReplayParams(mode=mode, initial_pose="ground_truth"))  # as the node
    t_offline = time.perf_counter() - t_offline
    gt, group = offline.bag.ground_truth, offline.group
    with bagio.open_bag(args.bag) as bag:
        types = {name: info.msgtype for name, info in bag.topics.items()}
        msgs = [(r.topic, r.log_time_ns, bytes(r.data)) for r in bag.raw()]
    classes = {bagio.ODOMETRY: Odometry, bagio.POINT_CLOUD2: PointCloud2, bagio.POSE_STAMPED: PoseStamped}

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=args.domain_id)
    player = Node("demo_player", context=ctx)
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {name: player.create_publisher(classes[t], name, reliable) for name, t in types.items() if t in classes}
    clock_pub = player.create_publisher(Clock, "/clock", 10)
    rtypes = MessageTypes.rclpy()
    poses: list = []
    newest = [0]  # stamp of the newest pose received
    diagnostics: list = []
    lock = threading.Lock()

    def on_pose(msg: PoseWithCovarianceStamped) -> None:
        r = pose_from_message(msg, group)
        P = from_ros_covariance(r.pose, np.asarray(msg.pose.covariance))
        with lock:
            poses.append((r.stamp_ns, r.pose, P))
            newest[0] = max(newest[0], r.stamp_ns)

    def wait_for_node(stamp_ns: int, timeout: float = 10.0) -> bool:
        """Block until the node has published a pose stamped stamp_ns or later; False (a stall) after timeout s
        without any new pose, or when the node has exited."""
        seen, deadline = len(poses), time.monotonic() + timeout
        while newest[0] < stamp_ns:
            if node.poll() is not None:
                return False
            if len(poses) != seen:
                seen, deadline = len(poses), time.monotonic() + timeout
            elif time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True

    player.create_subscription(PoseWithCovarianceStamped, "/localisation/pose", on_pose, reliable)
    player.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(player)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        deadline = time.monotonic() + 30.0
        while not (all(p.get_subscription_count() for p in pubs.values())
                   and player.count_publishers("/localisation/pose")):
            if node.poll() is not None:
                print(f"demo: the node exited with status {node.returncode}", file=sys.stderr)
                return 1
            if time.monotonic() > deadline:
                print("demo: the node did not come up within 30 s", file=sys.stderr)
                return 1
            time.sleep(0.05)
        time.sleep(0.5)  # discovery of anyone else on this domain
        foreign = {t: n for t in [*pubs, "/localisation/pose"] if (n := player.count_publishers(t)) != 1}
        foreign.update({t: p.get_subscription_count() for t, p in pubs.items() if p.get_subscription_count() != 1})
        if foreign:
            print(f"demo: ROS domain {args.domain_id} is in use by another process ({foreign}: participants per "
                  "topic, 1 expected); choose another with --domain-id", file=sys.stderr)
            return DOMAIN_IN_USE
        duration = (msgs[-1][1] - msgs[0][1]) / SEC
        print(f"demo: replaying {args.bag.name} ({len(msgs)} messages, {duration:.0f} s) at ×{args.speed:g}, "
              f"about {duration / args.speed:.0f} s", flush=True)
        t0 = msgs[0][1]
        start = time.monotonic() + 0.2
        next_report = start + args.every
        last_clock = None
        clock_step = int(SEC / args.clock_rate)
        window_ns = int(args.window * SEC)
        answered = {bagio.ODOM_TOPIC, bagio.LANDMARKS_TOPIC}  # the node publishes a pose for each of these
        waited, stalls = 0.0, 0
        for topic, stamp, data in msgs:
            delay = start + (stamp - t0) / SEC / args.speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if topic in answered and t0 <= stamp - window_ns and newest[0] < stamp - window_ns:
                w0 = time.monotonic()
                if not wait_for_node(stamp - window_ns):
                    stalls += 1
                    if node.poll() is not None:
                        print(f"demo: the node exited with status {node.returncode}", file=sys.stderr)
                        return 1
                pause = time.monotonic() - w0
                waited += pause
                start += pause  # keep the pace from here on instead of catching up in a burst
            if last_clock is None or stamp - last_clock >= clock_step:
                clock_pub.publish(Clock(clock=time_message(stamp, types=rtypes)))
                last_clock = stamp
            pub = pubs.get(topic)
            if pub is not None:
                pub.publish(data)
            if time.monotonic() >= next_report:
                next_report += args.every
                with lock:
                    snapshot = list(poses)
                n, pos, rot = _score(snapshot, gt, group)
                if pos is not None:
                    print(f"  bag time {(stamp - t0) / SEC:5.1f} s  poses {n:5d}  ATE so far {pos:.4f} m, "
                          f"{math.degrees(rot):.3f} deg", flush=True)
        if waited > 0.05 or stalls:
            print(f"demo: waited {waited:.1f} s for the node to keep up"
                  + (f", {stalls} stalls (no pose for 10 s)" if stalls else ""), flush=True)
        # Let the last estimates arrive, and one more /diagnostics (its timer runs on the /clock time).
        last_answered = max(stamp for topic, stamp, _ in msgs if topic in answered)
        wait_for_node(last_answered)
        n_diag, quiet_n, quiet_since = len(diagnostics), -1, time.monotonic()
        settle_end = time.monotonic() + 3.0
        while time.monotonic() < settle_end:
            last_clock += SEC // 10
            clock_pub.publish(Clock(clock=time_message(last_clock, types=rtypes)))
            time.sleep(0.1)
            if len(poses) != quiet_n:
                quiet_n, quiet_since = len(poses), time.monotonic()
            elif (len(diagnostics) > n_diag and time.monotonic() - quiet_since > 0.5
                  and _stamp_ns(diagnostics[-1].header.stamp) > msgs[-1][1]):  # counts after the last message
                break
    finally:
        executor.shutdown(timeout_sec=1.0)
        player.destroy_node()
        rclpy.shutdown(context=ctx)
    sent = sum(1 for topic, _, _ in msgs if topic == bagio.ODOM_TOPIC)
    got = int({kv.key: kv.value for kv in diagnostics[-1].status[0].values}.get("odometry_received", 0)) \
        if diagnostics else 0
    if got > sent:
        print(f"demo: the node received {got} odometry messages, the bag has {sent}: another process published on "
              f"ROS domain {args.domain_id} during the replay; choose another with --domain-id", file=sys.stderr)
        return DOMAIN_IN_USE
    return _summary(args, poses, offline, gt, diagnostics, t_offline)


def _summary(args: argparse.Namespace, poses: list, offline, gt, diagnostics: list, t_offline: float) -> int:
    """The metrics table, the node's diagnostics, the comparison with the offline replay and the plot."""
    import numpy as np

    from lie_estimation.eval.metrics import evaluate
    from lie_estimation.eval.plots import plot_run
    from lie_estimation.eval.trajectory import Trajectory

    if not poses:
        print("demo: no pose received from the node", file=sys.stderr)
        return 1
    est = Trajectory.from_sequence([p[0] for p in poses], [p[1] for p in poses], [p[2] for p in poses],
                                   duplicates="last")
    counters = {}
    if diagnostics:
        values = {kv.key: kv.value for kv in diagnostics[-1].status[0].values}
        for key in ("odometry_received", "landmark_messages_received", "landmarks_accepted", "landmarks_gated",
                    "late_reapplied", "dropped_too_late", "time_jump_resets", "rejected_total"):
            if key in values:
                counters[key] = int(values[key])
    report = evaluate(est, gt, dead_reckoning=offline.dead_reckoning, counters=counters)
    print()
    print(f"live node on {args.bag.name} at ×{args.speed:g} ({len(poses)} poses received):")
    print(report.table())
    if diagnostics and "mean_nis_per_dof" in values:
        print(f"node diagnostics: mean NIS per degree of freedom {values['mean_nis_per_dof']} (1 when consistent) "
              f"over {values.get('nis_samples', '?')} landmark updates, covariance trace "
              f"{values.get('covariance_trace', '?')}")
    ref = offline.run.estimates
    common = np.intersect1d(est.stamps, ref.stamps)
    if len(common):
        a = est.poses[np.searchsorted(est.stamps, common)].params
        b = ref.poses[np.searchsorted(ref.stamps, common)].params
        diff = float(np.abs(a - b).max())
        print(f"\nlive vs offline `localisation replay` (same filter, same messages): max difference {diff:.2e} "
              f"over {len(common)} stamps; offline it took {t_offline:.2f} s")
        missing = len(ref) - len(common)
        if missing:
            print(f"  ({missing} offline stamps have no live pose: messages lost in transit)")
    args.output.mkdir(parents=True, exist_ok=True)
    path = plot_run(args.output / f"{args.bag.stem}_live.png", est, gt, report=report,
                    dead_reckoning=offline.dead_reckoning,
                    title=f"{args.bag.name}: live localisation node, ×{args.speed:g} real time")
    print(f"wrote plot: {path.relative_to(REPO) if path.resolve().is_relative_to(REPO) else path}")
    ok = report.ate_position is not None and np.isfinite(report.ate_position)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
