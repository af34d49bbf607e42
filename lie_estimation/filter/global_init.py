"""Global initialisation: the pose from landmark readings alone, when nobody says where the robot starts.

:class:`GlobalInitialiser` is fed the events a filter would get (odometry twists and landmark readings, in stamp
order) and holds them: each reading is placed on the odometry composed since the first event (the Timeline's
interval rule: the twist stamped t_k covers (t_{k−1}, t_k], a reading waits for the odometry that covers it), and
readings older than ``window`` seconds are dropped. After every odometry message that placed new readings it
registers the window on the map (:mod:`lie_estimation.filter.registration`) and answers with an
:class:`InitResult`: not yet (and why), or a committed pose at the odometry's stamp with the covariance of the
registration's information.

Ambiguity (a consensus over the window). Hypotheses are the rigid fits of minimal sets of readings of distinct
landmarks (2 in 2D, 3 non-collinear in 3D), all of them or a fixed-seed sample of ``max_hypotheses``; each is
scored by the truncated χ² of every reading in the window, s = Σ min(d²_i, c) (c the χ²(dim) quantile at
``gate_probability``: a reading it does not explain costs c). The best few are refined by Gauss-Newton on their
inliers and merged when they converge to the same pose (Mahalanobis distance under their covariances below the
χ²(DoF) quantile); the rest are the modes. The best mode is committed only when

* its inliers hold ≥ 2 (2D) / 3 non-collinear (3D) distinct landmarks spread by ≥ ``min_spread`` and ≥ dim + 1
  readings (one more than a fit needs, so an outlier can show);
* the second mode's score is worse by ≥ ``margin`` (otherwise the readings do not decide: ``ambiguous``);
* its inliers are consistent (Σ d² within the χ² bound of its degrees of freedom) and are most of the window;
* its covariance is tight (position σ ≤ ``max_position_sigma``, angle σ ≤ ``max_angle_sigma``): a poorly
  conditioned fit waits for more readings instead of committing to a guess.

On commit the pose is polished on the measurement model's own residuals (:func:`registration.refine_on_model`:
polar and stereo readings by their own noise) and its covariance is the inverse of that information.
"""

from __future__ import annotations

import dataclasses
import math
from itertools import combinations
from typing import Any, NamedTuple, Optional

import numpy as np

from ..lie.base import LieGroup
from .eskf import gate_threshold
from .linalg import landmark_inputs
from .process import twist_to_tangent
from .registration import (gauss_newton, kabsch_batch, point_form, points_in_frame, refine_on_model, spread,
                           spread_batch, transform_from_rt)

__all__ = ["InitConfig", "InitResult", "GlobalInitialiser", "check_map_for_auto"]


def check_map_for_auto(landmark_map: Any, dim: int, min_spread: float = 0.2) -> None:
    """ValueError naming the shortfall when the map cannot fix a pose: fewer than 2 (2D) / 3 (3D) landmarks, or
    all of them (nearly) coincident (2D) / on one line (3D)."""
    n = 0 if landmark_map is None else len(landmark_map)
    need = 2 if dim == 2 else 3
    if n < need:
        raise ValueError(f"initial_pose auto needs a map of at least {need} landmarks for a {dim}D fix "
                         f"({'non-collinear ' if dim == 3 else ''}distinct positions); the map has {n}")
    if spread(landmark_map.positions) < min_spread / 2:
        raise ValueError(f"initial_pose auto: the map's {n} landmarks are "
                         f"{'on one line' if dim == 3 else 'all at one place'}: no pose can be fixed from them")


@dataclasses.dataclass(frozen=True)
class InitConfig:
    """The initialiser's settings (module docstring)."""

    window: float = 5.0
    """Seconds of readings registered together."""
    margin: float = 25.0
    """χ² margin of the best mode's score over the second's."""
    gate_probability: float = 0.999
    """Quantile of the inlier test of one reading."""
    max_position_sigma: float = 0.15
    max_angle_sigma: float = 0.05
    min_spread: float = 0.2
    """Metres: the least spread of a minimal set's landmarks (coincident / collinear sets are skipped)."""
    max_hypotheses: int = 120
    max_modes: int = 6
    max_refinements: int = 4
    """Minimal fits refined by Gauss-Newton per registration (the best-scoring ones not already in a mode)."""
    max_readings: int = 100
    """The most recent readings registered (older ones in the window are dropped first): a bound on the cost."""
    min_inlier_fraction: float = 0.6


