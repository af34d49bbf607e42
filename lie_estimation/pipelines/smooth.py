"""Full smoothing of a bag in the ESKF schema: the trajectory (and, optionally, the landmarks and an odometry bias)
by iterated least squares over every odometry and landmark reading at once (paper V-B, V-C, V-D).

Nodes are the odometry stamps plus any landmark stamp that falls between two of them. Between consecutive nodes
t_a < t_b a motion factor carries u = v·(t_b − t_a), v the twist of the odometry message that covers (t_{k−1}, t_k]
∋ t_b, with the same noise rule as the filter (``noise``: ``sample`` W = Σ·Δt·(t_k − t_{k−1}), ``density`` W = Σ·Δt).
The first node has the filter's prior (``initial_pose``, ``initial_sigma``). With a map the initial guess is the
poses registered on the landmarks of each reading (:func:`register_poses`), the odometry composed between them;
without one the composed odometry. Each landmark reading adds y = S⁻¹·X_i⁻¹·b_k + n (S the sensor extrinsic), or
y = polar(S⁻¹·X_i⁻¹·b_k) + n for range-bearing clouds, y = π(S⁻¹·X_i⁻¹·b_k) + n (the stereo projection of
``stereo_camera``, :mod:`lie_estimation.sensors.stereo`) for stereo pixel clouds; known landmarks (a map) are fixed variables, unknown ones
are estimated from the first observation. With ``calibrate`` a constant twist bias c ∈ R^DoF enters every motion
factor as u = (ṽ − c)·Δt (eq. 111 with B = Δt·I); it has a weak zero prior (σ = 10 in twist units) so that
unobservable axes stay finite.

Pose covariances for NEES are the marginals at the optimum (:func:`pose_marginals`): the pose-only information
matrix is block tridiagonal, inverted blockwise by a forward-backward recursion, and estimated landmarks and the
bias enter through a low-rank (Woodbury) correction. Without a map they are relative to the first pose (the gauge:
:func:`_anchored_marginals`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..lie.base import LieGroup
from ..filter.assembly import make_filter
from ..filter.auto_start import make_auto_filter
from ..filter.process import twist_to_tangent
from ..sensors.landmarks import LandmarkMap
from ..lie import GROUPS
from ..filter.params import initial_state, pose_element
from ..sensors.base import landmark_model_class, model_for_field_set
from ..sensors.stereo import StereoCamera
from ..filter.registration import point_form, spread, weighted_kabsch
from .params import ReplayParams
from .inputs import bag_landmark_dimension, choose_group
from .replay import read_bag, run_filter
from .smooth_imu import smooth_imu
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..filter.timeline import LandmarkEvent, OdometryEvent
from ..eval.metrics import evaluate
from ..eval.trajectory import Trajectory
from ..smoothing.factors import (BiasedMotionFactors, LandmarkFactors, MotionFactors, PolarLandmarkFactors,
                                 PriorFactors, StereoLandmarkFactors)
from ..smoothing.graph import Graph
from ..smoothing.model_factors import ModelLandmarkFactors
from ..smoothing.solver import Linearization, SolverOptions, SolverResult, marginal_covariances, optimize

__all__ = ["SmoothResult", "build_graph", "smooth_bag", "pose_marginals", "register_poses"]

BIAS_PRIOR_SIGMA = 10.0
PARTIAL_PRIOR_SIGMA = 100.0
"""σ (tangent units) of the first pose's prior when a partial map's landmarks anchor the frame (``partial``)."""
AUTO_PRIOR_SIGMA = (100.0, np.pi)
"""Position [m] and angle [rad] σ of the first pose's prior with ``initial_pose: auto`` (:func:`_auto_prior`)."""
BATCHED_MODELS = ("cartesian", "polar", "stereo")
"""The landmark models with batched analytic factors (:mod:`lie_estimation.smoothing.factors`); any other
registered model is smoothed through :class:`~lie_estimation.smoothing.model_factors.ModelLandmarkFactors`."""


@dataclasses.dataclass
class SmoothResult:
    """The smoothed trajectory (with marginal covariances), landmarks, bias (and its covariance), solver report."""

    group: type
    estimates: Trajectory
    ground_truth: Optional[Trajectory]
    landmarks: dict
    bias: Optional[np.ndarray]
    bias_covariance: Optional[np.ndarray]
    solver: SolverResult
    report: Any
    counts: dict
    messages: int
    total_time: float
    graph: Optional[Graph] = None
    """The optimised graph (poses ("x", i), landmarks ("b", id)), e.g. for landmark marginals (mapping)."""


