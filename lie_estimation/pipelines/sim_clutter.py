"""The simulator's clutter (``IdlessSimulationConfig.clutter``; docs/mapping.md): the false readings' draws."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..filter.association import NO_ID
from ..lie.kernels import PORTABLE as _P

__all__ = ["clutter_points", "with_clutter"]


def clutter_points(cfg: Any, d: int, visible: int, rng: np.random.Generator) -> np.ndarray:
    """False readings (n, d) in the sensor frame: Poisson(clutter·visible) many, range uniform in
    [range_min, range_max], bearing uniform in the field of view (elevation in the vertical one, se3); the sines
    and cosines from the portable back end, as every other angle of the simulator."""
    n = int(rng.poisson(cfg.clutter * visible))
    u = rng.random((n, 3))
    r = cfg.range_min + (cfg.range_max - cfg.range_min) * u[:, 0]
    az = (u[:, 1] - 0.5) * math.radians(cfg.fov)
    el = (u[:, 2] - 0.5) * math.radians(cfg.vfov) if d == 3 else np.zeros(n)
    pts = np.empty((n, 3))
    for k in range(n):
        ce, se = _P.cos(float(el[k])), _P.sin(float(el[k]))
        pts[k] = (r[k] * ce * _P.cos(float(az[k])), r[k] * ce * _P.sin(float(az[k])), r[k] * se)
    return pts[:, :d]


def with_clutter(cfg: Any, d: int, ids: np.ndarray, y: np.ndarray, R: np.ndarray, outlier: np.ndarray,
                 sigma: float, rng: np.random.Generator) -> tuple:
    """One message's readings with its clutter appended (ids NO_ID, covariance σ²I, not outliers): (ids, y, R,
    outlier, how many are clutter). Unchanged, and no draw, when ``cfg`` has no clutter."""
    if not getattr(cfg, "clutter", 0.0) > 0:  # drawn only when on: the other streams never see it
        return ids, y, R, outlier, 0
    yc = clutter_points(cfg, d, len(ids), rng)
    n = len(yc)
    return (np.concatenate([ids, np.full(n, NO_ID, dtype=np.uint32)]), np.concatenate([y, yc]),
            np.concatenate([R, np.broadcast_to(sigma * sigma * np.eye(d), (n, d, d))]),
            np.concatenate([outlier, np.zeros(n, dtype=bool)]), n)
