"""The live node mapping in real time (issue 16, speed target): 200 Hz odometry + 20 Hz landmark readings with 100
landmarks in the state, no message lost.

The node (its own process, ``python -m localisation.node``, wall clock, its default ``events`` executor and default
best-effort inputs) runs with ``mapping: true`` and no map. This process publishes, at a fixed rate (paced as
``bench_node.py`` paces: small bursts, sleeping between them), odometry at ``ODOM_RATE`` (zero twist: the robot
stands at the origin, where the identity start puts it) and, at the stamp of every ``ODOM_RATE / CLOUD_RATE``-th
odometry message, a cloud of ``READINGS`` exact readings of landmarks on a 10 × 10 grid (2 m apart, the robot at its
centre), cycling through the grid. A set-up phase sends the clouds until the node holds all ``LANDMARKS`` in its
state (``landmarks_mapped`` in /diagnostics); then ``SECONDS`` of the same stream are measured: every cloud is then
``READINGS`` updates of landmarks in a state of n = 3 + 2·100 = 203 (O(n²) each, docs/mapping.md).

Measured over the window, from the node's /diagnostics counters (before/after deltas) and a consumer process
(``bench_node.py --peer soak-consumer``: it takes the node's outputs and times each cloud → corrected pose):
messages sent vs received per topic, odometry coalesced, readings dropped too late or rejected, readings accepted
vs sent, the node's CPU share (utime + stime of its process tree over the window) and the latency p50/p99 (over
every cloud of the run, the set-up's included).
Target: nothing lost or shed (received = sent, coalesced = dropped = rejected = 0), every reading accepted, 100
landmarks in the state throughout. The same stream into the plain filter on a map of the same 100 landmarks
(``mapping: false``) is measured alongside, for scale.

Called by ``bench/run.py`` through :func:`run` (``make bench``); ``python bench/bench_node_mapping.py [--seconds S]``
runs it alone and writes ``bench/results/node_mapping.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
RESULTS_PATH = BENCH_DIR / "results" / "node_mapping.json"
ODOM_RATE = 200.0
CLOUD_RATE = 20.0
LANDMARKS = 100
READINGS = 10
SPACING = 2.0
SECONDS = 30.0
SETUP_TIMEOUT = 60.0

for _p in (str(REPO), str(REPO / "test"), str(BENCH_DIR)):
    if _p not in sys.path:
        sys.path.insert(0, _p)


def grid() -> tuple[np.ndarray, np.ndarray]:
    """Ids 0..LANDMARKS-1 and their positions: a square grid centred on the origin."""
    side = int(round(np.sqrt(LANDMARKS)))
    k = np.arange(side * side)
    pos = np.stack([(k % side - (side - 1) / 2) * SPACING, (k // side - (side - 1) / 2) * SPACING], axis=1)
    return k, pos


def _templates() -> tuple[Any, list]:
    """The odometry template and one cloud template per subset of READINGS grid landmarks."""
    from bench_node import StampedTemplate
    from lie_estimation.io.clouds import landmark_cloud
    from lie_estimation.io.messages import MessageTypes, odometry_message

    types = MessageTypes.rclpy()
    cov = np.diag([0.01, 0.01, 0.01, 0.001, 0.001, 0.001])
    odom = StampedTemplate(odometry_message(1, np.zeros(6), cov, types=types))
    ids, pos = grid()
    clouds = [StampedTemplate(landmark_cloud(ids[i:i + READINGS], pos[i:i + READINGS], sigma=0.05, stamp_ns=1,
                                             types=types)) for i in range(0, len(ids), READINGS)]
    return odom, clouds


def _cpu_s(pid: int) -> float:
    """utime + stime (s) of ``pid`` and its descendants."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = Path(d, "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            stats[int(d.name)] = (int(fields[1]), int(fields[11]) + int(fields[12]))
    family, total, grew = {pid}, 0, True
    while grew:
        grew = False
        for p, (ppid, _) in stats.items():
            if ppid in family and p not in family:
                family.add(p)
                grew = True
    for p in family:
        total += stats.get(p, (0, 0))[1]
    return total / tick


def settled(diags: Any, proc: Any) -> dict:
    """The values of the first /diagnostics status whose received counters equal the previous status's: the node
    has taken everything sent (it has drained)."""
    from ros_player import fresh_diagnostics

    seen: dict = {}

    def key(v: dict) -> tuple:
        return v.get("odometry_received"), v.get("landmark_messages_received"), v.get("poses_published")

    def same(v: dict) -> bool:
        if v is seen.get("v"):  # the same status, polled again
            return False
        prev, seen["v"] = seen.get("v"), v
        return prev is not None and key(prev) == key(v)

    return fresh_diagnostics(diags, same, 60, alive=proc)


