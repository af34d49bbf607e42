"""The filter that starts itself: global initialisation, tracking, lost detection and recovery, behind the
:class:`~lie_estimation.filter.timeline.Timeline` interface (``add``, ``flush``, ``eskf``, ``stats``), so the
replay and the live node run it exactly as they run a Timeline.

States (``status``):

* ``initialising``: events go to the :class:`~lie_estimation.filter.global_init.GlobalInitialiser`; nothing is
  estimated, ``add`` returns no estimate. On commit a Timeline is built by ``factory(X, P)`` at the commit's
  odometry stamp (its first odometry, which sets its clock and gives the first estimate), and the readings held
  after that stamp are handed to it.
* ``tracking``: events go to the Timeline; every message's corrections feed the
  :class:`~lie_estimation.filter.lost.LostDetector`.
* ``lost``: the detector fired: ``relocalisations`` is counted, and the initialiser is restarted on the recent
  events since the first outlier of the detector's window (kept in a buffer of ``window`` seconds); no estimate
  until it commits again, then ``tracking``.

The counters of the filter and its timeline carry over from one Timeline to the next, so that a run's totals are
its own whatever the number of restarts.
"""

from __future__ import annotations

import collections
from typing import Any, Callable, Optional

import numpy as np

from ..sensors.base import landmark_model_class
from .assembly import make_filter
from .global_init import GlobalInitialiser, InitConfig, InitResult, check_map_for_auto
from .lost import LostDetector
from .params import ParameterValueError, pose_element
from .timeline import Estimate, LandmarkEvent, OdometryEvent, Timeline

__all__ = ["AutoStartTimeline", "make_auto_filter", "describe_start", "start_failure", "auto_unsupported",
           "resolve_start"]


