"""The node's global initialisation (``global_localisation``): the filter is the library's self-starting one
(:class:`lie_estimation.filter.auto_start.AutoStartTimeline`, the code path of ``localisation replay`` with
``initial_pose: auto``); this part of :class:`localisation.behaviour.Localisation` reports its state (initialising,
tracking, lost) in the log and on /diagnostics, and stops the publication while no pose is committed."""

from __future__ import annotations

from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus

from lie_estimation.filter.auto_start import AutoStartTimeline

__all__ = ["GlobalStart"]


class GlobalStart:
    """A part of :class:`localisation.behaviour.Localisation`: the self-starting filter's state."""

    _auto = False
    _auto_status = "tracking"

    @property
    def auto_status(self) -> str:
        """``initialising``, ``tracking`` or ``lost`` with ``global_localisation``; ``tracking`` otherwise."""
        tl = self.timeline
        return tl.status if isinstance(tl, AutoStartTimeline) else "tracking"

    def _watch_status(self) -> None:
        """After each event: log a commit or a lost filter once; while not tracking nothing is published (the
        publish timer has no estimate to extrapolate)."""
        status = self.auto_status
        if status == self._auto_status:
            return
        previous, self._auto_status = self._auto_status, status
        tl = self.timeline
        log = self.node.get_logger()
        if status == "tracking":
            X = tl.eskf.X
            res = tl.commit_result
            held = res.held if res is not None else 0
            scores = "n/a" if res is None else f"{res.scores[0]:.3g} (best) / {res.scores[1]:.3g} (second)"
            log.info(f"global localisation committed ({'recovery' if tl.relocalisations else 'start'}): "
                     f"{self._describe(X)}, from {held} held readings, scores {scores}")
        elif status == "lost":
            self._latest = None
            log.warning(f"filter lost (windowed innovation test): relocalising ({tl.relocalisations} so far)")
        elif previous == "tracking":
            self._latest = None

    def _auto_diagnostics(self) -> tuple[list, list]:
        """(key-value pairs, problems) of the self-starting filter for /diagnostics; empty without it."""
        tl = self.timeline
        if not isinstance(tl, AutoStartTimeline):
            return [], []
        last = tl.last_result
        values: list[tuple[str, Any]] = [
            ("localisation_status", tl.status),
            ("relocalisations", tl.relocalisations),
            ("init_readings_held", tl.initialiser.held),
            ("init_unknown_ids", tl.initialiser.unknown_ids),
            ("init_best_score", last.scores[0] if last is not None else float("nan")),
            ("init_second_score", last.scores[1] if last is not None else float("nan")),
            ("init_reason", last.reason if last is not None else "no readings"),
        ]
        problems = []
        if tl.status != "tracking":
            what = "lost, relocalising" if tl.status == "lost" else "initialising"
            why = last.reason if last is not None else "no readings yet"
            problems.append((DiagnosticStatus.WARN, f"{what}: {tl.initialiser.held} readings held ({why}); "
                                                    "no pose published"))
        return values, problems
