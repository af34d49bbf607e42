"""Evaluation metrics: absolute and relative trajectory error, filter consistency (NEES, NIS), and the run report.

Every definition (formula, unit, which times are compared) is written out in ``docs/metrics.md``; the docstrings
here are the short form. Errors are computed between an estimate and the ground truth *at the ground-truth times*
(:func:`lie_estimation.eval.trajectory.associate`). The consistency tests (NEES, NIS, χ², Monte Carlo) are in
:mod:`lie_estimation.eval.consistency`, re-exported here; their χ² quantiles come from scipy, imported only when a
test is run, so importing this module needs numpy alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..lie.base import LieGroup
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..lie.so2 import wrap_angle
from .consistency import (ChiSquareTest, MonteCarloConsistency, check_pose_pair, chi2_mean_test, effective_sample_size,
                          json_float, nees, nees_monte_carlo, nis)
from .trajectory import DEFAULT_MAX_DT, Trajectory, associate, dead_reckoning

__all__ = [
    "ALIGNMENTS",
    "DEFAULT_RPE_DISTANCE",
    "AteResult",
    "RpeResult",
    "ChiSquareTest",
    "MonteCarloConsistency",
    "Report",
    "align",
    "pose_errors",
    "ate",
    "rpe",
    "nees",
    "nis",
    "chi2_mean_test",
    "effective_sample_size",
    "nees_monte_carlo",
    "evaluate",
    "dead_reckoning",
]

ALIGNMENTS = ("none", "translation", "se2", "se3")
"""Alignment choices for the ATE; ``"none"`` (the default) compares the poses as estimated, in the map frame."""

DEFAULT_RPE_DISTANCE = 1.0
"""Default RPE distance (m). Long enough to span many odometry steps and several landmark corrections at walking
speed, so it measures drift rather than per-sample noise; short enough that a few-metre test loop (the paper's 2 m
radius circle is 12.6 m round) still yields dozens of pairs."""


def _rmse(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


# ----------------------------------------------------------------------------------------------------------------
# Per-pose errors and alignment
# ----------------------------------------------------------------------------------------------------------------
def pose_errors(est: LieGroup, gt: LieGroup) -> tuple[np.ndarray, np.ndarray]:
    """Signed errors of each estimate, expressed in the map frame.

    Returns:
        position error t̂ − t_gt, shape (N, dim) (m), and rotation error, shape (N, 1) for SE2 (the heading
        difference θ̂ − θ_gt wrapped to (−π, π]) or (N, 3) for SE3 (Log(R̂·R_gtᵀ), a rotation vector about the map
        axes, whose norm is the angle of R_gt⁻¹·R̂) (rad).
    """
    check_pose_pair(est, gt)
    dp = est.translation - gt.translation
    if isinstance(est, SE2):
        dth = wrap_angle(est.angle - gt.angle)[..., None]
    else:
        dth = est.rotation.lminus(gt.rotation)
    return dp, dth


def align(est: LieGroup, gt: LieGroup, method: str = "none") -> LieGroup:
    """The transform T (same group) that, applied as T∘X̂, best fits the estimated positions to the ground truth.

    Least squares on positions, min Σ‖T·t̂_k − t_gt,k‖², without scale:

    * ``"none"``: identity.
    * ``"translation"``: T is the mean offset.
    * ``"se2"``: a rotation about z and a translation (Kabsch in the x-y plane; z, if any, by its mean offset).
    * ``"se3"``: a full rotation and translation (Kabsch/Umeyama without scale; SE3 trajectories only, since a
      planar trajectory leaves the tilt undetermined).
    """
    check_pose_pair(est, gt)
    G = type(est)
    if method not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {method!r}")
    if method == "none" or est.shape[0] == 0:
        return G.identity()
    pe, pg = est.translation, gt.translation
    ce, cg = pe.mean(axis=0), pg.mean(axis=0)
    if method == "translation":
        R = np.eye(G.dim)
    elif method == "se2":
        H = (pe - ce)[:, :2].T @ (pg - cg)[:, :2]
        th = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
        R = np.eye(G.dim)
        R[:2, :2] = [[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]
    else:
        if G is not SE3:
            raise ValueError("'se3' alignment needs an SE3 trajectory; use 'se2' for a planar one")
        H = (pe - ce).T @ (pg - cg)
        U, _, Vt = np.linalg.svd(H)
        D = np.eye(3)
        D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
        R = Vt.T @ D @ U.T
    M = np.eye(G.dim + 1)
    M[: G.dim, : G.dim] = R
    M[: G.dim, G.dim] = cg - R @ ce
    return G.from_matrix(M)


# ----------------------------------------------------------------------------------------------------------------
# ATE and RPE
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class AteResult:
    """Absolute trajectory error over associated poses.

    ``position_rmse`` (m) = sqrt(mean ‖t̂ − t_gt‖²); ``rotation_rmse`` (rad) = sqrt(mean φ²) with φ the wrapped
    heading difference (SE2) or the angle of R_gt⁻¹·R̂ (SE3); ``final_*`` the same errors at the last associated
    time; ``transform`` the alignment applied to the estimate (identity for ``"none"``).
    """

    position_rmse: float
    rotation_rmse: float
    final_position: float
    final_rotation: float
    n: int
    alignment: str
    transform: LieGroup
    position_errors: np.ndarray
    rotation_errors: np.ndarray


def ate(est: LieGroup, gt: LieGroup, alignment: str = "none") -> AteResult:
    """ATE between associated pose batches (N,) (see :func:`lie_estimation.eval.trajectory.associate`)."""
    T = align(est, gt, alignment)
    est_aligned = est if alignment == "none" else T.compose(est)
    dp, dth = pose_errors(est_aligned, gt)
    pos = np.linalg.norm(dp, axis=-1)
    rot = np.linalg.norm(dth, axis=-1)
    n = int(pos.shape[0])
    return AteResult(
        position_rmse=_rmse(pos),
        rotation_rmse=_rmse(rot),
        final_position=float(pos[-1]) if n else math.nan,
        final_rotation=float(rot[-1]) if n else math.nan,
        n=n,
        alignment=alignment,
        transform=T,
        position_errors=pos,
        rotation_errors=rot,
    )


@dataclass(frozen=True, eq=False)
class RpeResult:
    """Relative pose error over a travelled distance.

    For each start i, j is the first later sample at which the ground truth's travelled path since i reaches
    ``distance``; E = (X_gt,i⁻¹ X_gt,j)⁻¹ (X̂_i⁻¹ X̂_j). ``translation_rmse`` (m) is the RMSE of ‖t(E)‖ and
    ``rotation_rmse`` (rad) that of the angle of E, over ``n_pairs`` pairs (NaN when there are none).
    """

    distance: float
    translation_rmse: float
    rotation_rmse: float
    n_pairs: int
    pairs: np.ndarray
    translation_errors: np.ndarray
    rotation_errors: np.ndarray


def rpe(est: LieGroup, gt: LieGroup, distance: float = DEFAULT_RPE_DISTANCE) -> RpeResult:
    """RPE between associated pose batches (N,), pairs chosen by path length along the ground truth."""
    check_pose_pair(est, gt)
    if not distance > 0.0:
        raise ValueError(f"RPE distance must be positive, got {distance}")
    p = gt.translation
    L = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=-1))])
    # A nanometre of slack so that a path of exactly `distance` (summed in floating point) still counts as reached.
    j = np.maximum(np.searchsorted(L, L + distance - 1e-9, side="left"), np.arange(L.size) + 1)
    i = np.flatnonzero(j < L.size)
    j = j[i]
    pairs = np.stack([i, j], axis=-1) if i.size else np.zeros((0, 2), dtype=np.int64)
    if i.size == 0:
        empty = np.zeros(0)
        return RpeResult(float(distance), math.nan, math.nan, 0, pairs, empty, empty)
    d_gt = gt[i].between(gt[j])
    d_est = est[i].between(est[j])
    E = d_gt.between(d_est)
    terr = np.linalg.norm(E.translation, axis=-1)
    rerr = np.abs(E.angle)
    return RpeResult(float(distance), _rmse(terr), _rmse(rerr), int(i.size), pairs, terr, rerr)


# ----------------------------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------------------------
def _fmt(v: float | None, digits: int = 4) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    if v == 0.0:
        return "0"
    a = abs(v)
    if a >= 1e4:
        return f"{v:,.0f}"
    if a < 1e-3:
        return f"{v:.3e}"
    return f"{v:.{digits}g}"


@dataclass
class Report:
    """Everything ``localisation replay`` prints: accuracy, consistency, counters and throughput.

    Angles are in radians, lengths in metres, times in seconds. Fields that could not be computed (no ground truth,
    no covariance, no pairs) are None or NaN and print as ``n/a``.
    """

    group: str
    n_estimates: int
    n_ground_truth: int = 0
    n_associated: int = 0
    max_dt: float = DEFAULT_MAX_DT
    alignment: str = "none"
    ate_position: float | None = None
    ate_rotation: float | None = None
    final_position: float | None = None
    final_rotation: float | None = None
    rpe_distance: float = DEFAULT_RPE_DISTANCE
    rpe_translation: float | None = None
    rpe_rotation: float | None = None
    rpe_pairs: int = 0
    nees: ChiSquareTest | None = None
    nis: ChiSquareTest | None = None
    dead_reckoning_ate_position: float | None = None
    dead_reckoning_ate_rotation: float | None = None
    counters: dict = field(default_factory=dict)
    messages: int | None = None
    run_time: float | None = None
    alignment_params: list | None = None
    """Parameters of the alignment transform applied to the estimate (None for ``"none"``)."""

    @property
    def messages_per_s(self) -> float | None:
        if self.messages is None or not self.run_time:
            return None
        return self.messages / self.run_time

    @property
    def rotation_name(self) -> str:
        return "heading" if self.group == "SE2" else "rotation"

    def to_dict(self) -> dict:
        """JSON-safe nested dict (NaN and missing values become null); keys carry their units."""
        return {
            "group": self.group,
            "samples": {
                "estimates": self.n_estimates,
                "ground_truth": self.n_ground_truth,
                "associated": self.n_associated,
                "max_dt_s": self.max_dt,
            },
            "ate": {
                "alignment": self.alignment,
                "position_rmse_m": json_float(self.ate_position),
                f"{self.rotation_name}_rmse_rad": json_float(self.ate_rotation),
            },
            "final_error": {
                "position_m": json_float(self.final_position),
                f"{self.rotation_name}_rad": json_float(self.final_rotation),
            },
            "rpe": {
                "distance_m": self.rpe_distance,
                "pairs": self.rpe_pairs,
                "translation_rmse_m": json_float(self.rpe_translation),
                "rotation_rmse_rad": json_float(self.rpe_rotation),
            },
            "nees": None if self.nees is None else self.nees.to_dict(),
            "nis": None if self.nis is None else self.nis.to_dict(),
            "dead_reckoning": None
            if self.dead_reckoning_ate_position is None
            else {
                "ate_position_rmse_m": json_float(self.dead_reckoning_ate_position),
                f"ate_{self.rotation_name}_rmse_rad": json_float(self.dead_reckoning_ate_rotation),
            },
            "counters": {str(k): (int(v) if isinstance(v, (int, np.integer)) else json_float(v))
                         for k, v in self.counters.items()},
            "throughput": {
                "messages": self.messages,
                "run_time_s": json_float(self.run_time),
                "messages_per_s": json_float(self.messages_per_s),
            },
        }

    def table(self) -> str:
        """A human-readable table: metric, value, unit/notes; aligned columns."""
        rot = self.rotation_name
        align_note = "no alignment" if self.alignment == "none" else f"{self.alignment} alignment"

        def angle(v: float | None) -> str:
            return "rad" if v is None or not math.isfinite(v) else f"rad ({math.degrees(v):.3g}°)"

        rows: list[tuple[str, str, str]] = [
            ("estimates / ground truth / associated",
             f"{self.n_estimates} / {self.n_ground_truth} / {self.n_associated}", f"max dt {self.max_dt:g} s"),
            ("ATE position RMSE", _fmt(self.ate_position), f"m, {align_note}"),
            (f"ATE {rot} RMSE", _fmt(self.ate_rotation), angle(self.ate_rotation)),
            (f"RPE translation RMSE over {self.rpe_distance:g} m", _fmt(self.rpe_translation),
             f"m, {self.rpe_pairs} pairs"),
            (f"RPE rotation RMSE over {self.rpe_distance:g} m", _fmt(self.rpe_rotation), angle(self.rpe_rotation)),
            ("final position error", _fmt(self.final_position), "m"),
            (f"final {rot} error", _fmt(self.final_rotation), angle(self.final_rotation)),
        ]
        for name, test in (("NEES", self.nees), ("NIS", self.nis)):
            if test is None:
                rows.append((f"mean {name}", "n/a", ""))
                continue
            pct = f"{100 * test.probability:g}%"
            rows.append(
                (f"mean {name} (expected {test.expected:.3g})", _fmt(test.mean),
                 f"{pct} interval [{_fmt(test.lower)}, {_fmt(test.upper)}] over {test.n}: {test.verdict}")
            )
            if test.batches:
                rows.append(
                    (f"{name} effective samples (batch means)", f"{test.n_effective:.0f}",
                     f"{pct} interval [{_fmt(test.batch_lower)}, {_fmt(test.batch_upper)}] for the mean, "
                     f"allowing for time correlation: {test.batch_verdict}")
                )
        if self.dead_reckoning_ate_position is not None:
            ratio = ""
            if self.ate_position is not None and self.dead_reckoning_ate_position:
                ratio = f", filter/dead reckoning = {self.ate_position / self.dead_reckoning_ate_position:.3g}"
            rows.append(("dead reckoning ATE position RMSE", _fmt(self.dead_reckoning_ate_position), f"m{ratio}"))
            rows.append((f"dead reckoning ATE {rot} RMSE", _fmt(self.dead_reckoning_ate_rotation),
                         angle(self.dead_reckoning_ate_rotation)))
        for k, v in self.counters.items():
            rows.append((str(k), str(v) if isinstance(v, (int, np.integer)) else _fmt(v), "count"))
        if self.messages is not None:
            rows.append(("messages", str(self.messages), ""))
        rows.append(("messages/s", _fmt(self.messages_per_s), "msg/s"))
        rows.append(("run time", _fmt(self.run_time), "s"))
        header = ("metric", "value", "unit / notes")
        w0 = max(len(r[0]) for r in rows + [header])
        w1 = max(len(r[1]) for r in rows + [header])
        lines = [f"{header[0]:<{w0}}  {header[1]:>{w1}}  {header[2]}", f"{'-' * w0}  {'-' * w1}  {'-' * 12}"]
        lines += [f"{a:<{w0}}  {b:>{w1}}  {c}".rstrip() for a, b, c in rows]
        return "\n".join(lines)


def evaluate(
    est: Trajectory,
    gt: Trajectory | None = None,
    *,
    max_dt: float = DEFAULT_MAX_DT,
    rpe_distance: float = DEFAULT_RPE_DISTANCE,
    alignment: str = "none",
    probability: float = 0.95,
    nis: ChiSquareTest | tuple[Any, Any] | None = None,
    dead_reckoning: Trajectory | None = None,
    counters: Mapping[str, Any] | None = None,
    messages: int | None = None,
    run_time: float | None = None,
) -> Report:
    """Compute the whole :class:`Report` of a run.

    Args:
        est: the estimate (with covariances for NEES).
        gt: the ground truth, same group (None: accuracy and NEES are left out).
        max_dt: association window (s), see :func:`lie_estimation.eval.trajectory.associate`.
        rpe_distance: RPE path distance (m).
        alignment: ATE alignment, one of :data:`ALIGNMENTS` (applied to the estimate and to the dead reckoning,
            each fitted separately); RPE and NEES always use the unaligned estimate.
        probability: two-sided probability of the χ² intervals.
        nis: a precomputed test, or (values, dof) of the accepted measurements' NIS.
        dead_reckoning: the odometry-only trajectory, for its ATE.
        counters: event counts (gated, dropped, late, unknown ids, ...), printed as given.
        messages: messages processed; run_time: wall time (s) of the run; together they give messages/s.
    """
    r = Report(
        group=est.group.__name__,
        n_estimates=len(est),
        n_ground_truth=0 if gt is None else len(gt),
        max_dt=float(max_dt),
        alignment=alignment,
        rpe_distance=float(rpe_distance),
        counters=dict(counters or {}),
        messages=messages,
        run_time=run_time,
    )
    if isinstance(nis, ChiSquareTest):
        r.nis = nis
    elif nis is not None:
        values, dof = nis
        r.nis = chi2_mean_test(values, dof, probability)
    if gt is None:
        return r
    assoc = associate(est, gt, max_dt)
    r.n_associated = len(assoc)
    if assoc.est is not None:
        a = ate(assoc.est.poses, assoc.gt.poses, alignment)
        r.ate_position, r.ate_rotation = a.position_rmse, a.rotation_rmse
        r.final_position, r.final_rotation = a.final_position, a.final_rotation
        if alignment != "none":
            r.alignment_params = [float(v) for v in a.transform.params]
        rp = rpe(assoc.est.poses, assoc.gt.poses, rpe_distance)
        r.rpe_translation, r.rpe_rotation, r.rpe_pairs = rp.translation_rmse, rp.rotation_rmse, rp.n_pairs
        if assoc.est.covariances is not None:
            values = nees(assoc.est.poses, assoc.est.covariances, assoc.gt.poses)
            r.nees = chi2_mean_test(values, est.group.DoF, probability)
    if dead_reckoning is not None:
        dr = associate(dead_reckoning, gt, max_dt)
        if dr.est is not None:
            d = ate(dr.est.poses, dr.gt.poses, alignment)
            r.dead_reckoning_ate_position, r.dead_reckoning_ate_rotation = d.position_rmse, d.rotation_rmse
    return r
