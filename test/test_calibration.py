"""Online self-calibration (lie_estimation.filter.calibration, sensors.calibrated): Jacobians, recovery of known
calibrations, parameters."""

import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3, Bundle, Rn
from lie_estimation.filter.calibration import (CALIBRATION_NAMES, OdometryCalibrationModel, calibrated_state,
                                               pose_and_covariance)
from lie_estimation.sensors.calibrated import CalibratedPolarLandmarkModel
from lie_estimation.sensors.polar import BiasedPolarLandmarkModel, PolarLandmarkModel
from lie_estimation.filter.process import BodyTwistModel
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.filter.assembly import make_filter
from lie_estimation.pipelines.replay import ReplayParams

NC = len(CALIBRATION_NAMES)


def _state(rng, group=SE2):
    pose = group.exp(rng.normal(size=group.DoF))
    return Bundle(pose, Rn(rng.normal(size=NC) * np.array([0.05, 0.05, 0.05, 0.02, 0.02])))


@pytest.mark.parametrize("group", [SE2, SE3])
@pytest.mark.parametrize("seed", range(3))
def test_increment_jacobians_match_finite_differences(group, seed):
    rng = np.random.default_rng(seed)
    X = _state(rng, group)
    twist = rng.normal(size=group.DoF)
    S = np.diag(rng.uniform(0.01, 0.1, size=group.DoF))
    m = OdometryCalibrationModel()
    dt = 0.1
    inc = m.increment(X, twist, S, dt, noise="density")
    n = X.DoF
    for i in range(n):
        d = np.zeros(n)
        d[i] = 1e-6
        up = m.increment(X + d, twist, S, dt).u
        um = m.increment(X + (-d), twist, S, dt).u
        # only the calibration's columns may be non-zero: the increment does not depend on the pose
        np.testing.assert_allclose(inc.du_dx[:, i], (up - um) / 2e-6, atol=1e-8)
    # W is the twist covariance through ∂u/∂ũ (checked by differencing u in the twist)
    A = np.zeros((group.DoF, group.DoF))
    for i in range(group.DoF):
        d = np.zeros(group.DoF)
        d[i] = 1e-6
        A[:, i] = (m.increment(X, twist + d, S, dt).u - m.increment(X, twist - d, S, dt).u)[:group.DoF] / 2e-6
    np.testing.assert_allclose(inc.W[:group.DoF, :group.DoF], A @ S @ A.T / dt, rtol=1e-6, atol=1e-12)


def test_zero_calibration_is_the_body_twist_model():
    X = Bundle(SE2.from_xytheta(1.0, 2.0, 0.3), Rn(np.zeros(NC)))
    twist, cov = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.2]), np.diag([0.01, 0.0, 0.0, 0.0, 0.0, 0.02])
    a = OdometryCalibrationModel(density=1e-4).increment(X, twist, cov, 0.1, noise="sample", interval=0.1)
    b = BodyTwistModel().increment(X, twist, cov, 0.1, noise="sample", interval=0.1)
    np.testing.assert_allclose(a.u, b.u)
    np.testing.assert_allclose(a.W[:3, :3], b.W[:3, :3])
    np.testing.assert_allclose(np.diag(a.W[3:, 3:]), 1e-5)


def test_interval_noise_state_gives_the_sample_covariance_over_partial_intervals():
    # Bundle(pose, calibration, twist error n): an interval predicted in two pieces gets the variance of one error
    # over the whole interval, A Σ Aᵀ Δ² (the sample convention), and n is drawn anew at the next interval
    from lie_estimation.filter.factory import make_eskf

    X0 = Bundle(SE2.identity(), Rn(np.zeros(NC)), Rn(np.zeros(3)))
    S = np.diag([0.01, 0.0, 0.02])
    twist = np.array([0.4, 0.0, 0.3])
    for pieces in ((0.1,), (0.03, 0.07)):
        f = make_eskf(X0, np.zeros((11, 11)), process_model=OdometryCalibrationModel(noise_block=2))
        for dt in pieces:
            assert f.predict_twist(twist, S, dt, noise="sample", interval=0.1)
        P = f.P
        # first order: the pose's covariance is Jr-rotated, compare the total in the tangent at the end
        plain = make_eskf(SE2.identity(), np.zeros((3, 3)))
        plain.predict_twist(twist, S, 0.1, noise="sample", interval=0.1)
        np.testing.assert_allclose(P[:3, :3], plain.P, rtol=0.02, atol=1e-12)
        np.testing.assert_allclose(P[8:, 8:], S, atol=1e-15)  # the interval's error, Var = Σ
    f.predict_twist(twist * 1.01, S, 0.1, noise="sample", interval=0.1)  # a new interval: a new, independent n
    np.testing.assert_allclose(f.P[8:, 8:], S, atol=1e-15)
    # the pose's newest error is −A·n·dt: negatively correlated with n along the drive axis, ≈ −Σ_vx·dt
    assert f.P[0, 8] == pytest.approx(-0.01 * 0.1, rel=0.05)
    assert np.all(np.linalg.eigvalsh(f.P) > -1e-12)


