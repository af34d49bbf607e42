"""Measurement and process models are plug-ins: a sixth landmark model, defined here and nowhere in the library,
runs through the cloud decoder lookup, the filter assembly and the replay's filter run by its name alone.

The model is range-only (a radio beacon: y = |p| with p = (X·S)⁻¹·b the landmark in the sensor frame), with its
own PointCloud2 field set ``range_only`` (fields ``range``, ``id``, ``var_range``) and decoder, both registered
by name. Nothing in ``lie_estimation`` knows either name.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from lie_estimation.filter.assembly import make_filter, process_name
from lie_estimation.filter.eskf import ESKF
from lie_estimation.filter.factory import make_eskf
from lie_estimation.filter.process import (Increment, ProcessModel, process_model_class, process_model_names,
                                           register_process_model)
from lie_estimation.filter.scalar_se2 import ScalarSE2ESKF
from lie_estimation.filter.timeline import LandmarkEvent, OdometryEvent
from lie_estimation.io.clouds import (FLOAT64, UINT32, LandmarkReading, RecordLayout, cloud_message, cloud_records,
                                      decode_landmarks, field_set_decoder, field_set_names, field_set_of,
                                      register_field_set, value_variance_dtype)
from lie_estimation.io import bagio
from lie_estimation.io.messages import MAX_CLOUD_POINTS, MessageError, as_types, odometry_message, pose_stamped
from lie_estimation.io.polar_clouds import polar_landmark_cloud
from lie_estimation.lie.rn import Rn
from lie_estimation.lie.se2 import SE2
from lie_estimation.lie.se3 import SE3
from lie_estimation.pipelines.replay import ReplayParams, run_filter
from lie_estimation.pipelines.smooth import build_graph, smooth_bag
from lie_estimation.sensors.base import (LandmarkModel, LandmarkModelBase, landmark_model_class,
                                         landmark_model_names, model_for_field_set, register_landmark_model)
from lie_estimation.sensors.cartesian import observe, pose_of
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.smoothing.factors import LandmarkFactors, PolarLandmarkFactors
from lie_estimation.smoothing.model_factors import ModelLandmarkFactors


# ----------------------------------------------------------------------------------------------------------------
# The plug-in: one model class and one field set, registered by name
# ----------------------------------------------------------------------------------------------------------------
@register_landmark_model("range_only")
class RangeOnlyModel(LandmarkModelBase):
    """y = |(X·S)⁻¹·b|, H = (p/|p|)ᵀ · ∂p/∂δx (the chain rule over the library's observation); the pose is
    block 0 of an augmented state."""

    field_set = "range_only"
    measurement_dim = 1

    def __init__(self, extrinsic=None):
        self.extrinsic = extrinsic

    @classmethod
    def from_params(cls, group, params, landmark_map, extrinsic):
        return cls(extrinsic)

    def predict(self, X, b):
        pose, offset = pose_of(X, 0)  # the pose block of an augmented (Bundle) state
        p, Hp = observe(pose, np.asarray(b, dtype=np.float64), self.extrinsic)
        r = float(np.linalg.norm(p))
        H = np.zeros((1, X.DoF))
        H[:, offset:offset + pose.DoF] = (p / r)[None, :] @ Hp
        return np.array([r]), H

    def valid(self, y):
        return math.isfinite(y[0]) and y[0] > 0.0


_LAYOUTS: dict = {}


def range_only_cloud(ids, ranges, variance, stamp_ns):
    """The encoder of the test's field set: one row of (range, var_range, id) records."""
    names, offsets, codes = ["range", "var_range", "id"], [0, 8, 16], [FLOAT64, FLOAT64, UINT32]
    rec = np.zeros(len(ids), dtype=np.dtype({"names": names, "formats": ["<f8", "<f8", "<u4"], "offsets": offsets,
                                             "itemsize": 24}))
    rec["range"], rec["var_range"], rec["id"] = ranges, variance, ids
    return cloud_message(rec, names, offsets, codes, stamp_ns, "base_link", as_types(None))


def range_only_from_cloud(msg, dim):
    """The decoder: the library's shared layout checks, then this field set's values."""
    stamp, frame, rec, _ = cloud_records(
        msg, 1, MAX_CLOUD_POINTS,
        lambda d, step, fields: RecordLayout(value_variance_dtype(step, fields, ("range",), ("var_range",))),
        _LAYOUTS)
    if len(rec) and not (rec["var_range"] > 0.0).all():
        raise MessageError("bad_variance", "var_range must be > 0")
    return LandmarkReading(stamp, frame, rec["id"].astype(np.uint32), rec["range"].reshape(-1, 1).copy(),
                           rec["var_range"].reshape(-1, 1, 1).copy())


def _is_range_only(msg):
    names = {str(f.name) for f in msg.fields}
    return "range" in names and "var_range" in names and "bearing" not in names


register_field_set("range_only", range_only_from_cloud, _is_range_only)


# ----------------------------------------------------------------------------------------------------------------
# A drive past four beacons
# ----------------------------------------------------------------------------------------------------------------
LANDMARKS = LandmarkMap({1: (4.0, 3.0), 2: (-3.0, 4.0), 3: (0.0, -4.0), 4: (5.0, -2.0)})
SIGMA_R = 0.05


def _drive(n=300, dt=0.05, seed=3):
    """Truth, odometry events and the range readings as clouds (decoded later through the lookup)."""
    rng = np.random.default_rng(seed)
    v = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.4])
    cov = np.diag([0.02, 0.02, 1e-6, 1e-6, 1e-6, 0.01]) ** 2
    X = SE2.identity()
    truth, events, clouds = [X], [], []
    for k in range(1, n + 1):
        stamp = k * int(dt * 1e9)
        X = X.rplus(np.array([v[0], v[1], v[5]]) * dt)
        truth.append(X)
        noisy = v + rng.normal(size=6) * np.sqrt(np.diag(cov))
        events.append(OdometryEvent(stamp, noisy, cov))
        if k % 4 == 0:
            ids = LANDMARKS.ids
            r = np.array([np.linalg.norm(X.inverse().act(LANDMARKS[int(i)])) for i in ids])
            clouds.append(range_only_cloud(ids, r + rng.normal(size=len(r)) * SIGMA_R, SIGMA_R**2, stamp))
    return truth, events, clouds


