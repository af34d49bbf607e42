"""Full smoothing of a bag in the ESKF schema: the trajectory (and, optionally, the landmarks and an odometry bias)
by iterated least squares over every odometry and landmark reading at once (paper V-B, V-C, V-D).

Nodes are the odometry stamps plus any landmark stamp that falls between two of them. Between consecutive nodes
t_a < t_b a motion factor carries u = v·(t_b − t_a), v the twist of the odometry message that covers (t_{k−1}, t_k]
∋ t_b, with the same noise rule as the filter (``noise``: ``sample`` W = Σ·Δt·(t_k − t_{k−1}), ``density`` W = Σ·Δt).
The first node has the filter's prior (``initial_pose``, ``initial_sigma``). With a map the initial guess is the
ESKF's estimate (:func:`lie_estimation.replay.run_filter`), without one the composed odometry. Each landmark reading adds
y = X_i⁻¹·b_k + n; known landmarks (a map) are fixed variables, unknown ones are estimated from the first
observation. With ``calibrate`` a constant twist bias c ∈ R^DoF enters every motion factor as u = (ṽ − c)·Δt
(eq. 111 with B = Δt·I); it has a weak zero prior (σ = 10 in twist units) so that unobservable axes stay finite.

Pose covariances for NEES are the marginals at the optimum (:func:`pose_marginals`): the pose-only information
matrix is block tridiagonal, inverted blockwise by a forward-backward recursion, and estimated landmarks and the
bias enter through a low-rank (Woodbury) correction.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..eskf import twist_to_tangent
from ..landmarks import LandmarkMap
from ..replay import GROUPS, ReplayParams, initial_state, read_bag
from ..rn import Rn
from ..se2 import SE2
from ..timeline import LandmarkEvent, OdometryEvent
from ..trajectory import Trajectory
from .factors import BiasedMotionFactors, LandmarkFactors, MotionFactors, PriorFactors
from .graph import Graph
from .solver import Linearization, SolverOptions, SolverResult, optimize

__all__ = ["SmoothResult", "build_graph", "smooth_bag", "pose_marginals"]

BIAS_PRIOR_SIGMA = 10.0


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
                initial: Optional[Trajectory] = None) -> tuple[Graph, np.ndarray, dict]:
    """The smoothing graph of a bag's events; returns (graph, node stamps, info) with the poses keyed ("x", i),
    landmarks ("b", id), the bias "c". Initial poses: ``initial`` (e.g. the filter's estimates; each node takes the
    latest estimate at or before its stamp), else the odometry composed from X0."""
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
    for i, E in enumerate(steps.params.tolist()):
        X = X @ group._wrap(tuple(E))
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
    node = {int(s): i for i, s in enumerate(stamps)}
    pi, bk, ys, Rs = [], [], [], []
    for e in lms:
        ids = np.asarray(e.ids).reshape(-1).astype(np.int64)
        pts = np.asarray(e.points, dtype=np.float64).reshape(len(ids), dim)
        R = _covariances(e.covariances, len(ids), dim)
        i = node[int(e.stamp_ns)]
        pi.extend([poses[i]] * len(ids))
        bk.extend(("b", int(j)) for j in ids)
        ys.append(pts)
        Rs.append(R)
    info = {"nodes": n, "odometry": len(odo), "observations": len(pi), "estimated_landmarks": 0}
    if pi:
        ys, Rs = np.concatenate(ys), np.concatenate(Rs)
        ok = np.all(np.isfinite(ys), axis=1) & np.all(np.isfinite(Rs), axis=(1, 2)) & (np.linalg.det(Rs) > 0)
        L = Rn.of(dim)
        seen = sorted({b[1] for b in bk})
        if landmark_map is not None and len(landmark_map):
            missing = [j for j in seen if j not in landmark_map]
            if missing:
                raise ValueError(f"the map is missing landmark id(s) seen in the bag: {missing[:10]}")
            g.add_variables([("b", j) for j in seen], L(np.array([landmark_map[j] for j in seen])), fixed=True)
        else:
            # first observation through the dead-reckoned pose as the initial guess
            first = {}
            for p, b, y, good in zip(pi, bk, ys, ok):
                if good and b not in first:
                    first[b] = group(P[p[1]]).act(y)
            keys = sorted(first, key=lambda b: b[1])
            g.add_variables(keys, L(np.array([first[b] for b in keys])))
            info["estimated_landmarks"] = len(keys)
        sel = np.flatnonzero(ok)
        g.add(LandmarkFactors(group, [pi[i] for i in sel], [bk[i] for i in sel], ys[sel], covariance=Rs[sel]))
        info["observations"] = int(len(sel))
    return g, stamps, info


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


def smooth_bag(bag_path: str | Path, map_path: Any = None, params: Optional[ReplayParams] = None,
               calibrate: bool = False, options: Optional[SolverOptions] = None, mode: Optional[str] = None,
               callback: Any = None) -> SmoothResult:
    """Read a bag, smooth it, and evaluate the result like ``replay`` (:func:`lie_estimation.metrics.evaluate`).

    ``map_path`` a map YAML or LandmarkMap (landmarks fixed), or None to estimate the landmarks (then ``mode``
    or ``params.mode`` gives the group).
    """
    from ..metrics import evaluate

    t0 = time.perf_counter()
    params = params or ReplayParams()
    if map_path is None:
        mode = mode or params.mode
        if mode not in GROUPS:
            raise ValueError("without a map, give the mode (se2 or se3)")
        group = GROUPS[mode]
        landmark_map = None
        reader_map = LandmarkMap({}, dim=group.dim)
    else:
        landmark_map = map_path if isinstance(map_path, LandmarkMap) else LandmarkMap.from_yaml(map_path)
        group = GROUPS[mode or params.mode] if (mode or params.mode) else (SE2 if landmark_map.dim == 2 else None)
        group = group or GROUPS["se3"]
        reader_map = landmark_map
    bag = read_bag(bag_path, reader_map, params, group)
    if bag.counts["odometry"] == 0:
        raise ValueError(f"{bag_path}: no valid odometry message on {params.odom_topic}")
    frames = bag.landmark_frames - {"base_link", ""}
    if frames:
        raise ValueError(f"landmark clouds in frame(s) {', '.join(sorted(frames))}: the smoother needs them in base_link")
    X0, P0 = initial_state(group, params, bag.ground_truth)
    initial = None
    if landmark_map is not None:
        # with a map the filter's estimate is a far better start than dead reckoning (a biased odometry drifts
        # by radians over a bag, out of the basin of the landmark factors)
        from ..replay import make_filter, run_filter

        initial = run_filter(bag.events, make_filter(group, params, landmark_map, X0, P0)).estimates
    graph, stamps, info = build_graph(group, bag.events, landmark_map, X0, P0, params.noise, calibrate, initial)
    res = optimize(graph, options or SolverOptions(), callback=callback)
    poses = [("x", i) for i in range(len(stamps))]
    cov = pose_marginals(graph, poses)
    G, idx = graph.indices(poses)
    est = Trajectory(stamps, G(graph.params(G)[idx]), cov)
    bias = bias_cov = None
    if calibrate:
        bias = graph.value("c").params.copy()
        from .solver import marginal_covariances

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
                        bag.messages, total)
