"""Live mapping: an ESKF whose state grows with the landmarks it meets (EKF-SLAM on the composite manifold
⟨X, b_1, ..., b_N⟩ = G × R^{d·N}, paper section IV, eqs. 84-91; landmarks as in V-D).

State and covariance. The state is the pose X ∈ G (SE2 or SE3) and the landmark positions b_k ∈ R^d in the map
frame; ⊕ acts block-wise (X ⊕ δx on the pose, b + δb on each landmark: the Bundle's ⊕), and P is the covariance of
the composite local error (δx, δb_1, ..., δb_N). :attr:`MappingFilter.state` gives it as a
:class:`~lie_estimation.lie.bundle.Bundle` element ``Bundle(X, Rn(b_1..b_N))``.

* **Prediction** moves the pose only: X ← X ⊕ u, P_xx ← F P_xx Fᵀ + G W Gᵀ, P_xb ← F P_xb (F = Ad⁻¹_{Exp(u)},
  G = Jr(u), eqs. 99-100). P_xb is not multiplied out at every step: the filter keeps the product F_acc of the
  F's since the last correction and applies it there (P_xb = F_acc P_xb⁰), so a prediction costs O(DoF³) whatever
  the number of landmarks.
* **Correction** with a reading of landmark k in the state: y = h(X, b_k) + n with the landmark model's ŷ and pose
  Jacobian H_x. Every built-in model (Cartesian, polar, stereo) measures a function of q = (X·S)⁻¹·b, so the
  landmark Jacobian follows from the pose one: a right perturbation ρ of X's translation moves q by −Sᵣᵀρ, one of
  b by R_Yᵀ δb, hence H_b = ∂y/∂b = −H_x[:, :d]·R_Xᵀ (no per-model code). The update is the Kalman update on the
  sparse H = [H_x, 0.., H_b, 0..]: P Hᵀ from 2 column blocks, Z = H P Hᵀ + R, gate d² = zᵀZ⁻¹z, δ = P Hᵀ Z⁻¹ z,
  P ← P − (PHᵀ) Z⁻¹ (PHᵀ)ᵀ, symmetrised (the Joseph form would cost O(n³) at n = DoF + d·N). Cost per reading
  O(n²·m), n = DoF + d·N: ~(d·N)² multiply-adds, the figure ``bench/bench_mapping.py`` measures.
* **Known landmarks** (ids of the map given to the filter) stay fixed: their readings update the pose (and, through
  P_xb, the landmarks correlated with it) with H_b = 0, as the plain ESKF would.
* **Augmentation** (an id neither in the map nor in the state): the landmark's position from the reading by the
  inverse observation, b = (X·S)·q(y) (Cartesian: q = y; polar: the polar inverse; stereo: the triangulated point),
  refined by Gauss-Newton on y = h(X, b), and its covariance from the inverse observation Jacobians:
  G_y = (H_bᵀR⁻¹H_b)⁻¹H_bᵀR⁻¹ (H_b⁻¹ when y has d numbers), G_x = −G_y H_x, P_bb = G_x P_xx G_xᵀ + G_y R G_yᵀ,
  P_bx = G_x P_xx, P_b,others = G_x P_x,others. The reading that creates a landmark is used for that only.
* **Bounds.** At ``max_landmarks`` landmarks in the state, readings of new ids are refused and counted
  (``map_full``); the filter keeps localising on the landmarks it has. A new landmark within ``min_separation``
  of a landmark of another id is added but counted (``too_close``): two ids for one object, or a mislabelled
  reading, is for the user to see, never merged silently.

The class has the interface the :class:`~lie_estimation.filter.timeline.Timeline` needs of an ESKF (``dof``,
``group``, ``stats``, ``landmark_model``, ``predict_twist``, ``correct_landmarks``, ``save_state``,
``restore_state``, ``state_estimate``); a snapshot's estimate is the pose and its marginal P_xx, so replay's
trajectory and NEES are those of the pose.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional

import numpy as np

from ..lie.base import LieGroup
from ..lie.bundle import Bundle
from ..lie.rn import Rn
from ..sensors.base import LandmarkModel
from ..sensors.cartesian import CartesianLandmarkModel
from ..io.map_estimates import estimated_map_text
from .association import (NO_ID, assign_tentative, associate, confirm_provisional, drop_stale, expired_provisional,
                          fuse_tentative)
from .eskf import Correction, FilterStats, gate_threshold, measurement_dim
from .inverse_observation import initial_landmark, landmark_jacobian, tentative_point
from .linalg import inverse_pd, landmark_inputs
from .process import BodyTwistModel, ProcessModel

__all__ = ["MappingFilter", "MappingState", "MAPPING_COUNTERS", "AUTO_ID_START", "landmark_jacobian",
           "mapping_filter", "map_text"]

MAPPING_COUNTERS = ("added", "map_full", "too_close", "init_failed", "associated", "tentative", "promoted",
                    "tentative_dropped", "pruned")
"""Counters of the mapping: landmarks added to the state, new ids refused at ``max_landmarks``, new landmarks
closer than ``min_separation`` to another, readings from which no landmark could be initialised; for id-less
readings (:mod:`lie_estimation.filter.association`): associated by JCBB, left to the tentative list, tentative
landmarks promoted to the map (with a new id from :data:`AUTO_ID_START`), tentative ones dropped unconfirmed,
promoted ones removed again because they were never seen after their promotion (clutter)."""
AUTO_ID_START = 1_000_000_000
"""The first id given to a landmark found among id-less readings (above every map id in use: max + 1)."""



class MappingState(NamedTuple):
    """An immutable snapshot (``stats`` is the FilterStats tuple, as in :class:`~lie_estimation.filter.eskf.
    FilterState`, so the Timeline's rewinds work on it)."""

    x: Any
    pxx: np.ndarray
    facc: Optional[np.ndarray]
    p: np.ndarray
    """The full covariance, its pose rows and columns as of the last correction (current: ``pxx``, and
    ``facc`` @ p[:DoF, DoF:] for the pose-landmark block)."""
    b: np.ndarray
    ids: tuple
    stats: tuple
    counts: tuple
    readings: tuple = ()
    """Per estimated landmark, the readings it rests on (the one that created it and the accepted updates)."""
    tentative: tuple = ()
    """Unconfirmed landmarks from id-less readings: (position, covariance, sightings, last message)."""
    messages: int = 0
    """Landmark messages processed (the tentative list's clock)."""
    seen: Optional[dict] = None
    """{id: the last landmark message with a reading of it (accepted, gated or creating it)}; a new dict per
    message, never changed in place (snapshots share it)."""
    provisional: tuple = ()
    """Promoted landmarks on probation: (id, last message seen, sightings since promotion, promotion message)
    (:func:`~.association.confirm_provisional`)."""



def _cholesky(A: np.ndarray) -> Optional[np.ndarray]:
    try:
        return np.linalg.cholesky(0.5 * (A + A.T))
    except np.linalg.LinAlgError:
        return None



class MappingFilter:
    """The EKF-SLAM filter of the module docstring: pose X0 with covariance P0, the fixed landmarks of
    ``landmark_map`` (may be empty), up to ``max_landmarks`` estimated ones."""

    def __init__(self, X0: LieGroup, P0: Any, *, gate_probability: Optional[float] = 0.999,
                 process_model: Optional[ProcessModel] = None, landmark_model: Optional[LandmarkModel] = None,
                 max_landmarks: int = 500, min_separation: float = 0.0, dim: Optional[int] = None) -> None:
        if not isinstance(X0, LieGroup) or X0.shape != () or isinstance(X0, Bundle):
            raise TypeError("live mapping needs a plain pose state (SE2 or SE3), not a Bundle")
        self.group: type = type(X0)
        self.dof: int = X0.DoF
        self.dim: int = X0.dim if dim is None else int(dim)
        self.gate_probability = gate_probability
        self.process_model = process_model if process_model is not None else BodyTwistModel()
        self.landmark_model = CartesianLandmarkModel() if landmark_model is None else landmark_model
        if int(max_landmarks) < 0:
            raise ValueError(f"max_landmarks must be >= 0, got {max_landmarks}")
        self.max_landmarks = int(max_landmarks)
        self.min_separation = float(min_separation)
        self.stats = FilterStats()
        self._counts = [0] * len(MAPPING_COUNTERS)
        P0 = np.array(P0, dtype=np.float64)
        if P0.shape != (self.dof, self.dof):
            raise ValueError(f"P0 must be ({self.dof}, {self.dof})")
        d = self.dim
        P0 = 0.5 * (P0 + P0.T)
        self._s = MappingState(X0, P0, None, P0.copy(), np.zeros((0, d)), (), self.stats.as_tuple(),
                               tuple(self._counts))
        self._index: dict = {}
        # Not state (a rewind keeps them): ids are never given twice, not even a removed landmark's; the message
        # at which each automatic id was promoted; and the relabelling requests of the last message, which a
        # Timeline takes (Timeline._relabel) to apply a promoted landmark's earlier sightings as its readings.
        self._promoted: dict = {}
        self.relabels: list = []

    # --- state ---------------------------------------------------------------------------------------------------
    @property
    def X(self) -> LieGroup:
        """The pose estimate."""
        return self._s.x

    @property
    def P(self) -> np.ndarray:
        """The pose covariance P_xx (the marginal of the pose)."""
        return self._s.pxx

    @property
    def landmark_ids(self) -> tuple:
        """The ids of the estimated landmarks, in state order."""
        return self._s.ids

    @property
    def landmark_readings(self) -> tuple:
        """Per estimated landmark, the readings it rests on."""
        return self._s.readings

    @property
    def landmarks(self) -> np.ndarray:
        """Positions (N, d) of the estimated landmarks, in the order of :attr:`landmark_ids`."""
        return self._s.b

    def landmark_covariances(self) -> np.ndarray:
        """Marginal covariances (N, d, d) of the estimated landmarks."""
        d, n = self.dim, len(self._s.ids)
        B = self._s.p[self.dof:, self.dof:].reshape(n, d, n, d)
        return np.ascontiguousarray(B[np.arange(n), :, np.arange(n), :])

    @property
    def counts(self) -> dict:
        """The mapping counters (:data:`MAPPING_COUNTERS`) by name."""
        return dict(zip(MAPPING_COUNTERS, self._counts))

    @property
    def state(self) -> Bundle:
        """The whole state as a composite element ⟨X, b_1..b_N⟩ (pose, Rn of the stacked positions)."""
        return Bundle(self._s.x, Rn(self._s.b.reshape(-1)))

    def full_covariance(self) -> np.ndarray:
        """The covariance (DoF + d·N)² of the composite error (δx, δb_1, ..., δb_N)."""
        return self._full(self._s)

    def _full(self, s: MappingState) -> np.ndarray:
        """A new array: the full covariance with the pose block and the pose-landmark block brought up to date."""
        D = self.dof
        P = s.p.copy()
        P[:D, :D] = s.pxx
        if s.facc is not None:
            P[:D, D:] = s.facc @ s.p[:D, D:]
            P[D:, :D] = P[:D, D:].T
        return P

    def save_state(self) -> MappingState:
        return self._s._replace(stats=self.stats.as_tuple(), counts=tuple(self._counts))

    def state_estimate(self, state: MappingState) -> tuple[LieGroup, np.ndarray]:
        """The pose and its covariance held by a snapshot."""
        return state.x, state.pxx

    def restore_state(self, state: MappingState) -> None:
        self._s = state
        self.stats.load(state.stats)
        self._counts = list(state.counts)
        self._index = {j: i for i, j in enumerate(state.ids)}

    # --- prediction ----------------------------------------------------------------------------------------------
    def predict(self, u: Any, W: Any, *, du_dx: Any = None) -> bool:
        """X ← X ⊕ u; P_xx ← F P_xx Fᵀ + G W Gᵀ, F_acc ← F F_acc (module docstring)."""
        u = np.asarray(u, dtype=np.float64)
        W = np.asarray(W, dtype=np.float64)
        if not (np.isfinite(u).all() and np.isfinite(W).all()):
            self.stats.invalid_predictions += 1
            return False
        s = self._s
        Xn, F, G = s.x.rplus(u, jacobians=True)
        if du_dx is not None:
            F = F + G @ np.asarray(du_dx, dtype=np.float64)
        pxx = F @ s.pxx @ F.T + G @ W @ G.T
        facc = F if s.facc is None else F @ s.facc
        self._s = s._replace(x=Xn, pxx=0.5 * (pxx + pxx.T), facc=facc if s.ids else None)
        self.stats.predictions += 1
        return True

    def predict_twist(self, twist: Any, cov: Any, dt: float, *, noise: str = "density",
                      interval: Optional[float] = None) -> bool:
        """Predict with a body twist held for ``dt`` seconds (as :meth:`ESKF.predict_twist`)."""
        inc = self.process_model.increment(self.X, twist, cov, float(dt), noise=noise, interval=interval)
        return self.predict(inc.u, inc.W, du_dx=inc.du_dx)

    # --- correction ----------------------------------------------------------------------------------------------
    def correct_landmarks(self, ids: Any, points: Any, covs: Any, landmark_map: Any, *,
                          model: Optional[LandmarkModel] = None) -> list[Correction]:
        """One reading: each landmark in turn updates (a known or an estimated one) or is added (a new id)."""
        model = self.landmark_model if model is None else model
        dim = measurement_dim(model, landmark_map)
        ids_l, pts_l, covs_l = landmark_inputs(ids, points, covs, dim, False)
        self.relabels.clear()
        self._s, pruned = _expire(self._s, self.dof, self.dim)
        if pruned:  # the order of the others is kept, their indices are not
            self._index, self._counts[8] = {j: i for i, j in enumerate(self._s.ids)}, self._counts[8] + pruned
        out: list = []
        idless = []
        for lid, y, R in zip(ids_l, pts_l, covs_l):
            if R is None or not model.valid(y):
                self.stats.invalid += 1
                out.append(Correction(False, "invalid", math.nan, dim, lid))
                continue
            y = np.array(y, dtype=np.float64)
            known = landmark_map.get(lid) if landmark_map is not None else None
            if lid == NO_ID:
                idless.append((len(out), y, R))
                out.append(None)
            elif known is not None:
                out.append(self._update(model, y, R, lid, np.array(known), None))
            elif lid in self._index:
                out.append(self._update(model, y, R, lid, self._s.b[self._index[lid]], self._index[lid]))
            else:
                out.append(self._augment(model, y, R, lid, landmark_map))
                if lid in self._promoted and out[-1].reason == "added":  # a promoted one's first sighting, again
                    self._probation(lid, self._promoted[lid])
        if idless:
            # a landmark shows once in a message: one with an id'd reading here (a promoted one's relabelled
            taken = {j for j in ids_l if j != NO_ID}  # first sighting too) is no candidate for the others
            for (n, _, _), c in zip(idless, self._idless(model, idless, landmark_map, taken)):
                out[n] = c
        seen, m = {c.id for c in out if c.reason in ("accepted", "gated")}, self._s.messages
        last = {**(self._s.seen or {}), **{j: m for j in seen | {c.id for c in out if c.reason == "added"}}}
        self._s = self._s._replace(messages=m + 1, provisional=confirm_provisional(self._s.provisional, seen, m),
                                   seen=last)
        return out

    @property
    def message_index(self) -> int:
        """Landmark messages processed so far: the index the next one gets (its sightings' ``relabels``)."""
        return self._s.messages

    def _idless(self, model: Any, readings: list, landmark_map: Any, taken: set = frozenset()) -> list[Correction]:
        """JCBB of the id-less readings against every landmark, updates with the pairings, the tentative list for
        the rest (:mod:`lie_estimation.filter.association`)."""
        s = self._s
        tentative, dropped = drop_stale(s.tentative, s.messages)
        self._counts[7] += dropped
        self._s = s = s._replace(tentative=tentative)
        cand, pos, cols, last = _candidates(s, landmark_map, taken, self.dof, self.dim)
        ys, Rs = np.array([y for _, y, _ in readings]), np.array([R for _, _, R in readings])
        pairing = associate(s.x, self._full(s), model, ys, Rs, pos, cols, self.gate_probability, s.tentative, last)
        out: list = [None] * len(readings)
        for i, ((_, y, R), a) in enumerate(zip(readings, pairing)):
            if a >= 0:
                lid = cand[a]
                self._counts[4] += 1
                k = self._index.get(lid)
                b = np.array(landmark_map[lid]) if k is None else self._s.b[k]
                out[i] = self._update(model, y, R, lid, b, k)
        loose = [i for i, a in enumerate(pairing) if a < 0]  # into the tentative list, jointly (association.py)
        pts = [tentative_point(model, readings[i][1], readings[i][2], self._s.x, self._s.pxx, self.dim)
               for i in loose]
        for i in (i for i, p in zip(loose, pts) if p is None):
            self._counts[3] += 1
            out[i] = Correction(False, "invalid", math.nan, len(readings[i][1]), NO_ID)
        loose, pts = [i for i, p in zip(loose, pts) if p is not None], [p for p in pts if p is not None]
        m = self._s.messages
        tentative, confirmed = fuse_tentative(self._s.tentative, m, pts, [(m, readings[i][0]) for i in loose],
                                              assign_tentative(self._s.tentative, m, pts))
        self._s = self._s._replace(tentative=tentative)
        for i, entry in zip(loose, confirmed):
            out[i] = self._promote(model, readings[i][1], readings[i][2], landmark_map, cand + sorted(taken), entry)
        return out

    def _promote(self, model: Any, y: np.ndarray, R: np.ndarray, landmark_map: Any, ids: list,
                 entry: Optional[tuple]) -> Correction:
        """A reading left in the tentative list (``entry`` None), or the one that confirmed ``entry``: the new
        landmark from it, created again at its first sighting by the Timeline (``relabels``)."""
        if entry is None:
            self._counts[5] += 1
            return Correction(False, "tentative", math.nan, len(y), NO_ID)
        lid = max([AUTO_ID_START - 1, *self._promoted] + ids + list(self._s.ids)) + 1
        c = self._augment(model, y, R, lid, landmark_map)
        if c.reason == "added":
            self._promoted[lid] = self._s.messages
            self._probation(lid, self._s.messages)
            self.relabels.append((lid, entry[4][:1]))  # its first sighting: the later ones go to JCBB again
        return c

    def _probation(self, lid: int, promoted: int) -> None:
        self._counts[6] += 1
        self._s = self._s._replace(provisional=self._s.provisional + ((lid, self._s.messages, 0, promoted),))

    def _update(self, model: Any, y: np.ndarray, R: np.ndarray, lid: int, b: np.ndarray,
                k: Optional[int]) -> Correction:
        s = self._s
        D, d = self.dof, self.dim
        m = y.shape[0]
        y_pred, Hx = model.predict(s.x, b)
        z = model.innovation(y, y_pred)
        P = self._full(s)
        PHt = P[:, :D] @ Hx.T
        Hb = None
        if k is not None:
            Hb = landmark_jacobian(s.x, Hx)
            c = D + d * k
            PHt = PHt + P[:, c:c + d] @ Hb.T
        Z = Hx @ PHt[:D] + R + (Hb @ PHt[c:c + d] if Hb is not None else 0.0)
        Zi = inverse_pd(0.5 * (Z + Z.T))
        if Zi is None or not np.isfinite(z).all():
            self.stats.invalid += 1
            return Correction(False, "invalid", math.nan, m, lid)
        Ziz = Zi @ z
        d2 = float(z @ Ziz)
        if d2 > gate_threshold(self.gate_probability, m):
            self.stats.gated += 1
            return Correction(False, "gated", d2, m, lid)
        dx = PHt @ Ziz
        C = _cholesky(Zi)
        if C is None:
            self.stats.invalid += 1
            return Correction(False, "invalid", d2, m, lid)
        Wk = PHt @ C
        P -= Wk @ Wk.T  # P − PHᵀ Z⁻¹ H P, in place on the fresh copy; W·Wᵀ keeps it exactly symmetric
        if not (np.isfinite(dx).all() and np.isfinite(P).all()):
            self.stats.invalid += 1
            return Correction(False, "invalid", d2, m, lid)
        self._s = s._replace(x=s.x.rplus(dx[:D]), b=s.b + dx[D:].reshape(-1, d), pxx=P[:D, :D].copy(), facc=None,
                             p=P)
        if k is not None:
            self._s = self._s._replace(readings=self._s.readings[:k] + (self._s.readings[k] + 1,)
                                       + self._s.readings[k + 1:])
        self.stats.accepted += 1
        return Correction(True, "accepted", d2, m, lid)

    def _augment(self, model: Any, y: np.ndarray, R: np.ndarray, lid: int, landmark_map: Any) -> Correction:
        m = y.shape[0]
        if len(self._s.ids) >= self.max_landmarks:
            self._counts[1] += 1
            return Correction(False, "map_full", math.nan, m, lid)
        s = self._s
        init = initial_landmark(model, y, R, s.x, self.dim)
        A = None if init is None else inverse_pd(init[2].T @ init[3] @ init[2])
        if A is None:
            self._counts[3] += 1
            self.stats.invalid += 1
            return Correction(False, "invalid", math.nan, m, lid)
        b, Hx, Hb, Ri = init
        Gy = A @ Hb.T @ Ri
        Gx = -Gy @ Hx
        pbb_new = Gx @ s.pxx @ Gx.T + Gy @ R @ Gy.T
        P = self._full(s)
        n0 = P.shape[0]
        Pn = np.empty((n0 + self.dim, n0 + self.dim))
        Pn[:n0, :n0] = P
        Pn[n0:, :n0] = Gx @ P[:self.dof, :]  # [P_bx, P_b,others] = G_x [P_xx, P_x,others]
        Pn[:n0, n0:] = Pn[n0:, :n0].T
        Pn[n0:, n0:] = 0.5 * (pbb_new + pbb_new.T)
        if self.min_separation > 0 and _too_close(b, self._s.b, landmark_map, self.min_separation):
            self._counts[2] += 1
        n = len(s.ids)
        self._s = s._replace(b=np.vstack([s.b, b[None]]), ids=s.ids + (lid,), readings=s.readings + (1,), p=Pn,
                             facc=None)
        self._index[lid] = n
        self._counts[0] += 1
        return Correction(False, "added", math.nan, m, lid)




def _candidates(s: MappingState, landmark_map: Any, taken: set, D: int, d: int) -> tuple:
    """The landmarks an id-less reading may be paired with (the map's and the estimated ones, less ``taken``):
    (ids, positions (c, d), columns of their blocks in P (-1 fixed), the last message each was seen in (-1 never)),
    the last for :func:`~.association.prefer_tentative` (an entry may take a landmark's reading only if it was
    first seen after that landmark)."""
    fixed = [] if landmark_map is None else [j for j in landmark_map.ids.tolist() if j != NO_ID and j not in taken]
    mine = [k for k, j in enumerate(s.ids) if j not in taken]
    ids = fixed + [s.ids[k] for k in mine]
    pos = np.array([landmark_map[j] for j in fixed] + [s.b[k] for k in mine], dtype=np.float64).reshape(len(ids), d)
    cols = np.array([-1] * len(fixed) + [D + d * k for k in mine], dtype=np.int64)
    last = s.seen or {}
    return ids, pos, cols, np.array([last.get(j, -1) for j in ids], dtype=np.int64)


def _expire(s: MappingState, D: int, d: int) -> tuple[MappingState, int]:
    """The state less its provisional landmarks not seen for too long (:func:`~.association.expired_provisional`),
    and how many they were."""
    provisional, expired = expired_provisional(s.provisional, s.messages)
    s = s._replace(provisional=provisional)
    return (_without(s, expired, D, d) if expired else s), len(expired)


def _without(s: MappingState, ids: list, D: int, d: int) -> MappingState:
    """The state less the estimated landmarks ``ids``: their rows and columns of P deleted (marginalised out)."""
    gone = {s.ids.index(j) for j in ids}
    keep = [k for k in range(len(s.ids)) if k not in gone]
    cols = np.concatenate([np.arange(D)] + [D + d * k + np.arange(d) for k in keep]).astype(np.int64)
    return s._replace(p=s.p[np.ix_(cols, cols)], b=s.b[keep].reshape(-1, d), ids=tuple(s.ids[k] for k in keep),
                      readings=tuple(s.readings[k] for k in keep))


def _too_close(b: np.ndarray, estimated: np.ndarray, landmark_map: Any, distance: float) -> bool:
    """Whether ``b`` lies within ``distance`` of an estimated or a mapped landmark."""
    others = [estimated]
    if landmark_map is not None and len(landmark_map):
        others.append(np.asarray(landmark_map.positions))
    pts = np.vstack(others)
    return bool(len(pts)) and float(np.min(np.linalg.norm(pts - b, axis=1))) < distance


def map_text(f: MappingFilter, landmark_map: Any = None, header: str = "") -> str:
    """The map file (:mod:`lie_estimation.io.map_estimates`) of a mapping filter: the fixed landmarks of
    ``landmark_map`` (without covariance) and the estimated ones (with their marginal covariance and readings),
    sorted by id."""
    fixed = {} if landmark_map is None else {int(j): landmark_map[int(j)] for j in landmark_map}
    est = dict(zip(f.landmark_ids, f.landmarks))
    every = {**fixed, **est}
    ids = sorted(every)
    pos = np.array([every[j] for j in ids], dtype=np.float64).reshape(len(ids), f.dim)
    covs = dict(zip(f.landmark_ids, f.landmark_covariances()))
    frame = landmark_map.frame_id if landmark_map is not None else "map"
    return estimated_map_text(frame, ids, pos, covs, dict(zip(f.landmark_ids, f.landmark_readings)), header)


def mapping_filter(params: Any, X0: LieGroup, P0: Any, landmark_model: Any, landmark_map: Any) -> MappingFilter:
    """The live-mapping filter of the parameters (``mapping``, ``max_landmarks``, ``mapping_min_separation``,
    ``gate_probability``); the self-calibration, twist-bias and sensor-pose states are not combined with it."""
    if getattr(params, "calibrated", False) or params.twist_bias_sigma is not None or \
            params.sensor_pose_sigma is not None or getattr(params, "imu_model", None) is not None:
        raise ValueError("mapping: true cannot be combined with the self-calibration, twist_bias_sigma, "
                         "sensor_pose_sigma or imu_model keys (the mapping state is the pose and the landmarks)")
    dim = landmark_map.dim if landmark_map is not None else X0.dim
    return MappingFilter(X0, P0, gate_probability=params.gate_probability, landmark_model=landmark_model,
                         max_landmarks=params.max_landmarks, min_separation=params.mapping_min_separation, dim=dim)
