"""The node's IMU input (``imu_model``, issue 17): sensor_msgs/Imu on ``imu_topic`` as prediction events, in stamp
order with the odometry and the landmark readings, and the pose part of the IMU state for the outputs.

The rules are replay's (:mod:`lie_estimation.pipelines.imu_inputs`, docs/eskf.md "IMU"), applied message by
message in arrival order (replay's log order): a malformed or non-finite message is rejected (``malformed_imu``),
so is a reading not stamped after the previous accepted one (``imu_out_of_order``) and a saturated one
(``imu_saturated``); a gap longer than ``imu_max_gap`` is counted (``imu_gaps``) and predicted over with the
reading's covariance inflated by (gap / imu_max_gap)² (the densities' per-reading covariance at the median recent
interval when the message has none). The message's conventions: covariance −1 in element 0 or all zero leaves the
noise to the model's densities. The orientation is used with ``imu_orientation_reference: roll_pitch`` (its roll and
pitch, an absolute measurement applied at the message's stamp: ``filter/imu_orientation.py``, replay's rule, every
outcome counted as replay counts it); otherwise the messages that carry one are counted
(``imu_orientation_ignored``), never used silently.

* ``imu`` (se3): each accepted reading is one prediction (the odometry is not used by the filter, nor its
  covariance checked; its poses still give TF map->odom). The state is Bundle(SE23, b_g, b_a): the outputs carry
  its pose and the (ρ, θ) block of its covariance, and ``~/odometry``'s twist is the state's: body velocity Rᵀv
  and the gyro's rate minus its bias.
* ``gyro_odometry`` (se2): each reading's ω_z with the newest odometry at or before its stamp is one prediction
  (replay's pairing). A reading waits for an odometry message stamped at or after it (whatever the arrival order
  of the two topics), at most ``lag`` seconds (then it takes the newest wheel speed); readings before the first
  odometry are counted (``imu_before_odometry``) and dropped.

``~/set_pose`` (and ``initial_pose_from_topic``) replace the pose and its covariance and keep the rest of the state:
the body-frame velocity and the biases with their covariance (the IMU's properties, unchanged by where the robot
is); ``~/reset`` starts everything again from the configured priors (velocity at rest, biases at zero).

``imu_static_alignment`` (``imu``): the inputs of the first second of IMU readings are held, the filter is rebuilt
from replay's static alignment of those readings (roll, pitch and gyro bias when at rest: ``pipelines.imu_inputs.
alignment_of``), and the held inputs are then processed from the start, as replay does; ``~/reset`` keeps that
alignment as the initial state.

Readings missing between those received are estimated from the stamps (``imu_missing``: each interval longer than
1.5 × the median recent interval counts its rounded ratio − 1): what the driver, the transport or a full keep-last
queue (which DDS does not report) lost.

A stamp more than :data:`CLOCK_JUMP` seconds before the previous reading is a clock jump (a restarted simulator, a
looping bag), not an out-of-order reading: it is accepted, and the filter resets on it as on odometry. The first
IMU stamp more than ``CLOCK_OFFSET_LIMIT`` from the first stamp of the other inputs is reported once
(``imu_clock_offset_s``): the IMU is probably stamped in another clock.
"""

from __future__ import annotations

import collections
from typing import Any, NamedTuple, Optional

import numpy as np
from nav_msgs.msg import Odometry

from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent, Timeline
from lie_estimation.io.cdr import odometry_pose_cdr
from lie_estimation.io.imu_cdr import decode_imu_cdr
from lie_estimation.io.messages import MessageError
from lie_estimation.lie.bundle import Bundle
from lie_estimation.lie.se2 import SE2
from lie_estimation.lie.se23 import SE23
from lie_estimation.lie.se3 import SE3
from lie_estimation.filter.imu import StaticAlignment
from lie_estimation.filter.imu_orientation import ImuTwist, OrientationTimeline, orientation_model, orientation_timeline
from lie_estimation.pipelines.imu_inputs import (CLOCK_OFFSET_LIMIT, ORIENTATION_COUNTS, alignment_of,
                                                 reading_covariance)

__all__ = ["ImuSample", "ImuInput", "ImuState", "CLOCK_JUMP", "IMU_POSE_INDEX", "ALIGNMENT_WINDOW",
           "ALIGNMENT_READINGS"]

