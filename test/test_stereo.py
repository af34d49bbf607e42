"""The native stereo measurement model (lie_estimation/sensors/stereo.py), the stereo pixel PointCloud2 field set,
and the filter and smoother on simulated stereo data (no dataset needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lie_estimation import SE3, SO3, Bundle, Rn
from lie_estimation.filter.factory import make_eskf
from lie_estimation.sensors.cartesian import CartesianLandmarkModel
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.io.clouds import landmark_cloud
from lie_estimation.io.stereo_clouds import is_stereo_cloud, stereo_landmark_cloud, stereo_landmarks_from_cloud
from lie_estimation.io.messages import MessageError
from lie_estimation.filter.assembly import make_filter
from lie_estimation.pipelines.replay import ReplayParams, run_filter
from lie_estimation.sensors.stereo import StereoCamera, StereoLandmarkModel, stereo_project, triangulate
from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent

from lie_fixtures import model_jacobian

CAM = StereoCamera(fu=484.5, fv=484.5, cu=321.7, cv=247.5, baseline=0.24)
# optical frame (z forward, x right, y down) of a camera looking along body x, a few cm off the body origin
S = SE3.from_rotation_translation(SO3.from_matrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])),
                                  [0.05, -0.1, 0.03])


def pixels_of(p):
    """The rectified stereo projection written out independently of the module (ul, vl, ur, vr)."""
    x, y, z = p
    return np.array([CAM.fu * x / z + CAM.cu, CAM.fv * y / z + CAM.cv, CAM.fu * (x - CAM.baseline) / z + CAM.cu,
                     CAM.fv * y / z + CAM.cv])


def landmark_in_view(X, rng, depth=(1.0, 4.0)):
    """A world point that the camera at X sees at a random depth, inside the 640 x 480 image."""
    z = rng.uniform(*depth)
    u, v = rng.uniform(40, 600), rng.uniform(40, 440)
    p_c = np.array([(u - CAM.cu) * z / CAM.fu, (v - CAM.cv) * z / CAM.fv, z])
    return (X @ S).act(p_c)


# --- the model ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_prediction_is_the_projection_and_H_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    X = SE3.exp(rng.normal(size=6) * 0.5)
    b = landmark_in_view(X, rng)
    m = StereoLandmarkModel(CAM, S)
    y, H = m.predict(X, b)
    np.testing.assert_allclose(y, pixels_of((X @ S).inverse().act(b)), rtol=1e-12)
    assert H.shape == (4, 6)
    np.testing.assert_allclose(H, model_jacobian(m, X, b), rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(H[1], H[3])  # vl = vr in a rectified pair


@pytest.mark.parametrize("seed", range(3))
def test_H_is_the_projection_jacobian_times_the_cartesian_models_H(seed):
    rng = np.random.default_rng(10 + seed)
    X = SE3.exp(rng.normal(size=6))
    b = landmark_in_view(X, rng)
    p, Hc = CartesianLandmarkModel(S).predict(X, b)
    _, Jp, ok = stereo_project(p, CAM)
    assert ok
    # ∂π/∂p against finite differences of the written-out projection
    eps = 1e-6
    Jn = np.stack([(pixels_of(p + e) - pixels_of(p - e)) / (2 * eps) for e in np.eye(3) * eps], axis=-1)
    np.testing.assert_allclose(Jp, Jn, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(StereoLandmarkModel(CAM, S).predict(X, b)[1], Jp @ Hc, rtol=1e-12, atol=1e-9)


def test_bundle_state_puts_H_in_the_pose_columns():
    rng = np.random.default_rng(3)
    X = Bundle(Rn(np.array([0.5, -0.2])), SE3.exp(rng.normal(size=6) * 0.3))
    b = landmark_in_view(X.elements[1], rng)
    m = StereoLandmarkModel(CAM, S, pose_block=1)
    y, H = m.predict(X, b)
    np.testing.assert_array_equal(H[:, :2], 0.0)
    np.testing.assert_allclose(H[:, 2:], StereoLandmarkModel(CAM, S).predict(X.elements[1], b)[1])
    np.testing.assert_allclose(H, model_jacobian(m, X, b), rtol=1e-6, atol=1e-5)


def test_batched_landmarks_broadcast():
    rng = np.random.default_rng(4)
    X = SE3.exp(rng.normal(size=6) * 0.3)
    b = np.stack([landmark_in_view(X, rng) for _ in range(5)])
    m = StereoLandmarkModel(CAM, S)
    y, H = m.predict(X, b)
    assert y.shape == (5, 4) and H.shape == (5, 4, 6)
    for i in range(5):
        yi, Hi = m.predict(X, b[i])
        np.testing.assert_allclose(y[i], yi)
        np.testing.assert_allclose(H[i], Hi)


def test_points_behind_the_camera_are_counted_rejections_not_crashes():
    m = StereoLandmarkModel(CAM, S)
    X = SE3.identity()
    behind = (X @ S).act(np.array([0.1, 0.0, -2.0]))
    on_plane = (X @ S).act(np.array([0.1, 0.0, 0.0]))  # z = 0: infinite disparity, no projection
    y, H = m.predict(X, behind)
    assert np.isnan(y).all() and np.isnan(H).all()
    m.predict(X, on_plane)
    assert m.rejections["behind_camera"] == 2
    # the filter counts it as an invalid correction and leaves the state alone
    eskf = make_eskf(X, np.eye(6) * 0.01, landmark_model=m)
    lm = LandmarkMap({1: behind.tolist(), 2: ((X @ S).act(np.array([0.2, 0.1, 2.0]))).tolist()})
    ok_px = pixels_of(np.array([0.2, 0.1, 2.0]))
    out = eskf.correct_landmarks([1, 2], np.array([ok_px, ok_px]), np.diag([4.0] * 4), lm)  # 4 numbers each
    assert [c.reason for c in out] == ["invalid", "accepted"]
    assert eskf.stats.invalid == 1 and m.rejections["behind_camera"] == 3


def test_generic_correct_path_uses_the_model_unchanged():
    rng = np.random.default_rng(5)
    X_true = SE3.exp(rng.normal(size=6) * 0.2)
    b = landmark_in_view(X_true, rng)
    m = StereoLandmarkModel(CAM, S)
    y = m.predict(X_true, b)[0]
    X0 = X_true + np.array([0.01, -0.01, 0.0, 0.0, 0.005, 0.0])
    eskf = make_eskf(X0, np.eye(6) * 1e-4, landmark_model=m)
    c = eskf.correct(y, *m.predict(X0, b), np.eye(4))
    assert c.accepted and c.dof == 4
    # the innovation shrinks: the update moved the projection towards the measurement
    assert np.linalg.norm(y - m.predict(eskf.X, b)[0]) < np.linalg.norm(y - m.predict(X0, b)[0])


def test_camera_and_model_reject_bad_input():
    with pytest.raises(ValueError, match="baseline"):
        StereoCamera(484.5, 484.5, 320.0, 240.0, 0.0)
    with pytest.raises(ValueError, match="fu"):
        StereoCamera(math.nan, 484.5, 320.0, 240.0, 0.2)
    with pytest.raises(ValueError, match="missing cv"):
        StereoCamera.from_mapping({"fu": 1.0, "fv": 1.0, "cu": 0.0, "baseline": 0.1})
    with pytest.raises(ValueError, match="unknown k1"):
        StereoCamera.from_mapping({**CAM.to_dict(), "k1": 0.1})
    assert StereoCamera.from_mapping(CAM.to_dict()) == CAM
    with pytest.raises(TypeError, match="3D pose"):
        from lie_estimation import SE2

        StereoLandmarkModel(CAM, SE2.identity())
    with pytest.raises(ValueError, match="stereo_camera"):
        ReplayParams(stereo_camera={"fu": 1.0})


def test_triangulation_inverts_the_projection():
    rng = np.random.default_rng(6)
    p = np.column_stack([rng.uniform(-1, 1, 8), rng.uniform(-1, 1, 8), rng.uniform(1, 6, 8)])
    px = np.array([pixels_of(q) for q in p])
    q, C = triangulate(px, CAM, np.array([1.0, 2.0, 1.0, 2.0]))
    np.testing.assert_allclose(q, p, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    bad = px[:1].copy()
    bad[0, 2] = bad[0, 0] + 1.0  # negative disparity: no point
    assert not np.isfinite(triangulate(bad, CAM, np.ones(4))[0]).any()


# --- the stereo PointCloud2 field set -------------------------------------------------------------------------------
def test_stereo_cloud_round_trip():
    px = np.array([[300.0, 200.0, 250.0, 201.0], [10.0, 20.0, 12.0, 19.5]])  # the second: negative disparity, kept
    msg = stereo_landmark_cloud([3, 7], px, [1.0, 2.0, 3.0, 4.0], stamp_ns=5, frame_id="camera")
    assert is_stereo_cloud(msg)
    r = stereo_landmarks_from_cloud(msg)
    assert r.stamp_ns == 5 and r.frame_id == "camera" and r.ids.tolist() == [3, 7]
    np.testing.assert_array_equal(r.points, px)
    np.testing.assert_array_equal(r.covariances[1], np.diag([1.0, 2.0, 3.0, 4.0]))
    assert not is_stereo_cloud(landmark_cloud([1], [[1.0, 2.0, 3.0]], sigma=0.1, stamp_ns=0))
    empty = stereo_landmarks_from_cloud(stereo_landmark_cloud([], np.zeros((0, 4)), np.ones(4), stamp_ns=0))
    assert empty.points.shape == (0, 4)


@pytest.mark.parametrize("break_it,reason", [
    (lambda m: setattr(m, "fields", [f for f in m.fields if f.name != "var_vr"]), "missing_field"),
    (lambda m: setattr(m.fields[0], "datatype", 6), "bad_datatype"),
    (lambda m: setattr(m, "is_bigendian", True), "big_endian"),
    (lambda m: setattr(m, "row_step", m.row_step + 1), "row_step"),
    (lambda m: setattr(m, "data", m.data[:-1]), "data_length"),
])
def test_malformed_stereo_clouds_raise_counted_reasons(break_it, reason):
    msg = stereo_landmark_cloud([1], [[300.0, 200.0, 250.0, 200.0]], np.ones(4), stamp_ns=0)
    break_it(msg)
    with pytest.raises(MessageError) as e:
        stereo_landmarks_from_cloud(msg)
    assert e.value.reason == reason


@pytest.mark.parametrize("pixels,variances,reason", [
    ([[np.nan, 200.0, 250.0, 200.0]], np.ones(4), "nonfinite_point"),
    ([[300.0, 200.0, 250.0, 200.0]], [1.0, 0.0, 1.0, 1.0], "bad_variance"),
    ([[300.0, 200.0, 250.0, 200.0]], [1.0, -1.0, 1.0, 1.0], "bad_variance"),
])
def test_bad_stereo_values_raise_counted_reasons(pixels, variances, reason):
    msg = stereo_landmark_cloud([1], pixels, variances, stamp_ns=0, validate=False)
    with pytest.raises(MessageError) as e:
        stereo_landmarks_from_cloud(msg)
    assert e.value.reason == reason


# --- the filter and the smoother on a simulated run -----------------------------------------------------------------
def simulate(seed, K=300, depth=(1.0, 4.0), pixel_sigma=2.0, m=20, twist_bias=(0.0,) * 6):
    """A helix with noisy body-twist odometry at 15 Hz (plus a constant ``twist_bias``) and stereo pixels (in the
    640 x 480 image only) of m landmarks placed in front of the camera along the path."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / 15.0
    twist = np.array([0.3, 0.0, 0.02, 0.0, 0.02, 0.25])
    tw_sd = np.array([0.03, 0.03, 0.03, 0.05, 0.05, 0.05])
    X = [SE3.identity()]
    for _ in range(K - 1):
        X.append(X[-1] @ SE3.exp(twist * dt))
    marks = np.stack([landmark_in_view(X[int(k)], rng, depth) for k in np.linspace(0, K - 1, m)])
    lm = LandmarkMap({j + 1: marks[j].tolist() for j in range(m)})
    events, cov = [], np.diag(tw_sd**2)
    for k in range(K):
        t = int(round(k * dt * 1e9))
        events.append(OdometryEvent(t, twist + np.asarray(twist_bias) + rng.normal(size=6) * tw_sd, cov))
        p = (X[k] @ S).inverse().act(marks)
        y = np.stack([pixels_of(q) for q in p]) + rng.normal(size=(m, 4)) * pixel_sigma
        vis = (p[:, 2] > 0.3) & (y[:, 0] >= 0) & (y[:, 0] < 640) & (y[:, 2] >= 0) & (y[:, 1] >= 0) & (y[:, 1] < 480)
        idx = np.flatnonzero(vis)
        events.append(LandmarkEvent(t, (idx + 1).astype(np.uint32), y[idx], np.tile(np.eye(4) * pixel_sigma**2,
                                                                                       (len(idx), 1, 1))))
    return X, lm, events


