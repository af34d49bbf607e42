"""The IMU message's orientation as an absolute roll/pitch reference (imu_orientation_reference: roll_pitch):
the measurement model and its Jacobian (sensors/imu_orientation.py), the update in the time line
(filter/imu_orientation.py), the replay's handling of /imu orientations (pipelines/imu_inputs.py), and a simulated
run with sparse landmarks where it bounds the roll/pitch error."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE3, SE23, SO3, Bundle, Rn
from lie_estimation.filter.factory import make_eskf
from lie_estimation.filter.imu import ImuModel, imu_state
from lie_estimation.filter.imu_orientation import ImuTwist, OrientationTimeline, orientation_timeline
from lie_estimation.filter.timeline import OdometryEvent, Timeline
from lie_estimation.io import bagio, clouds, messages
from lie_estimation.io.imu_cdr import IMU, ImuWriter
from lie_estimation.pipelines.params import ReplayParams
from lie_estimation.pipelines.imu_roll_pitch import run_roll_pitch
from lie_estimation.pipelines.replay import replay
from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_imu_3d
from lie_estimation.sensors.imu_orientation import RollPitchModel, roll_pitch_jacobian, roll_pitch_of
from lie_estimation.sensors.landmarks import LandmarkMap

R3 = Rn.of(3)
SIGMA = 0.01  # rad, the simulated AHRS's roll/pitch noise


def _state(R: SO3) -> Bundle:
    return Bundle(SE23.from_parts(R, [1.0, 2.0, 3.0], [0.1, 0.0, -0.2]), R3(np.zeros(3)), R3(np.zeros(3)))


def test_roll_pitch_and_its_jacobian() -> None:
    rng = np.random.default_rng(0)
    model = RollPitchModel()
    for R in [SO3.random(rng) for _ in range(6)] + [SO3.from_rpy(3.1, 0.2, -1.0), SO3.from_rpy(0.0, 1.4, 2.0)]:
        X = _state(R)
        np.testing.assert_allclose(roll_pitch_of(R.matrix()), R.to_rpy()[:2], atol=1e-12)
        y, H = model.predict(X)
        h = 1e-6
        num = np.zeros((2, 15))
        for i in range(15):
            e = np.zeros(15)
            e[i] = h
            num[:, i] = model.innovation(model.predict(X.rplus(e))[0], model.predict(X.rplus(-e))[0]) / (2 * h)
        np.testing.assert_allclose(H, num, atol=1e-8)
        assert not H[:, :6].any() and not H[:, 9:].any()  # rotation columns only
        # yaw does not change roll and pitch: H is orthogonal to the world z axis in the body, Rᵀe_z
        np.testing.assert_allclose(H[:, 6:9] @ R.matrix()[2], 0.0, atol=1e-12)
    # roll wraps: ±π apart by a hair is a hair
    assert abs(model.innovation(np.array([np.pi - 1e-3, 0.0]), np.array([-np.pi + 1e-3, 0.0]))[0] + 2e-3) < 1e-12


def test_measurement_from_a_message() -> None:
    model = RollPitchModel()
    q = SO3.from_rpy(0.1, -0.2, 0.7).quaternion()
    cov = np.diag([1e-4, 4e-4, 9e-4])
    m, why = model.measurement(q, cov)
    assert why == "used"
    np.testing.assert_allclose(m.y, [0.1, -0.2], atol=1e-12)
    np.testing.assert_allclose(m.R, roll_pitch_jacobian(SO3(q).matrix()) @ cov @ roll_pitch_jacobian(SO3(q).matrix()).T)
    level, _ = model.measurement([0.0, 0.0, 0.0, 1.0], cov)
    np.testing.assert_allclose(level.R, cov[:2, :2], atol=1e-18)  # level, at base_link: the roll/pitch block
    assert model.measurement(q, [-1.0] + [0.0] * 8) == (None, "not_provided")  # REP-145: no orientation
    assert model.measurement(None, None) == (None, "not_provided")
    assert model.measurement(q, np.zeros(9)) == (None, "no_covariance")
    m0, _ = RollPitchModel(sigma=0.02).measurement(q, np.zeros(9))
    np.testing.assert_allclose(m0.R, np.eye(2) * 4e-4)
    assert model.measurement(q, np.diag([1.0, -1.0, 1.0]))[1] == "invalid"
    assert model.measurement([0.0, 0.0, 0.0, 2.0], cov)[1] == "invalid"
    assert model.measurement(SO3.from_rpy(0.0, 1.56, 0.0).quaternion(), cov)[1] == "near_vertical"
    # a rotated IMU: the base's roll and pitch, R_WB = R_WI R_BIᵀ
    R_bi = SO3.from_rpy(0.0, 0.0, np.pi / 2).matrix()
    R_wb = SO3.from_rpy(0.05, 0.1, 0.3).matrix()
    m2, _ = RollPitchModel(extrinsic_rotation=R_bi).measurement(SO3.from_matrix(R_wb @ R_bi).quaternion(), cov)
    np.testing.assert_allclose(m2.y, [0.05, 0.1], atol=1e-12)
    with pytest.raises(ValueError, match="rotation"):
        RollPitchModel(extrinsic_rotation=np.eye(3) * 2.0)
    with pytest.raises(ValueError, match="sigma"):
        RollPitchModel(sigma=0.0)


def _noisy_orientation(rng, R: SO3) -> SO3:
    return R.rplus(rng.normal(size=3) * SIGMA)


def test_roll_pitch_reference_bounds_the_tilt_with_sparse_landmarks() -> None:
    """One landmark reading every 10 s: without the reference roll and pitch drift with the gyro's bias and noise;
    with it they stay at the AHRS's level, and inside the filter's 3σ (``scripts/imu_study.py --sections
    roll_pitch``: the same over many seeds)."""
    cfg = ImuSimConfig(duration=20.0, imu_rate=100.0, landmark_rate=0.1, max_landmarks=2, gyro_bias_sigma=2e-2,
                       seed=4)
    run = simulate_imu_3d(cfg)
    free, ref = run_roll_pitch(run, False, 1, SIGMA), run_roll_pitch(run, True, 1, SIGMA)
    # the same sparse landmark updates (the roll/pitch ones are not counted with them), all the AHRS's used
    assert free.landmark_updates == ref.landmark_updates and 0 < ref.landmark_updates <= 6
    assert ref.reference_updates == len(run.readings) // 10
    assert ref.rms < 0.25 * free.rms and ref.rms < 0.5 * SIGMA, (ref.rms, free.rms)
    assert ref.within_3sigma > 0.97 and free.within_3sigma > 0.9


def _orientation_bag(tmp_path, run, cov_of) -> str:
    """/imu with an AHRS orientation (``cov_of(k)``: its covariance, 9 numbers, or None for none), /landmarks,
    /ground_truth."""
    rng = np.random.default_rng(3)
    cfg, types = run.config, messages.MessageTypes.rosbags(bagio.typestore())
    ser = bagio.typestore().serialize_cdr
    w = ImuWriter("imu_link")
    path = tmp_path / "o.mcap"
    dt = float(run.t[1] - run.t[0])
    gv, av = np.eye(3) * cfg.gyro_noise_density ** 2 / dt, np.eye(3) * cfg.accel_noise_density ** 2 / dt
    events = []
    for k, r in enumerate(run.readings):
        s = int(round(run.t[k + 1] * 1e9))
        c = cov_of(k)
        q = None if c is None else _noisy_orientation(rng, run.truth[k + 1].rotation).quaternion()
        events.append((s, 0, "/imu", IMU, w.message(s, r[3:], r[:3], gv, av, orientation=q, orientation_covariance=c)))
    poses = SE3(run.truth.params[..., :7])
    for k in range(0, len(run.t), 10):
        s = int(round(run.t[k] * 1e9))
        events.append((s, 1, bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED,
                       ser(messages.pose_stamped(poses[k], s, messages.MAP_FRAME, types), bagio.POSE_STAMPED)))
    for k, (ids, pts) in sorted(run.observations.items()):
        s = int(round(run.t[k] * 1e9))
        msg = clouds.landmark_cloud(ids, pts, sigma=cfg.landmark_sigma, stamp_ns=s, types=types)
        events.append((s, 2, bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2, ser(msg, bagio.POINT_CLOUD2)))
    with bagio.BagWriter(path) as bag:
        for topic, t in (("/imu", IMU), (bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED),
                         (bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2)):
            bag.add_topic(topic, t)
        for s, _, topic, t, data in sorted(events, key=lambda e: e[:2]):
            bag.write_raw(topic, s, data, t)
    return str(path)


def test_replay_uses_the_orientation_only_when_asked_and_counts_it(tmp_path) -> None:
    cfg = ImuSimConfig(duration=3.0, imu_rate=50.0, landmark_rate=0.5, max_landmarks=2, seed=6)
    run = simulate_imu_3d(cfg)
    cov = (np.eye(3) * SIGMA ** 2).ravel().tolist()
    # every 4th message without orientation (covariance[0] = −1), every 5th with an "unknown" (all-zero) covariance
    path = _orientation_bag(tmp_path, run, lambda k: None if k % 4 == 1 else [0.0] * 9 if k % 5 == 2 else cov)
    n = len(run.readings)
    n_none = sum(k % 4 == 1 for k in range(n))
    n_zero = sum(k % 4 != 1 and k % 5 == 2 for k in range(n))
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    base = dict(imu_model="imu", mode="se3", initial_pose="ground_truth", imu_velocity_sigma=3.0, gate_probability=None,
                imu_gyro_noise_density=cfg.gyro_noise_density, imu_accel_noise_density=cfg.accel_noise_density,
                initial_sigma=[0.1, 0.1, 0.1, 0.02, 0.02, 0.02])
    off = replay(path, lmap, ReplayParams(**base))
    assert off.bag.counts["imu_orientation_ignored"] == n - n_none
    assert any("not used (imu_orientation_reference none" in note for note in off.notes)
    assert "timeline_orientation_accepted" not in off.run.counters
    on = replay(path, lmap, ReplayParams(**base, imu_orientation_reference="roll_pitch"))
    c = on.bag.counts
    assert (c["imu_orientation_used"], c["imu_orientation_not_provided"], c["imu_orientation_no_covariance"]) == (
        n - n_none - n_zero, n_none, n_zero)
    # every used one applied once, at its stamp (the first message only sets the clock: no prediction, no update)
    applied = sum(on.run.counters[f"timeline_orientation_{r}"] for r in ("accepted", "gated", "invalid"))
    assert on.run.counters["timeline_orientation_accepted"] == applied and n - n_none - n_zero - 1 <= applied
    assert on.run.counters["accepted"] == off.run.counters["accepted"]  # landmark counters: landmarks only
    assert any("IMU orientation (roll_pitch)" in note for note in on.notes)
    sig = replay(path, lmap, ReplayParams(**base, imu_orientation_reference="roll_pitch", imu_orientation_sigma=0.02))
    assert sig.bag.counts["imu_orientation_used"] == n - n_none
    with pytest.raises(ValueError, match="roll_pitch needs imu_model imu"):
        ReplayParams(imu_orientation_reference="roll_pitch")
    with pytest.raises(ValueError, match="imu_orientation_sigma"):
        ReplayParams(imu_model="imu", imu_orientation_reference="roll_pitch", imu_orientation_sigma=-1.0)


def test_the_update_belongs_to_its_message_in_the_time_line() -> None:
    """Applied once per message, when the prediction reaches the message's stamp, also across a rewind; a
    prediction with the same twist that ends at a landmark reading inside the interval does not apply it."""
    X, P = imu_state(SE23.from_parts(SO3.from_rpy(0.2, -0.1, 0.0), np.zeros(3), np.zeros(3)), np.eye(9) * 1e-2,
                     1e-2, 1e-1)
    eskf = make_eskf(X, P, process_model=ImuModel(), gate_probability=None)
    rp = RollPitchModel()
    tl = orientation_timeline(Timeline(eskf, LandmarkMap([], dim=3), lag=1.0), rp)
    assert isinstance(tl, OrientationTimeline)
    m, _ = rp.measurement(SO3.from_rpy(0.0, 0.0, 0.0).quaternion(), np.eye(3) * 1e-4)
    reading = np.array([0.0, 0.0, 9.80665, 0.0, 0.0, 0.0])
    stamps = [10_000_000 * k for k in range(1, 6)]
    events = [OdometryEvent(s, ImuTwist(reading, s, m), np.zeros((6, 6))) for s in stamps]
    tl.feed([events[i] for i in (0, 1, 3, 4)])
    assert tl.stats.as_dict()["orientation_accepted"] == 3  # the first sets the clock
    roll_before = eskf.X.elements[0].rotation.to_rpy()[0]
    tl.add(events[2])  # late: a rewind re-applies the later ones, once each
    d = tl.stats.as_dict()
    assert d["orientation_accepted"] == 4 and d["rewinds"] == 1
    assert abs(eskf.X.elements[0].rotation.to_rpy()[0]) < abs(roll_before) + 1e-12 < 0.2
    assert eskf.stats.accepted == 0  # not a landmark update
    with pytest.raises(ValueError, match="new plain Timeline"):
        orientation_timeline(tl, rp)