class InitResult(NamedTuple):
    """What the initialiser says after an event: ``committed`` with the pose X at ``stamp_ns`` and P, or not yet
    with ``reason``; ``held`` readings in the window, ``scores`` (best, second; inf when there is none) and the
    best mode's ``inliers``."""

    committed: bool
    reason: str
    stamp_ns: Optional[int]
    X: Optional[LieGroup]
    P: Optional[np.ndarray]
    held: int
    scores: tuple
    inliers: int


class _Reading(NamedTuple):
    stamp_ns: int
    id: int
    b: np.ndarray
    q: np.ndarray  # body-frame point
    C: np.ndarray  # its covariance
    y: np.ndarray  # the raw measurement
    R: np.ndarray
    T: Any  # the body pose at the reading, in the odometry frame of the window
    S: np.ndarray  # the odometry's accumulated covariance at the reading


class _Mode(NamedTuple):
    X: LieGroup
    P: np.ndarray
    d2: np.ndarray
    score: float


class GlobalInitialiser:
    """The pose from a window of readings and odometry (module docstring).

    ``model`` is the landmark model of the readings (the filter's, pose only), ``field_set`` its readings' field
    set (how they become points: :func:`registration.point_form`); ``extrinsic`` the sensor pose in the body frame
    (None: the body frame); ``noise`` the odometry convention (``sample`` / ``density``, as the filter's).
    """

    def __init__(self, group: type, landmark_map: Any, model: Any, field_set: str = "cartesian", *,
                 extrinsic: Optional[LieGroup] = None, noise: str = "sample",
                 config: Optional[InitConfig] = None) -> None:
        self.group, self.map, self.model, self.field_set = group, landmark_map, model, field_set
        self.extrinsic, self.noise = extrinsic, noise
        self.config = config or InitConfig()
        check_map_for_auto(landmark_map, group.dim, self.config.min_spread)
        self.dim = group.dim
        self.mdim = getattr(model, "measurement_dim", None) or landmark_map.dim
        self._c = gate_threshold(self.config.gate_probability, self.dim)
        self.unknown_ids = 0
        self.invalid = 0
        self.reset()

    def reset(self) -> None:
        """Forget every held event (the counters stay)."""
        self._t: Optional[int] = None
        self._T = self.group.identity()
        self._S = np.zeros((self.group.DoF, self.group.DoF))
        self._pending: list = []
        self._placed: list[_Reading] = []
        self._new = False
        self.last: Optional[InitResult] = None

    @property
    def held(self) -> int:
        """Readings held (placed in the window or waiting for their odometry)."""
        return len(self._placed) + sum(len(r[1]) for r in self._pending)

    # --- events --------------------------------------------------------------------------------------------------
    def landmarks(self, stamp_ns: int, ids: Any, points: Any, covs: Any) -> None:
        """Hold a reading until the odometry that covers it; unknown ids and invalid readings are counted, skipped."""
        ids_l, ys, Rs = landmark_inputs(ids, points, covs, self.mdim, False)
        keep = []
        for lid, y, R in zip(ids_l, ys, Rs):
            if lid not in self.map:
                self.unknown_ids += 1
            elif R is None or not self.model.valid(y):
                self.invalid += 1
            else:
                keep.append((int(lid), np.asarray(y, dtype=np.float64), np.asarray(R, dtype=np.float64)))
        if not keep:
            return
        if self._t is not None and stamp_ns <= self._t:
            self._place(stamp_ns, keep, self._T, self._S)  # covered already (the filter's rule: at its place)
        else:
            self._pending.append((int(stamp_ns), keep))

    def odometry(self, stamp_ns: int, twist: Any, cov: Any) -> Optional[InitResult]:
        """Compose the odometry, place the readings it covers, and try to register the window when new readings
        were placed (None otherwise)."""
        stamp_ns = int(stamp_ns)
        if self._t is None:  # the first odometry only sets the clock (the robot at rest before it)
            self._t = stamp_ns
            for st, keep in self._pending:
                self._place(st, keep, self._T, self._S)
            self._pending = []
            return self._solve() if self._new else None
        if stamp_ns < self._t:  # the clock went back (a bag loop, a restart): the held window is void
            self.reset()
            return self.odometry(stamp_ns, twist, cov)
        if stamp_ns == self._t:
            return None
        v, Sig = twist_to_tangent(self.group, twist, cov)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(Sig))):
            return None
        interval = (stamp_ns - self._t) * 1e-9
        rest = []
        for st, keep in self._pending:
            if st <= stamp_ns:
                dt = max(0.0, (st - self._t) * 1e-9)
                self._place(st, keep, self._T.rplus(v * dt), self._S + self._W(Sig, dt, interval))
            else:
                rest.append((st, keep))
        self._pending = rest
        self._T = self._T.rplus(v * interval)
        self._S = self._S + self._W(Sig, interval, interval)
        self._t = stamp_ns
        return self._solve() if self._new else None

    def _W(self, Sig: np.ndarray, dt: float, interval: float) -> np.ndarray:
        return Sig * dt * (interval if self.noise == "sample" else 1.0)

    def _place(self, stamp_ns: int, keep: list, T: Any, S: np.ndarray) -> None:
        ys = np.array([k[1] for k in keep])
        Rs = np.array([k[2] for k in keep])
        q, C = point_form(self.field_set, ys, Rs, self.model)
        if self.extrinsic is not None:
            q = self.extrinsic.act(q)
            Rm = self.extrinsic.matrix()[:-1, :-1]
            C = Rm @ C @ Rm.T
        for (lid, y, R), qi, Ci in zip(keep, q, C):
            if np.all(np.isfinite(qi)) and np.all(np.isfinite(Ci)):
                self._placed.append(_Reading(int(stamp_ns), lid, np.asarray(self.map[lid], dtype=np.float64),
                                             qi, Ci, y, R, T, S))
                self._new = True
            else:
                self.invalid += 1

    # --- the registration ----------------------------------------------------------------------------------------
    def _solve(self) -> InitResult:
        self._new = False
        horizon = self._t - int(self.config.window * 1e9)
        self._placed = [r for r in self._placed if r.stamp_ns >= horizon][-self.config.max_readings:]
        rs = self._placed
        G = self.group
        if not rs:
            return self._result(False, "no readings")
        Tinv = self._T.inverse()
        D = Tinv @ G(np.stack([r.T.params for r in rs]))
        # the odometry's uncertainty between each reading and now (summed, not transported: a short window)
        SigD = self._S[None] - np.stack([r.S for r in rs])
        p, Cp = points_in_frame(D, np.stack([r.q for r in rs]), np.stack([r.C for r in rs]), SigD)
        b = np.stack([r.b for r in rs])
        ids = np.array([r.id for r in rs])
        if not self._enough(ids, b):
            return self._result(False, "too few landmarks")
        modes = self._modes(p, Cp, b, ids)
        if not modes:
            return self._result(False, "too few landmarks")
        best = modes[0]
        second = modes[1].score if len(modes) > 1 else math.inf
        scores = (best.score, second)
        inl = best.d2 <= self._c
        n_in = int(np.count_nonzero(inl))
        if not self._enough(ids[inl], b[inl]) or n_in < self.dim + 1:
            return self._result(False, "too few landmarks", scores, n_in)
        if second - best.score < self.config.margin:
            return self._result(False, "ambiguous", scores, n_in)
        from scipy.stats import chi2  # deferred: scipy
        dof = n_in * self.dim - G.DoF
        if (float(best.d2[inl].sum()) > chi2.ppf(self.config.gate_probability, dof)
                or n_in < self.config.min_inlier_fraction * len(rs)):
            return self._result(False, "inconsistent", scores, n_in)
        if not self._tight(best.P):
            return self._result(False, "uncertain", scores, n_in)
        idx = np.flatnonzero(inl)
        X, P, _ = refine_on_model(best.X, self.model, [D[int(i)] for i in idx], b[idx],
                                  np.stack([rs[i].y for i in idx]), np.stack([rs[i].R for i in idx]), SigD[idx])
        if not (np.all(np.isfinite(P)) and self._tight(P)):
            return self._result(False, "uncertain", scores, n_in)
        return self._result(True, "committed", scores, n_in, X, P)

    def _result(self, committed: bool, reason: str, scores: tuple = (math.inf, math.inf), inliers: int = 0,
                X: Any = None, P: Any = None) -> InitResult:
        self.last = InitResult(committed, reason, self._t, X, P, self.held, scores, inliers)
        return self.last

    def _enough(self, ids: np.ndarray, b: np.ndarray) -> bool:
        """≥ 2 (2D) / 3 (3D) distinct landmarks, spread (3D: not collinear)."""
        u, first = np.unique(ids, return_index=True)
        return len(u) >= self.dim and spread(b[first]) >= self.config.min_spread / 2

    def _tight(self, P: np.ndarray) -> bool:
        d = self.dim
        pos = np.linalg.eigvalsh(P[:d, :d])[-1]
        ang = np.linalg.eigvalsh(P[d:, d:])[-1]
        return (math.sqrt(max(pos, 0.0)) <= self.config.max_position_sigma
                and math.sqrt(max(ang, 0.0)) <= self.config.max_angle_sigma)

    def _minimal_sets(self, ids: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Index rows (H, dim) of readings of distinct, spread landmarks: all (up to max_hypotheses), else a
        fixed-seed sample."""
        n, k, cfg = len(ids), self.dim, self.config
        if math.comb(n, k) <= 4 * cfg.max_hypotheses:
            cands = np.array(list(combinations(range(n), k)), dtype=np.int64).reshape(-1, k)
        else:
            rng = np.random.default_rng(0)  # fixed: the same window gives the same answer
            cands = np.sort(rng.integers(0, n, (4 * cfg.max_hypotheses, k)), axis=1)
            cands = cands[np.all(np.diff(cands, axis=1) > 0, axis=1)]  # no reading twice
        ci = ids[cands]
        distinct = ci[:, 0] != ci[:, 1]
        if k == 3:
            distinct &= (ci[:, 0] != ci[:, 2]) & (ci[:, 1] != ci[:, 2])
        cands = cands[distinct]
        if len(cands):
            cands = cands[spread_batch(b[cands]) >= cfg.min_spread / math.sqrt(k)]
        if len(cands) > cfg.max_hypotheses:  # a spread sample of the allowed ones, the same for the same window
            cands = cands[np.linspace(0, len(cands) - 1, cfg.max_hypotheses).astype(np.int64)]
        return cands

    def _modes(self, p: np.ndarray, Cp: np.ndarray, b: np.ndarray, ids: np.ndarray) -> list[_Mode]:
        sets = self._minimal_sets(ids, b)
        if not len(sets):
            return []
        G, c, d = self.group, self._c, self.dim
        W = np.linalg.inv(Cp)
        Rs, ts = kabsch_batch(p[sets], b[sets])
        # e_hi = p_i − R_hᵀ (b_i − t_h), every hypothesis against every reading at once
        e = p[None] - np.einsum("hji,hnj->hni", Rs, b[None] - ts[:, None])
        d2 = np.einsum("hni,nij,hnj->hn", e, W, e)
        score = np.minimum(d2, c).sum(axis=1)
        modes: list[_Mode] = []
        taken = np.zeros(len(sets), dtype=bool)  # hypotheses within reach of a mode found already
        refined = 0
        for h in np.argsort(score, kind="stable"):
            if taken[h]:
                continue
            if refined >= self.config.max_refinements:
                break
            refined += 1
            inl = d2[h] <= c
            if np.count_nonzero(inl) < d:
                inl = np.zeros(len(p), dtype=bool)
                inl[sets[h]] = True
            X, P, dd = gauss_newton(transform_from_rt(G, Rs[h], ts[h]), p[inl], Cp[inl], b[inl], iterations=4)
            dd_all = self._d2(X, p, W, b)
            inl2 = dd_all <= c
            if np.count_nonzero(inl2) >= d and np.any(inl2 != inl):  # re-select the inliers at the refined pose
                X, P, dd = gauss_newton(X, p[inl2], Cp[inl2], b[inl2], iterations=3)
            dd_all = self._d2(X, p, W, b)
            M = X.matrix()
            taken |= self._near(Rs, ts, M[:d, :d], M[:d, d])
            if any(self._same(X, m.X, m.P + P) for m in modes):
                continue
            modes.append(_Mode(X, P, dd_all, float(np.minimum(dd_all, c).sum())))
            if len(modes) >= self.config.max_modes:
                break
        modes.sort(key=lambda m: m.score)
        return modes

    @staticmethod
    def _near(Rs: np.ndarray, ts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Which raw minimal fits (R_h, t_h) are within 0.5 m and 0.2 rad of the pose (R, t): their refinement would
        join its mode."""
        cos = (np.einsum("hij,ij->h", Rs, R) - (R.shape[0] - 2)) / 2  # cos of the relative angle (trace rule)
        return (np.linalg.norm(ts - t, axis=1) < 0.5) & (cos > np.cos(0.2))

    @staticmethod
    def _d2(X: LieGroup, p: np.ndarray, W: np.ndarray, b: np.ndarray) -> np.ndarray:
        M = X.matrix()
        d = M.shape[0] - 1
        e = p - (b - M[:d, d]) @ M[:d, :d]
        return np.einsum("ni,nij,nj->n", e, W, e)

    def _same(self, X: LieGroup, Y: LieGroup, P: np.ndarray) -> bool:
        """Whether X is Y's mode: within the χ²(DoF) 0.999 bound under P (0.5 m / 0.2 rad when P is not finite)."""
        tau = X.rminus(Y)
        d = self.dim
        if not np.all(np.isfinite(P)):
            return bool(np.linalg.norm(tau[:d]) < 0.5 and np.linalg.norm(tau[d:]) < 0.2)
        try:
            m = float(tau @ np.linalg.solve(P, tau))
        except np.linalg.LinAlgError:
            return False
        return m < gate_threshold(0.999, len(tau))