def measure(mapping: bool, seconds: float = SECONDS) -> dict:
    """One run (``mapping`` true: no map, the node maps the grid; false: the grid as its map)."""
    from bench_node import Stamps
    from nav_msgs.msg import Odometry
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from lie_estimation.io.map_estimates import estimated_map_text
    from ros_player import (DiagnosticsCollector, RosSession, domain_id_for, node_command, read_log, start_process,
                            stop_process, wait_until, write_params)

    kind = "mapping" if mapping else "known_map"
    domain = domain_id_for(f"bench_node_mapping_{kind}")
    logs = Path(tempfile.mkdtemp(prefix=f"bench_node_mapping_{kind}."))
    params: dict = dict(mode="se2", initial_pose=[0.0, 0.0, 0.0], diagnostics_period=0.5, publish_tf=False)
    if mapping:
        params.update(mapping=True, max_landmarks=max(LANDMARKS, 500))
    else:
        ids, pos = grid()
        (logs / "grid.yaml").write_text(estimated_map_text("map", ids, pos))
        params["landmark_map_file"] = str(logs / "grid.yaml")
    pfile = write_params(logs / "params.yaml", **params)
    consumer_out = logs / "consumer.json"
    peer = [sys.executable, str(BENCH_DIR / "bench_node.py"), "--peer", "soak-consumer"]
    # the node's default input QoS (input_qos sensor_data, keep-last 100)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE)
    procs: dict = {}
    every = int(round(ODOM_RATE / CLOUD_RATE))
    try:
        procs["node"] = start_process(node_command(pfile), domain, logs, "node")
        procs["consumer"] = start_process(peer, domain, logs, "consumer", extra_env={"SOAK_OUT": str(consumer_out)})
        with RosSession(domain, f"bench_{kind}") as session:
            n = session.node
            odom = n.create_publisher(Odometry, "/odom", qos)
            cloud_pub = n.create_publisher(PointCloud2, "/landmarks", qos)
            diags = DiagnosticsCollector(n)
            wait_until(lambda: odom.get_subscription_count() >= 1 and cloud_pub.get_subscription_count() >= 2
                       and n.count_subscribers("/localisation/pose") >= 1 and diags.count() > 0, 60,
                       what="the node and the consumer", alive=procs["node"])
            time.sleep(1.0)  # the reliable outputs' matching, both ways
            odom_msg, clouds = _templates()
            stamps = Stamps()
            sent = {"odometry": 0, "landmarks": 0}
            state = {"i": 0, "cloud": 0}

            def publish() -> None:
                stamp = stamps()
                odom.publish(odom_msg.at(stamp))
                sent["odometry"] += 1
                if state["i"] % every == every - 1:
                    cloud_pub.publish(clouds[state["cloud"] % len(clouds)].at(stamp))
                    state["cloud"] += 1
                    sent["landmarks"] += 1
                state["i"] += 1

            def stream(duration: float, until: Any = None) -> None:
                """Publish at ODOM_RATE for ``duration`` s (or until ``until()``), paced in small bursts."""
                t0 = time.perf_counter()
                k = 0
                while True:
                    elapsed = time.perf_counter() - t0
                    if elapsed >= duration or (until is not None and k % 100 == 0 and until()):
                        return
                    due = int(elapsed * ODOM_RATE) + 1
                    while k < due:
                        publish()
                        k += 1
                    time.sleep(max(t0 + k / ODOM_RATE - time.perf_counter(), 0.001))

            # set-up: the grid's landmarks into the state (mapping) / the filter warmed up (known map)
            def ready() -> bool:
                latest = diags.latest("localisation")
                return latest is not None and (not mapping or int(latest[3].get("landmarks_mapped", 0)) >= LANDMARKS)

            stream(SETUP_TIMEOUT, until=ready)
            stream(2.0)
            if not ready():
                raise RuntimeError(f"the node did not reach {LANDMARKS} landmarks in the state")
            before = settled(diags, procs["node"])  # the set-up stream's last messages taken
            sent0 = dict(sent)
            cpu0, t0 = _cpu_s(procs["node"].pid), time.perf_counter()
            stream(seconds)
            t1 = time.perf_counter()
            after = settled(diags, procs["node"])
            cpu1 = _cpu_s(procs["node"].pid)
            # the CPU is counted until the drain: a node behind the stream spends it there
            levels = [lv for ts, name, lv, _, _ in list(diags.history) if name.startswith("localisation")]
            alive = procs["node"].poll() is None
    finally:
        codes = {}
        for name, proc in procs.items():
            codes[name] = stop_process(proc, timeout=10)
    node_err = read_log(procs["node"])[1] if "node" in procs else ""
    # the consumer's cloud -> corrected pose latencies (every cloud of the run, the set-up's too)
    lat = np.asarray(json.loads(consumer_out.read_text())["latencies_ns"] if consumer_out.is_file() else [],
                     dtype=np.float64) * 1e-9
    delta = lambda key: int(float(after.get(key, 0))) - int(float(before.get(key, 0)))  # noqa: E731
    span = t1 - t0
    s_odom, s_lm = sent["odometry"] - sent0["odometry"], sent["landmarks"] - sent0["landmarks"]
    res = {
        "kind": kind, "seconds": seconds, "publish_s": span, "landmarks": LANDMARKS, "readings_per_cloud": READINGS,
        "state_dimension": 3 + 2 * LANDMARKS if mapping else 3,
        "landmarks_in_state_end": int(float(after.get("landmarks_mapped", 0))) if mapping else 0,
        "sent_odometry": s_odom, "sent_landmarks": s_lm,
        "received_odometry": delta("odometry_received"), "received_landmarks": delta("landmark_messages_received"),
        "offered_odometry_hz": s_odom / span, "offered_landmarks_hz": s_lm / span,
        "odometry_coalesced": delta("odometry_coalesced"), "dropped_too_late": delta("dropped_too_late"),
        "rejected": delta("rejected_total"), "accepted_readings": delta("landmarks_accepted"),
        "gated_readings": delta("landmarks_gated"), "map_full": delta("mapping.map_full"),
        "node_cpu_share": (cpu1 - cpu0) / span,
        "latency_samples": int(lat.size),
        "latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else float("nan"),
        "warn_statuses": sum(1 for lv in levels if lv == 1), "load_avg_1min_end": os.getloadavg()[0],
        "node_alive": alive, "node_exit": codes.get("node"), "logs": str(logs),
    }
    res["met"] = bool(alive and res["received_odometry"] == s_odom and res["received_landmarks"] == s_lm
                      and res["odometry_coalesced"] == 0 and res["dropped_too_late"] == 0 and res["rejected"] == 0
                      and res["accepted_readings"] == READINGS * s_lm
                      and (not mapping or res["landmarks_in_state_end"] == LANDMARKS))
    if not alive:
        res["node_stderr_tail"] = node_err[-1500:]
    return res


