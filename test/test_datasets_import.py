"""Importers on small synthetic .mat files (always) and on the real datasets (when ../shared/data exists)."""

import math
import os
from pathlib import Path

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SO3
from lie_estimation.pipelines import study as ev
from lie_estimation.datasets import utias2d, utias_stereo
from lie_estimation.sensors.polar import PolarLandmarkModel

scipy_io = pytest.importorskip("scipy.io")

# ../shared/data beside the repository (as CI lays it out), or $LOCALISATION_DATA
DATA = Path(os.environ.get("LOCALISATION_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
LITW = DATA / "lost_in_the_woods" / "dataset2.mat"
STEREO = DATA / "utias_dataset3_stereo" / "dataset3.mat"


def synthetic_2d(path, K=300, seed=0):
    """A Lost-in-the-Woods-shaped file: a robot on a circle, 6 landmarks, noisy odometry and readings."""
    rng = np.random.default_rng(seed)
    T, d = 0.1, 0.219
    v, om = 0.3 * np.ones(K), 0.2 * np.ones(K)
    X = [SE2.from_xytheta(0.0, 0.0, 0.0)]
    for k in range(K - 1):
        X.append(X[-1] @ SE2.exp(np.array([v[k] * T, 0.0, om[k] * T])))
    th = np.array([x.angle for x in X])
    xy = np.array([x.translation for x in X])
    l = rng.uniform(-2, 4, size=(6, 2))
    m = PolarLandmarkModel(SE2.from_xytheta(d, 0, 0))
    r = np.zeros((K, 6)); b = np.zeros((K, 6))
    var = dict(v_var=4e-4, om_var=8e-4, r_var=9e-4, b_var=6.7e-4)
    for k in range(K):
        for j in range(6):
            y, _ = m.predict(X[k], l[j])
            if y[0] < 4.0 and abs(y[1]) < 2.0:
                r[k, j] = y[0] + rng.normal() * math.sqrt(var["r_var"])
                b[k, j] = y[1] + rng.normal() * math.sqrt(var["b_var"])
    valid = np.ones(K, np.uint8); valid[100:110] = 0
    scipy_io.savemat(path, dict(
        t=np.arange(K)[:, None] * T, v=(v + rng.normal(size=K) * math.sqrt(var["v_var"]))[:, None],
        om=(om + rng.normal(size=K) * math.sqrt(var["om_var"]))[:, None], r=r, b=b, l=l, d=np.array([[d]]),
        x_true=xy[:, :1], y_true=xy[:, 1:], th_true=th[:, None], true_valid=valid[:, None],
        **{k: np.array([[val]]) for k, val in var.items()}))
    return dict(truth=X, r=r, valid=valid)


def test_2d_import_writes_bag_map_params_and_filters(tmp_path):
    info = synthetic_2d(tmp_path / "d2.mat")
    out = utias2d.import_bag(tmp_path / "d2.mat", tmp_path / "out")
    assert out["steps"] == 300 and out["points"] == int((info["r"] > 0).sum())
    assert out["ground_truth"] == 290  # the validity gap is left out
    res = ev.run(tmp_path / "out")
    assert res["model"] == "polar" and res["malformed"] == 0
    assert res["ate_m"] < 0.05 and res["dead_reckoning_ate_m"] > res["ate_m"]
    assert 0.5 < res["mean_nees"] < 9  # consistent data: NEES near 3
    # the restriction keeps only short readings
    short = ev.run(tmp_path / "out", max_range=1.0, data=ev.read_events(out["bag"], 2, ev.ReplayParams.from_yaml(
        out["params"]), SE2))
    assert short["accepted"] < res["accepted"]


def test_2d_cartesian_import_replays_with_the_stock_replay(tmp_path):
    synthetic_2d(tmp_path / "d2.mat")
    out = utias2d.import_bag(tmp_path / "d2.mat", tmp_path / "cart", cartesian=True)
    from lie_estimation.pipelines.replay import ReplayParams, replay

    r = replay(out["bag"], out["map"], ReplayParams.from_yaml(out["params"]))
    assert r.report.ate_position < 0.05
    assert r.bag.counts["malformed"] == 0


def test_2d_import_writes_a_self_calibrating_parameter_file(tmp_path):
    from lie_estimation.pipelines.replay import ReplayParams, replay

    synthetic_2d(tmp_path / "d2.mat")
    for cartesian in (False, True):
        out = utias2d.import_bag(tmp_path / "d2.mat", tmp_path / f"o{cartesian}", cartesian=cartesian)
        params = ReplayParams.from_yaml(out["params_calibrated"])
        assert params.calibrated and (params.sensor_delay_sigma is not None)
        r = replay(out["bag"], out["map"], params)
        assert r.report.ate_position < 0.05 and r.run.estimates.poses.DoF == 3  # the pose, not the Bundle
        crab, sd = r.run.calibration["odometry"]["crab_angle"]
        assert abs(crab) < 4 * sd + 0.005  # the synthetic robot does not crab


def test_import_refuses_wrong_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        utias2d.load(tmp_path / "missing.mat")
    scipy_io.savemat(tmp_path / "other.mat", {"a": np.zeros(3)})
    with pytest.raises(ValueError, match="missing variable"):
        utias2d.load(tmp_path / "other.mat")
    (tmp_path / "junk.mat").write_bytes(b"not a mat file" * 20)
    with pytest.raises(ValueError, match="MATLAB v5"):
        utias_stereo.load(tmp_path / "junk.mat")


def test_triangulation_inverts_projection_and_covariance_is_first_order():
    rng = np.random.default_rng(2)
    fu, fv, cu, cv, base = 480.0, 470.0, 320.0, 240.0, 0.24
    p = np.column_stack([rng.uniform(-1, 1, 10), rng.uniform(-1, 1, 10), rng.uniform(1, 5, 10)])
    px = np.column_stack([fu * p[:, 0] / p[:, 2] + cu, fv * p[:, 1] / p[:, 2] + cv,
                          fu * (p[:, 0] - base) / p[:, 2] + cu, fv * p[:, 1] / p[:, 2] + cv])
    var = np.array([1.0, 2.0, 1.5, 2.5])
    q, C = utias_stereo.triangulate(px, fu, fv, cu, cv, base, var)
    np.testing.assert_allclose(q, p, atol=1e-12)
    # Monte Carlo at small noise: sample covariance of the triangulated point matches J Σ Jᵀ
    n = 20000
    noisy = px[0] + rng.normal(size=(n, 4)) * np.sqrt(var) * 0.05
    qs, _ = utias_stereo.triangulate(noisy, fu, fv, cu, cv, base, var)
    np.testing.assert_allclose(np.cov(qs.T), C[0] * 0.05**2, rtol=0.08, atol=1e-12)


def synthetic_stereo(path, K=200, seed=1):
    rng = np.random.default_rng(seed)
    fu = fv = 484.5; cu, cv, base = 321.7, 247.5, 0.24
    C_c_v = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # x fwd, y left, z up -> optical
    rho = np.array([0.05, 0.0, 0.02])
    S = SE3.from_rotation_translation(SO3.from_matrix(C_c_v.T), rho)
    t = np.cumsum(np.r_[0, rng.uniform(0.05, 0.08, K - 1)])
    v = np.tile([0.2, 0.0, 0.0], (K, 1)); w = np.tile([0.0, 0.0, 0.15], (K, 1))
    X = [SE3.identity()]
    for k in range(K - 1):
        X.append(X[-1] @ SE3.exp(np.r_[v[k], w[k]] * (t[k + 1] - t[k])))
    marks = np.column_stack([rng.uniform(-3, 3, 20), rng.uniform(-3, 3, 20), rng.uniform(-0.5, 0.5, 20)])
    y_var = np.array([4.0, 4.0, 4.0, 4.0]); y = -np.ones((4, K, 20))
    for k in range(K):
        pc = (X[k] @ S).inverse().act(marks)
        for j in range(20):
            if pc[j, 2] > 0.5:
                u = [fu * pc[j, 0] / pc[j, 2] + cu, fv * pc[j, 1] / pc[j, 2] + cv,
                     fu * (pc[j, 0] - base) / pc[j, 2] + cu, fv * pc[j, 1] / pc[j, 2] + cv]
                y[:, k, j] = np.array(u) + rng.normal(size=4) * np.sqrt(y_var)
    v_var = np.array([3e-3, 3e-3, 3e-3]); w_var = np.array([3e-2, 3e-2, 3e-2])
    theta = np.array([x.rotation.log() for x in X])
    scipy_io.savemat(path, dict(
        t=t[None, :], theta_vk_i=theta.T, r_i_vk_i=np.array([x.translation for x in X]).T,
        v_vk_vk_i=(v + rng.normal(size=(K, 3)) * np.sqrt(v_var)).T,
        # the real file's angular velocity has the opposite sign of the body rate (see utias_stereo.import_bag)
        w_vk_vk_i=-(w + rng.normal(size=(K, 3)) * np.sqrt(w_var)).T,
        rho_i_pj_i=marks.T, y_k_j=y, C_c_v=C_c_v, rho_v_c_v=rho[:, None], fu=[[fu]], fv=[[fv]], cu=[[cu]],
        cv=[[cv]], b=[[base]], y_var=y_var[:, None], v_var=v_var[:, None], w_var=w_var[:, None]))


def test_stereo_import_and_se3_filter(tmp_path):
    synthetic_stereo(tmp_path / "d3.mat")
    out = utias_stereo.import_bag(tmp_path / "d3.mat", tmp_path / "out")
    assert out["points"] > 100
    res = ev.run(tmp_path / "out")
    assert res["model"] == "cartesian"
    assert res["ate_m"] < 0.3 * res["dead_reckoning_ate_m"]
    assert res["mean_nees"] < 20


def test_cli_import_errors(tmp_path):
    from lie_estimation.cli import main

    assert main(["import", "utias-2d", str(tmp_path / "none.mat"), str(tmp_path / "o")]) == 1
    synthetic_2d(tmp_path / "d2.mat", K=50)
    assert main(["import", "utias-2d", str(tmp_path / "d2.mat"), str(tmp_path / "o")]) == 0
    assert main(["import", "utias-2d", str(tmp_path / "d2.mat"), str(tmp_path / "o")]) == 1  # exists
    assert main(["import", "utias-stereo", str(tmp_path / "d2.mat"), str(tmp_path / "o"), "--cartesian"]) == 2
    assert main(["import", "utias-2d", str(tmp_path / "d2.mat"), str(tmp_path / "o2"), "--stereo", "pixels"]) == 2


def test_stereo_pixel_import_replays_with_the_native_model(tmp_path):
    from lie_estimation.pipelines.replay import ReplayParams, replay

    synthetic_stereo(tmp_path / "d3.mat")
    out = utias_stereo.import_bag(tmp_path / "d3.mat", tmp_path / "px", stereo_output="pixels")
    params = ReplayParams.from_yaml(out["params"])
    assert params.stereo_camera == {"fu": 484.5, "fv": 484.5, "cu": 321.7, "cv": 247.5, "baseline": 0.24}
    res = replay(out["bag"], out["map"], params)
    assert res.bag.stereo and res.run.counters["accepted"] > 100 and res.run.counters["invalid"] == 0
    r = res.report
    assert r.nis.expected == 4.0  # 4 pixel coordinates per reading
    assert r.ate_position < 0.3 * r.dead_reckoning_ate_position
    # the same readings triangulated, through the Cartesian model
    pts = utias_stereo.import_bag(tmp_path / "d3.mat", tmp_path / "pt", stereo_output="points")
    rp = replay(pts["bag"], pts["map"], ReplayParams.from_yaml(pts["params"])).report
    assert r.ate_position < 2 * rp.ate_position and rp.nis.expected == 3.0
    with pytest.raises(ValueError, match="stereo_camera"):
        replay(out["bag"], out["map"], ReplayParams.from_yaml(pts["params"]))
    with pytest.raises(ValueError, match="stereo_output"):
        utias_stereo.import_bag(tmp_path / "d3.mat", tmp_path / "x", stereo_output="rays")


# --- real data ---------------------------------------------------------------------------------------------------
needs_litw = pytest.mark.skipif(not LITW.is_file(), reason=f"real-data test: {LITW} not present (UTIAS dataset2.mat)")
needs_stereo = pytest.mark.skipif(not STEREO.is_file(),
                                  reason=f"real-data test: {STEREO} not present (UTIAS dataset3.mat)")


@needs_litw
def test_lost_in_the_woods_import_and_replay(tmp_path):
    from lie_estimation.pipelines.replay import ReplayParams, replay

    out = utias2d.import_bag(LITW, tmp_path)
    assert out["steps"] == 12609 and out["points"] == 61086 and out["ground_truth"] == 12278
    # the self-calibrating filter of params_calibrated.yaml, through `localisation replay`'s pipeline
    cal = replay(out["bag"], out["map"], ReplayParams.from_yaml(out["params_calibrated"]))
    base = ev.run(tmp_path)
    # pinned figures (docs/datasets.md): dead reckoning 2.80 m; stated noise alone (no sideways motion) is poor
    assert base["dead_reckoning_ate_m"] == pytest.approx(2.80, abs=0.01)
    assert 0.06 < base["ate_m"] < 0.08 and base["mean_nees"] > 100
    # odometry calibration + laser offset + laser delay estimated online: the targets (ATE <= 0.032 m, NEES <= 10)
    r = cal.report
    assert r.ate_position <= 0.0200 and r.ate_rotation <= 0.0105
    assert 5.0 < r.nees.mean <= 9.0
    c = cal.run.calibration
    # what the filter found from odometry and laser alone; docs/datasets.md compares it with the ground truth
    assert c["odometry"]["crab_angle"][0] == pytest.approx(-0.080, abs=0.003)
    assert c["odometry"]["turn_rate_scale"][0] == pytest.approx(-0.050, abs=0.01)
    assert c["sensor_delay"]["value"][0] == pytest.approx(0.065, abs=0.008)
    assert c["sensor_offset"]["value"][1] == pytest.approx(-0.015, abs=0.005)  # the laser is 1.5 cm right


@needs_stereo
def test_stereo_dataset3_import_and_replay(tmp_path):
    out = utias_stereo.import_bag(STEREO, tmp_path)
    assert out["steps"] == 1900 and out["points"] == 9410
    res = ev.run(tmp_path)
    assert res["ate_m"] < 0.3 * res["dead_reckoning_ate_m"]
    assert res["ate_m"] < 0.05 and res["dead_reckoning_ate_m"] > 1.0


@needs_stereo
@pytest.mark.parametrize("output", ["pixels", "points"])
def test_stereo_dataset3_replay_pinned(tmp_path, output):
    # docs/datasets.md, "Stereo dataset3": measured ATE 0.0289 m (pixels, native model) and 0.0275 m (points),
    # NEES 23.1 and 22.9 (the reference's disagreement with the camera, not the filter: see there), NIS 0.221 / 4
    # and 0.194 / 3, dead reckoning 1.273 m
    from lie_estimation.pipelines.replay import ReplayParams, replay

    out = utias_stereo.import_bag(STEREO, tmp_path, stereo_output=output)
    res = replay(out["bag"], out["map"], ReplayParams.from_yaml(out["params"]))
    r = res.report
    assert res.bag.stereo == (output == "pixels")
    assert r.nis.expected == (4.0 if output == "pixels" else 3.0)
    assert r.dead_reckoning_ate_position == pytest.approx(1.273, abs=0.005)
    assert r.ate_position == pytest.approx(0.0289 if output == "pixels" else 0.0275, abs=0.0015)
    assert r.ate_rotation < 0.075
    assert 20.0 < r.nees.mean < 26.0
    assert r.nis.mean == pytest.approx(0.221 if output == "pixels" else 0.194, abs=0.02)
    assert res.run.counters["invalid"] == 0 and res.run.counters["accepted"] == 9410
    # the Gauss-Markov camera-pose state (params_calibrated.yaml): measured ATE 0.0287 / 0.0271 m, NEES 5.43 /
    # 5.33, NIS unchanged. The same readings, the same ATE, an honest covariance.
    cal = ReplayParams.from_yaml(out["params_calibrated"])
    assert cal.sensor_pose_sigma is not None
    assert cal.stereo_camera == ReplayParams.from_yaml(out["params"]).stereo_camera
    rc = replay(out["bag"], out["map"], cal)
    c = rc.report
    assert c.ate_position == pytest.approx(0.0287 if output == "pixels" else 0.0271, abs=0.0015)
    assert c.ate_position < 1.5 * (0.0206 if output == "pixels" else 0.0204)  # the smoother on the same bag
    assert 4.5 < c.nees.mean < 6.5 and c.nees.mean < r.nees.mean / 3
    # allowing for the samples' time correlation (about 115 effective of 1900): over-confident before, and now at
    # or inside the lower edge of the region (5.38 / 5.39)
    assert r.nees.batch_verdict == "over-confident" and 90 < c.nees.n_effective < 150
    assert c.nees.mean > 0.95 * c.nees.batch_lower
    assert c.nis.mean == pytest.approx(r.nis.mean, rel=0.05)
    assert rc.run.counters["accepted"] == 9410 and set(rc.run.calibration) == {"sensor_pose"}


@needs_stereo
def test_dataset3_camera_disagrees_with_the_ground_truth_by_a_correlated_rotation():
    # docs/datasets.md: per-frame fits leave 0.35 px (median) against the stated σ of 6-11 px; the offset's
    # correlated part is mostly rotation (σ 0.0085, 0.0205, 0.0060 rad) with τ ≈ 1.8 s
    d = utias_stereo.camera_disagreement(STEREO)
    assert np.count_nonzero(np.isfinite(d.offsets[:, 0])) == 988
    assert np.nanmedian(d.rms) < 0.5 < np.sqrt(utias_stereo.load(STEREO).y_var.min()) / 10
    assert d.sigma[3:] == pytest.approx([0.0085, 0.0205, 0.0060], abs=0.001)
    assert np.all(d.sigma[:3] < 0.005) and 1.0 < d.tau < 3.0