def _covariances(covs: Any, k: int, dim: int) -> np.ndarray:
    C = np.asarray(covs, dtype=np.float64)
    if C.ndim == 0:
        return np.broadcast_to(np.eye(dim) * C**2, (k, dim, dim))
    if C.shape == (k,):  # one σ per landmark (as the ESKF reads it, even when k == dim)
        return np.eye(dim)[None] * (C**2)[:, None, None]
    if C.shape == (dim, dim):
        return np.broadcast_to(C, (k, dim, dim))
    if C.shape == (k, dim, dim):
        return C
    raise ValueError(f"landmark covariances of shape {C.shape} for {k} landmarks")


def build_graph(group: type, events: list, landmark_map: Optional[LandmarkMap], X0: Any, P0: np.ndarray,
                noise: str = "sample", calibrate: bool = False,
                initial: Optional[Trajectory] = None, *, extrinsic: Any = None, polar: bool = False,
                anchors: Optional[Trajectory] = None, stereo: Any = None, model: Any = None,
                partial: bool = False) -> tuple[Graph, np.ndarray, dict]:
    """The smoothing graph of a bag's events; returns (graph, node stamps, info) with the poses keyed ("x", i),
    landmarks ("b", id), the bias "c".

    Initial poses: ``initial`` (e.g. the filter's estimates; each node takes the latest estimate at or before its
    stamp); else the odometry composed from X0, restarted at every pose of ``anchors`` (poses at landmark stamps,
    e.g. from :func:`register_poses`). ``extrinsic`` is the sensor pose in the body frame (None: the readings are
    in base_link); ``polar`` says that the readings are (range, bearing[, elevation]) (:class:`PolarLandmarkFactors`),
    ``stereo`` (a :class:`~lie_estimation.sensors.stereo.StereoCamera` or its mapping) that they are stereo pixels
    (ul, vl, ur, vr) of that camera (:class:`StereoLandmarkFactors`). ``model`` (a registered landmark model,
    :mod:`lie_estimation.sensors.base`) says that they are that model's measurements (:class:`ModelLandmarkFactors`,
    landmarks of the map only; readings the model finds invalid are dropped). With ``partial`` the map may miss
    some of the ids seen: those are estimated like landmarks without a map, the map's ones stay fixed.
    """
    if stereo is not None and polar:
        raise ValueError("polar and stereo readings are exclusive")
    if model is not None and (polar or stereo is not None):
        raise ValueError("a landmark model replaces the polar and stereo readings")
    if model is not None and (landmark_map is None or not len(landmark_map)):
        raise ValueError(_no_map_message(model.name))
    odo = sorted((e for e in events if isinstance(e, OdometryEvent)), key=lambda e: e.stamp_ns)
    if len(odo) < 2:
        raise ValueError("smoothing needs at least two odometry messages")
    ostamps = np.array([e.stamp_ns for e in odo], dtype=np.int64)
    keep = np.concatenate([[True], np.diff(ostamps) > 0])
    odo = [e for e, k in zip(odo, keep) if k]
    ostamps = ostamps[keep]
    tw, S = zip(*(twist_to_tangent(group, e.twist, e.covariance) for e in odo))
    tw, S = np.array(tw), np.array(S)
    lms = [e for e in events if isinstance(e, LandmarkEvent) and ostamps[0] <= e.stamp_ns <= ostamps[-1]
           and len(np.asarray(e.ids).reshape(-1))]
    stamps = np.union1d(ostamps, np.array([e.stamp_ns for e in lms], dtype=np.int64))
    n = len(stamps)
    # the odometry message covering (stamps[i-1], stamps[i]]
    k = np.searchsorted(ostamps, stamps[1:], side="left")
    dt = np.diff(stamps) * 1e-9
    interval = (ostamps[k] - ostamps[np.maximum(k - 1, 0)]) * 1e-9
    u = tw[k] * dt[:, None]
    scale = dt * (interval if noise == "sample" else 1.0)
    W = S[k] * scale[:, None, None]
    W = W + 1e-12 * np.eye(group.DoF)  # a zero-variance axis (e.g. SE2 from a planar bag) stays invertible
    # initial guess: the odometry composed from X0
    steps = group.exp(u)
    P = np.empty((n, group._nparams))
    X = group._wrap(tuple(X0.params.tolist()))
    P[0] = X0.params
    restart = {}
    if anchors is not None and len(anchors):
        restart = {int(t): tuple(a) for t, a in zip(anchors.stamps, np.asarray(anchors.poses.params).tolist())}
    for i, E in enumerate(steps.params.tolist()):
        a = restart.get(int(stamps[i + 1]))
        X = group._wrap(a) if a is not None else X @ group._wrap(tuple(E))
        P[i + 1] = X._v
    if initial is not None and len(initial):
        j = np.searchsorted(initial.stamps, stamps, side="right") - 1
        ok = j >= 0
        P[ok] = initial.poses.params[j[ok]]
    g = Graph()
    poses = [("x", i) for i in range(n)]
    g.add_variables(poses, group(P))
    g.add(PriorFactors(group, [poses[0]], X0, covariance=P0))
    if calibrate:
        C = Rn.of(group.DoF)
        g.add_variable("c", C(np.zeros(group.DoF)))
        g.add(PriorFactors(C, ["c"], C(np.zeros(group.DoF)), sigma=BIAS_PRIOR_SIGMA))
        B = dt[:, None, None] * np.eye(group.DoF)
        g.add(BiasedMotionFactors(group, poses[:-1], poses[1:], ["c"] * (n - 1), u, B, covariance=W))
    else:
        g.add(MotionFactors(group, poses[:-1], poses[1:], u, covariance=W))
    dim = group.dim
    m = (model.measurement_dim or dim) if model is not None else 4 if stereo is not None else dim  # per reading
    node = {int(s): i for i, s in enumerate(stamps)}
    pi, bk, ys, Rs = [], [], [], []
    for e in lms:
        ids = np.asarray(e.ids).reshape(-1).astype(np.int64)
        pts = np.asarray(e.points, dtype=np.float64).reshape(len(ids), m)
        R = _covariances(e.covariances, len(ids), m)
        i = node[int(e.stamp_ns)]
        pi.extend([poses[i]] * len(ids))
        bk.extend(("b", int(j)) for j in ids)
        ys.append(pts)
        Rs.append(R)
    info = {"nodes": n, "odometry": len(odo), "observations": len(pi), "estimated_landmarks": 0}
    if pi:
        ys, Rs = np.concatenate(ys), np.concatenate(Rs)
        ok = np.all(np.isfinite(ys), axis=1) & np.all(np.isfinite(Rs), axis=(1, 2)) & (np.linalg.det(Rs) > 0)
        if model is not None:
            ok &= np.array([model.valid(y) for y in ys.tolist()], dtype=bool)
        L = Rn.of(dim)
        seen = sorted({b[1] for b in bk})
        mapped = landmark_map is not None and len(landmark_map) > 0
        known = {j for j in seen if j in landmark_map} if mapped else set()
        missing = [j for j in seen if j not in known]
        if mapped and missing and not partial:
            raise ValueError(f"the map is missing landmark id(s) seen in the bag: {missing[:10]}")
        if known:
            fixed = sorted(known)
            g.add_variables([("b", j) for j in fixed], L(np.array([landmark_map[j] for j in fixed])), fixed=True)
        if len(known) < len(seen):
            # first observation through the initial pose as the landmark's initial guess
            body = _body_points(group, ys, extrinsic, polar, stereo)
            first = {}
            for p, b, y, good in zip(pi, bk, body, ok):
                if good and b not in first and b[1] not in known:
                    first[b] = group(P[p[1]]).act(y)
            keys = sorted(first, key=lambda b: b[1])
            g.add_variables(keys, L(np.array([first[b] for b in keys])))
            info["estimated_landmarks"] = len(keys)
            # a landmark with no valid reading has no variable: drop its (invalid) readings' keys
            ok &= np.array([b[1] in known or b in first for b in bk], dtype=bool)
        sel = np.flatnonzero(ok)
        S = _sensor_pose(group, extrinsic)
        if model is not None:
            g.add(ModelLandmarkFactors(group, [pi[i] for i in sel], np.array([landmark_map[bk[i][1]] for i in sel]),
                                       ys[sel], model, covariance=Rs[sel]))
        elif stereo is not None:
            g.add(StereoLandmarkFactors(group, [pi[i] for i in sel], [bk[i] for i in sel], ys[sel], stereo,
                                        covariance=Rs[sel], extrinsic=S))
        else:
            kind = PolarLandmarkFactors if polar else LandmarkFactors
            g.add(kind(group, [pi[i] for i in sel], [bk[i] for i in sel], ys[sel], covariance=Rs[sel], extrinsic=S))
        info["observations"] = int(len(sel))
    return g, stamps, info


