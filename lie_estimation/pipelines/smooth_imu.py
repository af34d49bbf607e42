"""Smoothing a bag with its IMU (``imu_model: imu``): preintegrated IMU factors between keyframes, the landmark
readings at the keyframes (docs/smoothing.md, "Preintegrated IMU factors"; the filter's IMU input is
:mod:`.imu_inputs`).

Keyframes are the first IMU stamp and every landmark reading's stamp after it (up to the last IMU stamp); each has an
extended pose (SE23) and a bias (R⁶ = (b_g, b_a)). The IMU readings are the replay's (:func:`.imu_inputs.imu_events`:
the same rejections, counts and clock-offset check): reading k holds over (t_{k−1}, t_k], so an interval
[τ_a, τ_b] integrates the parts of the readings that overlap it (a reading that straddles a keyframe is split).
The noise is the model's densities (``imu_*_noise_density``, ``imu_*_bias_density``), not the per-message
covariance; the prior on the first keyframe is the filter's (``initial_pose``/``initial_sigma`` on the pose,
``imu_velocity_sigma`` on a zero velocity, ``imu_gyro_bias_sigma``/``imu_accel_bias_sigma`` on zero biases; with
``imu_static_alignment`` the alignment's roll, pitch and gyro bias). The initial guess is the IMU filter's run
(:func:`~lie_estimation.pipelines.replay.run_filter`): its poses at the keyframes, velocities by central
differences of their positions, biases 0. Landmark readings (Cartesian clouds, map landmarks fixed) are
:class:`~lie_estimation.smoothing.factors.LandmarkFactors` on the extended poses (``sensor_extrinsic`` as the sensor
pose). Pose covariances are the marginals at the optimum (position and rotation blocks of the extended pose's).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..eval.metrics import evaluate
from ..eval.trajectory import Trajectory
from ..filter.assembly import make_filter
from ..filter.imu import imu_filter_parts
from ..filter.params import initial_state, pose_element
from ..filter.timeline import LandmarkEvent, OdometryEvent
from ..lie.rn import Rn
from ..lie.se3 import SE3
from ..lie.se23 import SE23
from ..sensors.base import model_for_field_set
from ..sensors.landmarks import LandmarkMap
from ..smoothing.factors import LandmarkFactors, PriorFactors
from ..smoothing.graph import Graph
from ..smoothing.imu_factors import BIAS_GROUP, PreintegrationParams, add_imu_chain, preintegrate
from ..smoothing.solver import SolverOptions, marginal_covariances, optimize
from .imu_inputs import IMU_COUNTS, alignment_of
from .params import ReplayParams
from .replay import read_bag, run_filter

__all__ = ["smooth_imu", "keyframe_readings", "MARGINAL_CHUNK"]

MARGINAL_CHUNK = 32
"""Keyframes per marginal-covariance solve (bounds the dense right-hand side's memory)."""

_POSE = [0, 1, 2, 6, 7, 8]  # the SE3 (ρ, θ) part of the SE23 tangent (ρ, ν, θ)


def keyframe_readings(stamps_ns: Any, readings: Any, keyframes_ns: Any) -> tuple:
    """(readings (F, N, 6), dt (F, N)) for :func:`~lie_estimation.smoothing.imu_factors.preintegrate`: reading k
    (``readings`` (K, 6), stamps (K,) increasing) holds over (t_{k−1}, t_k] (the first reading, with no start, is
    not used), and interval f runs from ``keyframes_ns[f]`` to ``keyframes_ns[f + 1]``; each reading contributes
    the part of its hold inside the interval."""
    s = np.asarray(stamps_ns, dtype=np.int64)
    r = np.asarray(readings, dtype=np.float64)
    kf = np.asarray(keyframes_ns, dtype=np.int64)
    if len(s) < 2 or len(kf) < 2 or np.any(np.diff(kf) <= 0) or kf[0] < s[0] or kf[-1] > s[-1]:
        raise ValueError("keyframes must be increasing and within the IMU readings' span (two readings at least)")
    starts, ends, held = s[:-1], s[1:], r[1:]
    lo = np.searchsorted(ends, kf[:-1], side="right")
    hi = np.searchsorted(starts, kf[1:], side="left")
    N = int(np.max(hi - lo))
    idx = lo[:, None] + np.arange(N)[None, :]
    valid = idx < hi[:, None]
    idx = np.where(valid, idx, 0)
    dt = (np.minimum(ends[idx], kf[1:, None]) - np.maximum(starts[idx], kf[:-1, None])) * 1e-9
    valid &= dt > 0.0
    return np.where(valid[..., None], held[idx], 0.0), np.where(valid, dt, 0.0)


def _landmark_covariances(C: Any, k: int) -> np.ndarray:
    """A landmark event's covariances (a σ, one σ per landmark, 3x3 or (k, 3, 3)) as (k, 3, 3)."""
    C = np.asarray(C, dtype=np.float64)
    if C.ndim == 0 or C.shape == (k,):
        return np.eye(3)[None] * (np.broadcast_to(C, (k,)) ** 2)[:, None, None]
    return np.array(np.broadcast_to(C, (k, 3, 3)))


def _initial_values(est: Trajectory, key_ns: np.ndarray, X0: SE23) -> SE23:
    """The filter's poses at the keyframes (the last estimate at or before each), velocities by central
    differences of their positions; the first keyframe is the prior's mean."""
    stamps = np.asarray(est.stamps, dtype=np.int64)
    j = np.clip(np.searchsorted(stamps, key_ns, side="right") - 1, 0, len(stamps) - 1)
    poses = est.poses[j]
    t = key_ns * 1e-9
    v = np.gradient(poses.translation, t, axis=0) if len(t) > 1 else np.zeros((1, 3))
    X = SE23(np.concatenate([poses.params, v], axis=1))
    return SE23(np.concatenate([X0.params[None], X.params[1:]]))


def smooth_imu(bag_path: str | Path, landmark_map: LandmarkMap, params: ReplayParams,
               options: Optional[SolverOptions] = None, callback: Any = None) -> dict:
    """Smooth the bag with its IMU (module docstring); returns the fields of
    :class:`~lie_estimation.pipelines.smooth.SmoothResult` (group SE3: the poses of the extended poses)."""
    t0 = time.perf_counter()
    if params.imu_model != "imu":
        raise ValueError("smooth_imu needs imu_model: imu")
    if landmark_map is None:
        raise ValueError("smoothing with the IMU needs a landmark map (--map): the landmarks are not estimated")
    bag = read_bag(bag_path, landmark_map, params, SE3)
    if model_for_field_set(bag.field_set) != "cartesian":
        raise ValueError("smoothing with the IMU supports Cartesian landmark clouds only")
    imu = [e for e in bag.events if isinstance(e, OdometryEvent)]
    if len(imu) < 2:
        raise ValueError(f"{bag_path}: fewer than two valid IMU readings on {params.imu_topic}")
    frames = bag.landmark_frames - {"base_link", ""}
    if frames and params.sensor_extrinsic is None:
        raise ValueError(f"landmark clouds are in frame(s) {', '.join(sorted(frames))}, not base_link: set "
                         "sensor_extrinsic (the base_link -> sensor pose) in the parameters (--params)")
    extrinsic = None
    if frames:  # the sensor pose as an extended pose at rest (only its rotation and position act on points)
        extrinsic = SE23(np.concatenate([pose_element(SE3, params.sensor_extrinsic, "sensor_extrinsic").params,
                                         np.zeros(3)]))
    X0, P0 = initial_state(SE3, params, bag.ground_truth)
    alignment = alignment_of(bag.events, params) if params.imu_static_alignment else None
    state, P, model = imu_filter_parts(SE3, params, X0, P0, alignment)
    prm = PreintegrationParams.from_model(model)
    imu_ns = np.array([e.stamp_ns for e in imu], dtype=np.int64)
    landmarks = [e for e in bag.events if isinstance(e, LandmarkEvent) and imu_ns[0] < e.stamp_ns <= imu_ns[-1]]
    key_ns = np.unique(np.concatenate([imu_ns[:1], [e.stamp_ns for e in landmarks]]).astype(np.int64))
    if len(key_ns) < 2:
        raise ValueError(f"{bag_path}: no landmark reading within the IMU's span: nothing to smooth")
    pim = preintegrate(*keyframe_readings(imu_ns, np.stack([np.asarray(e.twist) for e in imu]), key_ns), prm,
                       state.elements[1].params.tolist() + state.elements[2].params.tolist())
    est = run_filter(bag.events, make_filter(SE3, params, landmark_map, X0, P0, model="cartesian",
                                             imu_alignment=alignment)).estimates
    K = len(key_ns)
    xs, bs = [("x", i) for i in range(K)], [("c", i) for i in range(K)]
    g = Graph()
    g.add_variables(xs, _initial_values(est, key_ns, state.elements[0]))
    b0 = np.concatenate([state.elements[1].params, state.elements[2].params])
    g.add_variables(bs, BIAS_GROUP(np.tile(b0, (K, 1))))
    g.add(PriorFactors(SE23, xs[:1], state.elements[0], covariance=P[:9, :9]))
    g.add(PriorFactors(BIAS_GROUP, bs[:1], BIAS_GROUP(b0), covariance=P[9:, 9:]))
    add_imu_chain(g, xs, bs, pim)
    node = {int(s): i for i, s in enumerate(key_ns)}
    pose_keys, lm_keys, pts, covs = [], [], [], []
    for e in landmarks:
        ids = np.asarray(e.ids).reshape(-1)
        pose_keys += [xs[node[int(e.stamp_ns)]]] * len(ids)
        lm_keys += [("b", int(i)) for i in ids]
        pts.append(np.asarray(e.points, dtype=np.float64).reshape(-1, 3))
        covs.append(_landmark_covariances(e.covariances, len(ids)))
    seen = sorted({k[1] for k in lm_keys})
    if seen:
        g.add_variables([("b", i) for i in seen], Rn.of(3)(np.stack([landmark_map[i] for i in seen])), fixed=True)
        g.add(LandmarkFactors(SE23, pose_keys, lm_keys, np.concatenate(pts), covariance=np.concatenate(covs),
                              extrinsic=extrinsic))
    res = optimize(g, options or SolverOptions(), callback=callback)
    cov = np.concatenate([np.stack(list(marginal_covariances(g, xs[a:a + MARGINAL_CHUNK]).values()))
                          for a in range(0, K, MARGINAL_CHUNK)])
    E = g.values()[SE23]
    poses = SE3(np.array(E.params[:, :7]))
    traj = Trajectory(key_ns, poses, cov[:, _POSE][:, :, _POSE])
    counters = {"nodes": K, "observations": len(lm_keys), "iterations": len(res.iterations),
                "malformed_messages": bag.counts["malformed"], "imu_factors": K - 1}
    counters.update({k: bag.counts[k] for k in IMU_COUNTS if bag.counts.get(k)})  # the replay's IMU rejections
    if bag.counts.get("imu_clock_offset_s"):
        counters["imu_clock_offset_s"] = bag.counts["imu_clock_offset_s"]
    total = time.perf_counter() - t0
    report = evaluate(traj, bag.ground_truth, max_dt=params.max_dt, rpe_distance=params.rpe_distance,
                      alignment=params.alignment, counters=counters, messages=bag.messages, run_time=total)
    # the IMU biases are variables ("c", i) of the graph; SmoothResult.bias is the odometry twist bias (None here)
    return dict(group=SE3, estimates=traj, ground_truth=bag.ground_truth, landmarks={}, bias=None,
                bias_covariance=None, solver=res, report=report, counts=bag.counts, messages=bag.messages,
                total_time=total, graph=g)
