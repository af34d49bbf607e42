"""Filter consistency: NEES and NIS, the χ² test of their mean (allowing for time correlation by batch means), and
the Monte Carlo test over runs.

The definitions are in ``docs/metrics.md`` ("Consistency"); :mod:`lie_estimation.eval.metrics` puts them in the
run report (and re-exports them). The χ² quantiles come from scipy, imported only when a test is run, so importing
this module needs numpy alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional, Sequence, Union

import numpy as np

from ..lie.base import LieGroup
from ..lie.se2 import SE2
from ..lie.se3 import SE3

__all__ = ["ChiSquareTest", "MonteCarloConsistency", "check_pose_pair", "chi2_mean_test", "effective_sample_size",
           "json_float", "nees", "nees_monte_carlo", "nis"]


def check_pose_pair(est: LieGroup, gt: LieGroup) -> None:
    """TypeError unless ``est`` and ``gt`` are two SE2 or two SE3 batches, ValueError unless of one batch shape (what
    every metric compares)."""
    if type(est) is not type(gt) or type(est) not in (SE2, SE3):
        raise TypeError(f"need two SE2 or two SE3 batches, got {type(est).__name__} and {type(gt).__name__}")
    if est.shape != gt.shape:
        raise ValueError(f"estimate and ground truth batch shapes differ: {est.shape} vs {gt.shape}")


def json_float(v: Any) -> float | None:
    """A float for JSON: None for None, NaN and infinities (``json.dumps(allow_nan=False)`` accepts the result)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def nees(est: LieGroup, covariances: Any, gt: LieGroup) -> np.ndarray:
    """Normalised estimation error squared per pose: e = X_gt ⊖ X̂ = Log(X̂⁻¹·X_gt), NEES = eᵀ P⁻¹ e.

    ``covariances`` (N, DoF, DoF) are the estimate's local-tangent covariances, the frame e lives in. Raises
    ValueError naming the first sample whose covariance is not positive definite.
    """
    check_pose_pair(est, gt)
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
            "mean": json_float(self.mean),
            "expected": json_float(self.expected),
            "lower": json_float(self.lower),
            "upper": json_float(self.upper),
            "n": self.n,
            "dof_total": self.dof_total,
            "probability": self.probability,
            "consistent": self.consistent,
            "verdict": self.verdict,
            "batch_means": {
                "lower": json_float(self.batch_lower),
                "upper": json_float(self.batch_upper),
                "batches": self.batches,
                "batch_length": self.batch_length,
                "n_effective": json_float(self.n_effective),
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
