"""Time-ordered processing of odometry and landmark events for an :class:`~lie_estimation.filter.eskf.ESKF`.

Rules (``docs/eskf.md`` explains them with examples):

* Stamps are integer nanoseconds. Events are processed in stamp order; at equal stamps odometry comes before
  landmarks, and otherwise arrival order decides.
* An odometry twist stamped t_k is the motion over (t_{k-1}, t_k], t_{k-1} the previous odometry stamp: wheel
  odometry reports the velocity measured since the last report. The first odometry after a (re)start only sets
  the clock; before it the robot is taken to be at rest, and landmark readings are applied without prediction.
* A landmark reading at t with t_{k-1} < t < t_k is applied after predicting to t with the twist of t_k (a partial
  interval); the rest of the interval is predicted when the odometry at t_k is processed. A reading newer than the
  latest odometry therefore waits (``pending``) for the odometry that covers it. If none arrives while the
  reading is within ``lag`` of the newest stamp seen, or on :meth:`Timeline.flush`, it is applied with the last
  twist held (zero-order extrapolation), or without motion if there has been no odometry.
* An event older than the newest stamp seen, but by no more than ``lag`` seconds, is inserted at its place: the
  filter is rewound to the stored state before it and the later events are applied again (their estimates are
  emitted again, marked ``revised``). A landmark reading older than that is counted (``too_late``) and dropped.
  An odometry message older than that is taken as a backwards jump of the clock (a bag played in a loop, a
  simulator restart): the filter is reset to its initial state, with a logged reason and a count (``resets``);
  with ``reset_on_jump=False`` it is counted as ``too_late`` instead.
* History is bounded: the states and events older than ``lag`` are discarded (the last odometry before that
  window is kept, because a late odometry message needs the interval it splits).
* Processing is deterministic: the same sequence of events gives the same estimates, bit for bit, whether they
  are passed to :meth:`Timeline.feed` at once or to :meth:`Timeline.add` one at a time; a late event within the
  lag leaves the filter exactly where the same events in stamp order would have.
* With ``batch`` = n > 0 (offline replay), odometry is held until a landmark reading follows, n are held, or
  :meth:`Timeline.flush`, then predicted by one ``ESKF.predict_batch`` and emitted in order: the estimates of one
  by one to rounding, later (a late message among held ones needs no rewind). A live node keeps ``batch`` 0.
"""

from __future__ import annotations

import bisect
import logging
import math
from typing import Any, Callable, Iterable, NamedTuple, Optional, Sequence

import numpy as np

from ..lie.base import LieGroup
from .eskf import ESKF, measurement_dim
from .events import Event, LandmarkEvent, OdometryEvent, coalesce_odometry, odometry_ok

__all__ = ["Timeline", "OdometryEvent", "LandmarkEvent", "Estimate", "TimelineStats", "coalesce_odometry",
           "stack_estimates"]

log = logging.getLogger(__name__)

_ODOM, _LANDMARKS = 0, 1  # sort rank at equal stamps


class Estimate:
    """The filter's estimate right after processing one event.

    ``stamp_ns`` is the event's stamp, ``kind`` ``"odometry"`` or ``"landmarks"``; ``X`` and ``P`` (read-only)
    are the estimate and its covariance, built on first access from the filter's snapshot (a consumer that never
    looks at P does not pay for it); ``revised`` marks an estimate recomputed after a late event (one for the
    same event was emitted before); ``corrections`` holds the landmark updates' results.
    """

    __slots__ = ("stamp_ns", "kind", "revised", "corrections", "_state", "_eskf", "_X", "_P", "event_key")

    def __init__(
        self, stamp_ns: int, kind: str, state: Any, eskf: ESKF, revised: bool, corrections: tuple = ()
    ) -> None:
        self.stamp_ns = stamp_ns
        self.kind = kind
        self.revised = revised
        self.corrections = corrections
        self._state = state
        self._eskf = eskf
        self._X = self._P = None
        self.event_key: Optional[tuple] = None
        """(stamp, rank, arrival number) of the event: the same for its revisions, unique since the last start."""

    def _load(self) -> None:
        self._X, self._P = self._eskf.state_estimate(self._state)

    @property
    def X(self) -> LieGroup:
        """The estimate X̂ at ``stamp_ns``."""
        if self._X is None:
            self._load()
        return self._X

    @property
    def P(self) -> np.ndarray:
        """The covariance of the local error at ``stamp_ns``."""
        if self._P is None:
            self._load()
        return self._P

    def __repr__(self) -> str:
        return (
            f"Estimate(stamp_ns={self.stamp_ns}, kind={self.kind!r}, X={self.X!r}, revised={self.revised}, "
            f"corrections={len(self.corrections)})"
        )


