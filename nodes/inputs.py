"""Inputs: the sensor subscriptions' callback (odometry and landmark clouds, raw CDR bytes), their decoding into
Timeline events, and the order in which the events reach the Timeline.

:class:`InputHandling` is a part of :class:`localisation.behaviour.Localisation` (it uses the state that class
configures: ``config``, ``timeline``, the counters, the decoders).
"""

from __future__ import annotations

import bisect
from typing import Any, Callable

import numpy as np
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2

from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent, coalesce_odometry
from lie_estimation.io.cdr import odometry_pose_cdr
from lie_estimation.io.clouds import field_set_decoder, field_set_of
from lie_estimation.io.messages import MessageError

from .imu import ImuSample

__all__ = ["HELD_LIMIT", "TAKE_LIMIT", "InputHandling", "deserialize"]

HELD_LIMIT = 100_000
"""Inputs held while waiting for ``initial_pose_from_topic`` or for odometry (beyond it the oldest are dropped
and counted as ``held_overflow``)."""

TAKE_LIMIT = 10_000
"""Most messages taken from one input subscription per drain (see ``InputHandling._on_input``)."""


def deserialize(data: bytes, cls: type) -> Any:
    """CDR bytes -> message; the subscriptions take raw bytes so that undecodable data is counted here instead
    of raising inside the executor (which would stop the node)."""
    try:
        return deserialize_message(data, cls)
    except Exception as err:
        raise MessageError("bad_cdr", f"cannot deserialise {cls.__name__}: {type(err).__name__}: {err}") from None


