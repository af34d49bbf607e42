"""Landmark readings that arrived before the odometry that covers them: the node holds them here.

Why the node holds them and not the Timeline: a reading handed to the Timeline makes its stamp the Timeline's
newest, and the Timeline judges "too late" and "time jumped back" against its newest stamp. Odometry queued behind
an early reading (a busy executor serves the quiet landmark topic first) could then look older than the lag, i.e.
like a backwards time jump, and reset the filter. So the node gives a reading to the Timeline just before the
odometry that covers it, the order a bag's log has (:meth:`localisation.inputs.InputHandling._process`).

ROS-free; one instance per Timeline (a new filter starts with an empty buffer).
"""

from __future__ import annotations

from typing import Any, Callable

__all__ = ["EarlyReadings"]


class EarlyReadings:
    """The landmark events stamped after the newest odometry given to the Timeline, in arrival order, at most
    ``limit`` (beyond it the oldest is dropped: :meth:`hold` says so, the caller counts it)."""

    def __init__(self, limit: int) -> None:
        self.limit = int(limit)
        self._events: list = []

    def __len__(self) -> int:
        return len(self._events)

    def hold(self, event: Any) -> bool:
        """Keep ``event``; True if the oldest reading was dropped to make room."""
        events = self._events
        dropped = len(events) >= self.limit
        if dropped:
            events.pop(0)
        events.append(event)
        return dropped

    def _take(self, taken: Callable[[int], bool]) -> list:
        out = [e for e in self._events if taken(e.stamp_ns)]
        if out:
            self._events = [e for e in self._events if not taken(e.stamp_ns)]
        return out

    def take_before(self, stamp_ns: int) -> list:
        """Remove and return the readings stamped before ``stamp_ns``, in stamp order (arrival order at equal
        stamps): they go to the Timeline before the odometry at ``stamp_ns``."""
        return sorted(self._take(lambda t: t < stamp_ns), key=lambda e: e.stamp_ns)

    def take_at(self, stamp_ns: int) -> list:
        """Remove and return the readings stamped exactly ``stamp_ns``, in arrival order."""
        return self._take(lambda t: t == stamp_ns)

    def take_older_than(self, cutoff_ns: int) -> list:
        """Remove and return the readings stamped before ``cutoff_ns``, in arrival order (those that waited longer
        than the lag for odometry)."""
        return self._take(lambda t: t < cutoff_ns)

    def clear(self) -> int:
        """Forget every reading (a time jump: their stamps lie in the new timeline's future); how many there were."""
        n = len(self._events)
        self._events = []
        return n