def stack_estimates(estimates: Sequence[Estimate]) -> tuple[np.ndarray, np.ndarray]:
    """The parameters (n, k) and covariances (n, d, d) of ``estimates``, their ``X`` and ``P``: one filter's
    snapshots gathered by its ``stack_states`` (not n estimates built one by one; the mapping filter has none)."""
    if not estimates:
        raise ValueError("stack_estimates needs at least one estimate")
    stack = getattr(estimates[0]._eskf, "stack_states", None)
    if stack is not None and all(e._eskf is estimates[0]._eskf for e in estimates):
        return stack([e._state for e in estimates])
    return np.stack([e.X.params for e in estimates]), np.stack([e.P for e in estimates])


class TimelineStats:
    """Counters of the timeline (the filter keeps its own in ``eskf.stats``)."""

    __slots__ = ("odometry", "landmarks", "too_late", "resets", "rewinds", "extrapolated", "invalid_odometry")

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    def as_dict(self) -> dict:
        """The counters by name: events received (``odometry``, ``landmarks``), ``too_late`` (dropped),
        ``resets`` (backwards jumps), ``rewinds`` (late events re-applied in order, or readings re-applied with the
        ids the live-mapping filter found for them afterwards), ``extrapolated`` (landmark
        readings applied without covering odometry), ``invalid_odometry`` (non-finite twist or covariance,
        dropped as if not received)."""
        return {name: getattr(self, name) for name in self.__slots__}

    def __repr__(self) -> str:
        return "TimelineStats(" + ", ".join(f"{k}={v}" for k, v in self.as_dict().items()) + ")"


class _Clock(NamedTuple):
    """The timeline's own state, saved with the filter's: filter time, last odometry stamp and its twist."""

    t: Optional[int]
    t_odom: Optional[int]
    twist: Any
    cov: Any


_START = _Clock(None, None, None, None)


class _Entry:
    __slots__ = ("key", "event", "state", "emitted", "message")

    def __init__(self, key: tuple, event: Event) -> None:
        self.key = key
        self.event = event
        self.state: Optional[tuple] = None  # (FilterState, _Clock) after processing; None while pending
        self.emitted = False
        self.message: Optional[int] = None  # the filter's landmark-message index when processed (relabelling)


