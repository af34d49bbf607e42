"""The figure of ``localisation replay --plot``: trajectory with covariance ellipses, errors with their bounds, NEES.

matplotlib is imported inside the functions and drawn through its Agg canvas directly (no pyplot), so importing
this module costs nothing and plotting never changes the backend of an interactive session that imports it.
Definitions of every plotted quantity are in ``docs/metrics.md``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..io.atomic import atomic_open
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from .metrics import nees, pose_errors
from .trajectory import DEFAULT_MAX_DT, Trajectory, associate, map_position_covariance, map_rotation_covariance

__all__ = ["plot_run", "build_figure", "covariance_ellipse", "ELLIPSE_GID"]

PathLike = Union[str, "os.PathLike[str]"]

ELLIPSE_GID = "covariance-ellipse"
"""``gid`` of every covariance ellipse patch (lets tests and callers find them)."""

_EST, _GT, _DR = "tab:blue", "black", "tab:gray"
_AXIS_COLORS = ("tab:red", "tab:green", "tab:blue")


def covariance_ellipse(C: Any, k: float = 2.0) -> tuple[float, float, float]:
    """The k-σ ellipse of a 2x2 covariance: (width, height, angle in degrees of the width axis from x).

    Width and height are full axis lengths 2k√λ of the eigenvalues λ_max, λ_min. In 2D the k-σ ellipse holds
    1 − exp(−k²/2) of the probability (86.5% for k = 2).
    """
    C = np.asarray(C, dtype=np.float64)
    if C.shape != (2, 2):
        raise ValueError(f"need a 2x2 covariance, got shape {C.shape}")
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    w = np.clip(w, 0.0, None)
    angle = math.degrees(math.atan2(V[1, 1], V[0, 1]))
    return 2.0 * k * math.sqrt(w[1]), 2.0 * k * math.sqrt(w[0]), angle


def _chi2_interval(dof: int, probability: float = 0.95) -> tuple[float, float]:
    from scipy.stats import chi2

    lo, hi = chi2.ppf([(1.0 - probability) / 2.0, (1.0 + probability) / 2.0], dof)
    return float(lo), float(hi)


def _apply_alignment(est: Trajectory, report: Any) -> Trajectory:
    params = getattr(report, "alignment_params", None)
    if not params:
        return est
    T = est.group(np.asarray(params, dtype=np.float64))
    return Trajectory(est.stamps, T.compose(est.poses), est.covariances)


def build_figure(
    est: Trajectory,
    gt: Trajectory | None = None,
    report: Any = None,
    dead_reckoning: Trajectory | None = None,
    every: int | None = None,
    sigma: float = 2.0,
    max_dt: float | None = None,
    title: str | None = None,
) -> Any:
    """Draw the run figure and return the matplotlib ``Figure`` (see :func:`plot_run` for the panels)."""
    # deferred: matplotlib, imported only when a figure is drawn (the evaluation modules need numpy alone)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Ellipse

    if est.group not in (SE2, SE3):
        raise TypeError(f"can plot SE2 or SE3 trajectories, not {est.group.__name__}")
    if len(est) == 0:
        raise ValueError("nothing to plot: the estimate trajectory is empty")
    is3d = est.group is SE3
    if max_dt is None:
        max_dt = getattr(report, "max_dt", DEFAULT_MAX_DT)
    if every is None:
        every = max(1, math.ceil(len(est) / 25))
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    est_plot = _apply_alignment(est, report)

    fig = Figure(figsize=(13, 13 if is3d else 9.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    rows = 3 if is3d else 2
    axs = fig.subplots(rows, 2, squeeze=False)
    ax_xy, ax_pos, ax_rot, ax_nees = axs[0, 0], axs[0, 1], axs[1, 0], axs[1, 1]

    stamps0 = [est.stamps[0]] + ([gt.stamps[0]] if gt is not None and len(gt) else [])
    t0 = int(min(stamps0))

    def rel(stamps: np.ndarray) -> np.ndarray:
        return (stamps - t0).astype(np.float64) * 1e-9

    # (a) trajectory in the x-y plane ----------------------------------------------------------------------------
    if gt is not None:
        ax_xy.plot(gt.positions[:, 0], gt.positions[:, 1], color=_GT, lw=1.5, label="ground truth")
    if dead_reckoning is not None:
        dr = dead_reckoning
        ax_xy.plot(dr.positions[:, 0], dr.positions[:, 1], color=_DR, lw=1.0, ls="--", label="dead reckoning")
    pe = est_plot.positions
    ax_xy.plot(pe[:, 0], pe[:, 1], color=_EST, lw=1.2, label="estimate")
    ax_xy.plot(pe[0, 0], pe[0, 1], "o", color=_EST, ms=5)
    n_ell = 0
    if est_plot.covariances is not None:
        idx = np.arange(0, len(est_plot), every)
        C = map_position_covariance(est_plot.poses[idx], est_plot.covariances[idx])[:, :2, :2]
        for k, c in zip(idx, C):
            w, h, ang = covariance_ellipse(c, sigma)
            e = Ellipse((pe[k, 0], pe[k, 1]), w, h, angle=ang, fill=False, ec=_EST, lw=0.8, alpha=0.7)
            e.set_gid(ELLIPSE_GID)
            ax_xy.add_patch(e)
            n_ell += 1
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ell_note = f", {sigma:g}σ position ellipses every {every} estimates" if n_ell else ""
    ax_xy.set_title(f"(a) trajectory, map frame{' (x-y projection)' if is3d else ''}{ell_note}", fontsize=10)
    ax_xy.legend(loc="best", fontsize=8)
    ax_xy.grid(True, alpha=0.3)

    assoc = associate(est_plot, gt, max_dt) if gt is not None else None
    have = assoc is not None and assoc.est is not None
    if have:
        A, B = assoc.est, assoc.gt
        t = rel(A.stamps)
        dp, dth = pose_errors(A.poses, B.poses)
        Cp = Cr = None
        if A.covariances is not None:
            Cp = map_position_covariance(A.poses, A.covariances)
            Cr = map_rotation_covariance(A.poses, A.covariances)

        # (b) position error per map axis, with the ±kσ band of the same axis ---------------------------------------
        for i, name in enumerate("xyz"[: dp.shape[1]]):
            col = _AXIS_COLORS[i]
            ax_pos.plot(t, dp[:, i], color=col, lw=1.0, label=f"{name}")
            if Cp is not None:
                s = sigma * np.sqrt(np.clip(Cp[:, i, i], 0.0, None))
                ax_pos.fill_between(t, -s, s, color=col, alpha=0.12, lw=0)
        ax_pos.set_title(f"(b) position error (estimate − truth), map axes, ±{sigma:g}σ bands", fontsize=10)
        ax_pos.set_xlabel("time [s]")
        ax_pos.set_ylabel("error [m]")
        ax_pos.legend(loc="upper right", fontsize=8, ncol=3)
        ax_pos.grid(True, alpha=0.3)

        # (c) heading / rotation error -----------------------------------------------------------------------------
        deg = 180.0 / math.pi
        names = ["heading"] if dth.shape[1] == 1 else ["about x", "about y", "about z"]
        for i, name in enumerate(names):
            col = _AXIS_COLORS[i] if len(names) > 1 else _EST
            ax_rot.plot(t, dth[:, i] * deg, color=col, lw=1.0, label=name)
            if Cr is not None:
                s = sigma * np.sqrt(np.clip(Cr[:, i, i], 0.0, None)) * deg
                ax_rot.fill_between(t, -s, s, color=col, alpha=0.12, lw=0)
        what = "heading error θ̂ − θ" if len(names) == 1 else "rotation error Log(R̂·Rᵀ), map axes"
        ax_rot.set_title(f"(c) {what}, ±{sigma:g}σ bands", fontsize=10)
        ax_rot.set_xlabel("time [s]")
        ax_rot.set_ylabel("error [deg]")
        ax_rot.legend(loc="upper right", fontsize=8, ncol=3)
        ax_rot.grid(True, alpha=0.3)

        # (d) NEES ---------------------------------------------------------------------------------------------------
        if A.covariances is not None:
            dof = est.group.DoF
            v = nees(A.poses, A.covariances, B.poses)
            lo, hi = _chi2_interval(dof)
            ax_nees.semilogy(t, np.maximum(v, 1e-6), ".", color=_EST, ms=2.5, label="NEES")
            ax_nees.axhline(dof, color="k", lw=1.0, label=f"expected ({dof})")
            ax_nees.axhline(lo, color="tab:orange", lw=1.0, ls="--", label=f"χ²({dof}) 95% per sample")
            ax_nees.axhline(hi, color="tab:orange", lw=1.0, ls="--")
            test = getattr(report, "nees", None)
            if test is not None and test.n:
                ax_nees.axhline(test.mean, color="tab:purple", lw=1.5,
                                label=f"mean {test.mean:.3g} ({test.verdict})")
                ax_nees.axhspan(test.lower, test.upper, color="tab:purple", alpha=0.15,
                                label="95% interval of the mean")
            outside = float(np.mean((v < lo) | (v > hi))) if v.size else math.nan
            ax_nees.set_title(f"(d) NEES, {100 * outside:.1f}% of samples outside the per-sample interval",
                              fontsize=10)
            ax_nees.legend(loc="upper right", fontsize=7)
        else:
            ax_nees.text(0.5, 0.5, "no covariances: NEES not available", ha="center", va="center",
                         transform=ax_nees.transAxes)
            ax_nees.set_title("(d) NEES", fontsize=10)
        ax_nees.set_xlabel("time [s]")
        ax_nees.grid(True, alpha=0.3, which="both")
    else:
        msg = "no ground truth" if gt is None else "no estimate within the association window of the ground truth"
        for ax, name in ((ax_pos, "(b) position error"), (ax_rot, "(c) rotation error"), (ax_nees, "(d) NEES")):
            ax.text(0.5, 0.5, msg, ha="center", va="center", transform=ax.transAxes)
            ax.set_title(name, fontsize=10)

    if is3d:
        ax_z, ax_txt = axs[2, 0], axs[2, 1]
        if gt is not None:
            ax_z.plot(rel(gt.stamps), gt.positions[:, 2], color=_GT, lw=1.5, label="ground truth")
        if dead_reckoning is not None:
            ax_z.plot(rel(dead_reckoning.stamps), dead_reckoning.positions[:, 2], color=_DR, lw=1.0, ls="--",
                      label="dead reckoning")
        ax_z.plot(rel(est_plot.stamps), pe[:, 2], color=_EST, lw=1.2, label="estimate")
        if est_plot.covariances is not None:
            Cz = map_position_covariance(est_plot.poses, est_plot.covariances)[:, 2, 2]
            s = sigma * np.sqrt(np.clip(Cz, 0.0, None))
            ax_z.fill_between(rel(est_plot.stamps), pe[:, 2] - s, pe[:, 2] + s, color=_EST, alpha=0.15, lw=0,
                              label=f"±{sigma:g}σ")
        ax_z.set_title("(e) height z", fontsize=10)
        ax_z.set_xlabel("time [s]")
        ax_z.set_ylabel("z [m]")
        ax_z.legend(loc="best", fontsize=8)
        ax_z.grid(True, alpha=0.3)
        ax_txt.axis("off")
        if report is not None:
            ax_txt.text(0.0, 1.0, report.table(), family="monospace", fontsize=7, va="top", ha="left",
                        transform=ax_txt.transAxes)

    heading = title or f"{est.group.__name__} run"
    if report is not None:
        parts = []
        if report.ate_position is not None:
            parts.append(f"ATE {report.ate_position:.3g} m")
        if report.ate_rotation is not None:
            parts.append(f"{report.rotation_name} {math.degrees(report.ate_rotation):.3g}°")
        if report.rpe_translation is not None and math.isfinite(report.rpe_translation):
            parts.append(f"RPE@{report.rpe_distance:g} m {report.rpe_translation:.3g} m")
        if report.nees is not None and report.nees.n:
            parts.append(f"mean NEES {report.nees.mean:.3g} [{report.nees.lower:.3g}, {report.nees.upper:.3g}] "
                         f"{report.nees.verdict}")
        if report.alignment != "none":
            parts.append(f"{report.alignment} alignment")
        if parts:
            heading += "  —  " + ", ".join(parts)
    fig.suptitle(heading, fontsize=11)
    return fig


def plot_run(
    path: PathLike,
    est: Trajectory,
    gt: Trajectory | None = None,
    report: Any = None,
    dead_reckoning: Trajectory | None = None,
    every: int | None = None,
    sigma: float = 2.0,
    max_dt: float | None = None,
    title: str | None = None,
    overwrite: bool = True,
) -> Path:
    """Save the run figure as a PNG and return its path.

    Panels: (a) x-y trajectory of the estimate, the ground truth and the dead reckoning, with the ``sigma``-σ
    ellipse of the map-frame position covariance (R̂ P_ρρ R̂ᵀ, the position block of the ROS covariance) every
    ``every``-th estimate (default: at most 25 ellipses); (b) position error t̂ − t_gt per map axis at the
    ground-truth times with ±σ·√(C_ii) bands; (c) heading error (SE2) or rotation error Log(R̂·R_gtᵀ) per map axis
    (SE3) in degrees with the same bands; (d) NEES per time, log scale, with the expected value DoF, the per-sample
    two-sided 95% χ²(DoF) bounds and, given a ``report``, the mean NEES with its interval. SE3 adds (e) z over time
    and the report table. With an ``"se2"``/``"se3"``/``"translation"`` alignment in ``report`` the estimate is
    drawn aligned, like the ATE it reports. The PNG is written next to ``path`` and renamed into place when
    complete (:mod:`lie_estimation.io.atomic`); ``overwrite=False`` refuses an existing ``path``.
    """
    fig = build_figure(est, gt, report, dead_reckoning, every, sigma, max_dt, title)
    path = Path(path)
    with atomic_open(path, "wb", overwrite=overwrite) as f:
        fig.savefig(f, format="png")
    return path
