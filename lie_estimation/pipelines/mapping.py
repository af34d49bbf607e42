"""Offline mapping (``localisation map``): full smoothing and mapping (SAM, paper V-B) of a bag, the landmarks as
variables, written as a landmark map file that the localiser can use.

The graph is the smoother's (:func:`lie_estimation.pipelines.smooth.build_graph`): one pose per odometry / reading
stamp, motion factors, the prior on the first pose, a landmark factor per reading; every landmark id seen is a
variable, initialised from its first reading. The solution is unique only up to the gauge, a rigid motion of the
whole (every factor but the prior is invariant under X_i ← T·X_i, b_k ← T·b_k):

* **without a partial map** the prior fixes it: the map's frame is that of the first pose's prior, ``initial_pose``
  (``ground_truth``, the default, puts it in the ground truth's frame when the bag has one; ``identity``, or a bag
  without ground truth, makes the map frame the robot's first pose). The landmarks' marginal covariances are
  conditioned on the first pose (held fixed, as in a pose graph whose first vertex is fixed): they say how well the
  bag determines the map relative to where the robot started, not how well the prior knows that start.
* **with a partial map** (``PARTIAL.yaml``) its landmarks are fixed variables in its frame and anchor the gauge; the
  ids it lacks are estimated and added (the output holds all of its landmarks, seen or not); the prior on the first pose is weak (σ = ``PARTIAL_PRIOR_SIGMA``). The
  marginals are then in the map frame.

Each estimated landmark gets its marginal covariance (a block of H⁻¹ at the optimum) and its number of readings,
the optional ``covariance`` / ``readings`` keys of :mod:`lie_estimation.io.map_estimates`. With a reference map (the
simulation's truth, a survey) the result has the map error after a rigid alignment
(:func:`lie_estimation.eval.maps.map_error`) and, with ``/ground_truth`` in the bag, the trajectory ATE
(the smoother's report).

Readings without ids (id NO_ID) are given ids first by one run of the live-mapping filter over the bag
(:func:`associate_events`: JCBB and the tentative list); what it left unassociated is not in the graph.

Cost: one sparse solve per landmark coordinate for the marginals, on top of the smoothing itself.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import numpy as np

from ..eval.maps import MapError, in_truth_frame, map_error, match_by_position
from ..filter.assembly import make_filter
from ..filter.association import NO_ID
from ..filter.timeline import LandmarkEvent
from ..io.atomic import write_text
from ..io.map_estimates import estimated_map_text
from ..sensors.landmarks import LandmarkMap
from ..smoothing.graph import Graph
from ..smoothing.solver import SolverOptions, marginal_covariances
from .params import ReplayParams
from .replay import run_filter
from .smooth import SmoothResult, smooth_bag

__all__ = ["MappingResult", "map_bag", "landmark_readings", "landmark_marginals", "associate_events"]


@dataclasses.dataclass
class MappingResult:
    """A map built from a bag: positions of every landmark (``ids`` order), the estimated ones' covariances and
    readings, the frame, the smoothing run behind it, and the map errors against a reference (None without one)."""

    frame_id: str
    ids: np.ndarray
    positions: np.ndarray
    covariances: dict
    readings: dict
    known: frozenset
    """Ids fixed by the partial map (not estimated)."""
    smooth: SmoothResult
    error: Optional[MapError] = None
    """Estimated landmarks against the reference, after the rigid alignment."""
    error_in_frame: Optional[MapError] = None
    """The same without alignment (meaningful when the map's frame is the reference's: a partial map, or
    ``initial_pose: ground_truth`` in a simulated world)."""

    @property
    def landmark_map(self) -> LandmarkMap:
        """The map as the localiser reads it (positions only)."""
        if not len(self.ids):
            return LandmarkMap({}, frame_id=self.frame_id, dim=self.smooth.group.dim)
        return LandmarkMap.from_arrays(self.ids, self.positions, frame_id=self.frame_id)

    def text(self, header: str = "") -> str:
        """The map file's text (:func:`lie_estimation.io.map_estimates.estimated_map_text`)."""
        return estimated_map_text(self.frame_id, self.ids, self.positions, self.covariances, self.readings, header)

    def write(self, path: Any, overwrite: bool = False, header: str = "") -> None:
        """Write the map YAML atomically (temporary file, then rename)."""
        write_text(path, self.text(header), overwrite=overwrite)


def landmark_readings(graph: Graph) -> dict:
    """{id: number of landmark factors on ("b", id)} over the graph's factor batches."""
    counts: dict = {}
    for batch in graph.factors:
        for keys in batch.keys:
            for k in keys:
                if isinstance(k, tuple) and len(k) == 2 and k[0] == "b":
                    counts[k[1]] = counts.get(k[1], 0) + 1
    return counts


def landmark_marginals(graph: Graph, ids: list, gauge: Optional[Any] = None) -> dict:
    """{id: (dim, dim)} marginal covariances of the landmarks ("b", id) at the graph's values; ``gauge`` a variable
    held fixed while they are computed (the first pose, when nothing else fixes the frame)."""
    if not ids:
        return {}
    if gauge is not None:
        graph.set_fixed(gauge, True)
    try:
        covs = marginal_covariances(graph, [("b", j) for j in ids])
    finally:
        if gauge is not None:
            graph.set_fixed(gauge, False)
    return {j: covs[("b", j)] for j in ids}


