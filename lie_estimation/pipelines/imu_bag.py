"""Bags of the simulated IMU runs (:mod:`.simulate_imu`): /imu (sensor_msgs/Imu, frame ``imu_link``), /landmarks,
/ground_truth and, for the 2D course, /odom (the wheel odometry); docs/bag_schema.md.

The IMU messages carry the simulator's noise as the per-reading covariance (σ² = N²·rate on the diagonal, the
variance of one sample of white noise of density N), no orientation (covariance element 0 = −1). The 3D bag's
ground truth is the SE23 truth's pose (an SE3). A separate writer from :meth:`Simulation.write_bag
<lie_estimation.pipelines.simulate.Simulation.write_bag>`: the bundled bags do not change.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import numpy as np

from ..io import bagio, clouds, messages
from ..io.imu_cdr import IMU, ImuWriter
from ..lie.se3 import SE3
from .simulate_imu import Course2DRun, ImuRun

__all__ = ["IMU_TOPIC", "IMU_FRAME", "write_imu_bag", "map_dict"]

IMU_TOPIC = "/imu"
IMU_FRAME = "imu_link"


def map_dict(run: Any) -> dict:
    """The run's landmarks as the map mapping of docs/bag_schema.md (ids 0..M-1)."""
    return {"frame_id": messages.MAP_FRAME,
            "landmarks": [{"id": i, "position": [float(x) for x in p]} for i, p in enumerate(run.landmarks)]}


def _stamp(t: float) -> int:
    return int(round(t * 1e9))


def write_imu_bag(run: ImuRun | Course2DRun, path: str | os.PathLike, overwrite: bool = False,
                  compression: str = "zstd") -> dict[str, int]:
    """Write the run as a bag; returns the message count per topic."""
    store = bagio.typestore()
    types = messages.MessageTypes.rosbags(store)
    ser = store.serialize_cdr
    cfg = run.config
    dt = float(run.t[1] - run.t[0])
    events: list = []
    writer = ImuWriter(IMU_FRAME)
    gyro_var = np.eye(3) * cfg.gyro_noise_density ** 2 / dt
    accel_var = np.eye(3) * cfg.accel_noise_density ** 2 / dt
    three_d = isinstance(run, ImuRun)
    if three_d:
        readings = run.readings
    else:  # the planar robot's IMU: the gyro about z, gravity on the accelerometer's z
        readings = np.zeros((len(run.gyro), 6))
        readings[:, 2] = cfg.gravity
        readings[:, 5] = run.gyro
    for k, r in enumerate(readings):
        s = _stamp(run.t[k + 1])  # reading k is the motion over (t_k, t_k+1], stamped at its end
        events.append((s, 0, IMU_TOPIC, IMU, writer.message(s, r[3:], r[:3], gyro_var, accel_var)))
    if not three_d:
        cov = np.zeros((6, 6))
        cov[0, 0] = cov[1, 1] = cfg.speed_sigma ** 2 / dt
        cov[5, 5] = cfg.wheel_yaw_sigma ** 2 / dt
        for k, w in enumerate(run.wheel):
            s = _stamp(run.t[k + 1])
            msg = messages.odometry_message(s, [w[0], w[1], 0.0, 0.0, 0.0, w[2]], cov, types=types)
            events.append((s, 1, bagio.ODOM_TOPIC, bagio.ODOMETRY, ser(msg, bagio.ODOMETRY)))
    poses = SE3(run.truth.params[..., :7]) if three_d else run.truth
    every = max(1, int(round(cfg.imu_rate / 10.0)))
    for k in range(0, len(run.t), every):
        msg = messages.pose_stamped(poses[k], _stamp(run.t[k]), messages.MAP_FRAME, types)
        events.append((_stamp(run.t[k]), 2, bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED,
                       ser(msg, bagio.POSE_STAMPED)))
    for k, (ids, pts) in sorted(run.observations.items()):
        s = _stamp(run.t[k])
        msg = clouds.landmark_cloud(ids, pts, sigma=cfg.landmark_sigma, stamp_ns=s, types=types)
        events.append((s, 3, bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2, ser(msg, bagio.POINT_CLOUD2)))
    events.sort(key=lambda e: e[:2])
    with bagio.BagWriter(path, compression=compression, overwrite=overwrite) as w:
        w.add_topic(IMU_TOPIC, IMU)
        if not three_d:
            w.add_topic(bagio.ODOM_TOPIC, bagio.ODOMETRY)
        w.add_topic(bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2)
        w.add_topic(bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED)
        w.set_custom_data("localisation.simulate_imu", json.dumps(dataclasses.asdict(cfg), sort_keys=True))
        for t, _, topic, msgtype, data in events:
            w.write_raw(topic, t, data, msgtype)
        return dict(w.counts)
