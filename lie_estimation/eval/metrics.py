"""Evaluation metrics: absolute and relative trajectory error, filter consistency (NEES, NIS), and the run report.

Every definition (formula, unit, which times are compared) is written out in ``docs/metrics.md``; the docstrings
here are the short form. Errors are computed between an estimate and the ground truth *at the ground-truth times*
(:func:`lie_estimation.eval.trajectory.associate`). The χ² quantiles come from scipy, imported only when a consistency
test is run, so importing this module needs numpy alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np

from ..lie.base import LieGroup
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..lie.so2 import wrap_angle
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


def _check_pair(est: LieGroup, gt: LieGroup) -> None:
    if type(est) is not type(gt) or type(est) not in (SE2, SE3):
        raise TypeError(f"need two SE2 or two SE3 batches, got {type(est).__name__} and {type(gt).__name__}")
    if est.shape != gt.shape:
        raise ValueError(f"estimate and ground truth batch shapes differ: {est.shape} vs {gt.shape}")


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
    _check_pair(est, gt)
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
    _check_pair(est, gt)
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
    _check_pair(est, gt)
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
# Consistency
# ----------------------------------------------------------------------------------------------------------------
def nees(est: LieGroup, covariances: Any, gt: LieGroup) -> np.ndarray:
    """Normalised estimation error squared per pose: e = X_gt ⊖ X̂ = Log(X̂⁻¹·X_gt), NEES = eᵀ P⁻¹ e.

    ``covariances`` (N, DoF, DoF) are the estimate's local-tangent covariances, the frame e lives in. Raises
    ValueError naming the first sample whose covariance is not positive definite.
    """
    _check_pair(est, gt)
    P = np.asarray(covariances, dtype=np.float64)
    if P.shape != est.shape + (est.DoF, est.DoF):
        raise ValueError(f"covariances must have shape {est.shape + (est.DoF, est.DoF)}, got {P.shape}")
    e = gt.rminus(est)
    try:
        Lc = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        bad = next(k for k in range(P.shape[0]) if not _is_pd(P[k]))
        raise ValueError(f"covariance {bad} is not positive definite") from None
    # eᵀ P⁻¹ e = ‖L⁻¹ e‖² with P = L Lᵀ.
    z = np.linalg.solve(Lc, e[..., None])[..., 0]
    return np.sum(z * z, axis=-1)


def _is_pd(P: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(P)
        return True
    except np.linalg.LinAlgError:
        return False


def nis(innovations: Sequence[Any], S: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Normalised innovation squared νᵀ S⁻¹ ν for each (innovation ν, innovation covariance S) pair.

    The pairs may have different sizes (e.g. 2D and 3D landmarks); returns (values, dof) with dof = len(ν).
    """
    if len(innovations) != len(S):
        raise ValueError(f"{len(innovations)} innovations for {len(S)} covariances")
    values = np.empty(len(innovations))
    dofs = np.empty(len(innovations), dtype=np.int64)
    for k, (v, s) in enumerate(zip(innovations, S)):
        v = np.atleast_1d(np.asarray(v, dtype=np.float64))
        s = np.atleast_2d(np.asarray(s, dtype=np.float64))
        if s.shape != (v.size, v.size):
            raise ValueError(f"innovation {k} has size {v.size} but its covariance has shape {s.shape}")
        values[k] = float(v @ np.linalg.solve(s, v))
        dofs[k] = v.size
    return values, dofs


def _verdict(mean: float, lower: float, upper: float) -> str:
    if mean > upper:
        return "over-confident"
    if mean < lower:
        return "under-confident"
    return "consistent"


