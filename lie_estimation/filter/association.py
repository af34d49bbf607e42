"""Data association for readings without ids: individual Mahalanobis gating, then joint compatibility branch and
bound (JCBB, Neira & Tardós 2001), and the tentative list that new landmarks must pass before they enter the map.

A reading carries no id when its ``id`` field holds :data:`NO_ID` (2³²−1, the largest UINT32: documented in
``docs/bag_schema.md``; a map may not use that id for a landmark of its own while association is on).

JCBB. Given k readings and c candidate landmarks with the individual squared Mahalanobis distances
d²_ij = ν_ijᵀ S_ij⁻¹ ν_ij (∞ where outside the χ²(m) gate), find the hypothesis (reading i ↦ landmark j or none,
each landmark used at most once) with the most pairings whose *joint* innovation passes the χ²(Σm) gate:
the stacked ν with S = H P Hᵀ + R over all its pairings, so that a set of pairings that are each plausible but
together imply inconsistent pose corrections is rejected (the point of JCBB over nearest neighbour). Ties in the
number of pairings go to the smaller joint d². Depth-first over the readings, fewest candidates first, with the
bound "pairings so far + readings left ≤ best": exact, with a cap on the joint tests (``max_tests``) after which
the best hypothesis found so far is returned.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import numpy as np

from ..lie.base import LieGroup
from .eskf import gate_threshold

__all__ = ["NO_ID", "jcbb", "individual", "associate", "prefer_tentative", "assign_tentative", "fuse_tentative", "CONFIRMATIONS", "TENTATIVE_TIMEOUT", "PROBATION", "confirm_provisional",
           "expired_provisional"]

NO_ID = 2**32 - 1
"""The id of a reading that has none (the largest UINT32)."""

CONFIRMATIONS = 3
"""Sightings (in distinct messages) a tentative landmark needs before it enters the map."""
ONCE_SEEN_TEST = 0.99
"""The level of the likelihood-ratio test a tentative entry seen once must pass to take a landmark's reading
(:func:`prefer_tentative`)."""
TENTATIVE_TIMEOUT = 20
"""Landmark messages after its last sighting at which an unconfirmed tentative landmark is dropped; also the
messages within which a provisional landmark must be seen again (:func:`expired_provisional`)."""


def jcbb(individual: np.ndarray, joint: Callable[[Sequence[tuple[int, int]]], float],
         threshold: Callable[[int], float], max_tests: int = 5000) -> list[int]:
    """The JCBB hypothesis: per reading the index of its landmark, or -1.

    ``individual`` (k, c): individual d² (``inf`` for incompatible pairs); ``joint(pairs)`` the joint d² of a list of
    (reading, landmark) pairs; ``threshold(n)`` the gate of a joint test with ``n`` pairs.
    """
    k, c = individual.shape
    order = sorted(range(k), key=lambda i: int(np.isfinite(individual[i]).sum()))
    options = {i: [int(j) for j in np.argsort(individual[i]) if np.isfinite(individual[i, j])] for i in range(k)}
    best: list = [[], np.inf]
    tests = [0]

    def visit(depth: int, pairs: list, used: set, d2: float) -> None:
        if len(pairs) + (k - depth) < len(best[0]) or (len(pairs) + (k - depth) == len(best[0]) and d2 >= best[1]):
            return
        if depth == k:
            best[0], best[1] = list(pairs), d2
            return
        i = order[depth]
        for j in options[i]:
            if j in used or tests[0] >= max_tests:
                continue
            tests[0] += 1
            cand = pairs + [(i, j)]
            dj = joint(cand)
            if dj <= threshold(len(cand)):
                used.add(j)
                visit(depth + 1, cand, used, dj)
                used.discard(j)
        visit(depth + 1, pairs, used, d2)  # reading i unpaired

    if k and c:
        visit(0, [], set(), 0.0)
    out = [-1] * k
    for i, j in best[0]:
        out[i] = j
    return out



def individual(X: LieGroup, P: np.ndarray, model: Any, ys: np.ndarray, Rs: np.ndarray, positions: np.ndarray,
               columns: np.ndarray, gate_probability: Optional[float],
               extra: Optional[np.ndarray] = None) -> tuple:
    """The individual compatibility of every (reading, landmark) pair: (d² (k, c), ``inf`` outside the χ²(m)
    gate; ln det S (k, c); innovations ν (k, c, m); H_x (c, m, D); H_b (c, m, d)), with S = H P Hᵀ + R over the
    pose and the landmark's block (``columns``, -1 for a fixed one), plus H_b·``extra``[j]·H_bᵀ when given: a
    landmark not in the state whose position has covariance ``extra`` (c, d, d), taken as independent of it."""
    k, c = len(ys), len(positions)
    D = X.DoF
    d = positions.shape[1]
    m = ys.shape[1]
    yp, Hx = model.predict(X, positions)  # batched over the landmarks: (c, m), (c, m, D)
    yp, Hx = np.asarray(yp).reshape(c, m), np.asarray(Hx).reshape(c, m, D)
    R_X = X.rotation.matrix()
    Hb = -Hx[:, :, :d] @ R_X.T  # the landmark Jacobian of every built-in model (lie_estimation.filter.mapping)
    est = columns >= 0
    Pxx = P[:D, :D]
    S0 = Hx @ Pxx @ np.swapaxes(Hx, 1, 2)  # (c, m, m)
    if est.any():
        cols = columns[est][:, None] + np.arange(d)[None]
        Pxb = np.stack([P[:D, cc] for cc in cols])            # (e, D, d)
        Pbb = np.stack([P[np.ix_(cc, cc)] for cc in cols])     # (e, d, d)
        He, Hbe = Hx[est], Hb[est]
        cross = He @ Pxb @ np.swapaxes(Hbe, 1, 2)
        S0[est] += cross + np.swapaxes(cross, 1, 2) + Hbe @ Pbb @ np.swapaxes(Hbe, 1, 2)
    if extra is not None:
        S0 = S0 + Hb @ extra @ np.swapaxes(Hb, 1, 2)
    ind = np.full((k, c), np.inf)
    logdet = np.full((k, c), np.inf)
    gate1 = gate_threshold(gate_probability, m)
    nus = np.empty((k, c, m))
    for i in range(k):
        nu = np.asarray(model.innovation(np.broadcast_to(ys[i], yp.shape), yp), dtype=np.float64).reshape(c, m)
        nus[i] = nu
        S = S0 + Rs[i]
        try:
            d2 = np.einsum("ca,ca->c", nu, np.linalg.solve(S, nu[..., None])[..., 0])
        except np.linalg.LinAlgError:
            continue
        sign, ld = np.linalg.slogdet(S)
        ind[i] = np.where((d2 <= gate1) & (sign > 0), d2, np.inf)
        logdet[i] = np.where(sign > 0, ld, np.inf)
    return ind, logdet, nus, Hx, Hb


def associate(X: LieGroup, P: np.ndarray, model: Any, ys: np.ndarray, Rs: np.ndarray, positions: np.ndarray,
              columns: np.ndarray, gate_probability: Optional[float], tentative: tuple = (),
              last_seen: Optional[np.ndarray] = None) -> list[int]:
    """JCBB of readings ``ys`` (k, m) with noise ``Rs`` (k, m, m) against landmarks ``positions`` (c, d) of a filter
    with pose X and covariance P (pose first): ``columns`` (c,) the column of each landmark's block in P, or -1 for
    a fixed (mapped) landmark. Returns per reading the index of its landmark, or -1. With the ``tentative`` list
    and ``last_seen`` (c,) (the last message in which each landmark was associated, -1 never), a pairing is
    dropped where a tentative entry explains its reading better (:func:`prefer_tentative`)."""
    k, c = len(ys), len(positions)
    if not k or not c:
        return [-1] * k
    D = X.DoF
    d = positions.shape[1]
    m = ys.shape[1]
    ind, logdet, nus, Hx, Hb = individual(X, P, model, ys, Rs, positions, columns, gate_probability)

    def rows(j: int) -> tuple[np.ndarray, np.ndarray]:
        """The candidate's H restricted to the columns it touches, and those columns."""
        if columns[j] < 0:
            return Hx[j], np.arange(D)
        return np.hstack([Hx[j], Hb[j]]), np.concatenate([np.arange(D), columns[j] + np.arange(d)])

    def joint(pairs: list) -> float:
        cols = np.unique(np.concatenate([rows(j)[1] for _, j in pairs]))
        where = {int(col): n for n, col in enumerate(cols)}
        H = np.zeros((m * len(pairs), len(cols)))
        nu = np.empty(m * len(pairs))
        Rb = np.zeros((m * len(pairs),) * 2)
        for n, (i, j) in enumerate(pairs):
            h, cc = rows(j)
            H[n * m:(n + 1) * m, [where[int(x)] for x in cc]] = h
            nu[n * m:(n + 1) * m] = nus[i, j]
            Rb[n * m:(n + 1) * m, n * m:(n + 1) * m] = Rs[i]
        S = H @ P[np.ix_(cols, cols)] @ H.T + Rb
        try:
            return float(nu @ np.linalg.solve(S, nu))
        except np.linalg.LinAlgError:
            return np.inf

    pairing = jcbb(ind, joint, lambda n: gate_threshold(gate_probability, m * n))
    if tentative and last_seen is not None:
        pairing = prefer_tentative(X, model, ys, Rs, pairing, ind + logdet, tentative, last_seen, gate_probability)
    return pairing