def _events_with_readings(events, clouds):
    out = list(events)
    for msg in clouds:
        name, lm = decode_landmarks(msg, LANDMARKS.dim)  # the field set chosen from the cloud, decoded by name
        assert name == "range_only"
        out.append(LandmarkEvent(lm.stamp_ns, lm.ids, lm.points, lm.covariances))
    return sorted(out, key=lambda e: (e.stamp_ns, isinstance(e, LandmarkEvent)))


@pytest.mark.parametrize("augment", [{}, {"sensor_pose_sigma": 0.01}, {"twist_bias_sigma": 0.01}])
def test_a_test_only_model_runs_through_the_decoder_lookup_the_assembly_and_the_filter_run(augment):
    truth, events, clouds = _drive()
    X0 = SE2.from_xytheta(0.2, -0.1, 0.05)
    params = ReplayParams(initial_sigma=(0.3, 0.3, 0.1), **augment)
    name = model_for_field_set(field_set_of(clouds[0]))
    assert name == "range_only"
    tl = make_filter(SE2, params, LANDMARKS, X0, np.diag([0.3, 0.3, 0.1]) ** 2, model=name)
    inner = getattr(tl.eskf.landmark_model, "inner", tl.eskf.landmark_model)
    assert isinstance(inner, RangeOnlyModel)
    run = run_filter(_events_with_readings(events, clouds), tl)
    stats = tl.eskf.stats
    assert stats.accepted >= 0.9 * 4 * len(clouds) and stats.invalid == 0
    final = run.estimates.poses[len(run.estimates) - 1]
    pose = final if isinstance(final, SE2) else final.elements[0]
    err = (truth[-1].inverse() @ pose).log()
    assert np.linalg.norm(err[:2]) < 0.15 and abs(err[2]) < 0.05
    # the dead-reckoning start error of 0.2 m is corrected: the readings were used
    assert np.linalg.norm(err[:2]) < 0.5 * math.hypot(0.2, 0.1)


def test_the_assembly_reads_parameters_as_attributes_not_as_a_class():
    _, events, clouds = _drive(n=40)
    fields = {f: getattr(ReplayParams(), f) for f in ReplayParams.__dataclass_fields__}
    params = types.SimpleNamespace(calibrated=False, **fields)
    tl = make_filter(SE2, params, LANDMARKS, SE2.identity(), np.eye(3) * 0.01, model="range_only")
    run_filter(_events_with_readings(events, clouds), tl)
    assert tl.eskf.stats.accepted > 0


