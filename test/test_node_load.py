"""The live node under an odometry flood: landmark readings are never the input that is shed.

A burst of 2000 odometry messages (stamps 0.5 ms apart: 1 s of a 2 kHz source) with a cloud at every 20th
stamp (100 clouds), published as fast as a process can, into the node in its own process, with each executor.
The node's odometry queue is 10 deep (``input_queue_depth``), so each run of 20 odometry overflows it (that
odometry is shed) while the clouds' queue (1000) holds all of them. Before the node took every waiting message in
stamp order, rclpy's EventsExecutor handed each cloud over only after the odometry had moved more than ``lag``
ahead, and most clouds were dropped as too late. Nothing here is timed: a slower machine takes longer, the
counters are the same.

Inputs are reliable (the node's ``input_qos: reliable``) so that the transport cannot lose a cloud. DDS does not
order samples across topics, though: on a loaded machine a cloud whose first delivery failed is repaired (re-sent)
only after later odometry, and is then too late through no fault of the node (5 of 100 in a CI run, 18 in a full
local run). So the burst waits for each cloud's acknowledgement before it publishes on: every cloud is in the
node's queue before any later odometry is sent, whatever the load. Fast DDS acknowledges on the writer's heartbeat,
every 3 s by default (300 s for 100 clouds), so the burst is published by a child process (:data:`_BURST`) whose
writers beat every 5 ms (a Fast DDS XML profile given to that process alone; the node keeps the defaults).
"""


from __future__ import annotations

import os
import time
from typing import Iterator

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("localisation.node")

from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from lie_estimation.io.clouds import landmark_cloud  # noqa: E402
from lie_estimation.io.messages import MessageTypes, odometry_message  # noqa: E402

from ros_player import (  # noqa: E402
    REPO,
    DiagnosticsCollector,
    RosSession,
    as_int,
    domain_id_for,
    node_command,
    read_log,
    ros_env,
    start_process,
    stop_process,
    wait_until,
    write_params,
)

DOMAIN = domain_id_for(__name__)
MAP = REPO / "bags" / "se2_circle_map.yaml"
N_ODOM, EVERY = 2000, 20
STEP_NS = 500_000
POINTS = 5
ODOM_QUEUE = 10  # the node's input_queue_depth here: a run of EVERY odometry overflows it

_HEARTBEAT_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="burst_writers" is_default_profile="true">
    <times><heartbeatPeriod><sec>0</sec><nanosec>5000000</nanosec></heartbeatPeriod></times>
  </data_writer>
</profiles>
"""

_BURST = """
import pickle, sys, time
import rclpy
from nav_msgs.msg import Odometry
from rclpy.duration import Duration
from sensor_msgs.msg import PointCloud2
from ros_player import reliable_qos
odom, clouds = pickle.loads(open(sys.argv[1], "rb").read())
rclpy.init()
node = rclpy.create_node("burst")
odom_pub = node.create_publisher(Odometry, "/odom", reliable_qos(len(odom)))
cloud_pub = node.create_publisher(PointCloud2, "/landmarks", reliable_qos(len(clouds)))
deadline = time.monotonic() + 60
while odom_pub.get_subscription_count() == 0 or cloud_pub.get_subscription_count() == 0:
    assert time.monotonic() < deadline, "the node's subscriptions were not matched in 60 s"
    time.sleep(0.02)
time.sleep(0.5)  # reliable matching both ways
k = 0
for i, data in enumerate(odom):
    odom_pub.publish(data)
    if k < len(clouds) and clouds[k][0] == i:
        cloud_pub.publish(clouds[k][1])
        assert cloud_pub.wait_for_all_acked(Duration(seconds=60)), f"cloud {k} not acknowledged in 60 s"
        k += 1
