"""lie_estimation.io.cdr (the hand-written CDR layouts, checked against rosbags' serialiser, ROS-free) and the
node's buffer of early landmark readings (nodes/early.py, ROS-free too)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from lie_estimation import SE3
from lie_estimation.filter.timeline import LandmarkEvent
from lie_estimation.io import messages as M
from lie_estimation.io.messages import MessageError

pytest.importorskip("rosbags")
from lie_estimation.io import bagio as B  # noqa: E402
from lie_estimation.io import cdr  # noqa: E402

STORE = B.typestore()
TWIST_COV = (np.diag(np.arange(1.0, 7.0)) + 0.01).reshape(36)
POSE = SE3(np.array([1.0, -2.0, 0.5, 0.1, 0.2, 0.3, np.sqrt(1 - 0.14)]))


def _early_module():
    """nodes/early.py by path: it needs no rclpy, so this test runs without ROS."""
    path = Path(__file__).resolve().parent.parent / "nodes" / "early.py"
    spec = importlib.util.spec_from_file_location("_early_under_test", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("frame", ["", "m", "map", "mapp", "a_much_longer_frame_id"])
@pytest.mark.parametrize("little_endian", [True, False])
def test_odometry_pose_matches_rosbags(frame, little_endian):
    msg = M.odometry_message(1_500_000_007, np.arange(6.0), np.eye(6), pose=POSE, frame_id=frame,
                             child_frame_id=frame + "x")
    data = bytes(STORE.serialize_cdr(msg, B.ODOMETRY, little_endian=little_endian))
    np.testing.assert_array_equal(cdr.odometry_pose_cdr(data), POSE.params)
    with pytest.raises(MessageError, match="bad_cdr"):
        cdr.odometry_pose_cdr(data[:60])


@pytest.mark.parametrize("frame", ["", "m", "map", "mapp", "odom_frame_x"])
def test_pose_stamped_matches_rosbags_and_refuses_big_endian(frame):
    msg = M.pose_stamped(POSE, 3_000_000_011, frame_id=frame)
    stamp, pose = cdr.pose_stamped_cdr(bytes(STORE.serialize_cdr(msg, B.POSE_STAMPED)))
    assert stamp == 3_000_000_011
    np.testing.assert_array_equal(pose, POSE.params)
    with pytest.raises(MessageError, match="not little-endian"):
        cdr.pose_stamped_cdr(bytes(STORE.serialize_cdr(msg, B.POSE_STAMPED, little_endian=False)))


@pytest.mark.parametrize("odometry", [False, True])
@pytest.mark.parametrize("frame", ["", "map", "mapp", "world_frame"])
def test_writer_bytes_are_the_messages_rosbags_reads(odometry, frame):
    w = cdr.CdrWriter(odometry, frame, "base_link" if odometry else None)
    cov = np.arange(36.0) * 0.5
    if odometry:
        w.set_twist(np.arange(6.0) + 1.0, TWIST_COV)
    data = w.pose(12 * 1_000_000_000 + 345, tuple(POSE.params.tolist()), cov)
    assert data[:4] == cdr.LITTLE_ENDIAN_HEADER
    msg = STORE.deserialize_cdr(data, B.ODOMETRY if odometry else B.POSE_WITH_COVARIANCE_STAMPED)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (12, 345, frame)
    p = msg.pose.pose
    got = [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y, p.orientation.z,
           p.orientation.w]
    np.testing.assert_array_equal(got, POSE.params)
    np.testing.assert_array_equal(msg.pose.covariance, cov)
    if odometry:
        assert msg.child_frame_id == "base_link"
        t = msg.twist.twist
        np.testing.assert_array_equal([t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z],
                                      np.arange(6.0) + 1.0)
        np.testing.assert_array_equal(msg.twist.covariance, TWIST_COV)
        # the twist read back by the decoder of the same layouts
        r = cdr.TwistDecoder(B.ODOMETRY)(data)
        np.testing.assert_array_equal(r.twist, np.arange(6.0) + 1.0)
        np.testing.assert_array_equal(r.covariance.reshape(36), TWIST_COV)
        assert r.stamp_ns == 12 * 1_000_000_000 + 345 and r.frame_id == "base_link"  # the twist's frame
    # refilled in place: a second message with another stamp is complete too
    again = STORE.deserialize_cdr(w.pose(7, tuple(POSE.params.tolist()), cov),
                                  B.ODOMETRY if odometry else B.POSE_WITH_COVARIANCE_STAMPED)
    assert (again.header.stamp.sec, again.header.stamp.nanosec) == (0, 7)


def test_bagio_reexports_the_cdr_decoders():
    assert B.TwistDecoder is cdr.TwistDecoder and B.decode_twist_cdr is cdr.decode_twist_cdr
    assert set(cdr.TWIST_OFFSETS) == {B.ODOMETRY, B.TWIST_WITH_COVARIANCE_STAMPED, B.TWIST_STAMPED}


def _reading(stamp):
    return LandmarkEvent(stamp, np.array([1]), np.zeros((1, 2)), np.eye(2)[None])


def test_early_readings_release_in_the_order_the_node_feeds_them():
    early = _early_module().EarlyReadings(limit=3)
    assert len(early) == 0 and not early
    for stamp in (30, 10, 20):
        assert early.hold(_reading(stamp)) is False
    assert early.hold(_reading(10)) is True  # over the limit: the oldest (30) went
    assert [e.stamp_ns for e in early.take_before(20)] == [10, 10]  # stamp order
    assert [e.stamp_ns for e in early.take_at(20)] == [20]
    assert len(early) == 0
    for stamp in (50, 40, 60, 40):
        early.hold(_reading(stamp))
    assert [e.stamp_ns for e in early.take_older_than(55)] == [40, 40]  # 50 was dropped over the limit
    assert early.take_at(41) == [] and early.take_before(60) == [] and len(early) == 1
    assert early.clear() == 1 and len(early) == 0 and early.clear() == 0
