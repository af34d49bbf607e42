"""Importer of UTIAS "Lost in the Woods" (Barfoot, AER1513 assignment 2, ``dataset2.mat``) into the bag schema.

The file (MATLAB v5) holds K steps at 10 Hz of wheel odometry (v, ω), range/bearing to 17 known landmarks from a
laser mounted ``d`` = 0.219 m ahead of the robot centre along body x (r == 0: no measurement), the landmark
positions, Vicon ground truth (x, y, θ) with a validity flag, and the noise variances of v, ω, r, b.

What the bag holds (``docs/datasets.md``):

* ``/odom`` nav_msgs/Odometry at every t_k, twist (v_{k-1}, 0, 0, 0, 0, ω_{k-1}): v_k drives step k → k+1, and the
  schema's message at t carries the motion over (t_prev, t]. The first message only anchors time. Covariance
  diag(v_var, 0, 0, 0, 0, om_var) in the schema's per-sample convention (the robot cannot move sideways: vy is
  exact; z, roll and pitch are unused by SE(2)).
* ``/landmarks`` PointCloud2 at every t_k in the polar field set (``datasets.cloud``), frame ``laser``, with
  (r_var, b_var); or, with ``cartesian=True``, the Cartesian set with the first-order covariance of the
  conversion (for the comparison and for today's ``localisation replay``).
* ``/ground_truth`` PoseStamped where ``true_valid`` is 1 (the gaps are left out, not interpolated).
* ``/tf_static`` base_link → laser, SE(2) (d, 0, 0).

``params.yaml`` holds the plain filter's replay parameters, ``params_calibrated.yaml`` the self-calibrating one
(odometry calibration, laser position and delay estimated online: ``docs/datasets.md``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..io import bagio, messages
from ..sensors.landmarks import LandmarkMap
from ..lie.se2 import SE2
from ..io.clouds import landmark_cloud
from ..io.polar_clouds import polar_landmark_cloud
from .common import TF_MESSAGE, TF_STATIC_TOPIC, check_mat, start_import, tf_static_message, write_params
from ..sensors.polar import polar_to_cartesian

__all__ = ["Utias2D", "load", "import_bag", "SENSOR_FRAME", "BAG_NAME"]

SENSOR_FRAME = "laser"
BAG_NAME = "lost_in_the_woods.mcap"
_REQUIRED = ("t", "v", "om", "r", "b", "l", "d", "x_true", "y_true", "th_true", "true_valid",
             "v_var", "om_var", "r_var", "b_var")


LATERAL_SIGMA = 0.02
"""m/s: sideways velocity noise of the replay parameters; the measured slip has std 0.016 around a -0.021 mean
(docs/datasets.md)."""

CALIBRATED_PARAMS = "params_calibrated.yaml"
"""The second parameter file: the self-calibrating filter (docs/eskf.md, "Self-calibration")."""

CALIBRATION = {
    # prior σ of (speed scale, crab angle [rad], turn-rate scale, lever arm x, y [m]); the lever arm is fixed at 0:
    # the body frame is the centre of rotation, and the sensor's position is estimated instead (the two are not
    # separately observable)
    "odometry_calibration": [0.05, 0.1, 0.05, 0.0, 0.0],
    "sensor_offset_sigma": 0.015,  # m: the laser's mounting position as stated, to ~1.5 cm
    "sensor_delay_sigma": 0.1,  # s: the laser's delay, unknown a priori
}
CALIBRATED_LATERAL_SIGMA = 0.01
"""m/s: sideways slip noise once the crab angle is estimated (the slip around vy = c_α·v has std 0.0075 m/s on
the ground truth; docs/datasets.md)."""


@dataclasses.dataclass(frozen=True)
class Utias2D:
    """The dataset's arrays, flattened: K steps, m landmarks."""

    t: np.ndarray  # (K,) s
    v: np.ndarray  # (K,) m/s
    om: np.ndarray  # (K,) rad/s
    r: np.ndarray  # (K, m) m, 0 = none
    b: np.ndarray  # (K, m) rad
    landmarks: np.ndarray  # (m, 2)
    d: float
    truth: np.ndarray  # (K, 3) x, y, θ
    valid: np.ndarray  # (K,) bool
    v_var: float
    om_var: float
    r_var: float
    b_var: float

    @property
    def ids(self) -> np.ndarray:
        """Landmark ids: column j of r/b is id j + 1 (the course's 1-based numbering)."""
        return np.arange(1, self.landmarks.shape[0] + 1)

    @property
    def extrinsic(self) -> SE2:
        """base_link -> laser."""
        return SE2.from_xytheta(self.d, 0.0, 0.0)

    def landmark_map(self) -> LandmarkMap:
        return LandmarkMap({int(i): p for i, p in zip(self.ids, self.landmarks.tolist())})