def table(rows: list) -> str:
    head = ("run", "state n", "odom sent/recv", "clouds sent/recv", "coalesced", "too late", "accepted/readings",
            "node CPU", "p50 ms", "p99 ms", "met")
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for r in rows:
        lines.append(" | ".join(str(v) for v in (
            r["kind"], r["state_dimension"], f"{r['sent_odometry']}/{r['received_odometry']}",
            f"{r['sent_landmarks']}/{r['received_landmarks']}", r["odometry_coalesced"], r["dropped_too_late"],
            f"{r['accepted_readings']}/{READINGS * r['sent_landmarks']}", f"{r['node_cpu_share']:.0%}",
            f"{r['latency_p50_ms']:.2f}", f"{r['latency_p99_ms']:.2f}", r["met"])))
    return "\n".join(lines)


def run(*, seconds: float = SECONDS, write_json: bool = True) -> dict:
    """Both runs (mapping, then the known map), the table printed, ``bench/results/node_mapping.json`` written."""
    results = {"python": platform.python_version(), "cores": os.cpu_count(),
               "load_avg_1min_start": os.getloadavg()[0], "odom_rate_hz": ODOM_RATE, "cloud_rate_hz": CLOUD_RATE,
               "runs": [measure(True, seconds), measure(False, seconds)]}
    results["met"] = results["runs"][0]["met"]
    print(f"node at {ODOM_RATE:g} Hz odometry + {CLOUD_RATE:g} Hz clouds of {READINGS} readings, {LANDMARKS} "
          f"landmarks ({seconds:g} s, load {results['load_avg_1min_start']:.1f}):")
    print(table(results["runs"]))
    print("target (mapping, 100 landmarks in the state, nothing lost or shed): "
          + ("met" if results["met"] else "NOT met"))
    if write_json:
        RESULTS_PATH.parent.mkdir(parents=True, exist_ok=True)
        RESULTS_PATH.write_text(json.dumps(results, indent=2) + "\n")
    return results


def main(argv: Optional[list] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=SECONDS, help=f"measured seconds per run ({SECONDS:g})")
    args = parser.parse_args(argv)
    return 0 if run(seconds=args.seconds)["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
