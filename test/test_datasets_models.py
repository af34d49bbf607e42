"""The polar landmark models and the polar PointCloud2 field sets (synthetic data only)."""

import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3, Bundle, Rn
from lie_estimation.io.polar_clouds import is_polar_cloud, polar_landmark_cloud, polar_landmarks_from_cloud
from lie_estimation.sensors.polar import (BiasedPolarLandmarkModel, PolarLandmarkModel, cartesian_to_polar,
                                          polar_to_cartesian)
from lie_estimation.io.messages import MessageError


def numeric_jacobian(model, X, b, eps=1e-6):
    y0, _ = model.predict(X, b)
    cols = []
    for i in range(X.DoF):
        d = np.zeros(X.DoF)
        d[i] = eps
        yp, _ = model.predict(X + d, b)
        ym, _ = model.predict(X + (-d), b)
        cols.append((yp - ym) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("seed", range(5))
def test_polar_2d_matches_geometry_and_numeric_jacobian(seed):
    rng = np.random.default_rng(seed)
    S = SE2.from_xytheta(0.219, 0.03, 0.2)
    X = SE2.from_xytheta(*rng.normal(size=3))
    b = rng.normal(size=2) * 3 + 4
    m = PolarLandmarkModel(S)
    y, H = m.predict(X, b)
    p = (X @ S).inverse().act(b)
    assert y[0] == pytest.approx(math.hypot(*p))
    assert y[1] == pytest.approx(math.atan2(p[1], p[0]))
    np.testing.assert_allclose(H, numeric_jacobian(m, X, b), atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_polar_3d_matches_geometry_and_numeric_jacobian(seed):
    rng = np.random.default_rng(seed)
    S = SE3.random(rng)
    X = SE3.random(rng)
    b = rng.normal(size=3) * 3
    m = PolarLandmarkModel(S)
    y, H = m.predict(X, b)
    p = (X @ S).inverse().act(b)
    assert y[0] == pytest.approx(np.linalg.norm(p))
    assert y[1] == pytest.approx(math.atan2(p[1], p[0]))
    assert y[2] == pytest.approx(math.atan2(p[2], math.hypot(p[0], p[1])))
    np.testing.assert_allclose(H, numeric_jacobian(m, X, b), atol=1e-6)


def test_polar_cartesian_round_trip_and_inverse_jacobians():
    rng = np.random.default_rng(3)
    for n in (2, 3):
        p = rng.normal(size=(20, n)) * 4
        q, J = cartesian_to_polar(p)
        p2, K = polar_to_cartesian(q)
        np.testing.assert_allclose(p2, p, atol=1e-12)
        np.testing.assert_allclose(J @ K, np.broadcast_to(np.eye(n), J.shape), atol=1e-9)


def test_origin_gives_nan_jacobian_which_the_filter_rejects():
    _, J = cartesian_to_polar(np.zeros(2))
    assert np.isnan(J).all()


def test_bearing_interval_and_innovation_wrap():
    m = PolarLandmarkModel(bearing_centre=1.0)
    y, _ = m.predict(SE2.identity(), np.array([-1.0, -0.01]))  # behind-right: atan2 ≈ -π + 0.01
    assert 1.0 - math.pi <= y[1] < 1.0 + math.pi
    assert y[1] == pytest.approx(math.pi + 0.01, abs=1e-3)
    assert m.normalise([[2.0, -3.0]])[0, 1] == pytest.approx(-3.0 + 2 * math.pi)
    z = PolarLandmarkModel.innovation([1.0, math.pi - 0.01], [1.0, -math.pi + 0.01])
    assert z[1] == pytest.approx(-0.02)


def test_the_filter_wraps_the_bearing_of_a_landmark_straight_behind():
    from lie_estimation.filter.factory import make_eskf
    from lie_estimation.sensors.landmarks import LandmarkMap

    # predicted bearing just under +π, measured just over -π: the raw difference is ≈ -2π, the wrapped one 0.02 rad
    f = make_eskf(SE2.identity(), np.diag([1e-4, 1e-4, 1e-4]), landmark_model=PolarLandmarkModel())
    lm = LandmarkMap({1: [-2.0, 0.02]})
    measured = np.array([[2.0, -math.pi + 0.01]])
    c = f.correct_landmarks([1], measured, np.diag([1e-4, 1e-2]), lm)[0]
    assert c.accepted and c.d2 < 1.0
    assert abs(f.X.log()[2]) < 0.03  # the heading moved by a fraction of the 0.02 rad, not by ~2π


def test_biased_model_adds_the_landmarks_bias_and_its_column():
    lm = {(1.0, 2.0): 0, (3.0, -1.0): 1}
    X = Bundle(SE2.from_xytheta(0.1, 0.2, 0.3), Rn(np.array([0.05, -0.02])), Rn(np.array([0.01, 0.002])))
    m = BiasedPolarLandmarkModel(lm, SE2.from_xytheta(0.2, 0, 0), bias_block=1, bearing_bias_block=2)
    plain = PolarLandmarkModel(SE2.from_xytheta(0.2, 0, 0))
    y, H = m.predict(X, np.array([3.0, -1.0]))
    y0, H0 = plain.predict(X.elements[0], np.array([3.0, -1.0]))
    assert y[0] == pytest.approx(y0[0] - 0.02)
    assert y[1] == pytest.approx(y0[1] + 0.002)
    np.testing.assert_allclose(H[:, :3], H0)
    np.testing.assert_allclose(H[:, 3:], [[0, 1, 0, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(H, numeric_jacobian(m, X, np.array([3.0, -1.0])), atol=1e-6)
    with pytest.raises(KeyError):
        m.predict(X, np.array([9.0, 9.0]))


def test_eskf_with_polar_model_converges_on_synthetic_readings():
    from lie_estimation.filter.factory import make_eskf

    rng = np.random.default_rng(0)
    S = SE2.from_xytheta(0.2, 0.0, 0.0)
    truth = SE2.from_xytheta(1.0, -0.5, 0.4)
    marks = rng.uniform(-5, 5, size=(8, 2))
    R = np.diag([0.03**2, 0.02**2])
    f = make_eskf(SE2.from_xytheta(1.2, -0.3, 0.3), np.diag([0.3, 0.3, 0.2]) ** 2, landmark_model=PolarLandmarkModel(S),
             gate_probability=None)
    model = PolarLandmarkModel(S)
    for _ in range(20):
        for b in marks:
            y = model.predict(truth, b)[0] + rng.normal(size=2) * np.sqrt(np.diag(R))
            yp, H = f.landmark_model.predict(f.X, b)
            f.correct(y, yp, H, R)
    err = (truth - f.X)
    assert np.linalg.norm(err[:2]) < 0.02 and abs(err[2]) < 0.01
    assert err @ np.linalg.solve(f.P, err) < 16.3  # χ²(3) 99.9 %


# --- polar clouds ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
def test_cloud_round_trip(dim):
    rng = np.random.default_rng(dim)
    k = 7
    m = np.column_stack([rng.uniform(0.1, 9, k), rng.uniform(-3, 3, k)] + ([rng.uniform(-1.5, 1.5, k)] if dim == 3 else []))
    var = rng.uniform(1e-4, 1e-2, size=(k, dim))
    msg = polar_landmark_cloud(np.arange(k) + 5, m, var, stamp_ns=123_456_789_000, frame_id="laser")
    assert is_polar_cloud(msg)
    r = polar_landmarks_from_cloud(msg, dim)
    assert r.stamp_ns == 123_456_789_000 and r.frame_id == "laser"
    np.testing.assert_array_equal(r.ids, np.arange(k) + 5)
    np.testing.assert_array_equal(r.points, m)
    np.testing.assert_array_equal(np.diagonal(r.covariances, axis1=1, axis2=2), var)
    assert (r.covariances[:, 0, 1] == 0).all()


def test_3d_cloud_reads_as_2d_and_empty_cloud():
    msg = polar_landmark_cloud([1], [[2.0, 0.5, 0.1]], [0.01, 0.02, 0.03], stamp_ns=0)
    r = polar_landmarks_from_cloud(msg, 2)
    np.testing.assert_array_equal(r.points, [[2.0, 0.5]])
    e = polar_landmarks_from_cloud(polar_landmark_cloud(np.zeros(0, int), np.zeros((0, 2)), [1, 1], stamp_ns=0), 2)
    assert e.points.shape == (0, 2) and e.covariances.shape == (0, 2, 2)


@pytest.mark.parametrize("bad, reason", [
    ([[0.0, 0.1]], "bad_range"),
    ([[-1.0, 0.1]], "bad_range"),
    ([[np.nan, 0.1]], "nonfinite_point"),
])
def test_cloud_rejects_bad_values(bad, reason):
    msg = polar_landmark_cloud([1], bad, [0.01, 0.01], stamp_ns=0, validate=False)
    with pytest.raises(MessageError) as e:
        polar_landmarks_from_cloud(msg, 2)
    assert e.value.reason == reason


def test_cloud_rejects_bad_variance_elevation_and_missing_fields():
    msg = polar_landmark_cloud([1], [[1.0, 0.1]], [0.0, 0.01], stamp_ns=0, validate=False)
    with pytest.raises(MessageError, match="bad_variance"):
        polar_landmarks_from_cloud(msg, 2)
    msg = polar_landmark_cloud([1], [[1.0, 0.1, 2.0]], [0.01, 0.01, 0.01], stamp_ns=0, validate=False)
    with pytest.raises(MessageError, match="bad_elevation"):
        polar_landmarks_from_cloud(msg, 3)
    msg = polar_landmark_cloud([1], [[1.0, 0.1]], [0.01, 0.01], stamp_ns=0)
    with pytest.raises(MessageError, match="missing_field"):
        polar_landmarks_from_cloud(msg, 3)
    msg.fields = [f for f in msg.fields if f.name != "var_bearing"]
    with pytest.raises(MessageError, match="missing_field"):
        polar_landmarks_from_cloud(msg, 2)


def test_cloud_rejects_bad_layout():
    msg = polar_landmark_cloud([1, 2], [[1.0, 0.1], [2.0, 0.2]], [0.01, 0.01], stamp_ns=0)
    msg.row_step += 1
    with pytest.raises(MessageError, match="row_step"):
        polar_landmarks_from_cloud(msg, 2)
    msg = polar_landmark_cloud([1, 2], [[1.0, 0.1], [2.0, 0.2]], [0.01, 0.01], stamp_ns=0)
    msg.data = msg.data[:-1]
    with pytest.raises(MessageError, match="data_length"):
        polar_landmarks_from_cloud(msg, 2)
    msg = polar_landmark_cloud([1], [[1.0, 0.1]], [0.01, 0.01], stamp_ns=0)
    msg.is_bigendian = True
    with pytest.raises(MessageError, match="big_endian"):
        polar_landmarks_from_cloud(msg, 2)


def test_builder_validates():
    with pytest.raises(ValueError):
        polar_landmark_cloud([1], [[0.0, 0.1]], [0.01, 0.01], stamp_ns=0)
    with pytest.raises(ValueError):
        polar_landmark_cloud([1, 2], [[1.0, 0.1]], [0.01, 0.01], stamp_ns=0)
    with pytest.raises(ValueError):
        polar_landmark_cloud([1], [[1.0, 0.1]], [-0.01, 0.01], stamp_ns=0)