assert odom_pub.wait_for_all_acked(Duration(seconds=60))
print("published", len(odom), k, flush=True)
node.destroy_node()
rclpy.shutdown()
"""
DRAIN_TIMEOUT = 180.0  # generous: the machine may be loaded; the result does not depend on it


@pytest.fixture(scope="module")
def session() -> Iterator[RosSession]:
    with RosSession(DOMAIN, "load_test") as s:
        yield s


def _burst_messages() -> tuple[list, list]:
    """(odometry bytes, [(index, cloud bytes)]): zero twist from the identity, clouds of the 5 map landmarks
    nearest the origin at their map positions, so that every point is accepted."""
    from rclpy.serialization import serialize_message

    types = MessageTypes.rclpy()
    m = LandmarkMap.from_yaml(MAP)
    near = np.argsort(np.linalg.norm(m.positions, axis=1))[:POINTS]
    base = time.time_ns() - 30 * 1_000_000_000  # in the past: never a future stamp
    cov = np.diag([0.01, 0.01, 0.01, 0.001, 0.001, 0.001])
    odom, clouds = [], []
    for i in range(N_ODOM):
        stamp = base + (i + 1) * STEP_NS
        odom.append(serialize_message(odometry_message(stamp, np.zeros(6), cov, types=types)))
        if i % EVERY == EVERY - 1:
            clouds.append((i, serialize_message(landmark_cloud(m.ids[near], m.positions[near], sigma=0.05,
                                                               stamp_ns=stamp, types=types))))
    return odom, clouds


@pytest.mark.parametrize("executor", ["events", "single_threaded"])
def test_an_odometry_flood_sheds_odometry_never_landmark_readings(session, tmp_path, executor):
    import pickle
    import sys

    # global_localisation false: the identity start, every reading applied at once (none held to initialise)
    params = write_params(tmp_path / "params.yaml", mode="se2", landmark_map_file=str(MAP), executor=executor,
                          input_qos="reliable", diagnostics_period=0.2, publish_tf=False, global_localisation=False,
                          input_queue_depth=ODOM_QUEUE)
    node = session.node
    diags = DiagnosticsCollector(node)
    odom, clouds = _burst_messages()
    burst_file, xml = tmp_path / "burst.pkl", tmp_path / "heartbeat.xml"
    burst_file.write_bytes(pickle.dumps((odom, clouds)))
    xml.write_text(_HEARTBEAT_XML)
    proc = start_process(node_command(params), DOMAIN, tmp_path, f"node_{executor}")
    burst = None
    try:
        wait_until(lambda: diags.count() > 0, 60, what="the node", alive=proc)
        burst = start_process([sys.executable, "-c", _BURST, str(burst_file)], DOMAIN, tmp_path, "burst",
                              extra_env={"FASTRTPS_DEFAULT_PROFILES_FILE": str(xml), "PYTHONPATH": os.pathsep.join(
                                  (str(REPO / "test"), ros_env(DOMAIN)["PYTHONPATH"]))})
        wait_until(lambda: burst.poll() is not None, DRAIN_TIMEOUT, what="the burst")
        assert burst.returncode == 0, read_log(burst)[1][-2000:]

        def drained():
            latest = diags.latest("localisation")
            if latest is None:
                return None
            values = latest[3]
            return values if as_int(values, "landmark_messages_received") >= len(clouds) else None

        wait_until(drained, DRAIN_TIMEOUT, what="every cloud to reach the node", alive=proc)
        # the counters of a status produced after the node has processed what it took
        t = time.monotonic()
        wait_until(lambda: any(ts > t + 0.3 for ts, *_ in diags.history[-3:]), 30, what="a fresh status",
                   alive=proc)
        _, level, message, values = diags.latest("localisation")
    finally:
        stop_process(burst)
        code = stop_process(proc)
        node.destroy_subscription(diags.subscription)
    err = read_log(proc)[1]
    assert code == 0, err[-2000:]
    # start-up says when it loads the map, and how long that took (a large map takes a while)
    before, after = err.find("loading the landmark map"), err.find("landmark map: 30 landmarks from")
    assert 0 <= before < after, err[:2000]
    assert as_int(values, "landmark_messages_received") == len(clouds) == N_ODOM // EVERY
    assert as_int(values, "dropped_too_late") == 0, values
    assert as_int(values, "rejected_total") == 0, values
    assert as_int(values, "landmarks_accepted") == POINTS * len(clouds), values
    received = as_int(values, "odometry_received")
    assert 0 < received < N_ODOM  # the flood: odometry was shed
    assert as_int(values, "odometry_coalesced") < received