def test_an_invalid_measurement_of_the_plug_in_is_counted_as_invalid():
    f = make_eskf(SE2.identity(), np.eye(3) * 0.01, landmark_model=RangeOnlyModel())
    out = f.correct_landmarks([1, 2], [[-1.0], [5.0]], 0.05, LANDMARKS)
    assert [c.reason for c in out][0] == "invalid" and f.stats.invalid == 1 and out[1].dof == 1


# ----------------------------------------------------------------------------------------------------------------
# The registries
# ----------------------------------------------------------------------------------------------------------------
def test_an_unknown_model_name_is_an_error_naming_the_known_ones():
    with pytest.raises(ValueError, match="unknown landmark model 'sonar'.*cartesian.*polar.*stereo"):
        landmark_model_class("sonar")
    with pytest.raises(ValueError, match="unknown landmark model 'sonar'.*range_only"):
        make_filter(SE2, ReplayParams(), LANDMARKS, SE2.identity(), np.eye(3), model="sonar")
    # 'imu' was the example of an unknown name until issue 17 registered it; now it is listed among the known ones
    with pytest.raises(ValueError, match="unknown process model 'ins'.*biased_twist.*imu.*twist"):
        process_model_class("ins")
    with pytest.raises(ValueError, match="unknown landmark field set 'sonar'.*cartesian.*polar.*range_only.*stereo"):
        field_set_decoder("sonar")
    with pytest.raises(ValueError, match="no landmark model reads the 'sonar' field set"):
        model_for_field_set("sonar")


def test_every_registered_model_satisfies_the_protocol():
    names = landmark_model_names()
    assert {"cartesian", "polar", "biased_polar", "stereo", "calibrated", "sensor_pose_offset"} <= set(names)
    for name in names:
        cls = landmark_model_class(name)
        assert cls.name == name
        for attr in ("predict", "innovation", "valid", "from_params"):
            assert callable(getattr(cls, attr)), (name, attr)
    params = ReplayParams(mode="se3", stereo_camera={"fu": 400.0, "fv": 400.0, "cu": 320.0, "cv": 240.0,
                                                     "baseline": 0.1})
    lm3 = LandmarkMap({1: (3.0, 0.5, 0.2)})
    for name in ("cartesian", "polar", "stereo", "range_only"):
        model = landmark_model_class(name).from_params(SE3, params, lm3, None)
        assert isinstance(model, LandmarkModel), name
        assert model.field_set in field_set_names(), name
        y, H = model.predict(SE3.identity(), np.array(lm3[1]))
        m = model.measurement_dim or lm3.dim
        assert y.shape == (m,) and H.shape == (m, 6), name
        assert model.innovation(y, y).shape == (m,) and model.valid(y.tolist())
    # an augmentation is built by the assembly, not by name
    with pytest.raises(ValueError, match="augments another model"):
        landmark_model_class("sensor_pose_offset").from_params(SE3, params, lm3, None)
    for name in process_model_names():
        assert process_model_class(name).name == name
    assert {"twist", "biased_twist", "odometry_calibration", "sensor_pose_offset"} <= set(process_model_names())


def test_the_process_model_name_follows_the_parameters_as_before():
    assert process_name(ReplayParams()) == "twist"
    assert process_name(ReplayParams(twist_bias_sigma=0.1)) == "biased_twist"
    assert process_name(ReplayParams(sensor_delay_sigma=0.01)) == "odometry_calibration"
    tl = make_filter(SE2, ReplayParams(twist_bias_sigma=0.1), LANDMARKS, SE2.identity(), np.eye(3))
    assert type(tl.eskf.process_model) is process_model_class("biased_twist")


def test_a_registered_process_model_plugs_into_the_filter():
    @register_process_model("test_scaled_twist")
    class Scaled:
        def increment(self, X, twist, cov, dt, *, noise="density", interval=None):
            return Increment(np.asarray(twist, float)[[0, 1, 5]] * 2.0 * dt, np.eye(3) * 1e-6)

    assert isinstance(Scaled(), ProcessModel) and "test_scaled_twist" in process_model_names()
    f = make_eskf(SE2.identity(), np.eye(3) * 0.01, process_model=process_model_class("test_scaled_twist")())
    f.predict_twist([1.0, 0, 0, 0, 0, 0], np.eye(6), 0.5)
    np.testing.assert_allclose(f.X.params[:2], [1.0, 0.0])
    with pytest.raises(ValueError, match="taken"):
        register_process_model("twist")(Scaled)