@dataclass(frozen=True)
class ChiSquareTest:
    """Two-sided χ² test of a mean of normalised squared errors.

    For n independent samples, sample k χ²-distributed with d_k degrees of freedom, the sum is χ²(Σd_k); so the
    mean lies in [χ²⁻¹((1−p)/2; Σd_k), χ²⁻¹((1+p)/2; Σd_k)] / n with probability p. ``expected`` = Σd_k / n.

    The NEES and NIS of one filter run are not independent: an error lasts as long as the filter takes to correct
    it, so successive samples are correlated and the χ² interval, which narrows as 1/√n, is too strict for a long
    run. ``batch_lower``/``batch_upper`` is the acceptance region that allows for the correlation: the same χ²
    interval for ``n_effective`` independent samples, estimated from ``batches`` contiguous batches of
    ``batch_length`` samples (:func:`effective_sample_size`; NaN and 0 with fewer than 100 samples).
    """

    mean: float
    expected: float
    lower: float
    upper: float
    n: int
    dof_total: int
    probability: float
    batch_lower: float = math.nan
    batch_upper: float = math.nan
    batches: int = 0
    batch_length: int = 0
    n_effective: float = math.nan

    @property
    def consistent(self) -> bool | None:
        """Whether the mean lies inside the interval (None without samples)."""
        if self.n == 0:
            return None
        return bool(self.lower <= self.mean <= self.upper)

    @property
    def verdict(self) -> str:
        """``"consistent"``, ``"over-confident"`` (mean above the interval), ``"under-confident"`` or ``"n/a"``."""
        return _verdict(self.mean, self.lower, self.upper) if self.n else "n/a"

    @property
    def batch_verdict(self) -> str:
        """:attr:`verdict` against the batch-means region (``"n/a"`` without it)."""
        return _verdict(self.mean, self.batch_lower, self.batch_upper) if self.batches else "n/a"

    def to_dict(self) -> dict:
        return {
            "mean": _json_float(self.mean),
            "expected": _json_float(self.expected),
            "lower": _json_float(self.lower),
            "upper": _json_float(self.upper),
            "n": self.n,
            "dof_total": self.dof_total,
            "probability": self.probability,
            "consistent": self.consistent,
            "verdict": self.verdict,
            "batch_means": {
                "lower": _json_float(self.batch_lower),
                "upper": _json_float(self.batch_upper),
                "batches": self.batches,
                "batch_length": self.batch_length,
                "n_effective": _json_float(self.n_effective),
                "verdict": self.batch_verdict,
            },
        }


