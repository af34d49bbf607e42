"""Lost (kidnapped) detection: a windowed consistency test on the filter's landmark innovations.

A tracking filter's innovations are χ²(dof)-distributed (the NIS, d² = zᵀZ⁻¹z); a reading beyond the
``probability`` quantile is an outlier, rare (1 − probability) when the filter knows where it is. After a kidnap
(the robot moved and the odometry did not see it) every reading is one: the filter gates them all and coasts on
the odometry, confidently wrong. :class:`LostDetector` keeps the last ``window`` readings and declares the filter
lost when at least ``fraction`` of them are outliers: with the defaults (10 readings, 8 outliers) a consistent
filter is declared lost with a probability ~C(10,8)·(10⁻³)⁸, never in practice, and a kidnapped one within 8
readings. The outlying run's first stamp is where the re-initialisation's window starts (the readings before it
still describe the old pose).
"""

from __future__ import annotations

import collections
import math
from typing import Iterable, Optional

from .eskf import gate_threshold

__all__ = ["LostDetector"]


class LostDetector:
    """Declares the filter lost when ≥ ``fraction`` of its last ``window`` landmark readings are outliers at
    ``probability`` (module docstring)."""

    def __init__(self, window: int = 10, fraction: float = 0.8, probability: float = 0.999) -> None:
        if window < 1 or not 0.0 < fraction <= 1.0 or not 0.0 < probability < 1.0:
            raise ValueError("LostDetector needs window >= 1, fraction in (0, 1] and probability in (0, 1)")
        self.window, self.fraction, self.probability = int(window), float(fraction), float(probability)
        self._recent: collections.deque = collections.deque(maxlen=self.window)

    def reset(self) -> None:
        """Forget the recent readings (after a (re)initialisation)."""
        self._recent.clear()

    def update(self, stamp_ns: int, corrections: Iterable) -> bool:
        """Add one message's corrections (``d2`` and ``dof`` each; unknown and invalid ones are skipped); True when
        the window now says lost."""
        for c in corrections:
            d2 = getattr(c, "d2", math.nan)
            if not math.isfinite(d2):
                continue
            self._recent.append((int(stamp_ns), d2 > gate_threshold(self.probability, int(c.dof))))
        return self.lost

    @property
    def lost(self) -> bool:
        """Whether the window holds ``window`` readings, ≥ ``fraction`` of them outliers."""
        n = len(self._recent)
        return n == self.window and sum(o for _, o in self._recent) >= self.fraction * self.window

    @property
    def outliers_since(self) -> Optional[int]:
        """The stamp of the first outlier of the window (None without one)."""
        return next((t for t, o in self._recent if o), None)
