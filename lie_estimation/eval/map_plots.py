"""The figure of a built map (``localisation map --plot``): the x-y plane with the estimated trajectory, the
estimated landmarks with their 2σ ellipses, the landmarks of a partial map, and the reference map and ground truth
brought into the map's frame by the inverse of the map-error alignment."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..io.atomic import atomic_open
from .maps import MapError
from .plots import covariance_ellipse
from .trajectory import Trajectory

__all__ = ["plot_map"]


def plot_map(path: Any, ids: np.ndarray, positions: np.ndarray, covariances: dict, known: frozenset,
             trajectory: Optional[Trajectory] = None, ground_truth: Optional[Trajectory] = None,
             reference: Any = None, error: Optional[MapError] = None, title: str = "", sigma: float = 2.0,
             overwrite: bool = True) -> Path:
    """Save the map figure as a PNG (written next to ``path`` and renamed into place when complete)."""
    # deferred: matplotlib, only when a figure is drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Ellipse

    fig = Figure(figsize=(8, 7))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    T_inv = error.transform.inverse() if error is not None else None
    if trajectory is not None and len(trajectory):
        p = trajectory.positions
        ax.plot(p[:, 0], p[:, 1], color="tab:blue", lw=1, label="estimated trajectory")
    if ground_truth is not None and len(ground_truth) and T_inv is not None:
        g = T_inv.act(ground_truth.positions)
        ax.plot(g[:, 0], g[:, 1], color="black", lw=0.8, ls="--", label="ground truth (aligned)")
    if reference is not None and T_inv is not None and len(reference):
        r = T_inv.act(np.asarray(reference.positions))
        ax.scatter(r[:, 0], r[:, 1], marker="x", color="black", s=30, label="reference map (aligned)")
    est = np.array([j not in known for j in ids.tolist()], dtype=bool)
    if est.any():
        ax.scatter(positions[est, 0], positions[est, 1], color="tab:red", s=12, label="estimated landmarks")
    if (~est).any():
        ax.scatter(positions[~est, 0], positions[~est, 1], marker="s", color="tab:green", s=20,
                   label="partial map (fixed)")
    for j, p in zip(ids.tolist(), positions):
        C = covariances.get(j)
        if C is not None:
            w, h, a = covariance_ellipse(np.asarray(C)[:2, :2], sigma)
            ax.add_patch(Ellipse((p[0], p[1]), w, h, angle=a, fill=False, color="tab:red", lw=0.8))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    note = f", map RMSE {error.rmse:.3f} m ({error.alignment} aligned)" if error is not None else ""
    ax.set_title((title or "map") + note + f"; ellipses {sigma:g}σ", fontsize=9)
    ax.legend(fontsize=8, loc="best")
    ax.grid(True, alpha=0.3)
    path = Path(path)
    with atomic_open(path, "wb", overwrite=overwrite) as f:
        fig.savefig(f, format="png", dpi=100)
    return path
