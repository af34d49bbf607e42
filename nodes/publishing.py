"""Publishing: estimates to ``~/pose`` and ``~/odometry`` (straight into CDR bytes), the timed publication
(``publish_rate``), and TF map->odom from the odometry messages' poses (REP-105).

:class:`Publishing` is a part of :class:`localisation.behaviour.Localisation` (it uses the state that class
configures: ``config``, the publishers, the writers); :class:`RosCdrWriter` is :class:`lie_estimation.io.cdr.CdrWriter`
checked against rclpy's serialisation.
"""

from __future__ import annotations

import bisect
import math
from typing import Any, Optional

import numpy as np
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message

from lie_estimation.filter.factory import make_eskf
from lie_estimation.io.cdr import CdrWriter
from lie_estimation.io.messages import header_message
from lie_estimation.lie.covariance import to_ros_covariance
from lie_estimation.lie.se2 import SE2
from lie_estimation.lie.se3 import SE3

__all__ = ["RosCdrWriter", "Publishing", "pose7_of", "se3_of", "map_to_odom"]


class RosCdrWriter(CdrWriter):
    """:class:`CdrWriter` for an rclpy message class (PoseWithCovarianceStamped or Odometry), checked at
    construction against rclpy's own serialisation of a filled message, so that the bytes are exactly what
    ``publish(message)`` would send (up to the padding, which is zero here)."""

    def __init__(self, cls: type, frame_id: str, child_frame_id: Optional[str] = None) -> None:
        super().__init__(cls is Odometry, frame_id, child_frame_id)
        # check against rclpy with distinct values everywhere
        msg = cls()
        msg.header.frame_id = frame_id
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1234, 5678
        if cls is Odometry:
            msg.child_frame_id = child_frame_id or ""
            msg.twist.twist.linear.x, msg.twist.twist.angular.z = 0.5, -0.25
            msg.twist.covariance = np.arange(36, dtype=np.float64) + 100.0
            self.set_twist(np.array([0.5, 0.0, 0.0, 0.0, 0.0, -0.25]), np.arange(36.0) + 100.0)
        p = msg.pose.pose
        p.position.x, p.position.y, p.position.z = 1.0, 2.0, 3.0
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = 0.1, 0.2, 0.3, 0.9
        msg.pose.covariance = np.arange(36, dtype=np.float64)
        mine = self.pose(1234 * 1_000_000_000 + 5678, (1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.9), np.arange(36.0))
        # (the serialiser leaves padding bytes uninitialised, so equal messages, not equal bytes, are required)
        if len(mine) != len(serialize_message(msg)) or deserialize_message(mine, cls) != msg:  # pragma: no cover
            raise RuntimeError(f"the CDR layout of {cls.__name__} is not the expected one")


def se3_of(X: Any) -> SE3:
    """The estimate as an SE3 (an SE2 pose lies in the plane z = 0)."""
    return X if isinstance(X, SE3) else SE3(np.array(pose7_of(X)))


def pose7_of(X: Any) -> tuple:
    """(x, y, z, qx, qy, qz, qw) of an SE2 (in the plane z = 0, yaw-only quaternion) or SE3 estimate."""
    if isinstance(X, SE2):
        x, y, c, s = X.params.tolist()
        half = 0.5 * math.atan2(s, c)
        return x, y, 0.0, 0.0, 0.0, math.sin(half), math.cos(half)
    return tuple(X.params.tolist())


def map_to_odom(map_T_base: Any, odom_T_base: SE3) -> SE3:
    """REP-105's map->odom transform: X̂_map_base · (odom_T_base)⁻¹, both poses at the same stamp."""
    return se3_of(map_T_base) @ odom_T_base.inverse()