def _no_map_message(name: str) -> str:
    return (f"the {name!r} landmark model has no smoothing factor that estimates landmarks: smoothing its readings "
            "needs a map (--map)")


def _sensor_pose(group: type, extrinsic: Any) -> Optional[LieGroup]:
    """The extrinsic as a group element: given as one, or as ReplayParams' list form ([x, y, θ] / [x, y, z, q]); None
    stays None (the readings are in base_link)."""
    if extrinsic is None or isinstance(extrinsic, LieGroup):
        return extrinsic
    return pose_element(group, extrinsic, "extrinsic")


def _sensor_points(ys: np.ndarray, C: np.ndarray, polar: bool, stereo: Any) -> tuple[np.ndarray, np.ndarray]:
    """Readings (k, m) with covariances (k, m, m) as sensor-frame points (k, dim) with first-order covariances:
    polar → Cartesian, stereo pixels → triangulated (their diagonal variances), Cartesian as they are
    (:func:`lie_estimation.filter.registration.point_form`)."""
    if stereo is not None:
        return point_form("stereo", ys, C, StereoCamera.from_mapping(stereo))
    return point_form("polar" if polar else "cartesian", ys, C)


def _body_points(group: type, ys: np.ndarray, extrinsic: Any, polar: bool, stereo: Any = None) -> np.ndarray:
    """Readings as Cartesian points in base_link: polar → sensor-frame points, stereo pixels → triangulated, then
    through the extrinsic."""
    q = _sensor_points(ys, np.broadcast_to(np.eye(ys.shape[-1]), ys.shape[:1] + (ys.shape[-1],) * 2), polar,
                       stereo)[0]
    if extrinsic is None:
        return q
    return _sensor_pose(group, extrinsic).act(q)