def test_registration_checks_the_protocol_and_refuses_a_taken_name():
    with pytest.raises(TypeError, match="lacks predict"):
        register_landmark_model("broken")(type("Broken", (), {"field_set": "x", "measurement_dim": None}))
    with pytest.raises(ValueError, match="taken by 'CartesianLandmarkModel'"):
        register_landmark_model("cartesian")(RangeOnlyModel)
    with pytest.raises(ValueError, match="needs a matches"):
        register_field_set("another", range_only_from_cloud)
    with pytest.raises(ValueError, match="field set name 'polar' is taken"):
        register_field_set("polar", range_only_from_cloud, _is_range_only)


def test_the_built_in_clouds_keep_their_field_sets():
    msg = polar_landmark_cloud([1], [[2.0, 0.3]], [0.01, 0.001], stamp_ns=5)
    assert field_set_of(msg) == "polar" and model_for_field_set("polar") == "polar"
    name, lm = decode_landmarks(msg, 2)
    assert name == "polar" and lm.points.shape == (1, 2)
    assert field_set_of(range_only_cloud([1], [2.0], 0.01, 5)) == "range_only"


# ----------------------------------------------------------------------------------------------------------------
# The factory
# ----------------------------------------------------------------------------------------------------------------
def test_the_factory_chooses_the_scalar_form_and_the_base_class_does_not():
    assert type(make_eskf(SE2.identity(), np.eye(3))) is ScalarSE2ESKF
    assert type(make_eskf(SE2.identity(), np.eye(3), fast=False)) is ESKF
    assert type(ESKF(SE2.identity(), np.eye(3))) is ESKF  # no __new__ choosing a subclass
    assert not ESKF(SE2.identity(), np.eye(3)).fast and make_eskf(SE2.identity(), np.eye(3)).fast


# ----------------------------------------------------------------------------------------------------------------
# The smoother: the plug-in through the generic factor, by its field set's name
# ----------------------------------------------------------------------------------------------------------------
def _numeric_pose_jacobian(batch, X, eps=1e-6):
    """∂r/∂δx by central differences of the right perturbation X·Exp(δx), the solver's retraction."""
    r0 = batch.evaluate([X])
    J = np.zeros(r0.shape + (X.DoF,))
    for a in range(X.DoF):
        d = np.zeros((len(X), X.DoF))
        d[:, a] = eps
        J[..., a] = (batch.evaluate([X.rplus(d)]) - batch.evaluate([X.rplus(-d)])) / (2 * eps)
    return J


@pytest.mark.parametrize("group_name", ["se2", "se3"])
def test_the_generic_factor_has_the_model_residual_and_its_pose_jacobian(group_name):
    group = SE2 if group_name == "se2" else SE3
    rng = np.random.default_rng(7)
    X = group.exp(rng.normal(size=(5, group.DoF)))
    S = group.exp(rng.normal(size=group.DoF) * 0.3)
    b = rng.normal(size=(5, group.dim)) * 4.0
    model = RangeOnlyModel(S)
    y = np.array([[np.linalg.norm((X[f] @ S).inverse().act(b[f])) + 0.1 * f] for f in range(5)])
    batch = ModelLandmarkFactors(group, [("x", f) for f in range(5)], b, y, model, sigma=SIGMA_R)
    r, (J,) = batch.evaluate([X], jacobians=True)
    assert r.shape == (5, 1) and J.shape == (5, 1, group.DoF)
    np.testing.assert_allclose(r[:, 0], -0.1 * np.arange(5), atol=1e-12)  # ŷ − y: prediction minus measurement
    np.testing.assert_allclose(J, _numeric_pose_jacobian(batch, X), atol=1e-6)
    np.testing.assert_allclose(batch.evaluate([X]), r)


