"""The run figure: it is written, and what it draws is what the metrics define."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from lie_estimation import SE2, SE3
from lie_estimation.eval.metrics import evaluate
from lie_estimation.eval.plots import ELLIPSE_GID, build_figure, covariance_ellipse, plot_run
from lie_estimation.eval.trajectory import Trajectory

REPO = Path(__file__).resolve().parent.parent
XI = {SE2: [0.5, 0.0, 0.25], SE3: [0.5, 0.0, 0.03, 0.02, -0.01, 0.25]}


def run(G, n=160, seed=0):
    """A circle (helix) driven at 0.5 m/s, with estimates drawn from their own, slowly breathing covariance."""
    rng = np.random.default_rng(seed)
    stamps = 5 * 10**9 + np.arange(n) * 100_000_000
    truth = G.exp(np.arange(n)[:, None] * 0.1 * np.asarray(XI[G])[None, :])
    grow = 1.0 + 2.0 * np.sin(np.arange(n) * math.pi / n)
    base = np.array([0.04, 0.015, 0.02] if G is SE2 else [0.04, 0.015, 0.01, 0.005, 0.005, 0.02])
    sig = base[None, :] * grow[:, None]
    P = np.einsum("ni,ij->nij", sig**2, np.eye(G.DoF))
    est = truth.rplus(-sig * rng.standard_normal((n, G.DoF)))
    return Trajectory(stamps, est, P), Trajectory(stamps, truth)


def png_size(path):
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24]), len(data)


def ellipses(fig):
    return [p for ax in fig.axes for p in ax.patches if p.get_gid() == ELLIPSE_GID]


@pytest.mark.parametrize("G, height", [(SE2, 950), (SE3, 1300)])
def test_plot_run_writes_a_png_of_plausible_size(tmp_path, G, height):
    est, gt = run(G)
    dr_params = np.array(gt.poses.params)
    dr_params[:, 0] += np.linspace(0.0, 0.5, len(gt))
    r = evaluate(est, gt, dead_reckoning=Trajectory(gt.stamps, G(dr_params)), counters={"gated": 1})
    out = plot_run(tmp_path / "run.png", est, gt, report=r, dead_reckoning=Trajectory(gt.stamps, G(dr_params)))
    (w, h), nbytes = png_size(out)
    assert (w, h) == (1300, height)
    assert 50_000 < nbytes < 2_000_000


def test_every_nth_estimate_gets_an_ellipse():
    est, gt = run(SE2, n=160)
    for every in (1, 7, 40):
        fig = build_figure(est, gt, every=every)
        assert len(ellipses(fig)) == len(range(0, 160, every))


def test_ellipse_is_the_map_frame_position_covariance():
    # one estimate facing map +y with its long (2σ = 0.4 m) axis along the body x axis
    stamps = np.array([0, 10**8])
    est = Trajectory(stamps, SE2.from_xytheta([1.0, 1.1], [2.0, 2.0], [math.pi / 2, math.pi / 2]),
                     np.stack([np.diag([0.04, 0.0025, 0.01])] * 2))
    fig = build_figure(est, every=2, sigma=2.0)
    (e,) = ellipses(fig)
    assert e.center == pytest.approx((1.0, 2.0))
    assert e.width == pytest.approx(0.8) and e.height == pytest.approx(0.2)
    assert math.cos(math.radians(e.angle)) == pytest.approx(0.0, abs=1e-9)  # the long axis is vertical


def test_covariance_ellipse_axes_and_angle():
    w, h, ang = covariance_ellipse(np.diag([4.0, 1.0]), k=1.0)
    assert (w, h) == pytest.approx((4.0, 2.0))
    assert math.sin(math.radians(ang)) == pytest.approx(0.0, abs=1e-12)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    R = np.array([[c, -s], [s, c]])
    w, h, ang = covariance_ellipse(R @ np.diag([9.0, 0.25]) @ R.T, k=2.0)
    assert (w, h) == pytest.approx((12.0, 2.0))
    assert (ang - 30.0) % 180.0 == pytest.approx(0.0, abs=1e-9)


def test_error_panels_plot_the_signed_map_frame_errors():
    est, gt = run(SE2, n=50)
    fig = build_figure(est, gt)
    ax_pos = fig.axes[1]
    x_line = next(ln for ln in ax_pos.get_lines() if ln.get_label() == "x")
    np.testing.assert_allclose(x_line.get_ydata(), est.positions[:, 0] - gt.positions[:, 0])
    ax_rot = fig.axes[2]
    h_line = next(ln for ln in ax_rot.get_lines() if ln.get_label() == "heading")
    d = np.degrees(np.arctan2(np.sin(est.poses.angle - gt.poses.angle), np.cos(est.poses.angle - gt.poses.angle)))
    np.testing.assert_allclose(h_line.get_ydata(), d, atol=1e-9)


def test_estimate_is_drawn_with_the_reports_alignment():
    est, gt = run(SE2, n=50)
    T = SE2.from_xytheta(2.0, -1.0, 0.4)
    moved = Trajectory(est.stamps, T.compose(est.poses), est.covariances)
    r = evaluate(moved, gt, alignment="se2")
    fig = build_figure(moved, gt, report=r)
    line = next(ln for ln in fig.axes[0].get_lines() if ln.get_label() == "estimate")
    assert np.max(np.abs(line.get_xdata() - gt.positions[:, 0])) < 0.5
    unaligned = build_figure(moved, gt)
    line = next(ln for ln in unaligned.axes[0].get_lines() if ln.get_label() == "estimate")
    np.testing.assert_allclose(line.get_xdata(), moved.positions[:, 0])


def test_without_ground_truth_or_covariance_it_still_draws(tmp_path):
    est, gt = run(SE3, n=30)
    bare = Trajectory(est.stamps, est.poses)
    fig = build_figure(bare, gt)
    assert ellipses(fig) == []
    assert any("NEES not available" in t.get_text() for t in fig.axes[3].texts)
    fig = build_figure(est, None)
    assert any("no ground truth" in t.get_text() for t in fig.axes[1].texts)
    (w, h), _ = png_size(plot_run(tmp_path / "bare.png", est))
    assert (w, h) == (1300, 1300)
    with pytest.raises(ValueError, match="every"):
        build_figure(est, gt, every=0)


def test_plotting_leaves_pyplot_and_the_backend_alone(tmp_path):
    code = (
        "import sys, numpy as np\n"
        "from lie_estimation import SE2\n"
        "from lie_estimation.eval.trajectory import Trajectory\n"
        "from lie_estimation.eval.plots import plot_run\n"
        "t = Trajectory(np.arange(5), SE2.from_xytheta(np.arange(5.0), 0.0, 0.0))\n"
        f"plot_run({str(tmp_path / 'x.png')!r}, t, t)\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
    )
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "MPLBACKEND": "", "HOME": str(tmp_path)}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "x.png").stat().st_size > 10_000