class Publishing:
    """Estimates out: to the pose and odometry topics, on the publish timer, and as TF map->odom."""

    def _emit(self, out: list) -> None:
        nis = self._nis
        for e in out:
            if not e.revised:
                for c in e.corrections:
                    if c.accepted:
                        nis[0] += c.d2
                        nis[1] += 1
                        nis[2] += c.dof
        latest = out[-1]
        self._latest = latest
        if self.config.publish_rate > 0:
            return
        if self.config.publish_revisions:
            chosen = out
        else:
            last = self._last_published
            chosen = [e for e in out if not e.revised and (last is None or e.stamp_ns >= last)]
            if latest.revised and (not chosen or chosen[-1] is not latest):
                chosen.append(latest)
        for e in chosen:
            self._publish(e.stamp_ns, e.X, e.P)

    def _publish(self, stamp_ns: int, X: Any, P: Any, tf_stamp: Optional[int] = None) -> None:
        # Serialised straight into CDR templates (see RosCdrWriter): building nested rclpy messages costs more than
        # the filter update itself, and the node must keep up with a bare node's message rate (make bench).
        # A topic nobody subscribes to is skipped (a volatile topic loses nothing by it).
        if self._imu_model is not None:  # an IMU state (localisation.imu): its pose part, and its own twist
            if self._pub_odom.get_subscription_count() > 0:
                self._last_twist = self._imu_twist(X, P) or self._last_twist
            X, P = self._imu_pose_part(X, P)
        pose_wanted = self._pub_pose.get_subscription_count() > 0
        odom_wanted = self._pub_odom.get_subscription_count() > 0
        if pose_wanted or odom_wanted:
            pose7 = pose7_of(X)
            cov = self._ros_covariance(X, P)
            if pose_wanted:
                self._pub_pose.publish(self._pose_writer.pose(stamp_ns, pose7, cov))
            if odom_wanted:
                if self._last_twist is not None and self._last_twist[0] is not self._odom_twist_source:
                    tw, tcov = self._last_twist
                    self._odom_twist_source = tw
                    self._odom_writer.set_twist(tw, tcov)
                self._pub_odom.publish(self._odom_writer.pose(stamp_ns, pose7, cov))
        self._last_published = stamp_ns
        self.published += 1
        self._window["published"] += 1
        if self.tf_broadcaster is not None:
            self._broadcast_tf(stamp_ns if tf_stamp is None else tf_stamp, X)

    def _ros_covariance(self, X: Any, P: Any) -> np.ndarray:
        """The ROS 36-entry covariance of (X, P) (``covariance.to_ros_covariance``; SE2 written out on floats)."""
        pv = self.config.planar_variance
        if not isinstance(X, SE2):
            return np.ascontiguousarray(to_ros_covariance(X, P, pv).reshape(36))
        _, _, c, s = X.params.tolist()
        (a, b, e), (_, d, f), (_, _, g) = np.asarray(P, dtype=np.float64).tolist()
        # C = J P Jᵀ with J = diag(R, 1) on rows/columns (x, y, rot_z); P rows (ρx, ρy, θ)
        xx = c * c * a - 2 * c * s * b + s * s * d
        yy = s * s * a + 2 * c * s * b + c * c * d
        xy = c * s * (a - d) + (c * c - s * s) * b
        xt = c * e - s * f
        yt = s * e + c * f
        out = self._cov_buffer
        out[0], out[1], out[5], out[6], out[7], out[11], out[30], out[31], out[35] = xx, xy, xt, xy, yy, yt, xt, yt, g
        out[14] = out[21] = out[28] = pv
        return out

    def _on_publish_timer(self) -> None:
        try:
            latest = self._latest
            if not (self.active and self.enabled) or latest is None or self._waiting:
                return
            now = self.node.get_clock().now().nanoseconds
            dt = (now - latest.stamp_ns) * 1e-9
            if dt > self.config.max_extrapolation:
                self.ignored["stale_estimate"] += 1
                self._warn("stale", f"no estimate for {dt:.2f} s (> max_extrapolation): not publishing")
                return
            X, P = latest.X, latest.P
            twist, model = self._last_twist, {}
            if self._imu_model is not None:  # the IMU model with its newest input (localisation.imu)
                twist, model = self._imu_input, {"process_model": self.timeline.eskf.process_model}
            if dt > 0 and twist is not None:
                # A scratch filter: the prediction to now must not change the real one's state.
                scratch = make_eskf(X, P, gate_probability=None, **model)
                scratch.predict_twist(twist[0], twist[1], dt, noise=self.config.noise, interval=dt)
                X, P = scratch.X, scratch.P
            self._publish(max(now, latest.stamp_ns), X, P, tf_stamp=latest.stamp_ns)
        except Exception as err:  # pragma: no cover - defensive
            self.rejections["exception"] += 1
            self._warn("timer", f"error in the publish timer: {type(err).__name__}: {err}")

    def _store_odom_pose(self, stamp_ns: int, pose7: tuple) -> None:
        entry = (stamp_ns, pose7)
        stamps = self._odom_pose_stamps
        if not stamps or stamp_ns > stamps[-1]:
            stamps.append(stamp_ns)
            self._odom_poses.append(entry)
        else:
            i = bisect.bisect_left(stamps, stamp_ns)
            if i < len(stamps) and stamps[i] == stamp_ns:
                self._odom_poses[i] = entry
            else:
                stamps.insert(i, stamp_ns)
                self._odom_poses.insert(i, entry)
        cutoff = stamps[-1] - self._odom_keep_ns
        if stamps[0] < cutoff:
            k = bisect.bisect_left(stamps, cutoff)
            del stamps[:k]
            del self._odom_poses[:k]

    def odom_pose_at(self, stamp_ns: int) -> Optional[SE3]:
        """odom_T_base at ``stamp_ns`` from the odometry messages' poses (interpolated between two), or None."""
        stamps = self._odom_pose_stamps
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return SE3(np.array(self._odom_poses[i][1]))
        if i == 0 or i == len(stamps):
            return None
        (t0, a), (t1, b) = self._odom_poses[i - 1], self._odom_poses[i]
        A, B = SE3(np.array(a)), SE3(np.array(b))
        return A.interpolate(B, (stamp_ns - t0) / (t1 - t0))

    def _broadcast_tf(self, stamp_ns: int, X: Any) -> None:
        try:
            odom_T_base = self.odom_pose_at(stamp_ns)
        except ValueError:  # the odometry message carried an invalid pose (its twist was fine)
            self.rejections["bad_odom_pose"] += 1
            return
        if odom_T_base is None:
            return
        T = map_to_odom(X, odom_T_base)
        x, y, z, qx, qy, qz, qw = T.params.tolist()
        msg = TransformStamped()
        msg.header = header_message(stamp_ns, self.config.map_frame, types=self._types)
        msg.child_frame_id = self.config.odom_frame
        msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = x, y, z
        r = msg.transform.rotation
        r.x, r.y, r.z, r.w = qx, qy, qz, qw
        self.tf_broadcaster.sendTransform(msg)