def prefer_tentative(X: LieGroup, model: Any, ys: np.ndarray, Rs: np.ndarray, pairing: list, scores: np.ndarray,
                     tentative: tuple, last_seen: np.ndarray, gate_probability: Optional[float]) -> list:
    """The JCBB ``pairing`` less its reading when a tentative entry explains it better than its landmark does,
    where that pairing is the message's only one (alone, it was tested against the pose's prior only).

    ``scores`` (k, c): d² + ln det S of every (reading, landmark) pair, −2 ln of the Gaussian density of the
    innovation up to a constant (``inf`` outside the gate). An entry is scored alike in the measurement space,
    as a point at its position whose covariance C_t already holds the pose's uncertainty at its sightings:
    S_t = H_b C_t H_bᵀ + R (the pose error then and now being mostly one error, it is counted once). A reading
    leaves its landmark j for the tentative list when an entry scores lower (an entry seen once by more than
    the χ²(1) quantile at :data:`ONCE_SEEN_TEST`: a likelihood-ratio test, for such an entry is most often a
    stray reading or clutter) and was first seen *after* j's last reading (``last_seen``) but within
    :data:`TENTATIVE_TIMEOUT` messages of it. A landmark and an entry seen in turn at one place are one object
    (the reading stays with j); a landmark seen long before is being revisited (a loop closure, JCBB's to
    judge); a landmark that went out of view just as new readings appeared beside it is only one of the
    candidates. Where landmarks stand closer than the pose's uncertainty (a grid seen after a turn), the first
    readings of a neighbour would otherwise be taken for the landmark just left, with a large correction of the
    pose. With other pairings in the message the joint test has judged this one against them, and it stands."""
    paired = [i for i, j in enumerate(pairing) if j >= 0]
    if len(paired) != 1:  # with other pairings, JCBB's joint test has checked it against them: it stands
        return pairing
    D = X.DoF
    pos = np.array([e[0] for e in tentative], dtype=np.float64)
    cov = np.array([e[1] for e in tentative], dtype=np.float64)
    first = np.array([e[4][0][0] for e in tentative], dtype=np.int64)
    d2, logdet, *_ = individual(X, np.zeros((D, D)), model, ys[paired], Rs[paired], pos,
                                np.full(len(pos), -1, dtype=np.int64), gate_probability, extra=cov)
    # an entry seen once is most often a stray reading or clutter: it must win a likelihood-ratio test at 1 %
    # (−2 ln LR above the χ²(1) quantile); one seen twice or more competes on the likelihood alone
    once = np.array([e[2] < 2 for e in tentative])
    rival = d2 + logdet + np.where(once, gate_threshold(ONCE_SEEN_TEST, 1), 0.0)
    out = list(pairing)
    for n, i in enumerate(paired):
        j = pairing[i]
        gap = first - last_seen[j]
        fresh = (gap > 0) & (gap <= TENTATIVE_TIMEOUT) & (last_seen[j] >= 0)
        if fresh.any() and float(rival[n, fresh].min()) < float(scores[i, j]):
            out[i] = -1
    return out