def run(X, lm, events, stereo=True, **params):
    p = ReplayParams(mode="se3", sensor_extrinsic=S.params.tolist(), stereo_camera=CAM.to_dict() if stereo else None,
                     **params)
    if not stereo:  # the same readings triangulated (first-order covariance), for the Cartesian model
        out = []
        for e in events:
            if isinstance(e, LandmarkEvent):
                q, C = triangulate(e.points, CAM, np.diagonal(e.covariances, axis1=1, axis2=2))
                good = np.isfinite(q).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
                e = LandmarkEvent(e.stamp_ns, e.ids[good], q[good], C[good])
            out.append(e)
        events = out
    tl = make_filter(SE3, p, lm, X[0], np.eye(6) * 1e-6, model="stereo" if stereo else "cartesian")
    r = run_filter(events, tl)
    est = r.estimates.poses
    truth = SE3(np.stack([x.params for x in X]))
    e = truth.rminus(est[-len(X):])
    P = r.estimates.covariances[-len(X):]
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e)
    return float(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1)))), float(nees.mean()), r, tl


def test_filter_on_simulated_stereo_is_accurate_and_consistent():
    X, lm, events = simulate(1)
    ate, nees, r, tl = run(X, lm, events)
    assert r.counters["accepted"] > 1000 and r.counters["invalid"] == 0
    assert isinstance(tl.eskf.landmark_model, StereoLandmarkModel)
    assert ate < 0.03
    assert 3.0 < nees < 10.0  # 6 DoF, one run


