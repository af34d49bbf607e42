"""The simulator's clutter (``IdlessSimulationConfig.clutter``; docs/mapping.md): the false readings' draws."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..lie.kernels import PORTABLE as _P

__all__ = ["clutter_points"]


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