def assign_tentative(tentative: tuple, message: int, points: list, probability: Optional[float] = 0.99) -> list:
    """Per unassociated reading's world point (b, C) of one ``message``, the index of the tentative entry it
    joins, or -1 (it starts one): the assignment of least total d² over the pairs within the χ²(d) gate, each entry
    at most once and none already seen in this message. Jointly, not reading by reading: where landmarks stand
    closer than the readings' uncertainty, the first reading's nearest entry can be the second one's own."""
    from scipy.optimize import linear_sum_assignment  # deferred: scipy

    out = [-1] * len(points)
    if not points or not tentative:
        return out
    gate = gate_threshold(probability, len(points[0][0]))
    D = np.full((len(points), len(tentative)), np.inf)
    for t, (pos, cov, _, last, _) in enumerate(tentative):
        if last == message:
            continue
        for i, (b, C) in enumerate(points):
            diff = b - pos
            try:
                d2 = float(diff @ np.linalg.solve(cov + C, diff))
            except np.linalg.LinAlgError:
                continue
            if d2 <= gate:
                D[i, t] = d2
    ok = np.isfinite(D)
    if ok.any():
        rows, cols = linear_sum_assignment(np.where(ok, D, 1e6 + 10.0 * D[ok].max()))
        for r, c in zip(rows.tolist(), cols.tolist()):
            if ok[r, c]:
                out[r] = c
    return out