class InputHandling:
    """Messages in: guarded callbacks, decoding, stamp order, the early-reading buffer, time jumps."""

    def _guard(self, what: str, handler: Callable, msg: Any) -> Any:
        """Run one callback and return its result (None on failure); a failure is counted by reason and logged
        (throttled), never raised: the node and its state survive any message."""
        try:
            self.received[what] += 1
            if not self.active:
                self.ignored["inactive"] += 1
                return None
            if not self.enabled and what in ("odometry", "landmarks", "imu"):
                self.ignored["disabled"] += 1
                return None
            self._window[what] += 1
            return handler(msg)
        except MessageError as err:
            self.rejections[err.reason] += 1
            self.rejections[f"{what}_total"] += 1
            self._window[("rejected", what, err.reason)] += 1
            if err.reason == "no_covariance":
                self._warn_no_covariance()
            else:
                self._warn(f"{what}:{err.reason}", f"rejected a {what} message: {err}")
        except Exception as err:  # a bug or an input nothing anticipated: keep running, keep the state
            self.rejections["exception"] += 1
            self.rejections[f"{what}_total"] += 1
            self._window[("rejected", what, "exception")] += 1
            self._warn(f"{what}:exception", f"error handling a {what} message: {type(err).__name__}: {err}")

    def _warn_no_covariance(self) -> None:
        """One warning per configuration: a driver that never fills in its covariance would otherwise repeat it
        forever; /diagnostics keeps reporting the rejections (rejected.no_covariance, and the status message)."""
        if self._no_covariance_warned:
            return
        self._no_covariance_warned = True
        self.node.get_logger().warning(
            f"odometry on {self.config.odom_topic} has no twist covariance (all zero, as many drivers send, or -1): "
            "every such message is rejected and no pose is published. Set the parameter twist_covariance to 6 "
            "variances (vx vy vz wx wy wz), e.g. twist_covariance: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]. "
            "(This warning is given once; /diagnostics counts rejected.no_covariance.)")

    def _check_stamp(self, stamp_ns: int) -> None:
        """A stamp must be positive and, with ``max_future_stamp``, not further than that after both the node's
        clock and the newest stamp that passed this check.

        Why both: with use_sim_time the clock moves only when the /clock callback runs, and a drain of the
        waiting inputs (``_on_input``) takes messages published after the last /clock it saw. A node behind a
        bag played fast (1 s of bag time is 50 ms at 20x) would reject sound inputs as from the future, and lose
        the motion of the odometry it drops. A stamp far ahead of everything seen is still rejected. Clock
        jumping back (a bag played again) forgets the newest stamp."""
        if stamp_ns <= 0:
            raise MessageError("bad_stamp", f"stamp {stamp_ns} ns is zero or negative")
        if self._max_future_ns:
            now = self._now_ns()
            if now < self._clock_seen_ns:
                self._newest_stamp_ns = 0
            self._clock_seen_ns = now
            ref = max(now, self._newest_stamp_ns)
            if now > 0 and stamp_ns > ref + self._max_future_ns:
                raise MessageError(
                    "future_stamp", f"stamped {(stamp_ns - now) * 1e-9:.3f} s after the node's clock"
                    + (f" and {(stamp_ns - ref) * 1e-9:.3f} s after the newest input" if ref > now else ""))
            if stamp_ns > self._newest_stamp_ns:
                self._newest_stamp_ns = stamp_ns

    def _on_input(self, what: str, data: bytes) -> None:
        """The callback of both sensor subscriptions: this message, then every message waiting on the odometry
        subscription and then on the landmark one, processed in stamp order (odometry first at equal stamps).

        Why: an executor hands over one message per "ready" event in the order the events came, and rclpy's
        EventsExecutor queues one event per message *received*, while each event takes the *oldest message
        still held*. Once the node is behind, the odometry history (keep-last) has dropped the messages whose
        events are still queued, so each odometry event takes a fresh message, whereas a landmark event, queued
        behind thousands of odometry events, takes its reading only when the newest odometry is already more than
        ``lag`` ahead: 73-80 % of the readings were dropped as too late at 2 kHz + 100 Hz. Taking everything
        that waits, odometry before landmarks, makes the order independent of the executor: a reading left in
        its queue was published after every odometry taken, so it can never be too late (for a publisher in
        stamp order). The queued events left behind then find nothing to take, which costs microseconds.

        When more than ``coalesce_odometry_after`` odometry messages waited (the node is behind), runs of
        consecutive odometry are merged into one prediction (:func:`coalesce_odometry`, counted as
        ``odometry_coalesced``): odometry is shed, never a landmark correction.
        """
        batch = self._batch
        if self._draining:  # not reached with rclpy's executors (a callback never runs inside another)
            batch.append((what, data))
            return
        self._draining = True
        try:
            batch.append((what, data))
            self._take_waiting(self._odom_sub, "odometry", batch)
            imu = self._imu_sub is not None  # an IMU (localisation.imu): taken after the odometry, before landmarks
            if imu:
                self._take_waiting(self._imu_sub, "imu", batch)
            self._take_waiting(self._landmark_sub, "landmarks", batch)
            decode = {"odometry": self._on_odometry if self._imu_model != "imu" else self._imu_odometry_pose,
                      "landmarks": self._on_landmarks, "imu": self._on_imu}
            events = [e for e in (self._guard(w, decode[w], d) for w, d in batch) if e is not None]
            batch.clear()
            if len(events) > 1:  # at equal stamps odometry, then IMU, then landmarks; stable: arrival order after
                events.sort(key=lambda e: (e.stamp_ns, type(e) is LandmarkEvent, type(e) is ImuSample))
                n_odom = sum(1 for e in events if type(e) is OdometryEvent)
                if self._coalesce_after and n_odom > self._coalesce_after:
                    events, merged = coalesce_odometry(events, self._last_odom_stamp, self._noise)
                    if merged:
                        self.ignored["odometry_coalesced"] += merged
                        self._window["odometry_coalesced"] += merged
            if imu:  # the IMU's readings drive the prediction, the odometry is not one of its own (localisation.imu)
                events = [e for event in events for e in self._imu_route(event)]
            for event in events:
                what = "odometry" if type(event) is OdometryEvent else "landmarks"
                try:
                    self._process(event)
                except Exception as err:  # as _guard: keep running, keep the state
                    self.rejections["exception"] += 1
                    self.rejections[f"{what}_total"] += 1
                    self._window[("rejected", what, "exception")] += 1
                    self._warn(f"{what}:exception", f"error handling a {what} message: {type(err).__name__}: {err}")
        finally:
            batch.clear()
            self._draining = False

    def _on_lost(self, what: str, info: Any) -> None:
        """The middleware's "message lost" event (samples that never reached the subscription's queue)."""
        try:
            n = int(info.total_count_change)
            self.ignored[f"{what}_lost"] += n
            self._warn(f"{what}:lost", f"{n} {what} message(s) lost before reaching the node (middleware)")
        except Exception:  # pragma: no cover - defensive
            pass

    @staticmethod
    def _take_waiting(sub: Any, what: str, out: list) -> None:
        """Append (what, raw bytes) of the messages waiting on ``sub`` (at most TAKE_LIMIT)."""
        try:
            with sub.handle:
                take, cls = sub.handle.take_message, sub.msg_type
                for _ in range(TAKE_LIMIT):
                    m = take(cls, True)
                    if m is None:
                        return
                    out.append((what, m[0]))
        except Exception:  # a subscription destroyed under us (cleanup): nothing more to take
            return

    def _on_odometry(self, data: bytes) -> OdometryEvent:
        r = self._decode_twist(data)
        cov = r.covariance
        if cov is None:
            raise MessageError("no_covariance", "odometry twist without covariance (set twist_covariance)")
        self._check_stamp(r.stamp_ns)
        if self._floor is not None:
            # as replay.read_bag: the decoder reuses one read-only array while the bytes repeat, floor it once
            if cov is not self._floored[0]:
                c = np.array(cov)
                c[np.diag_indices(6)] = np.maximum(np.diag(c), self._floor)
                c.setflags(write=False)
                self._floored = (cov, c)
            cov = self._floored[1]
        if self.tf_broadcaster is not None and self._odom_cls is Odometry:
            self._store_odom_pose(r.stamp_ns, odometry_pose_cdr(data))
        if self._last_twist_stamp is None or r.stamp_ns >= self._last_twist_stamp:
            self._last_twist = (r.twist, cov)
            self._last_twist_stamp = r.stamp_ns
        return OdometryEvent(r.stamp_ns, r.twist, cov)

    def _on_landmarks(self, data: bytes) -> LandmarkEvent:
        msg = deserialize(data, PointCloud2)
        kind = field_set_of(msg)
        if kind != self._cloud_kind:
            raise MessageError("wrong_cloud_kind", f"a {kind} cloud, but landmark_model is {self._cloud_kind}")
        lm = field_set_decoder(kind)(msg, self._dim)
        if self._body_frames is not None and lm.frame_id not in self._body_frames:
            raise MessageError(
                "wrong_frame", f"cloud in frame {lm.frame_id!r}, not {self.config.base_link_frame!r}: set "
                "sensor_extrinsic (the base_link -> sensor pose)")
        self._check_stamp(lm.stamp_ns)
        return LandmarkEvent(lm.stamp_ns, lm.ids, lm.points, lm.covariances)

    def _process(self, event: Any) -> None:
        if self._waiting:
            if len(self._held) >= HELD_LIMIT:
                self._held.popleft()
                self.rejections["held_overflow"] += 1
            self._held.append(event)
            return
        # A landmark reading stamped after the newest odometry waits (self._early, see localisation.early) for the
        # odometry that covers it, and goes to the Timeline just before that odometry: the order a bag's log has.
        stamp = event.stamp_ns
        last = self._last_odom_stamp
        if type(event) is LandmarkEvent:
            if last is not None and stamp > last:
                if self._early.hold(event):
                    self.rejections["held_overflow"] += 1
                self._release_stale(stamp)
                return
            self._feed(event)
            return
        if self._early and (last is None or stamp > last):
            for e in self._early.take_before(stamp):
                self._feed(e)
        if self._feed(event):
            self._last_odom_stamp = stamp
        elif last is None or stamp > last:
            self._last_odom_stamp = stamp
        if self._early:
            for e in self._early.take_at(stamp):
                self._feed(e)

    def _release_stale(self, newest: int) -> None:
        """Readings that waited longer than the lag for odometry: applied with the last twist held (as the
        Timeline does when odometry stops)."""
        stale = self._early.take_older_than(newest - self.timeline.lag_ns)
        if stale:
            for e in stale:
                self._feed(e)
            out = self.timeline.flush()
            if out:
                self._emit(out)

    def _feed(self, event: Any) -> bool:
        """Give one event to the Timeline and publish what it produced; True if it reset the filter."""
        tl = self.timeline
        resets = tl.stats.resets
        out = tl.add(event)
        if self._auto:
            self._watch_status()
        jumped = tl.stats.resets != resets
        if jumped:
            self._time_jumped(event.stamp_ns)
        if out:
            self._emit(out)
        return jumped

    def _time_jumped(self, stamp_ns: int) -> None:
        if self._early:  # readings from before the jump: their stamps are in the new timeline's future
            self.ignored["dropped_at_reset"] += self._early.clear()
        self._last_published = None
        self._last_twist_stamp = None
        keep = bisect.bisect_right(self._odom_pose_stamps, stamp_ns)
        del self._odom_poses[keep:]
        del self._odom_pose_stamps[keep:]
        # the Timeline has logged the jump (through _ForwardToRos) and counted it