def test_models_refuse_bad_states_and_parameters():
    m = OdometryCalibrationModel()
    with pytest.raises(TypeError, match="Bundle"):
        m.increment(SE2.identity(), np.zeros(3), np.eye(3), 0.1)
    with pytest.raises(ValueError, match="Rn.of"):
        m.increment(Bundle(SE2.identity(), Rn(np.zeros(3))), np.zeros(3), np.eye(3), 0.1)
    with pytest.raises(ValueError, match="density"):
        OdometryCalibrationModel(density=[1.0, 2.0])
    with pytest.raises(ValueError, match="sigma"):
        calibrated_state(SE2.identity(), np.eye(3), -1.0)
    with pytest.raises(ValueError, match="motion"):
        CalibratedPolarLandmarkModel(delay_block=2)
    with pytest.raises(ValueError, match="index"):
        CalibratedPolarLandmarkModel(range_bias_block=2)


@pytest.mark.parametrize("seed", range(3))
def test_cartesian_variant_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    S = SE3.from_rotation_translation(SE3.exp(rng.normal(size=6)).rotation, [0.1, 0.05, 0.2])
    motion = OdometryCalibrationModel()
    motion.last_twist = rng.normal(size=6)
    X = Bundle(SE3.exp(rng.normal(size=6) * 0.3), Rn(np.zeros(NC)), Rn(rng.normal(size=3) * 0.02), Rn([0.05]))
    m = CalibratedPolarLandmarkModel(S, offset_block=2, delay_block=3, motion=motion, polar=False)
    b = rng.normal(size=3) * 3
    y, H = m.predict(X, b)
    np.testing.assert_allclose(y, ((X.elements[0] + (-motion.last_twist * 0.05)) @ S).inverse().act(b)
                               - X.elements[2].params, atol=1e-12)
    for i in range(X.DoF):
        d = np.zeros(X.DoF)
        d[i] = 1e-6
        num = (m.predict(X + d, b)[0] - m.predict(X + (-d), b)[0]) / 2e-6
        np.testing.assert_allclose(H[:, i], num, atol=1e-7)


@pytest.mark.parametrize("seed", range(3))
def test_landmark_model_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    S = SE2.from_xytheta(0.219, 0.02, 0.1)
    lm = rng.uniform(-3, 3, size=(4, 2)) + 5
    index = {tuple(p): i for i, p in enumerate(lm.tolist())}
    motion = OdometryCalibrationModel()
    motion.last_twist = np.array([0.4, -0.03, 0.3])
    X = Bundle(SE2.exp(rng.normal(size=3) * 0.3), Rn(np.zeros(NC)), Rn(rng.normal(size=2) * 0.02),
               Rn([0.07]), Rn(rng.normal(size=4) * 0.02))
    m = CalibratedPolarLandmarkModel(S, offset_block=2, delay_block=3, motion=motion, range_bias_block=4,
                                     index=index)
    for b in lm:
        y, H = m.predict(X, b)
        for i in range(X.DoF):
            d = np.zeros(X.DoF)
            d[i] = 1e-6
            num = (m.predict(X + d, b)[0] - m.predict(X + (-d), b)[0]) / 2e-6
            np.testing.assert_allclose(H[:, i], num, atol=1e-7)
    # without the extra states it is the plain polar model
    plain = CalibratedPolarLandmarkModel(S)
    X0 = Bundle(X.elements[0], Rn(np.zeros(NC)))
    y0, H0 = plain.predict(X0, lm[0])
    yp, Hp = PolarLandmarkModel(S).predict(X.elements[0], lm[0])
    np.testing.assert_allclose(y0, yp)
    np.testing.assert_allclose(H0[:, :3], Hp)