def associate_events(params: ReplayParams) -> Any:
    """The ``relabel`` of :func:`~lie_estimation.pipelines.smooth.smooth_bag` for id-less readings: when a bag has
    readings with id NO_ID, the live-mapping filter (``mapping: true``: JCBB and the tentative list,
    docs/mapping.md) runs over it once and each id-less reading takes the id of the landmark it updated (or
    created); readings it left unassociated (clutter, tentative sightings), and those of landmarks it removed again
(provisional ones never seen after their promotion), are dropped from the graph."""

    def relabel(events: list, group: type, X0: Any, P0: Any, landmark_map: Any, model: str) -> list:
        if not any(isinstance(e, LandmarkEvent) and np.any(np.asarray(e.ids) == NO_ID) for e in events):
            return events
        lmap = landmark_map if landmark_map is not None else LandmarkMap({}, dim=group.dim)
        final: dict = {}  # event key -> its last corrections (a relabelling rewind revises them)
        mapping = dataclasses.replace(params, mapping=True)
        timeline = make_filter(group, mapping, lmap, X0, P0, model=model, callback=lambda e: final.__setitem__(
            e.event_key, e.corrections) if e.kind == "landmarks" else None)
        run_filter(events, timeline)
        done: dict = {}  # stamp -> the corrections of its landmark events, in arrival order
        for key in sorted(final):
            done.setdefault(key[0], []).append(final[key])
        # a landmark the filter removed again (a provisional one never seen after its promotion: clutter) is not
        # in the graph either
        alive = set(timeline.eskf.landmark_ids) | {int(j) for j in lmap.ids.tolist()}
        out = []
        for e in events:
            if not isinstance(e, LandmarkEvent) or not np.any(np.asarray(e.ids) == NO_ID):
                out.append(e)
                continue
            queue = done.get(e.stamp_ns)
            corrections = queue.pop(0) if queue else ()
            ids = np.asarray(e.ids).reshape(-1).astype(np.int64)
            new = np.array([c.id if c.id is not None and c.reason in ("accepted", "gated", "added") else NO_ID
                            for c in corrections] if len(corrections) == len(ids) else ids, dtype=np.int64)
            keep = (new != NO_ID) & np.isin(new, np.fromiter(alive, dtype=np.int64, count=len(alive)))
            if keep.any():
                C = np.asarray(e.covariances)
                cov = C[keep] if C.ndim >= 1 and C.shape[:1] == (len(ids),) else C
                out.append(LandmarkEvent(e.stamp_ns, new[keep], np.asarray(e.points)[keep], cov))
        return out

    return relabel


def map_bag(bag_path: Any, params: Optional[ReplayParams] = None, partial: Any = None, mode: Optional[str] = None,
            options: Optional[SolverOptions] = None, reference: Any = None) -> MappingResult:
    """Build the landmark map of a bag (module docstring). ``partial`` a map file or LandmarkMap whose landmarks are
    known; ``reference`` a map file or LandmarkMap to measure the map error against; ``mode`` (or ``params.mode``)
    the group when there is no partial map."""
    params = params or ReplayParams()
    known_map = partial if partial is None or isinstance(partial, LandmarkMap) else LandmarkMap.from_file(partial)
    if known_map is not None:
        res = smooth_bag(bag_path, known_map, params, options=options, mode=mode, partial=True,
                         relabel=associate_events(params))
    else:
        res = smooth_bag(bag_path, None, params, options=options, mode=mode, relabel=associate_events(params))
    graph = res.graph
    known = frozenset(int(j) for j in known_map.ids) if known_map is not None else frozenset()
    estimated = sorted(j for j in res.landmarks if j not in known)
    covs = landmark_marginals(graph, estimated, gauge=("x", 0) if known_map is None else None)
    counts = landmark_readings(graph)
    # every landmark of the partial map (seen or not) and every estimated one
    every = {int(j): np.asarray(known_map[int(j)]) for j in known} if known_map is not None else {}
    every.update((j, res.landmarks[j]) for j in estimated)
    ids = sorted(every)
    dim = res.group.dim
    positions = np.array([every[j] for j in ids], dtype=np.float64).reshape(len(ids), dim)
    frame_id = known_map.frame_id if known_map is not None else "map"
    out = MappingResult(frame_id, np.array(ids, dtype=np.int64), positions, covs,
                        {j: counts.get(j, 0) for j in estimated}, known, res)
    if reference is not None:
        ref = reference if isinstance(reference, LandmarkMap) else LandmarkMap.from_file(reference)
        if ref.dim != dim:
            raise ValueError(f"the reference map is {ref.dim}-D, the bag's landmarks are {dim}-D")
        est = {j: res.landmarks[j] for j in estimated}
        if not set(est) & set(ref.ids.tolist()):  # ids of id-less mapping: matched by position
            match = match_by_position(in_truth_frame(est, res.estimates, res.ground_truth), ref)
            est = {match[j]: b for j, b in est.items() if j in match}
        out.error = map_error(est, ref)
        out.error_in_frame = map_error(est, ref, "none")
    return out