def register_poses(group: type, events: list, landmark_map: LandmarkMap, extrinsic: Any = None,
                   polar: bool = False, min_spread: float = 0.1, stereo: Any = None) -> Trajectory:
    """Absolute poses from the landmark readings alone: for each reading of ≥ 2 (SE2) / ≥ 3 (SE3) mapped landmarks
    whose body-frame points spread over at least ``min_spread`` (m, RMS about their centroid along the principal
    axis, in 3D along the second one: not all coincident, in 3D not all on a line), the rigid transform X minimising
    Σ w_i ‖X·q_i − b_i‖² (weighted Kabsch: SVD of the cross-covariance, w_i = 1/trace(Cov q_i)).

    These poses do not depend on the odometry, so they are a starting point that an odometry bias cannot spoil
    (the filter's estimate, which integrates the biased twist between landmark updates, can be out of the landmark
    factors' basin when the bias is large). Readings that do not qualify are skipped. Stereo pixel readings
    (``stereo`` the camera) are triangulated first (a disparity ≤ 0 is skipped).
    """
    d = group.dim
    m = 4 if stereo is not None else d
    S = _sensor_pose(group, extrinsic)
    stamps, mats = [], []
    for e in events:
        if not isinstance(e, LandmarkEvent):
            continue
        ids = np.asarray(e.ids).reshape(-1).astype(np.int64)
        if len(ids) < d:
            continue
        y = np.asarray(e.points, dtype=np.float64).reshape(len(ids), m)
        C = _covariances(e.covariances, len(ids), m)
        q, C = _sensor_points(y, C, polar, stereo)
        keep = (np.array([int(j) in landmark_map for j in ids]) & np.all(np.isfinite(q), axis=1)
                & np.all(np.isfinite(C), axis=(1, 2)))
        if keep.sum() < d:
            continue
        q, C = q[keep], C[keep]
        if S is not None:
            q = S.act(q)
        b = np.array([landmark_map[int(j)] for j in ids[keep]])
        w = 1.0 / np.maximum(np.trace(C, axis1=1, axis2=2), 1e-12)
        if spread(q, w) < min_spread:
            continue  # 2D: points (nearly) coincident; 3D: (nearly) on one line: the rotation is undetermined
        R, t = weighted_kabsch(q, b, w)
        M = np.eye(d + 1)
        M[:d, :d], M[:d, d] = R, t
        stamps.append(int(e.stamp_ns))
        mats.append(M)
    if not stamps:
        return Trajectory(np.zeros(0, dtype=np.int64), group.identity((0,)))
    order = np.argsort(stamps, kind="stable")
    st = np.array(stamps, dtype=np.int64)[order]
    uniq = np.concatenate([[True], np.diff(st) > 0])
    return Trajectory(st[uniq], group.from_matrix(np.array(mats)[order][uniq]))