class Timeline:
    """Feeds time-stamped events to an ESKF in order, with bounded rewind for late data.

    Parameters
    ----------
    eskf:
        The filter; its state at construction is the initial state that a backwards jump returns to.
    landmark_map:
        The known landmarks (:class:`~lie_estimation.sensors.landmarks.LandmarkMap`) for landmark events.
    lag:
        How late (seconds) an event may arrive and still be applied in order.
    noise:
        Twist noise convention passed to ``ESKF.predict_twist`` (``"density"`` or ``"sample"``).
    callback:
        Called with every :class:`Estimate` as it is produced (they are also returned by ``add``/``feed``).
    reset_on_jump:
        Whether odometry older than the lag resets the filter (a backwards clock jump) or is dropped.
    landmark_model:
        Measurement model for ``correct_landmarks`` (default the filter's).
    batch:
        Odometry messages held for one batched prediction (module docstring); 0, the default, predicts each at once.
    """

    def __init__(
        self,
        eskf: ESKF,
        landmark_map: Any = None,
        *,
        lag: float = 0.5,
        noise: str = "density",
        callback: Optional[Callable[[Estimate], None]] = None,
        reset_on_jump: bool = True,
        landmark_model: Any = None,
        batch: int = 0,
    ) -> None:
        if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 0:
            raise ValueError(f"batch must be an integer >= 0 (odometry messages held), got {batch!r}")
        self.batch = int(batch)
        lag = float(lag)
        if not lag >= 0.0 or not math.isfinite(lag):
            raise ValueError(f"lag must be finite and >= 0 seconds, got {lag!r}")
        if noise not in ("density", "sample"):
            raise ValueError(f"noise must be 'density' or 'sample', got {noise!r}")
        self.eskf = eskf
        self.landmark_map = landmark_map
        self.lag_ns: int = int(round(lag * 1e9))
        self.noise = noise
        self.callback = callback
        self.reset_on_jump = bool(reset_on_jump)
        self.landmark_model = landmark_model
        self.stats = TimelineStats()
        self._initial = eskf.save_state()
        self._start()

    def _start(self) -> None:
        self._log: list[_Entry] = []
        self._keys: list[tuple] = []
        self._done = 0  # entries [0, _done) are processed
        self._base = (self.eskf.save_state(), _START)  # state before the first entry in the log
        self._clock = _START
        self._newest: Optional[int] = None
        self._seq = 0
        self._held = False  # entries [_done, end) are all odometry, held for a batch (_run_batch)

    # --- inspection ----------------------------------------------------------------------------------------------
    @property
    def time_ns(self) -> Optional[int]:
        """The stamp the filter's estimate refers to (None before the first event)."""
        return self._clock.t

    @property
    def newest_ns(self) -> Optional[int]:
        """The newest stamp received since the last (re)start."""
        return self._newest

    @property
    def pending(self) -> int:
        """Landmark readings received but waiting for the odometry that covers them."""
        return sum(e.key[1] == _LANDMARKS for e in self._log[self._done:])

    @property
    def history(self) -> int:
        """Events kept for rewinding."""
        return len(self._log)

    # --- input ---------------------------------------------------------------------------------------------------
    def add_odometry(self, stamp_ns: int, twist: Any, covariance: Any) -> list[Estimate]:
        """Add an odometry twist (see :class:`OdometryEvent`); returns the estimates produced."""
        return self.add(OdometryEvent(stamp_ns, twist, covariance))

    def add_landmarks(self, stamp_ns: int, ids: Any, points: Any, covariances: Any) -> list[Estimate]:
        """Add a landmark reading (see :class:`LandmarkEvent`); returns the estimates produced."""
        return self.add(LandmarkEvent(stamp_ns, ids, points, covariances))

    def feed(self, events: Iterable[Event]) -> list[Estimate]:
        """Add events in the order given (their arrival order); same result as adding them one by one."""
        out: list[Estimate] = []
        for e in events:
            out += self.add(e)
        return out

    def add(self, event: Event) -> list[Estimate]:
        """Add one event; returns the estimates it produced (possibly none, or several after a rewind)."""
        if not isinstance(event, (OdometryEvent, LandmarkEvent)):
            raise TypeError(f"expected an OdometryEvent or LandmarkEvent, got {type(event).__name__}")
        stamp = event.stamp_ns
        if type(stamp) is not int:
            if isinstance(stamp, (bool, np.bool_)) or not isinstance(stamp, (int, np.integer)):
                raise TypeError(f"stamp_ns must be an integer (nanoseconds), got {stamp!r}")
            stamp = int(stamp)
        if isinstance(event, OdometryEvent):
            self.stats.odometry += 1
            if not odometry_ok(event, self.eskf.dof):
                self.stats.invalid_odometry += 1
                return []
            rank = _ODOM
        else:
            self._check_landmarks(event)
            self.stats.landmarks += 1
            rank = _LANDMARKS
        out: list[Estimate] = []
        if self._newest is not None and stamp < self._newest - self.lag_ns:
            if rank == _LANDMARKS or not self.reset_on_jump:
                self.stats.too_late += 1
                return out
            log.warning(
                "time jumped back by %.3f s (odometry at %d ns, newest stamp %d ns, lag %.3f s): resetting the "
                "filter to its initial state",
                (self._newest - stamp) * 1e-9, stamp, self._newest, self.lag_ns * 1e-9,
            )
            self.stats.resets += 1
            self.eskf.restore_state(self._initial._replace(stats=self.eskf.stats.as_tuple()))
            self._start()
        if self._newest is None or stamp > self._newest:
            self._newest = stamp
        key = (stamp, rank, self._seq)
        self._seq += 1
        i = bisect.bisect_right(self._keys, key)
        self._log.insert(i, _Entry(key, event))
        self._keys.insert(i, key)
        self._held = self._held and rank == _ODOM
        # The first entry whose processing this event changes: itself, or for odometry every event since the
        # previous odometry, which were predicted with another twist (a later one, or the held one).
        j = i
        if rank == _ODOM:
            # Readings stamped at the previous odometry's own stamp needed no prediction: they stay as they are.
            k = i - 1
            while k >= 0 and self._log[k].key[1] != _ODOM:
                k -= 1
            t_prev = self._log[k].key[0] if k >= 0 else None
            while j > 0 and self._log[j - 1].key[1] != _ODOM and (t_prev is None or self._log[j - 1].key[0] > t_prev):
                j -= 1
        if j < self._done:
            self._rewind(j)
            self.stats.rewinds += 1
        self._run(out, force=False)
        self._prune()
        return out

    def flush(self) -> list[Estimate]:
        """Apply the pending landmark readings now, extrapolating the last twist (e.g. at the end of a bag)."""
        out: list[Estimate] = []
        self._run(out, force=True)
        self._prune()
        return out

    def reset(self, reason: str = "requested") -> None:
        """Back to the initial state, forgetting history (counted in ``resets`` and logged with ``reason``)."""
        log.warning("resetting the filter to its initial state: %s", reason)
        self.stats.resets += 1
        self.eskf.restore_state(self._initial._replace(stats=self.eskf.stats.as_tuple()))
        self._start()

    # --- processing ----------------------------------------------------------------------------------------------
    def _check_landmarks(self, event: LandmarkEvent) -> None:
        """Reject malformed readings at the door, so that processing (perhaps much later) cannot fail."""
        if self.landmark_map is None:
            raise ValueError("a landmark event needs a Timeline with a landmark_map")
        model = self.landmark_model if self.landmark_model is not None else self.eskf.landmark_model
        dim = measurement_dim(model, self.landmark_map)
        k = int(np.size(event.ids))
        if np.shape(event.points) != (k, dim):
            raise ValueError(f"landmark points must have shape ({k}, {dim}) for {k} ids, got {np.shape(event.points)}")
        if np.shape(event.covariances) not in ((), (k,), (dim, dim), (k, dim, dim)):
            raise ValueError(
                f"landmark covariances must be a sigma, ({k},), ({dim}, {dim}) or ({k}, {dim}, {dim}); got "
                f"{np.shape(event.covariances)}"
            )

    def _rewind(self, j: int) -> None:
        state, clock = self._base if j == 0 else self._log[j - 1].state
        self.eskf.restore_state(state)
        self._clock = clock
        self._done = j
        self._held = False

    def _next_odometry(self, i: int) -> Optional[_Entry]:
        log_ = self._log
        for k in range(i + 1, len(log_)):
            if log_[k].key[1] == _ODOM:
                return log_[k]
        return None

    def _predict(self, twist: Any, cov: Any, t0: int, t1: int, interval_ns: int) -> None:
        if t1 > t0:
            self.eskf.predict_twist(
                twist, cov, (t1 - t0) * 1e-9, noise=self.noise, interval=interval_ns * 1e-9
            )

    def _run(self, out: list, force: bool) -> None:
        eskf = self.eskf
        while self._done < len(self._log):
            entry = self._log[self._done]
            ev = entry.event
            stamp = entry.key[0]
            t, t_odom, twist, cov = self._clock
            if entry.key[1] == _ODOM and self.batch:
                if not _run_batch(self, out, force):
                    return  # more odometry may follow: held for one batch
                continue
            if entry.key[1] == _ODOM:
                if t_odom is not None:
                    self._predict(ev.twist, ev.covariance, t, stamp, stamp - t_odom)
                self._clock = _Clock(stamp, stamp, ev.twist, ev.covariance)
                kind, corrections = "odometry", ()
            else:
                if t_odom is not None and stamp > t:
                    cover = self._next_odometry(self._done)
                    if cover is not None:
                        c = cover.event
                        self._predict(c.twist, c.covariance, t, stamp, cover.key[0] - t_odom)
                    elif force or stamp < self._newest - self.lag_ns:
                        self.stats.extrapolated += 1
                        self._predict(twist, cov, t, stamp, stamp - t)
                    else:
                        return  # wait for the odometry that covers it
                self._clock = _Clock(stamp, t_odom, twist, cov)
                entry.message = getattr(eskf, "message_index", None)
                corrections = tuple(
                    eskf.correct_landmarks(ev.ids, ev.points, ev.covariances, self.landmark_map,
                                           model=self.landmark_model)
                )
                kind = "landmarks"
            _emit(self, entry, eskf.save_state(), kind, corrections, out)
            if kind == "landmarks" and getattr(eskf, "relabels", None):
                self._relabel(eskf.relabels)

    def _relabel(self, requests: list) -> None:
        """Give id-less readings the ids the filter found for them afterwards and process again from the first:
        ``requests`` [(id, ((message index, reading index), ...)), ...] from a filter with ``relabels`` (the
        live-mapping filter, when a tentative landmark is promoted: its first sighting then creates it, as with
        ids). Sightings older than the history are left as they were."""
        where = {e.message: i for i, e in enumerate(self._log[:self._done]) if e.message is not None}
        first = None
        for lid, sightings in requests:
            for message, k in sightings:
                i = where.get(message)
                if i is None:
                    continue
                ev = self._log[i].event
                ids = np.array(ev.ids, dtype=np.int64).reshape(-1)
                ids[k] = lid
                self._log[i].event = ev._replace(ids=ids)
                first = i if first is None else min(first, i)
        requests.clear()
        if first is not None and first < self._done - 1:  # the last entry made the landmark from its reading
            self.stats.rewinds += 1
            self._rewind(first)

    def _prune(self) -> None:
        """Forget processed entries older than the lag, keeping the last odometry before the window."""
        log_ = self._log
        if len(log_) < 2 or self._newest is None:
            return
        cutoff = self._newest - self.lag_ns
        if log_[1].key[0] >= cutoff:  # the usual case: at most the kept odometry is old
            return
        c = 0
        last_odom = -1
        while c < self._done and log_[c].key[0] < cutoff:
            if log_[c].key[1] == _ODOM:
                last_odom = c
            c += 1
        if last_odom >= 0:
            c = last_odom
        if c <= 0:
            return
        self._base = log_[c - 1].state
        del log_[:c]
        del self._keys[:c]
        self._done -= c