def load(path: Union[str, Path]) -> Utias2D:
    """Read ``dataset2.mat`` (raises FileNotFoundError/ValueError with a clear message for a wrong file)."""
    m = check_mat(path, _REQUIRED)
    f = lambda k: np.asarray(m[k], dtype=np.float64).reshape(-1)  # noqa: E731
    s = lambda k: float(np.asarray(m[k]).reshape(-1)[0])  # noqa: E731
    r, b = np.asarray(m["r"], dtype=np.float64), np.asarray(m["b"], dtype=np.float64)
    K = f("t").shape[0]
    if r.shape != b.shape or r.shape[0] != K or np.asarray(m["l"]).shape != (r.shape[1], 2):
        raise ValueError(f"{path}: inconsistent shapes r {r.shape}, b {b.shape}, l {np.asarray(m['l']).shape}, K {K}")
    return Utias2D(
        t=f("t"), v=f("v"), om=f("om"), r=r, b=b, landmarks=np.asarray(m["l"], dtype=np.float64),
        d=s("d"), truth=np.stack([f("x_true"), f("y_true"), f("th_true")], axis=1),
        valid=f("true_valid") > 0.5, v_var=s("v_var"), om_var=s("om_var"), r_var=s("r_var"), b_var=s("b_var"),
    )


def _readings(data: Utias2D, max_range: Optional[float]):
    """Per step: (ids, (k, 2) polar) of the valid measurements (r > 0, and r < max_range if given)."""
    seen = data.r > 0.0
    if max_range is not None:
        seen &= data.r < max_range
    ids = data.ids
    for k in range(data.t.shape[0]):
        j = np.flatnonzero(seen[k])
        yield ids[j], np.stack([data.r[k, j], data.b[k, j]], axis=1)