def pose_marginals(graph: Graph, keys: list) -> np.ndarray:
    """Marginal covariances (len(keys), d, d) of a chain of poses ``keys`` (consecutive, free, one group) at the
    graph's values, the other free variables (landmarks, bias) marginalised out.

    The pose block T of H is block tridiagonal (motion factors link consecutive poses only); the other variables
    o enter as a low-rank term: Σ_pp = (T − H_po H_oo⁻¹ H_op)⁻¹ = T⁻¹ + V (H_oo − H_op V)⁻¹ Vᵀ with V = T⁻¹ H_po
    (Woodbury). The diagonal blocks of T⁻¹ come from the block forward-backward recursion, V from one sparse
    solve with as many right-hand sides as there are other unknowns.
    """
    import scipy.sparse.linalg as spla

    lin = Linearization(graph)
    values = {g: np.array(graph.params(g)) for g in graph.groups}
    data, _, _, _ = lin.linearize(values)
    H = lin.matrix(data).tocsr()
    G, idx = graph.indices(keys)
    d = G.DoF
    cols = lin.cols[G][idx]
    if np.any(cols < 0) or np.any(np.diff(cols) != d):
        raise ValueError("pose_marginals needs consecutive free poses")
    p = np.arange(cols[0], cols[-1] + d)
    o = np.setdiff1d(np.arange(lin.n), p)
    T = H[p][:, p]
    S = _tridiagonal_marginals(T, d)
    if len(o):
        U = H[p][:, o].toarray()
        A = H[o][:, o].toarray()
        V = spla.splu(T.tocsc(), permc_spec="MMD_AT_PLUS_A").solve(U)
        M = np.linalg.inv(A - U.T @ V)
        Vk = V.reshape(len(keys), d, len(o))
        S = S + np.einsum("kai,ij,kbj->kab", Vk, M, Vk)
    return 0.5 * (S + np.swapaxes(S, 1, 2))


def _anchored_marginals(graph: Graph, poses: list, P0: np.ndarray) -> np.ndarray:
    """Pose covariances relative to the first pose, for a graph whose only absolute information is x0's prior.

    Without a map every factor but that prior is invariant under a global transformation (X_i ← T·X_i, b_k ← T·b_k
    leaves X_i⁻¹X_j and X_i⁻¹·b_k unchanged), so at the optimum x0 sits exactly at the prior mean, and the world-frame
    marginals of the other poses are their marginals relative to x0 plus x0's prior uncertainty carried along the
    trajectory: an unobservable gauge term that says nothing about how well the bag determines the trajectory (and,
    with the prior mean taken from the ground truth, as ``initial_pose: ground_truth`` does, the first pose has no
    error at all, so that term only deflates the NEES). The map's frame is the first pose, as in a pose graph whose
    first vertex is fixed: the covariances of x1.. are conditioned on x0 (x0 held fixed), x0 keeps its prior P0.
    """
    first = poses[0]
    graph.set_fixed(first, True)
    try:
        rest = pose_marginals(graph, poses[1:]) if len(poses) > 1 else np.zeros((0,) + P0.shape)
    finally:
        graph.set_fixed(first, False)
    return np.concatenate([np.asarray(P0, dtype=np.float64)[None], rest])


