"""sensor_msgs/Imu in bags and in the replay: the CDR layout (io/imu_cdr.py), the input rules
(pipelines/imu_inputs.py: conventions, rejections, gaps), the simulated IMU bags and short end-to-end replays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lie_estimation import SE3, SO3
from lie_estimation.filter.imu import ImuModel, imu_filter_parts, static_alignment
from lie_estimation.io import bagio
from lie_estimation.io.imu_cdr import IMU, ImuWriter, decode_imu_cdr
from lie_estimation.io.messages import MessageError
from lie_estimation.pipelines.imu_bag import write_imu_bag
from lie_estimation.pipelines.imu_inputs import imu_events, read_imu
from lie_estimation.pipelines.params import ReplayParams
from lie_estimation.pipelines.replay import replay
from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_course_2d, simulate_imu_3d
from lie_estimation.sensors.landmarks import LandmarkMap


def test_imu_cdr_is_the_rosbags_layout_both_ways() -> None:
    store = bagio.typestore()
    for frame in ("imu_link", "i", "imu_link_long_name"):
        data = ImuWriter(frame).message(3_000_000_007, [0.1, -0.2, 0.3], [1.0, 2.0, 9.8], np.eye(3) * 1e-4,
                                        np.eye(3) * 1e-2)
        msg = store.deserialize_cdr(data, IMU)
        assert msg.header.frame_id == frame and msg.header.stamp.sec == 3 and msg.header.stamp.nanosec == 7
        assert store.serialize_cdr(msg, IMU) == data
        r = decode_imu_cdr(data)
        assert r.stamp_ns == 3_000_000_007 and r.frame_id == frame
        assert r.orientation is None and r.orientation_covariance is None  # element 0 = -1: not provided
        np.testing.assert_array_equal(r.reading, [1.0, 2.0, 9.8, 0.1, -0.2, 0.3])
        np.testing.assert_array_equal(r.angular_velocity_covariance, np.eye(3) * 1e-4)


def test_imu_cdr_conventions_and_errors() -> None:
    w = ImuWriter()
    r = decode_imu_cdr(w.message(1, [0, 0, 0], [0, 0, 9.8], orientation=[0, 0, 0, 1]))
    np.testing.assert_array_equal(r.orientation, [0, 0, 0, 1])
    assert not r.angular_velocity_covariance.any()  # all zero: "unknown", kept apart from "not provided"
    with pytest.raises(MessageError, match="not finite"):
        decode_imu_cdr(w.message(1, [math.nan, 0, 0], [0, 0, 9.8]))
    with pytest.raises(MessageError, match="truncated"):
        decode_imu_cdr(w.message(1, [0, 0, 0], [0, 0, 9.8])[:-8])
    with pytest.raises(MessageError):
        decode_imu_cdr(b"\x01\x00\x00\x00" + bytes(400))


def _bag_with(tmp_path, stamps_and_readings) -> str:
    path = tmp_path / "imu.mcap"
    w = ImuWriter()
    with bagio.BagWriter(path) as bag:
        bag.add_topic("/imu", IMU)
        for i, (s, gyro, acc) in enumerate(stamps_and_readings):  # logged in list order, 1 ms apart at least
            bag.write_raw("/imu", max(s, stamps_and_readings[i - 1][0] + 1_000_000 if i else s),
                          w.message(s, gyro, acc), IMU)
    return str(path)


def test_bad_readings_are_rejected_and_counted(tmp_path) -> None:
    ms = 1_000_000
    rows = [(10 * ms, [0, 0, 0.1], [0, 0, 9.8]), (20 * ms, [0, 0, 0.1], [0, 0, 9.8]),
            (15 * ms, [0, 0, 0.1], [0, 0, 9.8]),     # out of order (logged after 20 ms, stamped before)
            (30 * ms, [math.nan, 0, 0], [0, 0, 9.8]),  # NaN
            (40 * ms, [0, 0, 40.0], [0, 0, 9.8]),     # gyro saturated (limit 35 rad/s)
            (50 * ms, [0, 0, 0.1], [0, 0, 200.0]),    # accelerometer saturated (limit 160 m/s²)
            (60 * ms, [0, 0, 0.1], [0, 0, 9.8]),
            (500 * ms, [0, 0, 0.1], [0, 0, 9.8])]     # after a 0.44 s gap
    bag = _bag_with(tmp_path, rows)
    readings, counts = read_imu(bag, ReplayParams(imu_model="imu", mode="se3"))
    assert counts == {"imu": 4, "malformed_imu": 1, "imu_out_of_order": 1, "imu_saturated": 2, "imu_gaps": 0}
    assert [r[0] for r in readings] == [10 * ms, 20 * ms, 60 * ms, 500 * ms]
    assert all(c is None for _, _, c in readings)  # zero covariances: the model's densities
    params = ReplayParams(imu_model="imu", mode="se3")
    events, counts = imu_events(bag, params, [])
    assert counts["imu_gaps"] == 1
    assert not np.any(events[2].covariance)  # the model's densities, as the message has no covariance
    # the densities' per-reading variance at the median interval (40 ms here), inflated by (gap / imu_max_gap)²
    np.testing.assert_allclose(np.diag(events[3].covariance)[3:],
                               params.imu_gyro_noise_density ** 2 / 0.04 * (0.44 / 0.1) ** 2)
    with pytest.raises(ValueError, match="imu_topic|IMU topic"):
        read_imu(bag, ReplayParams(imu_model="imu", imu_topic="/other"))


def _replay_params(cfg: ImuSimConfig, **kw) -> ReplayParams:
    return ReplayParams(imu_gyro_noise_density=cfg.gyro_noise_density, imu_accel_noise_density=cfg.accel_noise_density,
                        imu_gyro_bias_density=cfg.gyro_bias_density, imu_accel_bias_density=cfg.accel_bias_density,
                        imu_gyro_bias_sigma=cfg.gyro_bias_sigma, imu_accel_bias_sigma=cfg.accel_bias_sigma,
                        gate_probability=None, **kw)


def test_replay_of_a_simulated_3d_imu_bag(tmp_path) -> None:
    cfg = ImuSimConfig(duration=3.0, imu_rate=100.0, seed=2)
    run = simulate_imu_3d(cfg)
    counts = write_imu_bag(run, tmp_path / "a.mcap")
    assert counts == {"/imu": 300, "/landmarks": 30, "/ground_truth": 31}
    with pytest.raises(FileExistsError):
        write_imu_bag(run, tmp_path / "a.mcap")
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    res = replay(tmp_path / "a.mcap", lmap, _replay_params(cfg, imu_model="imu", imu_velocity_sigma=3.0,
                                                           initial_sigma=[0.1, 0.1, 0.1, 0.02, 0.02, 0.02]))
    assert res.bag.counts["imu"] == 300 and res.run.counters["predictions"] == 299
    assert res.report.ate_position < 0.1 and res.report.ate_rotation < 0.02
    assert res.dead_reckoning is None  # IMU events are not twists


def test_replay_gyro_odometry_uses_the_gyro(tmp_path) -> None:
    cfg = ImuSimConfig(duration=20.0, imu_rate=50.0, landmark_rate=1.0, max_landmarks=2, seed=3)
    run = simulate_course_2d(cfg)
    write_imu_bag(run, tmp_path / "b.mcap")
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    wheel = replay(tmp_path / "b.mcap", lmap, _replay_params(cfg, initial_sigma=[0.05, 0.05, 0.02]))
    gyro = replay(tmp_path / "b.mcap", lmap, _replay_params(cfg, imu_model="gyro_odometry",
                                                            initial_sigma=[0.05, 0.05, 0.02]))
    assert gyro.bag.counts["imu"] == 1000
    assert gyro.report.ate_rotation < wheel.report.ate_rotation


def test_imu_parameters_are_checked() -> None:
    with pytest.raises(ValueError, match="imu_model"):
        ReplayParams(imu_model="ins")
    with pytest.raises(ValueError, match="needs mode se3"):
        ReplayParams(imu_model="imu", mode="se2")
    with pytest.raises(ValueError, match="imu_gyro_noise_density"):
        ReplayParams(imu_gyro_noise_density=-1.0)
    with pytest.raises(ValueError, match="imu_extrinsic"):
        ReplayParams(imu_extrinsic=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="cannot be combined"):
        ReplayParams(imu_model="gyro_odometry", twist_bias_sigma=0.1)


def _stationary(n: int, rng: np.random.Generator, roll: float, pitch: float, bg: np.ndarray, dt: float = 0.01):
    R = SO3.from_rpy(roll, pitch, 0.7).matrix()
    acc = R.T @ np.array([0.0, 0.0, 9.80665]) + 0.02 / np.sqrt(dt) * rng.standard_normal((n, 3))
    gyr = bg + 1e-3 / np.sqrt(dt) * rng.standard_normal((n, 3))
    return np.arange(1, n + 1) * int(dt * 1e9), np.concatenate([acc, gyr], axis=1)


def test_static_alignment_detects_rest_and_estimates_tilt_and_gyro_bias() -> None:
    rng = np.random.default_rng(9)
    bg = np.array([0.01, -0.02, 0.005])
    stamps, readings = _stationary(150, rng, 0.1, -0.05, bg)
    model = ImuModel(gyro_noise_density=1e-3, accel_noise_density=0.02)
    a = static_alignment(stamps, readings, model)
    assert a is not None and a.n == 101  # the first second
    assert abs(a.roll - 0.1) < 3 * a.tilt_sigma and abs(a.pitch + 0.05) < 3 * a.tilt_sigma
    assert np.all(np.abs(a.gyro_bias - bg) < 4 * a.gyro_bias_sigma)
    moving = readings.copy()
    moving[50:, 5] += 0.3  # a turn begins within the first second
    assert static_alignment(stamps, moving, model) is None
    params = ReplayParams(imu_model="imu", mode="se3")
    X, P, _ = imu_filter_parts(SE3, params, SE3.identity(), np.eye(6) * 0.01, a)
    np.testing.assert_allclose(X.elements[0].rotation.to_rpy(), [a.roll, a.pitch, 0.0], atol=1e-12)
    np.testing.assert_array_equal(X.elements[1].params, a.gyro_bias)
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_replay_with_static_alignment(tmp_path) -> None:
    rng = np.random.default_rng(10)
    stamps, readings = _stationary(150, rng, 0.1, -0.05, np.array([0.01, -0.02, 0.005]))
    path = tmp_path / "rest.mcap"
    w = ImuWriter()
    with bagio.BagWriter(path) as bag:
        for s, r in zip(stamps.tolist(), readings):
            bag.write_raw("/imu", s, w.message(s, r[3:], r[:3]), IMU)
    params = ReplayParams(imu_model="imu", mode="se3", imu_static_alignment=True, imu_accel_noise_density=0.02,
                          initial_pose="identity")
    res = replay(path, None, params)
    assert any(n.startswith("static alignment: roll ") for n in res.notes), res.notes
    rpy = SO3(res.run.estimates.poses[-1].params[3:]).to_rpy()
    assert abs(rpy[0] - 0.1) < 0.01 and abs(rpy[1] + 0.05) < 0.01
    off = replay(path, None, ReplayParams(imu_model="imu", mode="se3", initial_pose="identity"))
    assert not any(n.startswith("static alignment") for n in off.notes)
    # at rest: aligned, the dead reckoning stays within noise (~2 cm per axis over 1.5 s); unaligned, the 0.1 rad
    # of roll it ignores is ~1 m/s² of false acceleration (over a metre)
    drift, drift_off = (float(np.linalg.norm(r.run.estimates.poses[-1].translation)) for r in (res, off))
    assert drift < 0.1 and drift < 0.1 * drift_off, (drift, drift_off)


def test_an_imu_in_another_clock_is_reported(tmp_path) -> None:
    cfg = ImuSimConfig(duration=2.0, imu_rate=50.0, landmark_rate=1.0, max_landmarks=2, seed=4)
    run = simulate_course_2d(cfg)
    path = tmp_path / "c.mcap"
    write_imu_bag(run, path)
    # rewrite /imu 5 s late: the IMU's own clock
    moved = tmp_path / "d.mcap"
    with bagio.open_bag(path) as src, bagio.BagWriter(moved) as dst:
        for raw in src.raw(list(src.topics)):
            if raw.topic == "/imu":
                r = decode_imu_cdr(raw.data)
                data = ImuWriter().message(r.stamp_ns + 5_000_000_000, r.angular_velocity, r.linear_acceleration)
                dst.write_raw(raw.topic, raw.log_time_ns, data, IMU)
            else:
                dst.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
    lmap = LandmarkMap.from_arrays(np.arange(len(run.landmarks)), run.landmarks)
    res = replay(moved, lmap, _replay_params(cfg, imu_model="gyro_odometry"))
    assert res.bag.counts["imu_clock_offset_s"] == pytest.approx(5.0, abs=0.05)
    assert any("another clock" in n for n in res.notes)
    ok = replay(path, lmap, _replay_params(cfg, imu_model="gyro_odometry"))
    assert ok.bag.counts["imu_clock_offset_s"] == 0.0 and not any("another clock" in n for n in ok.notes)