def _emit(tl: Timeline, entry: _Entry, state: Any, kind: str, corrections: tuple, out: list) -> None:
    """The entry at ``_done`` is processed: store its state, emit its estimate."""
    entry.state = (state, tl._clock)
    est = Estimate(entry.key[0], kind, state, tl.eskf, entry.emitted, corrections)
    est.event_key = entry.key
    entry.emitted = True
    tl._done += 1
    out.append(est)
    if tl.callback is not None:
        tl.callback(est)


def _run_batch(tl: Timeline, out: list, force: bool) -> bool:
    """``batch``: process the run of odometry entries from ``_done`` (up to the next landmark reading), each stretch
    of it that predicts with one ``ESKF.predict_batch`` call; the first after a (re)start only sets the clock, and
    one at the filter's own time predicts nothing (the rules of ``_run``). False: held (the run reaches the end of
    the log, is shorter than ``batch`` and ``force`` is off)."""
    log_, i = tl._log, tl._done
    if tl._held and not force and len(log_) - i < tl.batch:  # one more odometry message held: no scan
        return False
    j = i + 1
    while j < len(log_) and log_[j].key[1] == _ODOM:
        j += 1
    tl._held = j == len(log_) and not force and j - i < tl.batch
    if tl._held:
        return False
    run: list = []
    t, t_odom = tl._clock.t, tl._clock.t_odom
    for entry in log_[i:j]:
        s = entry.key[0]
        if t_odom is not None and s > t:
            run.append((entry, s - t, s - t_odom))
        else:
            run = _predict_run(tl, run, out)
            tl._clock = _Clock(s, s, entry.event.twist, entry.event.covariance)
            _emit(tl, entry, tl.eskf.save_state(), "odometry", (), out)
        t = t_odom = s
    _predict_run(tl, run, out)
    return True


def _predict_run(tl: Timeline, run: list, out: list) -> list:
    """[(entry, dt_ns, interval_ns), ...]: one ``predict_batch``, then each entry's state and estimate in order;
    returns a new empty run."""
    if not run:
        return []
    events = [r[0].event for r in run]
    states = tl.eskf.predict_batch([e.twist for e in events], [e.covariance for e in events],
                                   [r[1] * 1e-9 for r in run], noise=tl.noise, intervals=[r[2] * 1e-9 for r in run])
    for (entry, _, _), e, state in zip(run, events, states):
        tl._clock = _Clock(entry.key[0], entry.key[0], e.twist, e.covariance)
        _emit(tl, entry, state, "odometry", (), out)
    return []