def _tridiagonal_marginals(T: Any, d: int) -> np.ndarray:
    """Diagonal blocks of T⁻¹ for a block-tridiagonal T with d×d blocks: D_k = T_kk − T_k,k−1 D_{k−1}⁻¹ T_k−1,k
    forward, then Σ_N = D_N⁻¹, Σ_k = D_k⁻¹ + G_k Σ_{k+1} G_kᵀ with G_k = −D_k⁻¹ T_k,k+1 backward."""
    n = T.shape[0] // d
    a = np.arange(d)
    r = (np.arange(n)[:, None, None] * d + a[None, :, None]) + 0 * a[None, None, :]
    c = (np.arange(n)[:, None, None] * d + a[None, None, :]) + 0 * a[None, :, None]
    diag = np.asarray(T[r.ravel(), c.ravel()]).reshape(n, d, d)
    off = np.asarray(T[r[:-1].ravel(), (c[:-1] + d).ravel()]).reshape(n - 1, d, d) if n > 1 else np.zeros((0, d, d))
    Dinv = np.empty_like(diag)
    Dinv[0] = np.linalg.inv(diag[0])
    for k in range(1, n):
        Dinv[k] = np.linalg.inv(diag[k] - off[k - 1].T @ Dinv[k - 1] @ off[k - 1])
    S = np.empty_like(diag)
    S[-1] = Dinv[-1]
    for k in range(n - 2, -1, -1):
        Gk = -Dinv[k] @ off[k]
        S[k] = Dinv[k] + Gk @ S[k + 1] @ Gk.T
    return S


def _auto_prior(group: type, params: ReplayParams, landmark_map: Optional[LandmarkMap], events: list,
                model: str) -> tuple:
    """The first pose's prior for ``initial_pose: auto``: the mean is the global initialisation's committed pose
    (:func:`~lie_estimation.filter.auto_start.make_auto_filter`, the replay's code path), the covariance wide
    (σ 100 m, π rad: the landmarks, not the prior, fix the trajectory; the commit is some readings later than
    the first node)."""
    if landmark_map is None:
        raise ValueError("initial_pose auto finds the pose from the landmark readings: it needs a landmark map")
    est = run_filter(events, make_auto_filter(group, params, landmark_map, model)).estimates
    if not len(est):
        raise ValueError("initial_pose auto: the readings never determined the pose; give initial_pose")
    sigma = np.array([AUTO_PRIOR_SIGMA[0]] * group.dim + [AUTO_PRIOR_SIGMA[1]] * (group.DoF - group.dim))
    return est.poses[0], np.diag(sigma**2)