class AutoStartTimeline:
    """Initialise from readings, track, detect lost, recover (module docstring).

    ``factory(X0, P0)`` builds the tracking Timeline (:func:`~lie_estimation.filter.assembly.make_filter` with the
    pose); ``initialiser`` and ``detector`` the two tests (``detector`` None: no lost detection);
    ``callback`` is called with each :class:`Estimate` as a Timeline's would be.
    """

    def __init__(self, factory: Callable[[Any, np.ndarray], Timeline], initialiser: GlobalInitialiser,
                 detector: Optional[LostDetector] = None, callback: Optional[Callable[[Estimate], None]] = None
                 ) -> None:
        self.factory, self.initialiser, self.detector, self.callback = factory, initialiser, detector, callback
        G = initialiser.group
        self._tl = factory(G.identity(), np.eye(G.DoF))  # a placeholder until the commit: counters, group
        self.status = "initialising"
        self.relocalisations = 0
        self.commits: list[int] = []
        """The stamps (ns) of every commit: the first is the start, the others recoveries."""
        self.lost_at: list[int] = []
        """The stamps (ns) at which the filter was declared lost."""
        self._recent: collections.deque = collections.deque()
        self.commit_result: Optional[InitResult] = None
        """The initialiser's answer of the last commit (held readings, scores)."""

    # --- the Timeline interface ----------------------------------------------------------------------------------
    @property
    def eskf(self) -> Any:
        """The current filter (a placeholder at the identity before the first commit)."""
        return self._tl.eskf

    @property
    def stats(self) -> Any:
        """The current timeline's counters (carried over between restarts)."""
        return self._tl.stats

    def __getattr__(self, name: str) -> Any:
        """The current Timeline's other attributes (``time_ns``, ``pending``, ``history``, ``lag_ns``, ...)."""
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._tl, name)

    @property
    def timeline(self) -> Timeline:
        """The tracking Timeline (the placeholder before the first commit)."""
        return self._tl

    @property
    def tracking(self) -> bool:
        """Whether a committed pose is being tracked."""
        return self.status == "tracking"

    def add(self, event: Any) -> list[Estimate]:
        """Process one event; the estimates it produced (none while initialising or lost)."""
        if self._recent and event.stamp_ns < self._recent[-1].stamp_ns - self._tl.lag_ns:
            self._recent.clear()  # a backwards jump of the clock (a bag played in a loop): the window is void
        self._keep(event)
        if self.status == "tracking":
            resets = self._tl.stats.resets
            out = self._tl.add(event)
            if self._tl.stats.resets != resets:
                # the Timeline went back to its start, the pose of the last commit: not this loop's; search again
                self.restart()
                self._keep(event)
                return self._initialise(event)
            return out + self._watch(out)
        return self._initialise(event)

    def flush(self) -> list[Estimate]:
        """Apply the waiting readings (tracking only)."""
        return self._tl.flush() if self.status == "tracking" else []

    def feed(self, events: Any) -> list[Estimate]:
        """``add`` each event; all the estimates."""
        out: list[Estimate] = []
        for e in events:
            out.extend(self.add(e))
        return out

    def set_pose(self, stamp_ns: int, X: Any, P: np.ndarray) -> None:
        """An operator's pose: tracking from it at once (the search stops)."""
        self._start(int(stamp_ns), X, P, None)

    def restart(self) -> None:
        """Back to initialising (a reset), the held events forgotten."""
        self.status = "initialising"
        self.initialiser.reset()
        self._recent.clear()
        if self.detector is not None:
            self.detector.reset()

    @property
    def last_result(self) -> Optional[InitResult]:
        """The initialiser's last answer (held readings, scores, reason)."""
        return self.initialiser.last

    # --- internals -----------------------------------------------------------------------------------------------
    def _keep(self, event: Any) -> None:
        self._recent.append(event)
        horizon = int(event.stamp_ns) - int(self.initialiser.config.window * 1e9)
        while self._recent and self._recent[0].stamp_ns < horizon:
            self._recent.popleft()

    def _initialise(self, event: Any) -> list[Estimate]:
        init = self.initialiser
        if isinstance(event, LandmarkEvent):
            init.landmarks(event.stamp_ns, event.ids, event.points, event.covariances)
            return []
        if not isinstance(event, OdometryEvent):
            return []
        res = init.odometry(event.stamp_ns, event.twist, event.covariance)
        if res is None or not res.committed:
            return []
        self.commit_result = res
        return self._start(int(res.stamp_ns), res.X, res.P, event)

    def _start(self, stamp_ns: int, X: Any, P: np.ndarray, event: Optional[OdometryEvent]) -> list[Estimate]:
        old = self._tl
        self._tl = self.factory(X, P)
        if self.callback is not None:
            self._tl.callback = self.callback
        self._tl.eskf.stats.load(old.eskf.stats.as_tuple())
        for name in old.stats.__slots__:
            setattr(self._tl.stats, name, getattr(old.stats, name))
        self.status = "tracking"
        self.commits.append(stamp_ns)
        if self.detector is not None:
            self.detector.reset()
        self.initialiser.reset()
        out: list[Estimate] = []
        if event is not None:
            out.extend(self._tl.add(OdometryEvent(stamp_ns, event.twist, event.covariance)))
            # what the commit did not use, to the Timeline in arrival order: the readings held beyond its stamp
            # (waiting for their odometry) and, after a relocalisation on the recent window, every event since. Estimates it gives again
            # for stamps already estimated by the lost filter replace those (a later estimate of a stamp wins).
            recent = list(self._recent)
            at = next((i for i in range(len(recent) - 1, -1, -1) if recent[i] is event), len(recent) - 1)
            for e in recent[:at]:
                if isinstance(e, LandmarkEvent) and e.stamp_ns > stamp_ns:
                    out.extend(self._tl.add(e))
            for e in recent[at + 1:]:
                out.extend(self._tl.add(e))
        return out

    def _watch(self, estimates: list[Estimate]) -> list[Estimate]:
        """Feed the detector; on lost, the relocalisation's estimates (none until it commits)."""
        det = self.detector
        if det is None:
            return []
        for est in estimates:
            if est.revised or not est.corrections:
                continue
            if det.update(est.stamp_ns, est.corrections):
                return self._lost(est.stamp_ns)
        return []

    def _lost(self, stamp_ns: int) -> list[Estimate]:
        since = self.detector.outliers_since
        self.status = "lost"
        self.relocalisations += 1
        self.lost_at.append(int(stamp_ns))
        self.detector.reset()
        self.initialiser.reset()
        # re-run the initialisation on the recent events since the outliers began (before them: the old pose)
        recent = [e for e in self._recent if since is None or e.stamp_ns >= since]
        first_odom = next((i for i, e in enumerate(recent) if isinstance(e, OdometryEvent)), None)
        if first_odom is not None and first_odom > 0:  # the odometry before the first reading anchors the clock
            prior = [e for e in self._recent if isinstance(e, OdometryEvent) and e.stamp_ns < recent[0].stamp_ns]
            if prior:
                recent = [prior[-1]] + recent
        for e in recent:
            out = self._initialise(e)
            if self.status == "tracking":
                return out  # committed on the recent window already; _start fed it the rest
        return []


def make_auto_filter(group: type, params: Any, landmark_map: Any, model: str, *,
                     config: Optional[InitConfig] = None, lost: bool = True,
                     callback: Optional[Callable[[Estimate], None]] = None) -> AutoStartTimeline:
    """The self-starting filter of the parameters (the same Timeline as
    :func:`~lie_estimation.filter.assembly.make_filter` once committed): the initialiser reads the ``model``
    landmark model's readings (pose only, in the ``sensor_extrinsic`` frame)."""
    extrinsic = pose_element(group, params.sensor_extrinsic, "sensor_extrinsic")
    pose_model = landmark_model_class(model).from_params(group, params, landmark_map, extrinsic)
    init = GlobalInitialiser(group, landmark_map, pose_model, pose_model.field_set, extrinsic=extrinsic,
                             noise=params.noise, config=config)
    return AutoStartTimeline(lambda X0, P0: make_filter(group, params, landmark_map, X0, P0, model=model),
                             init, LostDetector() if lost else None, callback)