ALIGNMENT_WINDOW = 1.0
"""Seconds of IMU readings held for ``imu_static_alignment`` (static_alignment's window)."""

ALIGNMENT_READINGS = 2000
"""At most this many readings are held for it (replay aligns on the first 2000 IMU events)."""

CLOCK_JUMP = 1.0
"""Seconds backwards beyond which an IMU stamp is a clock jump rather than an out-of-order reading."""

IMU_POSE_INDEX = np.array([0, 1, 2, 6, 7, 8])
"""The (ρ, θ) rows of the SE23 tangent (ρ, ν, θ): the pose block of the ``imu`` state's covariance."""

_POSE_ROWS = IMU_POSE_INDEX[:, None]
_ZERO6 = np.zeros((6, 6))
_ZERO6.setflags(write=False)


class ImuSample(NamedTuple):
    """An accepted IMU reading: (a, ω) in the reading's order and its 6x6 covariance (zeros: the densities)."""

    stamp_ns: int
    reading: np.ndarray
    covariance: np.ndarray


class ImuState:
    """The IMU state's side of :class:`ImuInput`: its pose part for the outputs, its twist, and the state a pose set
    from outside starts (module docstring)."""

    def _imu_pose_part(self, X: Any, P: Any) -> tuple:
        """(pose, its covariance) of an IMU state (SE3 and the (ρ, θ) block; SE2 and its 3x3 block); a pose is
        returned as it is."""
        if not isinstance(X, Bundle):
            return X, P
        # on the parameters (block 0 first): building the blocks as group values costs more than the publication
        P = np.asarray(P)
        if X.types[0] is SE23:  # SE23 parameters (x, y, z, qx, qy, qz, qw, v): the pose is the first 7
            return SE3._wrap(np.array(X.params[:7])), P[_POSE_ROWS, IMU_POSE_INDEX]
        return SE2._wrap(np.array(X.params[:4])), P[:3, :3]

    def _imu_twist(self, X: Any, P: Any) -> Optional[tuple]:
        """~/odometry's twist from the state, (twist (6,), covariance (36,)). ``imu``: linear the body velocity
        b = Rᵀv (first order: δb = δν + [b]× δθ for the right error), angular the newest gyro rate in base_link
        minus the bias estimate, with the bias variance plus the reading's. ``gyro_odometry``: the newest wheel
        speed and the gyro's yaw rate minus the bias (variance: the bias's plus the density's per reading)."""
        if self._imu_input is None or not isinstance(X, Bundle):
            return None
        if self._imu_model == "gyro_odometry":  # the wheel speed, the gyro's rate minus the bias estimate
            tw, cov = self._imu_input
            P = np.asarray(P)
            out = np.array(tw, dtype=np.float64)
            out[5] -= float(X.params[4])
            C = np.array(cov, dtype=np.float64).reshape(6, 6)
            C[5, :], C[:, 5] = 0.0, 0.0
            C[5, 5] = P[3, 3] + float(self.timeline.eskf.process_model.gyro_noise_density) ** 2 / self._imu_dt()
            return out, C.reshape(36)
        E, bg, ba = X.elements
        R = E.rotation.matrix()
        b = R.T @ E.velocity
        P = np.asarray(P)
        J = np.zeros((3, 15))
        J[:, 3:6] = np.eye(3)
        J[:, 6:9] = np.array([[0.0, -b[2], b[1]], [b[2], 0.0, -b[0]], [-b[1], b[0], 0.0]])
        reading, cov = self._imu_input
        model = self.timeline.eskf.process_model
        w = model.body_inputs(np.asarray(reading, dtype=np.float64), bg.params, ba.params)[0]
        Rbi = model.extrinsic.rotation.matrix()
        S = np.asarray(cov, dtype=np.float64)[3:, 3:]
        if not S.any():
            S = np.diag(model.gyro_noise_density ** 2 / self._imu_dt())
        C = np.zeros((6, 6))
        C[:3, :3] = J @ P @ J.T
        C[3:, 3:] = Rbi @ (P[9:12, 9:12] + S) @ Rbi.T
        return np.concatenate([b, w]), C.reshape(36)

    def _imu_split(self, X0: Any, P0: Any, start_auto: bool) -> tuple:
        """(pose, its covariance, full state (X, P) to start from or None) for ``_build_filter``: a full IMU state
        is kept as it is (re-enabling); a pose set from outside keeps the current velocity and biases (module
        docstring); a reset (``start_auto``) or the first filter starts from the priors."""
        if self._imu_model is None:
            return X0, P0, None
        if isinstance(X0, Bundle):
            pose, P = self._imu_pose_part(X0, P0)
            return pose, P, (X0, np.asarray(P0))
        if start_auto or self.timeline is None:
            return X0, P0, None
        X, P = self.timeline.eskf.X, np.asarray(self.timeline.eskf.P)
        Pp = np.asarray(P0, dtype=np.float64)
        if self._imu_model == "imu":
            E, bg, ba = X.elements
            T = X0 if isinstance(X0, SE3) else SE3(np.asarray(X0.params, dtype=np.float64))
            R_new = T.rotation
            v = R_new.matrix() @ (E.rotation.matrix().T @ E.velocity)  # the body-frame velocity kept
            full = Bundle(SE23.from_parts(R_new, T.translation, v), bg, ba)
            Pn = np.zeros((15, 15))
            keep = np.r_[3:6, 9:15]
            Pn[np.ix_(keep, keep)] = P[np.ix_(keep, keep)]
            Pn[np.ix_(IMU_POSE_INDEX, IMU_POSE_INDEX)] = Pp
            return X0, Pp, (full, Pn)
        b = X.elements[1]
        Pn = np.zeros((4, 4))
        Pn[:3, :3], Pn[3, 3] = Pp, P[3, 3]
        return X0, Pp, (Bundle(X0 if isinstance(X0, SE2) else SE2(X0.params), b), Pn)

    def _imu_restart(self, timeline: Timeline, full: tuple) -> Timeline:
        """``timeline`` (just built by make_filter from the pose) restarted from the full state ``full``."""
        eskf = timeline.eskf
        eskf.reset(*full)
        rp = self.config.replay_params
        out = Timeline(eskf, timeline.landmark_map, lag=rp.lag, noise=rp.noise, callback=timeline.callback)
        if isinstance(timeline, OrientationTimeline):  # the roll/pitch reference's kind (filter/imu_orientation.py)
            out = orientation_timeline(out, timeline.orientation_model)
        return out