def smooth_bag(bag_path: str | Path, map_path: Any = None, params: Optional[ReplayParams] = None,
               calibrate: bool = False, options: Optional[SolverOptions] = None, mode: Optional[str] = None,
               callback: Any = None, partial: bool = False, relabel: Any = None) -> SmoothResult:
    """Read a bag, smooth it, and evaluate the result like ``replay`` (:func:`lie_estimation.eval.metrics.evaluate`).

    ``map_path`` a map YAML or LandmarkMap (landmarks fixed), or None to estimate the landmarks (then ``mode``
    or ``params.mode`` gives the group). With ``partial`` the map may miss ids of the bag: those landmarks are
    estimated, the map's ones anchor the frame; the prior on the first pose is then weakened to
    :data:`PARTIAL_PRIOR_SIGMA` so that it does not compete with them. ``relabel(events, group, X0, P0, map, model)``,
    if given, returns the events to smooth in place of the bag's (the id-less readings given ids: mapping).
    """
    t0 = time.perf_counter()
    params = params or ReplayParams()
    if map_path is None and (mode or params.mode) not in GROUPS:
        raise ValueError("without a map, give the mode (se2 or se3)")
    landmark_map = None if map_path is None or isinstance(map_path, LandmarkMap) else LandmarkMap.from_yaml(map_path)
    landmark_map = map_path if isinstance(map_path, LandmarkMap) else landmark_map
    # the map, the mode and the bag's clouds must agree (an error naming them otherwise)
    group = choose_group(dataclasses.replace(params, mode=mode or params.mode), landmark_map, map_path,
                         bag_landmark_dimension(bag_path, params), params.landmarks_topic)
    if params.imu_model == "imu":  # preintegrated IMU factors between keyframes (pipelines/smooth_imu.py)
        return SmoothResult(**smooth_imu(bag_path, landmark_map, params, options, callback))
    reader_map = landmark_map if landmark_map is not None else LandmarkMap({}, dim=group.dim)
    bag = read_bag(bag_path, reader_map, params, group)
    if bag.counts["odometry"] == 0:
        raise ValueError(f"{bag_path}: no valid odometry message on {params.odom_topic}")
    frames = bag.landmark_frames - {"base_link", ""}
    if frames and params.sensor_extrinsic is None:
        raise ValueError(f"landmark clouds are in frame(s) {', '.join(sorted(frames))}, not base_link: set "
                         "sensor_extrinsic (the base_link -> sensor pose) in the parameters (--params)")
    extrinsic = pose_element(group, params.sensor_extrinsic, "sensor_extrinsic") if frames else None
    stereo = None
    if bag.stereo:
        if params.stereo_camera is None:
            raise ValueError("stereo pixel clouds (ul, vl, ur, vr fields) need stereo_camera {fu, fv, cu, cv, "
                             "baseline} in the parameters (--params; docs/bag_schema.md)")
        stereo = StereoCamera.from_mapping(params.stereo_camera)
    name = model_for_field_set(bag.field_set)
    model = None
    if name not in BATCHED_MODELS:
        if landmark_map is None:
            raise ValueError(_no_map_message(name))
        model = landmark_model_class(name).from_params(group, params, landmark_map, extrinsic)
    X0, P0 = initial_state(group, params, bag.ground_truth)
    if params.initial_pose == "auto":
        X0, P0 = _auto_prior(group, params, landmark_map, bag.events, name)
    if partial and landmark_map is not None:
        P0 = np.eye(group.DoF) * PARTIAL_PRIOR_SIGMA**2
    if relabel is not None:
        bag = dataclasses.replace(bag, events=relabel(bag.events, group, X0, P0, landmark_map, name))
    initial = anchors = None
    if model is not None:
        # register_poses knows the built-in readings only: the filter's run through the model is the start
        initial = run_filter(bag.events, make_filter(group, params, landmark_map, X0, P0, model=name)).estimates
    elif landmark_map is not None:
        # Start from the poses the landmarks alone give, the odometry filling the gaps between them: anything that
        # integrates the odometry (dead reckoning, the filter) can be spoiled by a large bias, and running the filter
        # first costs more than the smoothing itself (9 s against 1 s on the 12 609 poses of Lost in the Woods).
        anchors = register_poses(group, bag.events, landmark_map, extrinsic, bag.polar, stereo=stereo)
        if len(anchors) < 2:
            # with a map the filter's estimate is a far better start than dead reckoning
            eskf = make_filter(group, params, landmark_map, X0, P0, model=name)
            initial = run_filter(bag.events, eskf).estimates
    graph, stamps, info = build_graph(group, bag.events, landmark_map, X0, P0, params.noise, calibrate, initial,
                                      extrinsic=extrinsic, polar=bag.polar, anchors=anchors, stereo=stereo,
                                      model=model, partial=partial)
    res = optimize(graph, options or SolverOptions(), callback=callback)
    poses = [("x", i) for i in range(len(stamps))]
    if landmark_map is None:
        cov = _anchored_marginals(graph, poses, P0)
    else:
        cov = pose_marginals(graph, poses)
    G, idx = graph.indices(poses)
    est = Trajectory(stamps, G(graph.params(G)[idx]), cov)
    bias = bias_cov = None
    if calibrate:
        bias = graph.value("c").params.copy()
        bias_cov = marginal_covariances(graph, ["c"])["c"]
    landmarks = {k[1]: graph.value(k).params.copy() for k in graph.keys() if isinstance(k, tuple) and k[0] == "b"}
    total = time.perf_counter() - t0
    counters = {"nodes": info["nodes"], "observations": info["observations"],
                "iterations": len(res.iterations), "malformed_messages": bag.counts["malformed"]}
    if info["estimated_landmarks"]:
        counters["estimated_landmarks"] = info["estimated_landmarks"]
    report = evaluate(est, bag.ground_truth, max_dt=params.max_dt, rpe_distance=params.rpe_distance,
                      alignment=params.alignment, counters=counters, messages=bag.messages, run_time=total)
    return SmoothResult(group, est, bag.ground_truth, landmarks, bias, bias_cov, res, report, bag.counts,
                        bag.messages, total, graph)