def test_native_model_beats_triangulation_for_far_landmarks():
    # 4-15 m at σ = 2 px: the disparity's σ is 10-35 % of it, where a first-order triangulated covariance is a
    # poor Gaussian (the depth error is skewed and its linearised variance depends on the noisy disparity)
    # (measured, seeds 1-4: NEES 5.1-6.8 against 6.0-8.2, gated 0-3 against 14-17 of ~1250 readings)
    res = {True: [], False: []}
    for seed in (2, 3):
        X, lm, events = simulate(seed, depth=(4.0, 15.0))
        for stereo in (True, False):
            ate, nees, r, _ = run(X, lm, events, stereo=stereo)
            res[stereo].append((ate, nees, r.counters["gated"]))
    native, tri = np.sum(res[True], axis=0), np.sum(res[False], axis=0)
    assert native[1] / 2 < 10.0
    assert native[1] < tri[1]
    # a 99.9 % gate should reject about 0.1 % of consistent readings: the triangulated ones are rejected 10x as often
    assert native[2] <= 8 < 20 <= tri[2]


def test_smoother_stereo_factor_matches_the_filter_model():
    from lie_estimation.smoothing.factors import StereoLandmarkFactors

    rng = np.random.default_rng(7)
    Xs = SE3.exp(rng.normal(size=(3, 6)) * 0.3)
    b = np.stack([landmark_in_view(Xs[i], rng) for i in range(3)])
    y = rng.normal(size=(3, 4)) * 2 + np.stack([pixels_of((Xs[i] @ S).inverse().act(b[i])) for i in range(3)])
    f = StereoLandmarkFactors(SE3, [0, 1, 2], [0, 1, 2], y, CAM, sigma=2.0, extrinsic=S)
    r, (JX, Jb) = f.evaluate([Xs, Rn.of(3)(b)], jacobians=True)
    m = StereoLandmarkModel(CAM, S)
    for i in range(3):
        yp, H = m.predict(Xs[i], b[i])
        np.testing.assert_allclose(r[i], yp - y[i], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(JX[i], H, rtol=1e-10, atol=1e-8)
        eps = 1e-6
        Jn = np.stack([(m.predict(Xs[i], b[i] + e)[0] - m.predict(Xs[i], b[i] - e)[0]) / (2 * eps)
                       for e in np.eye(3) * eps], axis=-1)
        np.testing.assert_allclose(Jb[i], Jn, rtol=1e-6, atol=1e-5)


def test_smoother_on_simulated_stereo_pixels():
    from lie_estimation.pipelines.smooth import build_graph, register_poses
    from lie_estimation.smoothing.solver import SolverOptions, optimize

    X, lm, events = simulate(4, K=150)
    anchors = register_poses(SE3, events, lm, S, stereo=CAM)
    assert len(anchors) > 100  # every reading of >= 3 spread landmarks, triangulated, registers a pose
    g, stamps, info = build_graph(SE3, events, lm, X[0], np.eye(6) * 1e-6, extrinsic=S, stereo=CAM, anchors=anchors)
    assert info["observations"] == sum(len(e.ids) for e in events if isinstance(e, LandmarkEvent))
    res = optimize(g, SolverOptions())
    assert res.converged
    poses = SE3(np.stack([g.value(("x", i)).params for i in range(len(stamps))]))
    truth = SE3(np.stack([x.params for x in X]))
    ate = float(np.sqrt(np.mean(np.sum((poses.translation - truth.translation) ** 2, axis=1))))
    ate_filter = run(X, lm, events)[0]
    assert ate < 0.02 and ate <= ate_filter * 1.05


def test_stereo_with_sensor_offset_state_jacobian_and_filter():
    from lie_estimation.sensors.calibrated import CalibratedPolarLandmarkModel

    rng = np.random.default_rng(8)
    pose = SE3.exp(rng.normal(size=6) * 0.3)
    X = Bundle(pose, Rn(np.zeros(5)), Rn(np.array([0.01, -0.02, 0.005])))
    b = landmark_in_view(pose, rng)
    stereo = StereoLandmarkModel(CAM, S)
    m = CalibratedPolarLandmarkModel(S, offset_block=2, projection=stereo.project, measurement_dim=4)
    assert m.measurement_dim == 4 and CalibratedPolarLandmarkModel(S, offset_block=2).measurement_dim is None
    with pytest.raises(ValueError, match="measurement_dim"):
        CalibratedPolarLandmarkModel(S, offset_block=2, projection=stereo.project)
    y, H = m.predict(X, b)
    assert H.shape == (4, X.DoF)
    # y = π((X·S)⁻¹·b − e)
    np.testing.assert_allclose(y, pixels_of((pose @ S).inverse().act(b) - X.elements[2].params), rtol=1e-12)
    np.testing.assert_allclose(H, model_jacobian(m, X, b), rtol=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match="range biases"):
        CalibratedPolarLandmarkModel(S, range_bias_block=3, index={}, projection=stereo.project, measurement_dim=4)
    # through the replay's parameters: the same readings, the offset estimated
    Xs, lm, events = simulate(5, K=150)
    ate, nees, r, tl = run(Xs, lm, events, sensor_offset_sigma=0.01)
    assert isinstance(tl.eskf.landmark_model, CalibratedPolarLandmarkModel)
    assert r.calibration["sensor_offset"]["sigma"][0] < 0.01 and ate < 0.03
    with pytest.raises(ValueError, match="range_bias_sigma"):
        run(Xs, lm, events, range_bias_sigma=0.01)


def test_twist_bias_states_with_the_stereo_model():
    gyro = np.array([0.0, 0.0, 0.0, 0.03, -0.02, 0.04])
    Xs, lm, events = simulate(6, twist_bias=gyro)
    plain = run(Xs, lm, events)
    ate, nees, r, tl = run(Xs, lm, events, twist_bias_sigma=[0, 0, 0, 0.05, 0.05, 0.05])
    assert isinstance(tl.eskf.landmark_model, StereoLandmarkModel)
    bias = r.calibration["twist_bias"]
    assert bias["sigma"][:3] == [pytest.approx(0.0, abs=1e-8)] * 3
    # the angular-velocity bias is found from the pixels, within 3σ, and the filter is better for it
    assert np.all(np.abs(np.array(bias["value"][3:]) - gyro[3:]) < 3 * np.array(bias["sigma"][3:]))
    assert ate < plain[0] and nees < plain[1]
    with pytest.raises(ValueError, match="self-calibration"):
        ReplayParams(twist_bias_sigma=0.1, sensor_delay_sigma=0.1)