class ImuInput(ImuState):
    """A part of :class:`localisation.behaviour.Localisation`: the IMU subscription's decoding and rules, the events
    it gives the Timeline, and the pose part of the IMU state (module docstring)."""

    _imu_model: Optional[str] = None  # no IMU model: none of this is used
    _imu_sub: Any = None
    _imu_alignment: Optional[StaticAlignment] = None  # imu_static_alignment's result, once known

    def _configure_imu(self, cfg: Any) -> None:
        """The IMU's state of one configuration (``self._imu_model`` None: no IMU, nothing else is used)."""
        rp = cfg.replay_params
        self._imu_model = rp.imu_model
        self._imu_sub = None
        self._imu_params = rp
        self._imu_last_stamp: Optional[int] = None
        self._imu_intervals: collections.deque = collections.deque(maxlen=101)
        self._imu_wheels: collections.deque = collections.deque()  # gyro_odometry: (stamp, twist, covariance)
        self._imu_held: collections.deque = collections.deque()  # gyro_odometry: readings awaiting their odometry
        self._imu_input: Optional[tuple] = None  # (twist, covariance) of the newest IMU prediction event
        self._imu_first: Optional[int] = None  # first IMU stamp, and first stamp of the other inputs
        self._other_first: Optional[int] = None
        self.imu_clock_offset = 0.0
        self.imu_counts: collections.Counter = collections.Counter()
        self._imu_max_gap_ns = rp.imu_max_gap * 1e9
        self._imu_cov_cache: tuple = (None, None)
        self._imu_orientation = orientation_model(rp)  # imu_orientation_reference: roll_pitch, else None
        self._imu_nominal = 0.0  # median recent interval (ns), refreshed every 64 readings: for imu_missing
        self._imu_alignment = None
        self._imu_aligning = self._imu_model == "imu" and bool(rp.imu_static_alignment)
        self._imu_align_held: list = []  # the events of the first second, held while aligning
        self._imu_align_n = 0
        self._imu_jump_ns = int(CLOCK_JUMP * 1e9)

    # --- decoding (arrival order) --------------------------------------------------------------------------------
    def _on_imu(self, data: bytes) -> ImuSample:
        """CDR bytes -> an accepted reading, or MessageError with replay's reason (module docstring)."""
        p = self._imu_params
        try:
            r = decode_imu_cdr(data)
        except MessageError as err:
            raise MessageError("malformed_imu", str(err)) from None
        self._check_stamp(r.stamp_ns)
        last = self._imu_last_stamp
        jumped = last is not None and r.stamp_ns < last - self._imu_jump_ns
        if last is not None and r.stamp_ns <= last and not jumped:
            raise MessageError("imu_out_of_order", f"stamped {(last - r.stamp_ns) * 1e-9:.6f} s before the previous")
        reading = r.reading
        a_x, a_y, a_z, w_x, w_y, w_z = reading.tolist()  # on floats: numpy's reductions cost more at 6 numbers
        if (max(abs(w_x), abs(w_y), abs(w_z)) >= p.imu_gyro_limit
                or max(abs(a_x), abs(a_y), abs(a_z)) >= p.imu_accel_limit):
            raise MessageError("imu_saturated", "a component at or beyond imu_gyro_limit / imu_accel_limit")
        cov = self._imu_covariance(r)
        if jumped:
            self.imu_counts["imu_clock_jumps"] += 1
            self._imu_intervals.clear()
        elif last is not None:
            gap = r.stamp_ns - last
            nominal = self._imu_nominal
            if nominal and gap > 1.5 * nominal:  # readings missing in between: lost upstream or in the queue
                self.imu_counts["imu_missing"] += int(round(gap / nominal)) - 1
            if gap > self._imu_max_gap_ns:
                self.imu_counts["imu_gaps"] += 1
                base = self._imu_density_covariance() if cov is None else cov
                cov = base * (gap / self._imu_max_gap_ns) ** 2
            else:
                self._imu_intervals.append(gap)
        self._imu_last_stamp = r.stamp_ns
        self.imu_counts["imu"] += 1
        model = self._imu_orientation
        if model is not None:  # roll_pitch: the measurement rides on the reading to its event (replay's rule)
            m, why = model.measurement(r.orientation, r.orientation_covariance)
            self.imu_counts["imu_orientation_" + why] += 1
            if m is not None:
                reading = ImuTwist(reading, r.stamp_ns, m)
        elif r.orientation is not None:  # never silently: counted
            self.imu_counts["imu_orientation_ignored"] += 1
        if not self.imu_counts["imu"] % 64 and len(self._imu_intervals) >= 10:  # the nominal interval, now and then
            self._imu_nominal = float(np.median(self._imu_intervals))
        return ImuSample(r.stamp_ns, reading, _ZERO6 if cov is None else cov)

    def _imu_odometry_pose(self, data: bytes) -> None:
        """``imu``: the odometry is no input of the filter (its covariance is not needed, and not checked); its pose
        still gives TF map->odom."""
        r = self._decode_twist(data)
        self._check_stamp(r.stamp_ns)
        if self.tf_broadcaster is not None and self._odom_cls is Odometry:
            self._store_odom_pose(r.stamp_ns, odometry_pose_cdr(data))

    def _imu_covariance(self, r: Any) -> Optional[np.ndarray]:
        """:func:`reading_covariance` of the reading, read-only, the previous message's while the bytes repeat (a
        driver sends the same covariance in every message)."""
        g, a = r.angular_velocity_covariance, r.linear_acceleration_covariance
        key = (None if g is None else g.tobytes(), None if a is None else a.tobytes())
        if key != self._imu_cov_cache[0]:
            cov = reading_covariance(r)
            if cov is not None:
                cov.setflags(write=False)
            self._imu_cov_cache = (key, cov)
        return self._imu_cov_cache[1]

    def _imu_dt(self) -> float:
        """The median recent interval between IMU readings (s; 0.01 before two)."""
        return float(np.median(self._imu_intervals)) * 1e-9 if self._imu_intervals else 0.01

    def _imu_density_covariance(self) -> np.ndarray:
        """The per-reading covariance the model's white-noise densities give at the median recent interval."""
        p = self._imu_params
        dt = self._imu_dt()
        dens = np.zeros((6, 6))
        dens[:3, :3] = np.eye(3) * p.imu_accel_noise_density ** 2 / dt
        dens[3:, 3:] = np.eye(3) * p.imu_gyro_noise_density ** 2 / dt
        return dens

    # --- events (stamp order) ------------------------------------------------------------------------------------
    def _imu_route(self, event: Any) -> list:
        """The events for the Timeline in place of ``event``: with an IMU model the odometry is no prediction of its
        own, the IMU readings are (module docstring). Never raises (it runs outside the input guard)."""
        try:
            return self._imu_events(event)
        except Exception as err:  # a bug or an input nothing anticipated: keep running, keep the state
            self.rejections["exception"] += 1
            self._warn("imu:exception", f"error routing an IMU input: {type(err).__name__}: {err}")
            return []

    def _imu_events(self, event: Any) -> list:
        kind = type(event)
        if kind is not ImuSample:
            if self._other_first is None:
                self._other_first = event.stamp_ns
                self._imu_clock_check()
            if kind is LandmarkEvent:
                if self._imu_aligning:
                    self._imu_align_held.append(event)
                    return []
                return [event]
            return self._imu_wheel_speed(event) if self._imu_model == "gyro_odometry" else []
        if self._imu_first is None:
            self._imu_first = event.stamp_ns
            self._imu_clock_check()
        if self._imu_model == "imu":
            self._imu_input = (event.reading, event.covariance)
            out = OdometryEvent(event.stamp_ns, event.reading, event.covariance)
            return self._imu_align(out) if self._imu_aligning else [out]
        held = self._imu_held
        if held and event.stamp_ns < held[-1].stamp_ns - self._imu_jump_ns:  # a clock jump: start again
            self.ignored["dropped_at_reset"] += len(held)
            held.clear()
            self._imu_wheels.clear()
        held.append(event)
        out = self._imu_release(self._imu_wheels[-1][0] if self._imu_wheels else None)
        # readings that waited longer than the lag for their odometry: with the newest wheel speed
        while held and held[-1].stamp_ns - held[0].stamp_ns > self.timeline.lag_ns:
            out += self._imu_pair(held.popleft())
        return out

    def _imu_align(self, event: OdometryEvent) -> list:
        """``imu_static_alignment``: hold the events until the IMU readings span ``ALIGNMENT_WINDOW`` (or number
        :data:`ALIGNMENT_READINGS`), then rebuild the filter from replay's alignment of them (roll, pitch and the
        gyro bias if the robot was at rest, else the priors) and release them all, in order."""
        held = self._imu_align_held
        held.append(event)
        self._imu_align_n += 1
        if event.stamp_ns - self._imu_first <= ALIGNMENT_WINDOW * 1e9 and self._imu_align_n < ALIGNMENT_READINGS:
            return []
        self._imu_aligning = False
        self._imu_alignment = alignment_of(held, self._imu_params)
        a = self._imu_alignment
        self.node.get_logger().info("static alignment: " + (
            "no stationary first second, the priors are used" if a is None
            else f"roll {a.roll:.4f}, pitch {a.pitch:.4f} rad and the gyro bias from {a.n} readings"))
        cfg = self.config
        self._build_filter(cfg.X0, cfg.P0, start_auto=True)
        out, self._imu_align_held = held, []
        return out

    def _imu_wheel_speed(self, event: OdometryEvent) -> list:
        """gyro_odometry: keep the odometry's wheel speed; release the readings it covers."""
        wheels = self._imu_wheels
        if wheels and event.stamp_ns <= wheels[-1][0]:
            if event.stamp_ns >= wheels[-1][0] - self._imu_jump_ns:
                return []  # older than the newest: the readings it could serve are paired already
            wheels.clear()  # a clock jump
        tw = np.asarray(event.twist, dtype=np.float64).reshape(-1)
        if tw.size == 3:
            tw = np.array([tw[0], tw[1], 0.0, 0.0, 0.0, tw[2]])
        cov = np.asarray(event.covariance, dtype=np.float64).reshape(-1)
        cov = cov.reshape(6, 6) if cov.size == 36 else np.pad(cov.reshape(3, 3), ((0, 3), (0, 3)))
        wheels.append((event.stamp_ns, tw, cov))
        return self._imu_release(event.stamp_ns)

    def _imu_release(self, covered: Optional[int]) -> list:
        """The held readings stamped at or before ``covered`` (the newest odometry's stamp), paired."""
        out: list = []
        held = self._imu_held
        while held and covered is not None and held[0].stamp_ns <= covered:
            out += self._imu_pair(held.popleft())
        return out

    def _imu_pair(self, sample: ImuSample) -> list:
        """One reading's prediction: its ω_z with the newest odometry at or before its stamp (replay's rule)."""
        wheels = self._imu_wheels
        while len(wheels) > 1 and wheels[1][0] <= sample.stamp_ns:
            wheels.popleft()
        if not wheels or wheels[0][0] > sample.stamp_ns:
            self.imu_counts["imu_before_odometry"] += 1
            return []
        _, tw, cov = wheels[0]
        out = OdometryEvent(sample.stamp_ns, np.array([tw[0], tw[1], 0.0, 0.0, 0.0, sample.reading[5]]), cov)
        self._imu_input = (out.twist, out.covariance)
        return [out]

    def _imu_clock_check(self) -> None:
        """Report once an IMU whose first stamp is far from the other inputs' first (another clock)."""
        if self._imu_first is None or self._other_first is None:
            return
        offset = 1e-9 * (self._imu_first - self._other_first)
        if abs(offset) > CLOCK_OFFSET_LIMIT:
            self.imu_clock_offset = offset
            self.node.get_logger().warning(
                f"the first IMU stamp is {offset:+.3f} s from the other inputs' first: the IMU on "
                f"{self.config.imu_topic} is probably stamped in another clock (a constant offset); its readings "
                "will not line up with the odometry and landmark readings")

    def _imu_diagnostics(self, rate_hz: float) -> list:
        """The IMU's /diagnostics values (none without an IMU model); ``rate_hz``: IMU messages in the window."""
        if self._imu_model is None:
            return []
        c = self.imu_counts
        values: list = [("imu_model", self._imu_model), ("imu_rate_hz", rate_hz),
                        ("imu_received", self.received["imu"]),
                        ("imu_accepted", c["imu"]), ("imu_gaps", c["imu_gaps"]),
                        ("imu_clock_jumps", c["imu_clock_jumps"]), ("imu_before_odometry", c["imu_before_odometry"]),
                        ("imu_aligning", self._imu_aligning), ("imu_aligned", self._imu_alignment is not None),
                        ("imu_lost", self.ignored["imu_lost"]), ("imu_clock_offset_s", self.imu_clock_offset)]
        values += [(k, self.rejections[k]) for k in ("malformed_imu", "imu_out_of_order", "imu_saturated")]
        values.append(("imu_missing", c["imu_missing"]))
        values += [(k, c[k]) for k in ORIENTATION_COUNTS]  # the messages' orientations (replay's counts)
        if self._imu_orientation is not None:  # the roll/pitch updates (the Timeline's counters)
            counters = self.counters
            values += [(k, counters.get(f"timeline_{k}", 0)) for k in ("orientation_accepted", "orientation_gated",
                                                                        "orientation_invalid")]
        eskf = self.timeline.eskf if self.timeline is not None else None
        if eskf is not None and isinstance(eskf.X, Bundle):
            sd = np.sqrt(np.maximum(np.diag(eskf.P), 0.0))
            if self._imu_model == "imu":
                E, bg, ba = eskf.X.elements
                values += [("velocity_mps", float(np.linalg.norm(E.velocity))),
                           ("velocity_sigma_mps", float(np.linalg.norm(sd[3:6]))),
                           ("gyro_bias", " ".join(f"{v:.6g}" for v in bg.params)),
                           ("gyro_bias_sigma", float(np.linalg.norm(sd[9:12]))),
                           ("accel_bias", " ".join(f"{v:.6g}" for v in ba.params)),
                           ("accel_bias_sigma", float(np.linalg.norm(sd[12:15])))]
            else:
                values += [("gyro_bias", f"{float(eskf.X.elements[1].params[0]):.6g}"),
                           ("gyro_bias_sigma", float(sd[3]))]
        return values
