"""Live mapping in the node (``mapping: true``): the map it builds, saved by ``~/save_map`` and republished as it
grows (docs/node.md, "Live mapping").

The filter is the library's live-mapping one (:class:`lie_estimation.filter.mapping.MappingFilter`, EKF-SLAM on
⟨X, b_1..b_N⟩, built by ``make_filter`` exactly as ``localisation replay`` builds it with ``mapping: true``), so a
bag replayed into the node maps as the offline replay does. This part of
:class:`localisation.behaviour.Localisation` adds what only a live node needs:

* ``~/save_map`` (std_srvs/Trigger) writes the current map (the known landmarks and the mapped ones, these with
  their marginal covariance and readings count: the text of ``replay --map-output``) to ``map_output_file``,
  atomically (a temporary file, then a rename: a crash never leaves half a map). No landmark yet: a valid empty map
  (``landmarks: []`` with ``dim``), said in the response. Any failure (no ``map_output_file``, a missing or
  unwritable directory) is ``success: false`` with the reason; the node runs on. The input map file is replaced only
  when ``map_output_file`` names it.
* ``~/landmark_map`` and ``~/landmark_markers`` are rebuilt from the current map at most once every
  :data:`MAP_UPDATE_PERIOD` seconds (steady clock), and only when it changed: a landmark added, or one moved by more
  than :data:`MAP_UPDATE_TOLERANCE` since the last publication.
* The mapped landmarks survive ``~/enable`` false → true (the filter restarts its clock with the whole state) and
  ``~/set_pose`` / ``initialpose_topic`` (the pose is replaced, the landmarks kept with their covariance, their
  correlation with the old pose dropped); ``~/reset`` is a fresh start (the mapped landmarks are dropped, the
  configured map stays), and so is a backwards time jump (a looping bag) to the state of the last (re)start.
* Counters (``/diagnostics``): ``landmarks_mapped``, ``map_landmarks`` and ``mapping.<counter>`` for each of
  :data:`~lie_estimation.filter.mapping.MAPPING_COUNTERS` (summed over the rebuilds), with a WARN when readings of
  new landmarks are refused at ``max_landmarks`` or land too close to another landmark in the last period.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any, Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.clock import Clock, ClockType
from std_srvs.srv import Trigger

from lie_estimation.filter.mapping import MappingFilter, map_text
from lie_estimation.filter.timeline import Timeline
from lie_estimation.io.atomic import write_text
from lie_estimation.io.map_estimates import estimated_map_text

from .paths import resolve_file

__all__ = ["LiveMapping", "MAP_UPDATE_PERIOD", "MAP_UPDATE_TOLERANCE"]

MAP_UPDATE_PERIOD = 1.0
"""Seconds (steady clock) between two rebuilds of ``~/landmark_map`` and ``~/landmark_markers`` while mapping."""
MAP_UPDATE_TOLERANCE = 0.01
"""Metres a landmark must move (or be added) for the map messages to be rebuilt."""


class LiveMapping:
    """A part of :class:`localisation.behaviour.Localisation`: the mapped landmarks, ``~/save_map`` and the
    throttled map republication (module docstring)."""

    def _configure_mapping(self) -> None:
        """The ``~/save_map`` service and, with ``mapping``, the map update timer (steady clock)."""
        node = self.node
        self._mapping_base: collections.Counter = collections.Counter()
        self._mapping_window: dict = {}
        self._published_map: Optional[tuple] = None  # (ids, positions) of the map messages last built
        self._add(node.destroy_service, node.create_service(Trigger, "~/save_map", self._on_save_map))
        if self.config.replay_params.mapping:  # steady clock: the throttle is CPU time, whatever /clock does
            self._add(node.destroy_timer, node.create_timer(MAP_UPDATE_PERIOD, self._on_map_update,
                                                            clock=Clock(clock_type=ClockType.STEADY_TIME)))
            path = self.config.map_output_file
            if path and self.config.landmark_map_file and _same_file(path, self.config.landmark_map_file):
                self.node.get_logger().warning(f"map_output_file is the landmark_map_file {path}: ~/save_map "
                                               "replaces the input map")

    @property
    def mapping_filter(self) -> Optional[MappingFilter]:
        """The live-mapping filter (None without ``mapping``)."""
        eskf = self.timeline.eskf if self.timeline is not None else None
        return eskf if isinstance(eskf, MappingFilter) else None

    def current_map(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (n,), positions (n, dim)) of the map now: the configured landmarks and the mapped ones, by id."""
        m = self.config.landmark_map
        f = self.mapping_filter
        if f is None or not f.landmark_ids:
            return np.asarray(m.ids), np.asarray(m.positions, dtype=np.float64).reshape(len(m), m.dim)
        every = {int(j): p for j, p in zip(np.asarray(m.ids).tolist(), np.asarray(m.positions))}
        every.update(zip(f.landmark_ids, f.landmarks))
        ids = sorted(every)
        return np.array(ids, dtype=np.int64), np.array([every[j] for j in ids], dtype=np.float64).reshape(-1, m.dim)

    def mapping_counts(self) -> dict:
        """The mapping counters since configuration (summed over ~/reset), by name."""
        total = collections.Counter(self._mapping_base)
        f = self.mapping_filter
        if f is not None:
            total.update(f.counts)
        return dict(total)

    # --- the filter's rebuilds -----------------------------------------------------------------------------------
    def _keep_map(self, old: Optional[Timeline], X0: Any, P0: Any, fresh: bool) -> None:
        """After ``_build_filter``: carry the mapped landmarks of ``old`` into the new filter, unless ``fresh``
        (configure, ~/reset: they are dropped, their counters kept in the totals). The same pose object is a
        restart of the clock (~/enable): the whole state is kept; another pose (~/set_pose) replaces the pose and
        its covariance and drops its correlation with the landmarks."""
        new = self.mapping_filter
        before = old.eskf if old is not None and isinstance(old.eskf, MappingFilter) else None
        if new is None or before is None:
            return
        if fresh:
            self._mapping_base.update(before.counts)
            return
        state = before.save_state()._replace(stats=new.stats.as_tuple())
        if X0 is not before.X:
            D = before.dof
            P = before.full_covariance()
            P[:D, :] = 0.0
            P[:, :D] = 0.0
            P[:D, :D] = 0.5 * (np.asarray(P0) + np.asarray(P0).T)
            state = state._replace(x=X0, pxx=P[:D, :D].copy(), facc=None, p=P)
        new.restore_state(state)
        tl = self.timeline
        # a Timeline takes its initial state (and its first snapshot) from the filter it is given
        self.timeline = Timeline(new, tl.landmark_map, lag=self.config.replay_params.lag,
                                 noise=self.config.replay_params.noise)

    # --- ~/save_map ----------------------------------------------------------------------------------------------
    def save_map(self) -> tuple[bool, str]:
        """Write the current map to ``map_output_file`` (module docstring); (success, message)."""
        cfg = self.config
        if cfg is None:
            return False, "not configured"
        if not cfg.map_output_file:
            return False, "map_output_file is not set: give the node a map_output_file parameter to save the map to"
        path = Path(cfg.map_output_file).expanduser()
        if not path.parent.is_dir():
            why = "is not a directory" if path.parent.exists() else "does not exist"
            return False, f"cannot write {path}: the directory {path.parent} {why}"
        m, f = cfg.landmark_map, self.mapping_filter
        header = f"# Landmark map saved by the localisation node ({self.node.get_fully_qualified_name()})"
        try:
            if f is not None:
                text = map_text(f, m, header=header + f": {len(m)} known, {len(f.landmark_ids)} mapped")
                n_mapped = len(f.landmark_ids)
            else:
                ids, positions = self.current_map()
                text = estimated_map_text(m.frame_id, ids, positions, header=header + f": {len(m)} known")
                n_mapped = 0
            write_text(path, text)
        except (OSError, ValueError) as err:
            return False, f"cannot write {path}: {' '.join(str(err).split())}"
        total = len(m) + n_mapped
        if total == 0:
            return True, f"no landmarks yet: wrote an EMPTY map to {path}"
        return True, f"wrote {total} landmarks ({len(m)} known, {n_mapped} mapped) to {path}"

    def _on_save_map(self, request: Any, response: Any) -> Any:
        try:
            response.success, response.message = self.save_map()
        except Exception as err:  # pragma: no cover - defensive: the node must answer and run on
            response.success, response.message = False, f"{type(err).__name__}: {err}"
        if response.success:
            self.node.get_logger().info(f"~/save_map: {response.message}")
        else:
            self.node.get_logger().warning(f"~/save_map failed: {response.message}")
        return response

    # --- republication -------------------------------------------------------------------------------------------
    def _map_changed(self, ids: np.ndarray, positions: np.ndarray) -> bool:
        last = self._published_map
        if last is None or len(last[0]) != len(ids) or not np.array_equal(last[0], ids):
            return True
        return bool(len(ids)) and float(np.abs(positions - last[1]).max()) > MAP_UPDATE_TOLERANCE

    def _map_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The ids and positions the map messages are built from (and remembered as published)."""
        ids, positions = self.current_map()
        self._published_map = (ids, positions)
        return ids, positions

    def _on_map_update(self) -> None:
        try:
            if not self.active or self.mapping_filter is None:
                return
            ids, positions = self.current_map()
            if not self._map_changed(ids, positions):
                return
            self._map_messages = None  # rebuilt from _map_points by _publish_map (localisation.markers)
            self._publish_map()
            self._window["map_updates"] += 1
        except Exception as err:  # pragma: no cover - defensive
            self._warn("map_update", f"error updating the map messages: {type(err).__name__}: {err}")

    # --- diagnostics ---------------------------------------------------------------------------------------------
    def _mapping_diagnostics(self) -> tuple[list, list]:
        """(values, problems) of live mapping for the DiagnosticStatus (none without ``mapping``)."""
        if self.config is None or not self.config.replay_params.mapping:
            return [], []
        f = self.mapping_filter
        counts = self.mapping_counts()
        mapped = len(f.landmark_ids) if f is not None else 0
        values: list = [("landmarks_mapped", mapped), ("map_landmarks", len(self.config.landmark_map) + mapped),
                        ("max_landmarks", self.config.replay_params.max_landmarks)]
        values += [(f"mapping.{k}", v) for k, v in counts.items()]
        delta = {k: v - self._mapping_window.get(k, 0) for k, v in counts.items()}
        self._mapping_window = counts
        problems = []
        if delta.get("map_full", 0) > 0:
            problems.append((DiagnosticStatus.WARN, f"max_landmarks ({self.config.replay_params.max_landmarks}) "
                                                    f"reached: {delta['map_full']} readings of new landmarks "
                                                    "refused in the last period"))
        if delta.get("too_close", 0) > 0:
            problems.append((DiagnosticStatus.WARN, f"{delta['too_close']} new landmarks closer than "
                                                    "mapping_min_separation to another one in the last period"))
        return values, problems


def _same_file(a: str, b: str) -> bool:
    try:
        return Path(a).expanduser().resolve() == Path(resolve_file(b)).resolve()
    except Exception:  # an unresolvable input path was refused at configure; a mismatch is not a problem here
        return False