def _simulate(rng, *, crab=0.0, scale=0.0, turn=0.0, lever=(0.0, 0.0), delay=0.0, sensor_error=(0.0, 0.0),
              K=1000, T=0.1):
    """A robot driven by wheel commands (v, ω) whose body frame moves by the miscalibrated twist, seen by a polar
    sensor with a delay; the odometry reports the commands with noise."""
    S_nominal = SE2.from_xytheta(0.2, 0.0, 0.0)
    S_true = SE2.from_xytheta(0.2 + sensor_error[0], sensor_error[1], 0.0)
    lm = np.array([[x, y] for x in (-4.0, 0.0, 4.0) for y in (-4.0, 0.0, 4.0)])
    # speed and turn rate change every few seconds: a delay is observable only when the motion changes (a time
    # shift of a steady motion agrees with the odometry as well as the true timing does)
    # (always turning left, on circles of radius <= 2 m, to stay among the landmarks)
    v = np.repeat(rng.choice([0.1, 0.25, 0.4], size=K // 20 + 1), 20)[:K]
    om = np.repeat(rng.choice([0.2, 0.4, 0.6], size=K // 20 + 1), 20)[:K]
    X = SE2.from_xytheta(0.0, -1.0, 0.0)
    true, odo, readings = [], [], []
    v_sd, om_sd, r_sd, b_sd = 0.02, 0.03, 0.01, 0.005
    model = PolarLandmarkModel(S_true)
    xi_prev = np.zeros(3)
    for k in range(K):
        w = (1 + turn) * om[k]
        xi = np.array([(1 + scale) * v[k] - w * lever[1], crab * v[k] + w * lever[0], w])
        Xd = X + (-xi_prev * delay)  # where the robot was when the delayed reading was taken (delay < T)
        xi_prev = xi
        ys, ids = [], []
        for j, b in enumerate(lm):
            y, _ = model.predict(Xd, b)
            if y[0] < 5.0:
                ys.append(y + rng.normal(size=2) * [r_sd, b_sd])
                ids.append(j + 1)
        true.append(X)
        readings.append((ids, np.array(ys).reshape(-1, 2)))
        odo.append(np.array([v[k] + rng.normal() * v_sd, 0.0, om[k] + rng.normal() * om_sd]))
        X = X + xi * T
    return dict(S=S_nominal, lm=LandmarkMap({j + 1: p for j, p in enumerate(lm.tolist())}), true=true, odo=odo,
                readings=readings, sd=(v_sd, om_sd, r_sd, b_sd), T=T)


def _run(sim, params, X0):
    tl = make_filter(SE2, params, sim["lm"], X0, np.diag([0.05, 0.05, 0.02]) ** 2, model="polar")
    v_sd, om_sd, r_sd, b_sd = sim["sd"]
    cov = np.diag([v_sd**2, 0.0, 0.0, 0.0, 0.0, om_sd**2])
    errors = []
    for k, (u, (ids, ys)) in enumerate(zip(sim["odo"], sim["readings"])):
        t = int(round(k * sim["T"] * 1e9))
        if k:  # the twist at t_k is the motion over (t_{k-1}, t_k]: the previous command
            prev = sim["odo"][k - 1]
            tl.add_odometry(t, np.array([prev[0], 0, 0, 0, 0, prev[2]]), cov)
        else:
            tl.add_odometry(t, np.zeros(6), cov)
        tl.add_landmarks(t, np.array(ids), ys, np.tile(np.diag([r_sd**2, b_sd**2]), (len(ids), 1, 1)))
        X, P = pose_and_covariance(tl.eskf.X, tl.eskf.P)
        e = sim["true"][k] - X
        errors.append(float(e @ np.linalg.solve(P, e)))
    tl.flush()
    return tl, np.array(errors)


def test_filter_recovers_a_known_odometry_calibration_and_stays_consistent():
    rng = np.random.default_rng(4)
    truth = dict(crab=-0.08, scale=0.04, turn=-0.05, lever=(0.02, -0.015))
    sim = _simulate(rng, **truth)
    params = ReplayParams(sensor_extrinsic=[0.2, 0.0, 0.0], odometry_calibration=[0.1, 0.1, 0.1, 0.05, 0.05])
    tl, nees = _run(sim, params, sim["true"][0])
    c = tl.eskf.X.elements[1].params
    sd = np.sqrt(np.diag(tl.eskf.P)[3:8])
    expected = [truth["scale"], truth["crab"], truth["turn"], *truth["lever"]]
    assert np.all(np.abs(c - expected) < 4 * sd + 1e-3), (c, sd)
    assert sd[1] < 0.005  # the crab angle is well observed
    assert np.mean(nees[300:]) < 4.5  # 3 DoF: consistent once converged
    # the plain filter on the same data is badly over-confident: the calibration is what makes the difference
    _, plain = _run(sim, ReplayParams(sensor_extrinsic=[0.2, 0.0, 0.0]), sim["true"][0])
    assert np.mean(plain[300:]) > 30


def test_filter_estimates_a_sensor_delay_and_position_error():
    rng = np.random.default_rng(5)
    sim = _simulate(rng, delay=0.06, sensor_error=(-0.012, 0.015))
    params = ReplayParams(sensor_extrinsic=[0.2, 0.0, 0.0], sensor_delay_sigma=0.1, sensor_offset_sigma=0.03)
    tl, nees = _run(sim, params, sim["true"][0])
    X, P = tl.eskf.X, tl.eskf.P
    tau, tau_sd = X.elements[3].params[0], math.sqrt(P[10, 10])
    assert abs(tau - 0.06) < 4 * tau_sd + 2e-3 and tau_sd < 0.01
    e = X.elements[2].params  # the sensor's position error, in the sensor frame: true minus nominal
    e_sd = np.sqrt(np.diag(P)[8:10])
    assert np.all(np.abs(e - [-0.012, 0.015]) < 4 * e_sd + 1e-3), (e, e_sd)
    assert np.mean(nees[300:]) < 6.0  # 3 DoF; 4.95 with this seed: somewhat over-confident (next test)
    _, plain = _run(sim, ReplayParams(sensor_extrinsic=[0.2, 0.0, 0.0]), sim["true"][0])
    assert np.mean(plain[300:]) > 3 * np.mean(nees[300:])


def test_delay_estimate_without_a_delay_is_small_but_biased_up():
    # The known limitation (docs/eskf.md): with no delay in the data the estimate is biased up (~18 ms here, with
    # σ ≈ 2 ms), although the likelihood at a fixed delay is highest at 0.
    sim = _simulate(np.random.default_rng(5))
    tl, nees = _run(sim, ReplayParams(sensor_extrinsic=[0.2, 0.0, 0.0], sensor_delay_sigma=0.1), sim["true"][0])
    tau = tl.eskf.X.elements[2].params[0]
    assert 0.0 < tau < 0.03


def test_replay_params_validate_the_calibration_fields():
    p = ReplayParams()
    assert not p.calibrated  # off by default: today's filter
    assert ReplayParams(odometry_calibration=[0.05, 0.1, 0.05, 0.0, 0.0]).calibrated
    for bad in (dict(odometry_calibration=[0.1, 0.1]), dict(odometry_calibration=[-0.1] * 5),
                dict(odometry_calibration_density=[1.0, 2.0]), dict(sensor_offset_sigma=[0.1] * 4),
                dict(sensor_delay_sigma=-1.0), dict(sensor_delay_sigma="soon"), dict(range_bias_sigma=math.nan)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ReplayParams.from_dict(bad)
    lm = LandmarkMap({1: [1.0, 0.0]})
    with pytest.raises(ValueError, match="polar"):
        make_filter(SE2, ReplayParams(range_bias_sigma=0.1), lm, SE2.identity(), np.eye(3) * 0.01, model="cartesian")
    # Cartesian clouds get the same offset and delay states in the Cartesian model
    tl = make_filter(SE2, ReplayParams(sensor_delay_sigma=0.1, sensor_offset_sigma=0.01), lm, SE2.identity(),
                     np.eye(3) * 0.01, model="cartesian")
    assert tl.eskf.X.DoF == 3 + NC + 2 + 1 + 3 and not tl.eskf.landmark_model.polar  # + the interval's twist error
    # a Cartesian bag can still calibrate its odometry
    tl = make_filter(SE2, ReplayParams(odometry_calibration=[0.1] * 5), lm, SE2.identity(), np.eye(3) * 0.01)
    assert tl.eskf.X.DoF == 3 + NC


def test_default_parameters_build_todays_filter():
    lm = LandmarkMap({1: [1.0, 0.0]})
    tl = make_filter(SE2, ReplayParams(), lm, SE2.identity(), np.eye(3) * 0.01, model="polar")
    assert type(tl.eskf.X) is SE2 and tl.eskf.fast
    assert isinstance(tl.eskf.landmark_model, PolarLandmarkModel)
    assert not isinstance(tl.eskf.landmark_model, BiasedPolarLandmarkModel)
