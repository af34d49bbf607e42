"""Importer of the UTIAS stereo dataset (Barfoot, AER1513 assignment 3, ``dataset3.mat``) into the bag schema.

The file holds K irregular steps of body-frame linear and angular velocity, stereo pixel coordinates
[ul, vl, ur, vr] of 20 known landmarks (-1: not seen), the camera intrinsics (fu, fv, cu, cv, baseline b) and
extrinsics (C_c_v, rho_v_c_v), and Vicon ground truth (theta_vk_i with C_vk_i = Exp(-theta^), r_i_vk_i).

Conventions turned into the library's: the vehicle pose in the map is X = (R, t) with R = C_vk_iᵀ = Exp(θ) and
t = r_i_vk_i; the camera pose in the body frame is S = (C_c_vᵀ, rho_v_c_v), so that a landmark b is seen at
p_c = S⁻¹·X⁻¹·b = C_c_v (C_vk_i (b - r) - rho_v_c_v), the dataset's own formula.

By default (``stereo_output="points"``) each pixel quadruple is triangulated into a point of the (optical,
z forward) camera frame: z = fu·b/(ul - ur), x = (ul - cu)·z/fu, y = (v̄ - cv)·z/fv with v̄ = (vl + vr)/2, with
covariance J·diag(y_var)·Jᵀ, J = ∂(x, y, z)/∂(ul, vl, ur, vr) (first order); a disparity below
``min_disparity`` pixels (a point too far to triangulate) is dropped. With ``stereo_output="pixels"`` the
quadruples go into the bag as they are, in the stereo field set, for the native stereo model
(:mod:`lie_estimation.sensors.stereo`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..io import bagio, clouds, messages, stereo_clouds
from ..sensors import stereo
from ..sensors.landmarks import LandmarkMap
from ..lie.se3 import SE3
from ..lie.so3 import SO3
from .common import TF_MESSAGE, TF_STATIC_TOPIC, check_mat, start_import, tf_static_message, write_params

__all__ = ["Stereo", "load", "triangulate", "import_bag", "camera_disagreement", "Disagreement", "SENSOR_FRAME",
           "BAG_NAME", "STEREO_OUTPUTS", "CALIBRATED_PARAMS"]

SENSOR_FRAME = "camera"
BAG_NAME = "utias_stereo_dataset3.mcap"
STEREO_OUTPUTS = ("pixels", "points")
CALIBRATED_PARAMS = "params_calibrated.yaml"
"""The filter with the Gauss-Markov camera-pose state (:func:`camera_disagreement`)."""
"""What the landmark clouds carry: the pixel quadruples (native stereo model) or triangulated points."""
_REQUIRED = ("t", "theta_vk_i", "r_i_vk_i", "v_vk_vk_i", "w_vk_vk_i", "rho_i_pj_i", "y_k_j", "C_c_v", "rho_v_c_v",
             "fu", "fv", "cu", "cv", "b", "y_var", "v_var", "w_var")


@dataclasses.dataclass(frozen=True)
class Stereo:
    """The dataset's arrays, time first: K steps, m landmarks."""

    t: np.ndarray  # (K,)
    theta: np.ndarray  # (K, 3) axis-angle of C_vk_i = Exp(-theta^)
    r: np.ndarray  # (K, 3)
    v: np.ndarray  # (K, 3) body linear velocity
    w: np.ndarray  # (K, 3) body angular velocity
    landmarks: np.ndarray  # (m, 3)
    pixels: np.ndarray  # (K, m, 4) ul, vl, ur, vr; -1 = not seen
    C_c_v: np.ndarray
    rho_v_c_v: np.ndarray
    fu: float
    fv: float
    cu: float
    cv: float
    baseline: float
    y_var: np.ndarray  # (4,)
    v_var: np.ndarray  # (3,)
    w_var: np.ndarray  # (3,)

    @property
    def ids(self) -> np.ndarray:
        """Landmark ids: landmark j is id j + 1."""
        return np.arange(1, self.landmarks.shape[0] + 1)

    @property
    def extrinsic(self) -> SE3:
        """base_link -> camera (optical frame: z forward, x right, y down)."""
        return SE3.from_rotation_translation(SO3.from_matrix(self.C_c_v.T), self.rho_v_c_v)

    def truth(self) -> SE3:
        """The Vicon poses (K,) of the vehicle in the map."""
        return SE3.from_rotation_translation(SO3.exp(self.theta), self.r)

    @property
    def camera(self) -> stereo.StereoCamera:
        """The rectified pair's intrinsics."""
        return stereo.StereoCamera(self.fu, self.fv, self.cu, self.cv, self.baseline)

    def landmark_map(self) -> LandmarkMap:
        return LandmarkMap({int(i): p for i, p in zip(self.ids, self.landmarks.tolist())})