def describe_start(initial_pose: Any, timeline: Any, first_stamp_ns: Optional[int]) -> tuple[str, dict]:
    """The report's line on how the run started, and its counters: ``start`` (auto, ground_truth, identity or
    given), for ``auto`` the commit time after the first event (``commit_time_s``, None if it never committed),
    ``relocalisations`` and the lost stamps."""
    if not isinstance(timeline, AutoStartTimeline):
        how = initial_pose if isinstance(initial_pose, str) else "given"
        line = {"ground_truth": "start: ground_truth (the bag's first ground-truth pose)",
                "identity": "start: identity"}.get(how, "start: the given initial_pose")
        return line, {"start": how}
    t0 = first_stamp_ns or 0
    commit = (timeline.commits[0] - t0) * 1e-9 if timeline.commits else None
    info = {"start": "auto", "commit_time_s": commit, "relocalisations": timeline.relocalisations,
            "lost_at_s": [(t - t0) * 1e-9 for t in timeline.lost_at],
            "recovered_at_s": [(t - t0) * 1e-9 for t in timeline.commits[1:]],
            "init_unknown_ids": timeline.initialiser.unknown_ids}
    if commit is None:
        last = timeline.last_result
        info["never_committed"] = why = last.reason if last is not None else "no readings"
        return (f"start: auto (global initialisation) never committed ({why}): nothing estimated", info)
    return (f"start: auto (global initialisation), committed {commit:.2f} s after the first message; estimates and "
            f"errors cover the committed part; relocalisations: {timeline.relocalisations}", info)


def start_failure(info: dict) -> Optional[str]:
    """The error of a run whose ``auto`` start never committed (None otherwise): it estimated no pose, which a
    report must not pass off as a result (``localisation replay`` exits non-zero, an experiment task fails)."""
    why = info.get("never_committed")
    if why is None:
        return None
    return (f"the global initialisation never committed ({why}): no pose was estimated; give initial_pose "
            "(or ground_truth), or check that the readings see enough landmarks of the map")


def auto_unsupported(params: Any, landmark_map: Any, dim: int, landmarks: bool = True) -> Optional[str]:
    """Why ``initial_pose: auto`` cannot start this run (None: it can): live mapping (the map is being built),
    ``imu_model`` (the state is not a pose alone), no landmark readings to register (no map, or ``landmarks``
    False: no landmark topic, a dead-reckoning run), or a map too small or degenerate for a fix
    (:func:`~lie_estimation.filter.global_init.check_map_for_auto`)."""
    if getattr(params, "mapping", False):
        return "mapping: true builds the map during the run, there is no map to register the readings on"
    if getattr(params, "imu_model", None) is not None:
        return f"imu_model {params.imu_model!r}: the state is not a pose alone"
    if landmark_map is None or not landmarks:
        return ("no landmark " + ("map" if landmark_map is None else "readings") +
                " (dead reckoning): no readings to find the pose from")
    try:
        check_map_for_auto(landmark_map, dim)
    except ValueError as err:
        return str(err).removeprefix("initial_pose auto: ").removeprefix("initial_pose auto ")
    return None


def resolve_start(params: Any, landmark_map: Any, dim: int, *, landmarks: bool = True,
                  fallback: str = "ground_truth") -> tuple[Any, Optional[str]]:
    """The start a run uses, and the note saying why the default was not ``auto`` (None if no note).

    ``initial_pose`` None (the default: "auto where possible") is ``auto`` when :func:`auto_unsupported` finds
    nothing against it, otherwise ``fallback`` (replay: ``ground_truth``, which is the identity without ground
    truth; the node: ``identity``) with a note. An explicit ``auto`` that cannot work raises
    :class:`~lie_estimation.filter.params.ParameterValueError` (``initial_pose``) naming the reason (the CLI's exit
    status 2); every other value is returned as it is."""
    value = params.initial_pose
    if value is not None and not (isinstance(value, str) and value == "auto"):
        return value, None
    why = auto_unsupported(params, landmark_map, dim, landmarks)
    if why is None:
        return "auto", None
    if value is not None:
        raise ParameterValueError("initial_pose", f"auto cannot start this run: {why}; give initial_pose "
                                  "(ground_truth, identity or a pose) instead")
    return fallback, (f"note: the default start (initial_pose auto) is not possible here ({why}): "
                      f"initial_pose {fallback} instead")