def fuse_tentative(tentative: tuple, message: int, points: list, wheres: list, assigned: list) -> tuple:
    """The tentative list after one message: each point (b, C) fused (information-weighted) into the entry
    :func:`assign_tentative` gave it, or a new entry. Entries are (position, covariance, sightings, last message,
    where) with ``where`` the (message, index) of each sighting. Returns (new list, per point the entry that
    reached :data:`CONFIRMATIONS` with it — removed from the list — or None)."""
    by_entry = {t: i for i, t in enumerate(assigned) if t >= 0}
    confirmed: list = [None] * len(points)
    kept = []
    for t, (pos, cov, hits, last, seen) in enumerate(tentative):
        i = by_entry.get(t)
        if i is None:
            kept.append(tentative[t])
            continue
        b, C = points[i]
        K = cov @ np.linalg.inv(cov + C)
        entry = (pos + K @ (b - pos), cov - K @ cov, hits + 1, message, seen + (wheres[i],))
        if entry[2] >= CONFIRMATIONS:
            confirmed[i] = entry
        else:
            kept.append(entry)
    kept += [(b, C, 1, message, (wheres[i],)) for i, ((b, C), t) in enumerate(zip(points, assigned)) if t < 0]
    return tuple(kept), confirmed


def drop_stale(tentative: tuple, message: int) -> tuple[tuple, int]:
    """The entries seen within :data:`TENTATIVE_TIMEOUT` messages, and how many were dropped."""
    kept = tuple(e for e in tentative if message - e[3] <= TENTATIVE_TIMEOUT)
    return kept, len(tentative) - len(kept)


# A promoted landmark is *provisional* until it is associated again in PROBATION later messages. Clutter points
# that happen to fall within one gate pass the tentative list (once in ten 30-s runs at 5 % clutter, for three
# sightings), but clutter does not come back where it was: the landmark it made is not seen again, whereas a real
# one stays in view for the messages after its promotion. A provisional landmark not seen for TENTATIVE_TIMEOUT
# messages is removed from the state: marginalised out (its rows and columns of P deleted, exact for a Gaussian),
# so what its readings did to the pose stays and nothing else moves.
PROBATION = 1
"""Later messages in which a promoted landmark must be associated again to stay in the state."""


def confirm_provisional(provisional: tuple, seen: set, message: int) -> tuple:
    """The provisional entries ((id, last message seen, sightings since promotion, promotion message), ...) after
    ``message``, whose updated ids are ``seen``: those seen count a sighting when it is after their promotion
    (the sightings that promoted it do not count), those with PROBATION sightings leave."""
    out = []
    for lid, last, hits, promoted in provisional:
        if lid in seen and message > last:
            last, hits = message, hits + (message > promoted)
        if hits < PROBATION:
            out.append((lid, last, hits, promoted))
    return tuple(out)


def expired_provisional(provisional: tuple, message: int) -> tuple[tuple, list]:
    """(the provisional entries still in time, the ids of those not seen for more than TENTATIVE_TIMEOUT
    messages, counted from their promotion at the earliest)."""
    def late(e: tuple) -> bool:
        return message - max(e[1], e[3]) > TENTATIVE_TIMEOUT

    return tuple(e for e in provisional if not late(e)), [e[0] for e in provisional if late(e)]
