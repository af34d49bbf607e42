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
from typing import Any, Optional, Sequence

__all__ = ["WhitenessMonitor", "nis_interval", "whiteness_verdict", "format_whiteness"]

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
    """One sensor's sums over the current block of updates, and the last complete block's."""

    __slots__ = ("n", "d2", "m", "uu", "ul", "last", "total", "done")

    def __init__(self) -> None:
        self.n = self.m = self.total = 0
        self.d2 = self.uu = self.ul = self.last = 0.0
        self.done: Optional[tuple] = None


class WhitenessMonitor:
    """Windowed NIS and lag-1 autocorrelation of the normalised innovations, per sensor (module docstring).

    ``window``: the number of updates per sensor a window covers (≥ 10). The windows are consecutive blocks: the
    report shows the last complete block, or the current one while it holds more than half a window (or while the
    first one fills). Running sums, not a stored history: the monitor costs a few additions per update. Gated
    updates are counted too (their innovations are the evidence of over-confidence); invalid ones never reach it.
    """

    def __init__(self, window: int = 200) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 10:
            raise ValueError(f"the whiteness window must be an integer >= 10 updates, got {window!r}")
        self.window = window
        self._streams: dict = {}

    def _stream(self, sensor: str) -> _Stream:
        s = self._streams.get(sensor)
        if s is None:
            s = self._streams[sensor] = _Stream()
        return s

    def observe(self, sensor: str, d2: float, u: Sequence[float]) -> None:
        """One update of ``sensor``: its NIS d² and normalised innovation u (length m)."""
        s = self._stream(sensor)
        last, uu, ul = s.last, s.uu, s.ul
        for x in u:
            uu += x * x
            ul += x * last
            last = x
        s.last, s.uu, s.ul = last, uu, ul
        s.n += 1
        s.m += len(u)
        s.d2 += d2
        s.total += 1
        if s.n >= self.window:
            self._close(s)

    def observe2(self, sensor: str, d2: float, u0: float, u1: float) -> None:
        """:meth:`observe` for a 2-vector u = (u0, u1), written out (the scalar SE2 update's)."""
        s = self._streams.get(sensor) or self._stream(sensor)
        s.uu += u0 * u0 + u1 * u1
        s.ul += u0 * s.last + u1 * u0
        s.last = u1
        s.n += 1
        s.m += 2
        s.d2 += d2
        s.total += 1
        if s.n >= self.window:
            self._close(s)

    @staticmethod
    def _close(s: _Stream) -> None:
        s.done = (s.n, s.d2, s.m, s.uu, s.ul)
        s.n = s.m = 0
        s.d2 = s.uu = s.ul = 0.0

    def report(self, sensor: Optional[str] = None) -> dict:
        """Per sensor (or the one named): ``n`` (updates in the window), ``total``, ``mean_nis``, ``dof`` (mean
        m), ``nis_interval`` (95 %), ``rho1``, ``rho_bound`` and ``verdict`` (:func:`whiteness_verdict`)."""
        names = sorted(self._streams) if sensor is None else [sensor]
        out = {}
        for name in names:
            s = self._streams.get(name)
            if s is None:
                continue
            block = (s.n, s.d2, s.m, s.uu, s.ul)
            if s.done is not None and 2 * s.n <= self.window:
                block = s.done
            if block[0] > 0:
                out[name] = _summary(*block, s.total)
        return out


def _summary(n: int, d2: float, m: int, uu: float, ul: float, total: int) -> dict:
    mean_nis = d2 / n
    interval = nis_interval(n, m)
    rho1 = ul / uu if uu > 0.0 else 0.0  # about zero, the innovations' known mean
    bound = _RHO_Z / math.sqrt(max(m - 1, 1))
    return {"n": n, "total": total, "mean_nis": mean_nis, "dof": m / n, "nis_interval": interval, "rho1": rho1,
            "rho_bound": bound, "verdict": whiteness_verdict(mean_nis, interval, rho1, bound)}


def format_whiteness(report: dict[str, Any]) -> list[str]:
    """Lines for a text report, one per sensor."""
    lines = []
    for name, r in report.items():
        lo, hi = r["nis_interval"]
        lines.append(f"{name}: mean NIS {r['mean_nis']:.3f} (dof {r['dof']:.0f}, 95% [{lo:.3f}, {hi:.3f}] over "
                     f"the last {r['n']} updates), lag-1 autocorrelation {r['rho1']:+.3f} (|bound| "
                     f"{r['rho_bound']:.3f}): {r['verdict']}")
    return lines