def load(path: Union[str, Path]) -> Stereo:
    """Read ``dataset3.mat`` (raises FileNotFoundError/ValueError with a clear message for a wrong file)."""
    m = check_mat(path, _REQUIRED)
    a = lambda k: np.asarray(m[k], dtype=np.float64)  # noqa: E731
    s = lambda k: float(a(k).reshape(-1)[0])  # noqa: E731
    y = a("y_k_j")
    if y.ndim != 3 or y.shape[0] != 4:
        raise ValueError(f"{path}: y_k_j must be (4, K, m), got {y.shape}")
    return Stereo(
        t=a("t").reshape(-1), theta=a("theta_vk_i").T, r=a("r_i_vk_i").T, v=a("v_vk_vk_i").T, w=a("w_vk_vk_i").T,
        landmarks=a("rho_i_pj_i").T, pixels=np.transpose(y, (1, 2, 0)), C_c_v=a("C_c_v"),
        rho_v_c_v=a("rho_v_c_v").reshape(3), fu=s("fu"), fv=s("fv"), cu=s("cu"), cv=s("cv"), baseline=s("b"),
        y_var=a("y_var").reshape(4), v_var=a("v_var").reshape(3), w_var=a("w_var").reshape(3),
    )


def triangulate(
    pixels: np.ndarray, fu: float, fv: float, cu: float, cv: float, baseline: float, pixel_var: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) in the left camera's optical frame and their first-order covariances (n, 3, 3).

    ``pixels`` (n, 4) are [ul, vl, ur, vr] of a rectified pair, ``pixel_var`` (4,) their independent variances
    (:func:`lie_estimation.sensors.stereo.triangulate` with these intrinsics).
    """
    return stereo.triangulate(pixels, stereo.StereoCamera(fu, fv, cu, cv, baseline), pixel_var)


@dataclasses.dataclass(frozen=True)
class Disagreement:
    """How the camera and the Vicon ground truth disagree, frame by frame (:func:`camera_disagreement`).

    ``offsets`` (K, 6): e_k with X_k·Exp(e_k) the body pose that fits frame k's pixels best (tangent order
    (ρ, θ), body frame; NaN where fewer than ``min_landmarks`` landmarks were seen); ``rms`` (K,) that fit's pixel
    residual RMS [px]; ``mean`` (6,) the mean offset; ``sigma`` (6,) and ``tau`` [s] the first-order Gauss-Markov
    process fitted to the offsets' autocovariance (one τ for all axes); ``white`` (6,) the σ of the part that is
    uncorrelated from frame to frame (the lag-0 variance the process does not explain).
    """

    offsets: np.ndarray
    rms: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray
    tau: float
    white: np.ndarray


def camera_disagreement(data: Union[Stereo, str, Path], *, min_landmarks: int = 4, max_lag: int = 30,
                        iterations: int = 8) -> Disagreement:
    """Fit each frame's body pose to its pixels alone, starting from the ground truth, and describe the offset.

    Each frame with at least ``min_landmarks`` landmarks gets a Gauss-Newton fit of e_k (``iterations`` steps of
    the native stereo model's H, :class:`lie_estimation.sensors.stereo.StereoLandmarkModel`). Measured on dataset3
    (``docs/datasets.md``): the fits leave 0.35 px RMS (median), far below the stated pixel σ of 6-11 px, which is
    the scatter about the ground truth; what separates the two is the offset, a body rotation of 1-2 cm / 0.01-0.02
    rad that is common to the frame's landmarks and correlated over about 1.5 s. This is why white, independent
    pixel noise makes the filter over-confident there, and what the Gauss-Markov sensor-pose state
    (:mod:`lie_estimation.filter.sensor_offset`) represents.

    The autocovariance is taken over lags of 1..``max_lag`` frames (at the mean time those lags span: the steps are
    irregular), with the mean removed; τ minimises the summed squared misfit of σ_i²·exp(−Δ/τ) over the axes,
    each σ_i² then being linear least squares.
    """
    from scipy.optimize import minimize_scalar

    if not isinstance(data, Stereo):
        data = load(data)
    X = data.truth()
    model = stereo.StereoLandmarkModel(data.camera, data.extrinsic)
    K = len(data.t)
    seen = (data.pixels != -1.0).all(axis=2)
    offsets = np.full((K, 6), np.nan)
    rms = np.full(K, np.nan)
    for k in np.flatnonzero(seen.sum(axis=1) >= min_landmarks):
        js = np.flatnonzero(seen[k])
        y, b = data.pixels[k, js], data.landmarks[js]
        Y = X[k]
        for _ in range(iterations):
            yp, H = model.predict(Y, b)
            step = np.linalg.lstsq(H.reshape(-1, 6), (y - yp).ravel(), rcond=None)[0]
            Y = Y.rplus(step)
        offsets[k] = Y.rminus(X[k])
        rms[k] = float(np.sqrt(np.mean((y - model.predict(Y, b)[0]) ** 2)))
    mean = np.nanmean(offsets, axis=0)
    x = offsets - mean
    acov = np.zeros((max_lag + 1, 6))
    lag_time = np.zeros(max_lag + 1)
    for lag in range(max_lag + 1):
        a, c = x[:K - lag], x[lag:]
        ok = ~np.isnan(a[:, 0]) & ~np.isnan(c[:, 0])
        acov[lag] = np.mean(a[ok] * c[ok], axis=0)
        lag_time[lag] = np.mean(data.t[lag:][ok] - data.t[:K - lag][ok])
    decay = lambda tau: np.exp(-lag_time[1:] / tau)  # noqa: E731

    def misfit(log_tau: float) -> float:
        g = decay(np.exp(log_tau))
        s2 = np.maximum(g @ acov[1:] / (g @ g), 0.0)
        return float(np.sum((acov[1:] - np.outer(g, s2)) ** 2))

    tau = float(np.exp(minimize_scalar(misfit, bounds=(np.log(0.01), np.log(100.0)), method="bounded").x))
    g = decay(tau)
    s2 = np.maximum(g @ acov[1:] / (g @ g), 0.0)
    white = np.sqrt(np.maximum(acov[0] - s2, 0.0))
    return Disagreement(offsets, rms, mean, np.sqrt(s2), tau, white)


def import_bag(
    data: Union[Stereo, str, Path],
    outdir: Union[str, Path],
    *,
    stereo_output: str = "points",
    min_disparity: float = 1.0,
    angular_sign: float = -1.0,
    angular_lag: int = 1,
    overwrite: bool = False,
    steps: Optional[int] = None,
) -> dict:
    """Write OUTDIR/utias_stereo_dataset3.mcap, map.yaml and params.yaml; returns paths, counts and the time.

    ``angular_sign`` multiplies w_vk_vk_i. Measured against the (pixel-verified) ground truth, the body angular
    velocity is -w: a fit of Log(R_kᵀR_{k+1})/dt on w has slopes (-0.88, -0.84, -0.48) and the residual std is
    (0.095, 0.13, 0.42) rad/s with -w against (0.35, 0.28, 0.53) with +w (``docs/datasets.md``). The stated
    w_var equals the latter, so it is kept as a conservative variance.

    ``angular_lag``: the odometry message at t_k carries v_{k-1} and w_{k-1+angular_lag}. Measured the same way,
    the rotation over (t_k, t_{k+1}] is described best by w_{k+1} (increment residual std (0.0062, 0.0108,
    0.0287) rad against (0.0111, 0.0151, 0.0328) for w_k and (0.0106, 0.0119, 0.0290) for w_{k+2}), the
    translation by v_k ((0.0035, 0.0038, 0.0028) m against (0.0080, 0.0056, 0.0045) for v_{k+1}): the angular
    rate is stamped one sample later than the velocity. Hence the default 1 (0: the samples as paired in the file).

    ``stereo_output`` ``points`` writes the triangulated Cartesian points (disparities below ``min_disparity`` px
    dropped); ``pixels`` the pixel quadruples in the stereo field set (``docs/bag_schema.md``) and the intrinsics
    as ``stereo_camera`` in params.yaml, for the native model (:mod:`lie_estimation.sensors.stereo`).
    Measured on dataset3
    (``docs/datasets.md``), the triangulated points are marginally better (ESKF ATE 0.0275 against 0.0289 m, NEES
    22.9 against 23.1, smoother 0.0204 against 0.0206 m) and faster, hence the default: every disparity of the
    file is ≥ 32 px, where first-order triangulation is adequate.
    """
    if stereo_output not in STEREO_OUTPUTS:
        raise ValueError(f"stereo_output must be one of {', '.join(STEREO_OUTPUTS)}, got {stereo_output!r}")
    if angular_lag not in (0, 1):
        raise ValueError(f"angular_lag must be 0 or 1, got {angular_lag!r}")
    pixels_out = stereo_output == "pixels"
    t0 = time.perf_counter()
    if not isinstance(data, Stereo):
        data = load(data)
    out, K, stamps, types = start_import(outdir, data.t, steps)
    cov = np.diag(np.concatenate([data.v_var, data.w_var]))
    truth = data.truth()
    ids_all = data.ids
    n_points = dropped = 0
    bag_path = out / BAG_NAME
    with bagio.BagWriter(bag_path, overwrite=overwrite) as w:
        w.add_topic(bagio.ODOM_TOPIC, bagio.ODOMETRY)
        w.add_topic(bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2)
        w.add_topic(bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED)
        w.add_topic(TF_STATIC_TOPIC, TF_MESSAGE)
        w.write(TF_STATIC_TOPIC, int(stamps[0]),
                tf_static_message(data.extrinsic, int(stamps[0]), messages.BASE_FRAME, SENSOR_FRAME, types))
        for k in range(K):
            stamp = int(stamps[k])
            j = max(k - 1, 0)
            jw = min(max(k - 1 + angular_lag, 0), K - 1)
            tw = np.concatenate([data.v[j], angular_sign * data.w[jw]])
            w.write(bagio.ODOM_TOPIC, stamp, messages.odometry_message(stamp, tw, cov, types=types))
            px = data.pixels[k]
            seen = (px != -1.0).all(axis=1)
            if pixels_out:  # the native model needs no disparity cut: a far point is just a small disparity
                idx = np.flatnonzero(seen)
                cloud = stereo_clouds.stereo_landmark_cloud(ids_all[idx], px[idx], data.y_var, stamp_ns=stamp,
                                                       frame_id=SENSOR_FRAME, types=types)
            else:
                good = seen & (px[:, 0] - px[:, 2] >= min_disparity)
                dropped += int(np.count_nonzero(seen & ~good))
                idx = np.flatnonzero(good)
                p, C = stereo.triangulate(px[idx], data.camera, data.y_var)
                cloud = clouds.landmark_cloud(ids_all[idx], p, C, stamp_ns=stamp, frame_id=SENSOR_FRAME,
                                                types=types)
            n_points += len(idx)
            w.write(bagio.LANDMARKS_TOPIC, stamp, cloud)
            w.write(bagio.GROUND_TRUTH_TOPIC, stamp, messages.pose_stamped(truth[k], stamp, messages.MAP_FRAME, types))
    map_path = out / "map.yaml"
    data.landmark_map().to_yaml(map_path)
    params_path = out / "params.yaml"
    values = {
        "mode": "se3",
        "noise": "sample",
        "gate_probability": 0.999,
        "initial_pose": "ground_truth",
        "initial_sigma": [0.01, 0.01, 0.01, 0.01, 0.01, 0.01],
        "sensor_extrinsic": data.extrinsic.params.tolist(),
        "max_dt": 0.05,
    }
    if pixels_out:
        values["stereo_camera"] = data.camera.to_dict()
    write_params(params_path, values, header=(
        "UTIAS stereo dataset3.mat, imported by `localisation import utias-stereo`.\n"
        f"Odometry noise per sample: v_var {data.v_var.tolist()} (m/s)^2, w_var {data.w_var.tolist()} (rad/s)^2.\n"
        f"Landmarks: stereo pixels (y_var {data.y_var.tolist()} px^2) "
        + ("[ul, vl, ur, vr], native stereo model (stereo_camera: the intrinsics).\n" if pixels_out else
           "triangulated, first-order covariance.\n") +
        "sensor_extrinsic: base_link -> camera (optical frame) [x, y, z, qx, qy, qz, qw] (also on /tf_static).\n"
    ))
    fit = camera_disagreement(data)
    calibrated_path = out / CALIBRATED_PARAMS
    calibrated = {**values, "sensor_pose_sigma": [round(float(v), 5) for v in fit.sigma],
                  "sensor_pose_tau": round(fit.tau, 3)}
    write_params(calibrated_path, calibrated, header=(
        "UTIAS stereo dataset3.mat: as params.yaml, plus a Gauss-Markov camera-pose state\n"
        "(docs/eskf.md, docs/datasets.md).\n"
        "The camera and the Vicon ground truth disagree by a body rotation common to a frame's landmarks and\n"
        "correlated over seconds: per-frame fits to the pixels alone leave "
        f"{float(np.nanmedian(fit.rms)):.2f} px RMS (median), the stated pixel sigma is the\n"
        "scatter about the ground truth. sensor_pose_sigma / sensor_pose_tau: that offset's Gauss-Markov fit\n"
        "(lie_estimation.datasets.utias_stereo.camera_disagreement), tangent order (rho [m], theta [rad]).\n"
    ))
    return {
        "bag": bag_path, "map": map_path, "params": params_path, "params_calibrated": calibrated_path, "steps": K,
        "points": n_points, "dropped_low_disparity": dropped, "stereo_output": stereo_output,
        "time": time.perf_counter() - t0,
    }
