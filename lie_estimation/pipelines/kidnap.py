"""The simulator's kidnap: the true pose jumps at a given time while the odometry does not show it
(``simulate(config, kidnap=Kidnap(time, jump))``; the bag records it as the custom data
``localisation.simulate.kidnap``), to test the lost
detection and recovery of :mod:`lie_estimation.filter.auto_start`. Off by default; it draws no random number, so a
run with it differs from the same run without it by the jump only. Portable numerics: the turn's cos and sin come
from the PORTABLE back end (:mod:`lie_estimation.pipelines.scenarios`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..lie.kernels import PORTABLE as _P
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from .scenarios import layout_box

__all__ = ["Kidnap", "kidnap_truth", "baseline_config"]


@dataclasses.dataclass(frozen=True)
class Kidnap:
    """At ``time`` seconds after the start the true pose jumps by ``jump`` = (dx, dy, dθ): the position moved by
    (dx, dy) in the map frame [m], the attitude turned by dθ about the map's z axis [rad].

    ``whole_path``: the same move applied to the whole path instead, so there is no jump: the un-kidnapped run that
    drives, after ``time``, exactly the kidnapped run's path (the same landmarks in view), a baseline for the ATE
    after a recovery."""

    time: float
    jump: tuple = (2.0, -1.5, 1.0)
    whole_path: bool = False

    def validated(self, duration: float) -> "Kidnap":
        """Itself, or ValueError naming the bad field."""
        if not (isinstance(self.time, (int, float)) and math.isfinite(self.time) and 0 < self.time < duration):
            raise ValueError(f"kidnap time must be within (0, {duration}) seconds, got {self.time!r}")
        if len(self.jump) != 3 or not all(math.isfinite(float(v)) for v in self.jump):
            raise ValueError(f"kidnap jump must be 3 finite numbers (dx, dy, dtheta), got {self.jump!r}")
        return self


def kidnap_truth(G: type, truth: Any, t: np.ndarray, kidnap: Kidnap) -> Any:
    """The true poses ``truth`` (a batch at times ``t`` [s from the start]) with the kidnap applied: K·X_k from the
    first tick at or after ``kidnap.time`` on, K the ``kidnap.jump`` (dx, dy, dθ) at the pose of that tick: the
    position moved by (dx, dy) and the attitude turned by dθ about the map's z axis. A left product keeps every relative
    motion, so odometry computed from the un-kidnapped poses does not show the jump. With ``whole_path``, K·X_k for
    every k (the same K)."""
    kk = int(np.searchsorted(t, kidnap.time - 1e-12))
    dx, dy, dth = (float(v) for v in kidnap.jump)
    c, s = _P.cos_sin(dth)
    Rz = np.array([[c, -s], [s, c]]) if G is SE2 else np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p0 = truth[kk].params[:G.dim] if G is SE3 else truth[kk].matrix()[:2, 2]
    d = np.array([dx, dy] + ([0.0] if G is SE3 else []))
    M = np.eye(G.dim + 1)
    M[:G.dim, :G.dim], M[:G.dim, G.dim] = Rz, p0 + d - Rz @ p0
    K = G.from_matrix(M)
    params = truth.params.copy()
    first = 0 if kidnap.whole_path else kk
    params[first:] = (K @ truth[first:]).params
    return G(params)


def baseline_config(config: Any, kidnapped_truth: Any) -> Any:
    """The simulation config of the like-for-like un-kidnapped baseline of a kidnapped run: simulated with
    ``Kidnap(whole_path=True)`` (the same kidnap otherwise), it drives after the kidnap the kidnapped run's path among
    the kidnapped run's landmarks, so it reads the same readings, noise included (the simulator draws every random
    stream for all landmarks, visible or not). Without it the simulator would lay the landmarks out over the moved
    path's bounding box, another layout than the kidnapped run's: the landmarks' box is fixed to the kidnapped
    truth's (a config with its own ``box`` is returned as it is)."""
    if config.box is not None:
        return config
    lo, hi = layout_box(config, kidnapped_truth)
    return dataclasses.replace(config, box=tuple(float(v) for v in (*lo, *hi)))