@pytest.mark.parametrize("name", ["cartesian", "polar"])
def test_the_generic_factor_agrees_with_the_batched_factor_of_a_built_in_model(name):
    """Sign and perturbation convention: through the built-in model's protocol the generic factor gives the batched
    factor's residual and pose Jacobian."""
    rng = np.random.default_rng(11)
    X = SE2.exp(rng.normal(size=(6, 3)))
    S = SE2.from_xytheta(0.3, -0.1, 0.2)
    b = rng.normal(size=(6, 2)) * 5.0
    y = rng.normal(size=(6, 2))
    y[:, 0] = np.abs(y[:, 0]) + 1.0
    y[:, 1] = np.array([3.1, -3.1, 0.2, 1.0, -2.0, 3.0])  # bearings near ±π: the wrapping must agree
    keys = [("x", f) for f in range(6)]
    model = landmark_model_class(name).from_params(SE2, ReplayParams(), LANDMARKS, S)
    generic = ModelLandmarkFactors(SE2, keys, b, y, model, sigma=0.1)
    kind = LandmarkFactors if name == "cartesian" else PolarLandmarkFactors
    built_in = kind(SE2, keys, [("b", f) for f in range(6)], y, sigma=0.1, extrinsic=S)
    r, (J,) = generic.evaluate([X], jacobians=True)
    r0, (J0, _) = built_in.evaluate([X, Rn.of(2)(b)], jacobians=True)
    np.testing.assert_allclose(r, r0, atol=1e-12)
    np.testing.assert_allclose(J, J0, atol=1e-12)


def _write_range_only_bag(path, truth, events, clouds):
    msgs = [(bagio.ODOM_TOPIC, e.stamp_ns, odometry_message(e.stamp_ns, e.twist, e.covariance)) for e in events]
    msgs += [(bagio.GROUND_TRUTH_TOPIC, e.stamp_ns, pose_stamped(X, e.stamp_ns)) for e, X in zip(events, truth[1:])]
    msgs += [(bagio.LANDMARKS_TOPIC, m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m) for m in clouds]
    with bagio.BagWriter(path) as w:
        for topic, t, msg in sorted(msgs, key=lambda x: (x[1], x[0])):
            w.write(topic, t, msg)


def _position_errors(trajectory, truth_by_stamp):
    out = []
    for t, p in zip(trajectory.stamps.tolist(), np.asarray(trajectory.poses.params).tolist()):
        if int(t) in truth_by_stamp:
            out.append(np.linalg.norm(np.asarray(p)[:2] - truth_by_stamp[int(t)].params[:2]))
    return np.array(out)


def test_a_test_only_model_is_smoothed_by_name_through_the_generic_factor(tmp_path):
    pytest.importorskip("rosbags")
    truth, events, clouds = _drive()
    path = tmp_path / "range_only.mcap"
    _write_range_only_bag(path, truth, events, clouds)
    params = ReplayParams(initial_pose="identity", initial_sigma=(0.3, 0.3, 0.1))
    res = smooth_bag(path, LANDMARKS, params)
    readings = 4 * len(clouds)
    assert res.report.counters["observations"] >= 0.95 * readings  # the model's readings became factors
    assert set(res.landmarks) == set(LANDMARKS.ids)  # the map's landmarks, fixed
    assert res.solver.iterations
    truth_by_stamp = {e.stamp_ns: X for e, X in zip(events, truth[1:])}
    smoothed = _position_errors(res.estimates, truth_by_stamp)
    tl = make_filter(SE2, params, LANDMARKS, SE2.identity(), np.diag([0.3, 0.3, 0.1]) ** 2, model="range_only")
    filtered = _position_errors(run_filter(_events_with_readings(events, clouds), tl).estimates, truth_by_stamp)
    assert len(smoothed) == len(events) and len(filtered) > 0.9 * len(events)
    rms_s, rms_f = np.sqrt(np.mean(smoothed**2)), np.sqrt(np.mean(filtered**2))
    assert rms_s < 0.05 and rms_s < rms_f  # all the readings at once beat the filter's running estimate
    assert np.all(np.isfinite(np.asarray(res.estimates.covariances)))


def test_a_plug_in_model_without_a_map_is_an_error_naming_the_model(tmp_path):
    pytest.importorskip("rosbags")
    truth, events, clouds = _drive(n=40)
    path = tmp_path / "range_only.mcap"
    _write_range_only_bag(path, truth, events, clouds)
    with pytest.raises(ValueError, match="'range_only' landmark model .* needs a map"):
        smooth_bag(path, None, ReplayParams(mode="se2"))
    with pytest.raises(ValueError, match="'range_only' landmark model .* needs a map"):
        build_graph(SE2, _events_with_readings(events, clouds), None, SE2.identity(), np.eye(3),
                    model=RangeOnlyModel())
