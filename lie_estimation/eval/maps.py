"""Map error: estimated landmark positions against a reference map (the simulation's truth, a survey) after a rigid
alignment without scale.

An estimated map lives in its own frame (``localisation map``: the first pose's prior), a reference in another; the
error that says how good the map is for localisation is the residual after the best rigid motion between them:
min over T of Σ‖T·b̂_k − b_k‖² over the ids in both maps, T ∈ SE(2) (rotation about z and a translation; a 3-D
map's heights by their mean offset) or SE(3) (Kabsch/Umeyama without scale). The fit is
:func:`lie_estimation.eval.metrics.align`, the one used for the ATE, on the landmarks taken as poses without rotation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..lie.base import LieGroup
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from .metrics import align
from .trajectory import associate

__all__ = ["MapError", "map_error", "point_poses", "match_by_position", "in_truth_frame"]


def point_poses(points: np.ndarray) -> LieGroup:
    """Points (n, 2|3) as a batch of SE(2)/SE(3) poses with those translations and no rotation."""
    p = np.asarray(points, dtype=np.float64)
    d = p.shape[1]
    M = np.broadcast_to(np.eye(d + 1), (len(p), d + 1, d + 1)).copy()
    M[:, :d, d] = p
    return (SE2 if d == 2 else SE3).from_matrix(M)


@dataclass(frozen=True)
class MapError:
    """Landmark position errors after alignment: RMSE and max (m) over ``common`` ids; ``transform`` the fitted T
    (applied to the estimate); ``missing`` reference ids the estimate lacks, ``extra`` estimated ids the reference
    lacks."""

    rmse: float
    max: float
    common: int
    missing: int
    extra: int
    alignment: str
    transform: LieGroup
    errors: np.ndarray

    def to_dict(self) -> dict:
        return {"rmse_m": self.rmse, "max_m": self.max, "common": self.common, "missing": self.missing,
                "extra": self.extra, "alignment": self.alignment,
                "transform": [float(v) for v in self.transform.params]}


def map_error(estimate: Mapping[int, Any], reference: Any, alignment: str = "auto") -> MapError:
    """Errors of ``estimate`` ({id: position}) against ``reference`` (a LandmarkMap or {id: position}) over their
    common ids, after the rigid fit ``alignment`` ("se2", "se3", "none", or "auto": se2 for 2-D maps, se3 for 3-D
    ones; se2 needs ≥ 2 common landmarks, se3 ≥ 3). ValueError when there are too few."""
    ref = {int(k): np.asarray(reference[k], dtype=np.float64) for k in reference}
    est = {int(k): np.asarray(v, dtype=np.float64) for k, v in estimate.items()}
    common = sorted(set(ref) & set(est))
    dim = len(next(iter(ref.values()))) if ref else 2
    if alignment == "auto":
        alignment = "se2" if dim == 2 else "se3"
    need = {"none": 1, "se2": 2, "se3": 3}.get(alignment)
    if need is None:
        raise ValueError(f"map alignment must be auto, none, se2 or se3, got {alignment!r}")
    if len(common) < need:
        raise ValueError(f"map error: {len(common)} landmark(s) in both maps, the {alignment} alignment needs {need}")
    if alignment == "se3" and dim == 2:
        raise ValueError("map error: a 2-D map takes the se2 alignment")
    A = point_poses(np.array([est[k] for k in common]))
    B = point_poses(np.array([ref[k] for k in common]))
    T = align(A, B, alignment)
    e = np.linalg.norm(T.act(A.translation) - B.translation, axis=1)
    return MapError(float(np.sqrt(np.mean(e**2))), float(e.max()), len(common), len(set(ref) - set(est)),
                    len(set(est) - set(ref)), alignment, T, e)


def match_by_position(estimate: Mapping[int, Any], reference: Any, radius: float = 1.0) -> dict:
    """{estimated id: reference id} by mutual nearest neighbour within ``radius`` (m) in the common frame: for maps
    whose ids are not the reference's (built from id-less readings), when the map's frame is the reference's (a
    partial map, or ``initial_pose: ground_truth`` in a simulation)."""
    ref_ids = [int(k) for k in reference]
    if not ref_ids or not estimate:
        return {}
    R = np.array([np.asarray(reference[k], dtype=np.float64) for k in ref_ids])
    est_ids = [int(k) for k in estimate]
    E = np.array([np.asarray(estimate[k], dtype=np.float64) for k in est_ids])
    D = np.linalg.norm(E[:, None, :] - R[None, :, :], axis=2)
    a, b = D.argmin(axis=1), D.argmin(axis=0)
    return {est_ids[i]: ref_ids[a[i]] for i in range(len(est_ids)) if b[a[i]] == i and D[i, a[i]] <= radius}


def in_truth_frame(landmarks: Mapping[int, Any], estimates: Any, ground_truth: Any) -> dict:
    """``landmarks`` ({id: position} in the frame of the trajectory ``estimates``) moved into the frame of
    ``ground_truth`` by the rigid fit of the one trajectory to the other (se2 or se3, no scale): where a map built
    in the first pose's frame can be matched by position (:func:`match_by_position`) against a surveyed one. As
    they are when there is no ground truth or fewer than two associated poses."""
    if ground_truth is None or not landmarks:
        return dict(landmarks)
    assoc = associate(estimates, ground_truth)
    if assoc.est is None or len(assoc) < 2:
        return dict(landmarks)
    T = align(assoc.est.poses, assoc.gt.poses, "se2" if estimates.group.dim == 2 else "se3")
    return {j: T.act(np.asarray(b, dtype=np.float64)) for j, b in landmarks.items()}