def effective_sample_size(values: Any, batches: Optional[int] = None) -> Optional[tuple[float, int, int]]:
    """(effective number of independent samples n_eff, number of batches b, batch length B) of a time-correlated
    sequence, by the method of batch means; None for fewer than 100 values.

    The sequence (in time order) is cut into b contiguous batches of B samples (b = ⌊√n⌋ by default; the last
    n − b·B samples are left out). When B is much longer than the correlation time the batch means are nearly
    independent, and B·Var(batch means)/Var(samples) estimates the integrated autocorrelation time τ (1 for
    independent samples; taken as at least 1), so n_eff = n/τ. The ratio does not depend on the samples' scale, so
    a filter whose covariance is off by a factor gets the same n_eff as a consistent one.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    n = x.size
    if n < 100:
        return None
    b = int(math.isqrt(n)) if batches is None else int(batches)
    if not 2 <= b <= n // 2:
        raise ValueError(f"batches must be between 2 and half the number of values ({n}), got {batches!r}")
    B = n // b
    var = float(x.var(ddof=1))
    if not var > 0.0:
        return float(n), b, B
    means = x[: b * B].reshape(b, B).mean(axis=1)
    tau = max(1.0, B * float(means.var(ddof=1)) / var)
    return n / tau, b, B


def chi2_mean_test(values: Any, dof: Union[int, Any], probability: float = 0.95) -> ChiSquareTest:
    """Test the mean of NEES or NIS samples against the χ² interval for ``n`` samples (see :class:`ChiSquareTest`).

    ``dof`` is one number for all samples or one per sample; ``values`` in time order, for the batch-means region
    that allows for their correlation.
    """
    from scipy.stats import chi2

    x = np.asarray(values, dtype=np.float64).ravel()
    n = int(x.size)
    d = np.broadcast_to(np.asarray(dof, dtype=np.int64), x.shape)
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    if n == 0:
        return ChiSquareTest(math.nan, math.nan, math.nan, math.nan, 0, 0, probability)
    total = int(d.sum())
    lo, hi = chi2.ppf([(1.0 - probability) / 2.0, (1.0 + probability) / 2.0], total) / n
    expected = total / n
    ess = effective_sample_size(x)
    if ess is None:
        return ChiSquareTest(float(x.mean()), expected, float(lo), float(hi), n, total, probability)
    n_eff, b, B = ess
    blo, bhi = chi2.ppf([(1.0 - probability) / 2.0, (1.0 + probability) / 2.0], expected * n_eff) / n_eff
    return ChiSquareTest(float(x.mean()), expected, float(lo), float(hi), n, total, probability,
                         float(blo), float(bhi), b, B, float(n_eff))


@dataclass(frozen=True, eq=False)
class MonteCarloConsistency:
    """NEES (or NIS) of M runs at the same K times.

    ``per_time`` (K,) is the average over runs at each time, with the per-time interval
    [``lower``, ``upper``] = χ²⁻¹((1∓p)/2; M·d)/M; ``fraction_inside`` is the share of times inside it (≈ p for a
    consistent filter). ``overall`` tests the grand mean over runs and times against the same M-run interval: the
    errors of one run are correlated in time, so averaging over time narrows the spread by an unknown factor, and
    the M-run interval (which assumes no narrowing) is the conservative acceptance region.
    """

    per_time: np.ndarray
    lower: float
    upper: float
    fraction_inside: float
    overall: ChiSquareTest


def nees_monte_carlo(values: Any, dof: int, probability: float = 0.95) -> MonteCarloConsistency:
    """Consistency of a Monte Carlo set: ``values`` (M runs, K times) of NEES with ``dof`` degrees of freedom."""
    from scipy.stats import chi2

    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"values must have shape (runs, times) with both non-zero, got {x.shape}")
    m = x.shape[0]
    per_time = x.mean(axis=0)
    lo, hi = chi2.ppf([(1.0 - probability) / 2.0, (1.0 + probability) / 2.0], m * dof) / m
    inside = float(np.mean((per_time >= lo) & (per_time <= hi)))
    overall = ChiSquareTest(float(x.mean()), float(dof), float(lo), float(hi), m, m * dof, probability)
    return MonteCarloConsistency(per_time, float(lo), float(hi), inside, overall)


# ----------------------------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------------------------
def _json_float(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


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
                "position_rmse_m": _json_float(self.ate_position),
                f"{self.rotation_name}_rmse_rad": _json_float(self.ate_rotation),
            },
            "final_error": {
                "position_m": _json_float(self.final_position),
                f"{self.rotation_name}_rad": _json_float(self.final_rotation),
            },
            "rpe": {
                "distance_m": self.rpe_distance,
                "pairs": self.rpe_pairs,
                "translation_rmse_m": _json_float(self.rpe_translation),
                "rotation_rmse_rad": _json_float(self.rpe_rotation),
            },
            "nees": None if self.nees is None else self.nees.to_dict(),
            "nis": None if self.nis is None else self.nis.to_dict(),
            "dead_reckoning": None
            if self.dead_reckoning_ate_position is None
            else {
                "ate_position_rmse_m": _json_float(self.dead_reckoning_ate_position),
                f"ate_{self.rotation_name}_rmse_rad": _json_float(self.dead_reckoning_ate_rotation),
            },
            "counters": {str(k): (int(v) if isinstance(v, (int, np.integer)) else _json_float(v))
                         for k, v in self.counters.items()},
            "throughput": {
                "messages": self.messages,
                "run_time_s": _json_float(self.run_time),
                "messages_per_s": _json_float(self.messages_per_s),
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
