"""Innovation whiteness: is the filter's stated uncertainty consistent with its own innovations?

A consistent filter's innovations z_k = y_k ⊖ ŷ_k are zero-mean, white, with covariance Z_k = H P Hᵀ + R. Two
checks need no ground truth (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, section 5.4):

* **NIS over a window.** The sum of the last N normalised innovations squared d²_k = z_kᵀ Z_k⁻¹ z_k is χ²(Σ m_k)
  for a consistent filter; its mean against the two-sided 95 % interval of χ²(Σ m_k) / N says whether the filter is
  over-confident (mean NIS too high: noise stated too small) or under-confident (too low).
* **Lag-1 autocorrelation** of the normalised innovations u_k = L_kᵀ z_k (Z_k⁻¹ = L_k L_kᵀ, so u_k ~ N(0, I)),
  taken as one stream per sensor in processing order: for white innovations it is ~N(0, 1/n); |ρ₁| above
  2.576/√n (99 %) flags innovations correlated in time, which a scale of the noise cannot fix (an unmodelled
  bias, delay or shared error: the stereo dataset3 reference of docs/datasets.md, the landmarks of one scan sharing
  the pose error).

:class:`WhitenessMonitor` keeps both over a sliding window per sensor; the filter feeds it through the innovation
hook of :mod:`lie_estimation.filter.adaptation`. Replay's report and the node's ``/diagnostics`` show
:meth:`WhitenessMonitor.report`. scipy (χ² quantiles) is imported on first report only.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Optional, Sequence

__all__ = ["WhitenessMonitor", "nis_interval", "whiteness_verdict"]

_RHO_Z = 2.576  # two-sided 99 % normal quantile: the bound |ρ₁| ≤ 2.576/√n of a white stream


def nis_interval(n: int, dof_sum: int, probability: float = 0.95) -> tuple[float, float]:
    """The two-sided ``probability`` interval of the mean NIS of n updates of Σ m = ``dof_sum`` dimensions."""
    from scipy.stats import chi2  # deferred: scipy

    a = 0.5 * (1.0 - probability)
    return float(chi2.ppf(a, dof_sum)) / n, float(chi2.ppf(1.0 - a, dof_sum)) / n


def whiteness_verdict(mean_nis: float, interval: tuple, rho1: float, rho_bound: float) -> str:
    """One word for a window: ``consistent``, ``over-confident`` (NIS above its interval), ``under-confident``
    (below) or ``correlated`` (NIS inside but |ρ₁| above its bound)."""
    if mean_nis > interval[1]:
        return "over-confident"
    if mean_nis < interval[0]:
        return "under-confident"
    if abs(rho1) > rho_bound:
        return "correlated"
    return "consistent"


class _Stream:
    """One sensor's window: (d², m) per update and the normalised innovation components in order."""

    __slots__ = ("nis", "u", "total")

    def __init__(self, window: int, max_dim: int) -> None:
        self.nis: deque = deque(maxlen=window)
        self.u: deque = deque(maxlen=window * max_dim)
        self.total = 0


class WhitenessMonitor:
    """Sliding-window NIS and lag-1 autocorrelation of the normalised innovations, per sensor (module docstring).

    ``window``: the number of updates per sensor the statistics cover (≥ 10). Gated updates are counted too (their
    innovations are the evidence of over-confidence); invalid ones never reach the monitor.
    """

    def __init__(self, window: int = 200) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 10:
            raise ValueError(f"the whiteness window must be an integer >= 10 updates, got {window!r}")
        self.window = window
        self._streams: dict = {}

    def observe(self, sensor: str, d2: float, u: Sequence[float]) -> None:
        """One update of ``sensor``: its NIS d² and normalised innovation u (length m)."""
        s = self._streams.get(sensor)
        if s is None:
            s = self._streams[sensor] = _Stream(self.window, 8)
        s.nis.append((d2, len(u)))
        s.u.extend(u)
        s.total += 1

    def report(self, sensor: Optional[str] = None) -> dict:
        """Per sensor (or the one named): ``n`` (updates in the window), ``total``, ``mean_nis``, ``dof`` (mean
        m), ``nis_interval`` (95 %), ``rho1``, ``rho_bound`` and ``verdict`` (:func:`whiteness_verdict`)."""
        names = sorted(self._streams) if sensor is None else [sensor]
        return {name: self._one(self._streams[name]) for name in names if name in self._streams}

    @staticmethod
    def _one(s: _Stream) -> dict:
        n = len(s.nis)
        dof_sum = sum(m for _, m in s.nis)
        mean_nis = sum(d for d, _ in s.nis) / n
        interval = nis_interval(n, dof_sum)
        u = list(s.u)
        rho1 = _lag1(u)
        bound = _RHO_Z / math.sqrt(max(len(u) - 1, 1))
        return {"n": n, "total": s.total, "mean_nis": mean_nis, "dof": dof_sum / n, "nis_interval": interval,
                "rho1": rho1, "rho_bound": bound, "verdict": whiteness_verdict(mean_nis, interval, rho1, bound)}


def _lag1(u: Sequence[float]) -> float:
    """Lag-1 autocorrelation about zero (the innovations' known mean): Σ u_k u_{k+1} / Σ u_k²."""
    if len(u) < 2:
        return 0.0
    den = sum(x * x for x in u)
    if den <= 0.0:
        return 0.0
    return sum(a * b for a, b in zip(u, u[1:] if isinstance(u, list) else list(u)[1:])) / den


def format_whiteness(report: dict[str, Any]) -> list[str]:
    """Lines for a text report, one per sensor."""
    lines = []
    for name, r in report.items():
        lo, hi = r["nis_interval"]
        lines.append(f"{name}: mean NIS {r['mean_nis']:.3f} (dof {r['dof']:.0f}, 95% [{lo:.3f}, {hi:.3f}] over "
                     f"the last {r['n']} updates), lag-1 autocorrelation {r['rho1']:+.3f} (|bound| "
                     f"{r['rho_bound']:.3f}): {r['verdict']}")
    return lines