def import_bag(
    data: Union[Utias2D, str, Path],
    outdir: Union[str, Path],
    *,
    max_range: Optional[float] = None,
    cartesian: bool = False,
    overwrite: bool = False,
    steps: Optional[int] = None,
) -> dict:
    """Write OUTDIR/lost_in_the_woods.mcap, map.yaml and params.yaml; returns paths, counts and the time taken.

    ``max_range`` drops readings at r ≥ max_range (the course's restricted variants); ``cartesian`` writes the
    landmarks in the Cartesian field set instead of the polar one; ``steps`` keeps only the first steps (tests).
    """
    t0 = time.perf_counter()
    if not isinstance(data, Utias2D):
        data = load(data)
    out, K, stamps, types = start_import(outdir, data.t, steps)
    cov = np.zeros((6, 6))
    cov[0, 0], cov[5, 5] = data.v_var, data.om_var
    S = data.extrinsic
    R_polar = np.diag([data.r_var, data.b_var])
    n_points = 0
    bag_path = out / BAG_NAME
    with bagio.BagWriter(bag_path, overwrite=overwrite) as w:
        w.add_topic(bagio.ODOM_TOPIC, bagio.ODOMETRY)
        w.add_topic(bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2)
        w.add_topic(bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED)
        w.add_topic(TF_STATIC_TOPIC, TF_MESSAGE)
        w.write(TF_STATIC_TOPIC, int(stamps[0]),
                tf_static_message(S, int(stamps[0]), messages.BASE_FRAME, SENSOR_FRAME, types))
        truth = SE2.from_xytheta(data.truth[:K, 0], data.truth[:K, 1], data.truth[:K, 2])
        readings = _readings(data, max_range)
        for k in range(K):
            stamp = int(stamps[k])
            j = max(k - 1, 0)
            tw = np.array([data.v[j], 0.0, 0.0, 0.0, 0.0, data.om[j]])
            w.write(bagio.ODOM_TOPIC, stamp, messages.odometry_message(stamp, tw, cov, types=types))
            ids, polar = next(readings)
            n_points += len(ids)
            if cartesian:
                p, J = polar_to_cartesian(polar)
                C = J @ R_polar @ np.swapaxes(J, -1, -2)
                msg = landmark_cloud(ids, p, C, stamp_ns=stamp, frame_id=SENSOR_FRAME, types=types)
            else:
                msg = polar_landmark_cloud(ids, polar, (data.r_var, data.b_var), stamp_ns=stamp,
                                           frame_id=SENSOR_FRAME, types=types)
            w.write(bagio.LANDMARKS_TOPIC, stamp, msg)
            if data.valid[k]:
                w.write(bagio.GROUND_TRUTH_TOPIC, stamp,
                        messages.pose_stamped(truth[k], stamp, messages.MAP_FRAME, types))
    map_path = out / "map.yaml"
    data.landmark_map().to_yaml(map_path)
    params_path = out / "params.yaml"
    write_params(params_path, {
        "mode": "se2",
        "noise": "sample",
        "gate_probability": 0.999,
        "initial_pose": "ground_truth",
        "initial_sigma": [0.01, 0.01, 0.01],
        "sensor_extrinsic": [data.d, 0.0, 0.0],
        "twist_variance_floor": [0.0, LATERAL_SIGMA**2, 0.0, 0.0, 0.0, 0.0],
        "max_dt": 0.05,
    }, header=(
        "UTIAS Lost in the Woods (dataset2.mat), imported by `localisation import utias-2d`.\n"
        f"Odometry noise per sample: v_var {data.v_var:g} (m/s)^2, om_var {data.om_var:g} (rad/s)^2 (in /odom).\n"
        f"Landmark noise: r_var {data.r_var:g} m^2, b_var {data.b_var:g} rad^2 (in /landmarks, "
        f"{'Cartesian, first-order' if cartesian else 'polar'}).\n"
        f"Laser {data.d:g} m ahead of the centre: sensor_extrinsic [x, y, theta] (also on /tf_static).\n"
        f"twist_variance_floor: the robot slips sideways (vy ≈ -0.08·vx on the ground truth, as if the drive axis were\n"
        f"~4.6° off); its odometry reports no vy, so vy gets variance ({LATERAL_SIGMA:g} m/s)² (docs/datasets.md).\n"
        + (f"Readings restricted to r < {max_range:g} m.\n" if max_range is not None else "")
    ))
    calibrated_path = out / CALIBRATED_PARAMS
    calibrated = {
        "mode": "se2", "noise": "sample", "gate_probability": 0.999, "initial_pose": "ground_truth",
        "initial_sigma": [0.01, 0.01, 0.01], "sensor_extrinsic": [data.d, 0.0, 0.0],
        "twist_variance_floor": [0.0, CALIBRATED_LATERAL_SIGMA**2, 0.0, 0.0, 0.0, 0.0], "max_dt": 0.05,
        "odometry_calibration": CALIBRATION["odometry_calibration"],
    }
    calibrated["sensor_offset_sigma"] = CALIBRATION["sensor_offset_sigma"]
    calibrated["sensor_delay_sigma"] = CALIBRATION["sensor_delay_sigma"]
    write_params(calibrated_path, calibrated, header=(
        "UTIAS Lost in the Woods, self-calibrating filter (docs/eskf.md \"Self-calibration\", docs/datasets.md).\n"
        "As params.yaml, plus states estimated online from the odometry and the laser alone (no ground truth):\n"
        "odometry_calibration: prior sigma of speed scale, crab angle [rad], turn-rate scale, lever arm x, y [m]\n"
        "(lever arm fixed: the body frame is the centre of rotation).\n"
        + "sensor_offset_sigma: the laser's position error [m]; sensor_delay_sigma: the laser's delay [s].\n"
        + f"twist_variance_floor: sideways slip ({CALIBRATED_LATERAL_SIGMA:g} m/s)^2 around the estimated crab.\n"
        + (f"Readings restricted to r < {max_range:g} m.\n" if max_range is not None else "")
    ))
    return {
        "bag": bag_path, "map": map_path, "params": params_path, "params_calibrated": calibrated_path,
        "steps": K, "points": n_points,
        "ground_truth": int(data.valid[:K].sum()), "time": time.perf_counter() - t0,
    }
