"""Initial values for a pose graph: the file's, odometry (a spanning tree), or LAGO (rotations first).

* ``odometry``: compose the measurements along a spanning tree rooted at the first vertex that prefers edges
  between consecutive vertices (the odometry chain), so loop closures do not enter.
* ``lago``: Carlone et al.'s linear approximation. Rotations are estimated alone — in 2D as angles, with each
  edge's 2π ambiguity resolved against the tree, by weighted linear least squares; in 3D by the chordal
  relaxation R_j ≈ R_i·Z_ij on the 9 matrix entries, projected back onto SO(3). Then, with rotations fixed,
  positions solve the linear problem t_j − t_i = R_i·Δt_ij weighted by the rotated translation information.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..lie.so3 import SO3
from .g2o import PoseGraph

__all__ = ["initialize", "odometry_init", "lago_init", "INIT_METHODS"]

INIT_METHODS = ("file", "odometry", "lago")


def _tree(pg: PoseGraph, root: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BFS order, parent of each vertex and the edge (signed: +k forward, -k-1 backward) linking it to its parent."""
    n = len(pg)
    E = pg.edges
    consecutive = np.abs(E[:, 0] - E[:, 1]) == 1
    # minimum_spanning_tree ignores zero weights: odometry edges weigh 1, the others 2
    w = np.where(consecutive, 1.0, 2.0)
    W = sp.coo_matrix((w, (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    W = W.maximum(W.T)
    T = csgraph.minimum_spanning_tree(W)
    order, parent = csgraph.breadth_first_order(T, root, directed=False, return_predecessors=True)
    if len(order) != n:
        raise ValueError(f"the pose graph is not connected: {n - len(order)} vertices unreachable from the first")
    lookup = {}
    for k, (i, j) in enumerate(E):
        lookup.setdefault((int(i), int(j)), k)
    link = np.zeros(n, dtype=np.int64)
    for v in order[1:]:
        p = int(parent[v])
        k = lookup.get((p, int(v)))
        link[v] = k if k is not None else -lookup[(int(v), p)] - 1
    return order, parent, link


def _root(pg: PoseGraph) -> object:
    """The first vertex's pose: the file's, or the identity when the file has no VERTEX lines."""
    return pg.poses[0] if pg.has_vertices else pg.group.identity()


def odometry_init(pg: PoseGraph) -> object:
    """Poses composed along the odometry-preferring spanning tree, the first vertex kept where the file has it
    (at the identity when the file has no VERTEX lines)."""
    order, parent, link = _tree(pg)
    G = pg.group
    Z = pg.measurements
    Zi = Z.inverse()
    out = np.zeros((len(pg), G._nparams))
    out[order[0]] = _root(pg).params
    zp, zip_ = Z.params, Zi.params
    for v in order[1:]:
        k = link[v]
        step = zp[k] if k >= 0 else zip_[-k - 1]
        out[v] = (G._wrap(out[parent[v]]) @ G._wrap(step)).params
    return G(out)


def _weighted_lstsq(A: sp.spmatrix, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    Aw = sp.diags(w) @ A
    H = (A.T @ Aw).tocsc()
    return spla.splu(H, permc_spec="MMD_AT_PLUS_A").solve(Aw.T @ b)


def _edge_rows(m: int, i: np.ndarray, j: np.ndarray, n_free: int, col: np.ndarray, k: int) -> sp.csr_matrix:
    """Rows of 'x_j − x_i' for k-vectors per vertex; col is the free index of each vertex (−1 for the root)."""
    rows, cols, vals = [], [], []
    for c in range(k):
        r = np.arange(m) * k + c
        for v, s in ((j, 1.0), (i, -1.0)):
            ok = col[v] >= 0
            rows.append(r[ok])
            cols.append(col[v][ok] * k + c)
            vals.append(np.full(int(ok.sum()), s))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m * k, n_free * k))


def lago_init(pg: PoseGraph) -> object:
    """LAGO-style initial poses (rotations first, then positions); the first vertex stays where the file puts it
    (at the identity when the file has no VERTEX lines)."""
    n, G = len(pg), pg.group
    i, j = pg.edges[:, 0], pg.edges[:, 1]
    m = len(i)
    col = np.arange(n) - 1
    col[0] = -1
    cov = np.linalg.inv(pg.information)
    X0 = _root(pg)
    if G is SE2:
        tree = odometry_init(pg)
        th_tree = np.arctan2(tree.params[:, 3], tree.params[:, 2])
        dth = np.arctan2(pg.measurements.params[:, 3], pg.measurements.params[:, 2])
        k = np.round((th_tree[j] - th_tree[i] - dth) / (2 * np.pi))
        A = _edge_rows(m, i, j, n - 1, col, 1)
        b = dth + 2 * np.pi * k
        b = b + np.where(i == 0, th_tree[0], 0.0) - np.where(j == 0, th_tree[0], 0.0)
        th = np.empty(n)
        th[0] = th_tree[0]
        th[1:] = _weighted_lstsq(A, b, 1.0 / cov[:, 2, 2])
        R = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
        dt = pg.measurements.params[:, :2]
    else:
        Rm = pg.measurements.rotation.matrix()  # (m, 3, 3)
        # chordal: R_j − R_i Z = 0; unknown x = vec(R) row-major per vertex, 9 entries
        R0 = X0.rotation.matrix()
        rows, cols, vals, rhs = [], [], [], np.zeros(m * 9)
        e = np.arange(m)
        for a in range(3):
            for c in range(3):
                r = e * 9 + a * 3 + c
                ok = col[j] >= 0
                rows.append(r[ok]); cols.append(col[j][ok] * 9 + a * 3 + c); vals.append(np.ones(int(ok.sum())))
                for bb in range(3):  # (R_i Z)[a, c] = Σ_b R_i[a, b] Z[b, c]
                    ok = col[i] >= 0
                    rows.append(r[ok]); cols.append(col[i][ok] * 9 + a * 3 + bb); vals.append(-Rm[ok, bb, c])
                rhs[r] += np.where(i == 0, (R0 @ Rm)[:, a, c], 0.0) - np.where(j == 0, R0[a, c], 0.0)
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(m * 9, (n - 1) * 9))
        w = np.repeat(1.0 / np.trace(cov[:, 3:, 3:], axis1=1, axis2=2), 9)
        x = _weighted_lstsq(A, rhs, w).reshape(n - 1, 3, 3)
        U, _, Vt = np.linalg.svd(x)
        D = np.ones((n - 1, 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Vt))
        R = np.concatenate([R0[None], (U * D[:, None, :]) @ Vt])
        dt = pg.measurements.params[:, :3]
    d = R.shape[-1]
    # positions: t_j − t_i = R_i Δt, weighted by the (rotated) translation information, block-diagonal per edge
    Ri = R[i]
    b = np.einsum("eab,eb->ea", Ri, dt)
    t0 = X0.translation if hasattr(X0, "translation") else X0.params[:d]
    t0 = np.asarray(t0).reshape(d)
    b = b + np.where((i == 0)[:, None], t0, 0.0) - np.where((j == 0)[:, None], t0, 0.0)
    Wt = np.einsum("eab,ebc,edc->ead", Ri, pg.information[:, :d, :d], Ri)
    A = _edge_rows(m, i, j, n - 1, col, d)
    # the d x d weights per edge as a block-diagonal matrix (rows of A are edge-major, component-minor)
    blk = _block_diag(Wt)
    H = (A.T @ blk @ A).tocsc()
    t = np.empty((n, d))
    t[0] = t0
    t[1:] = spla.splu(H, permc_spec="MMD_AT_PLUS_A").solve(A.T @ (blk @ b.reshape(-1))).reshape(n - 1, d)
    if G is SE2:
        return SE2.from_xytheta(t[:, 0], t[:, 1], np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    return SE3.from_rotation_translation(SO3.from_matrix(R), t)


def _block_diag(W: np.ndarray) -> sp.csr_matrix:
    m, d, _ = W.shape
    r = np.arange(m)[:, None, None] * d + np.arange(d)[None, :, None]
    c = np.arange(m)[:, None, None] * d + np.arange(d)[None, None, :]
    r, c = np.broadcast_arrays(r, c)
    return sp.csr_matrix((W.ravel(), (r.ravel(), c.ravel())), shape=(m * d, m * d))


def initialize(pg: PoseGraph, method: str) -> object:
    """Initial poses by ``method``: ``file``, ``odometry`` or ``lago``. ``file`` needs VERTEX lines; the other two
    need only the edges."""
    if method == "file":
        if not pg.has_vertices:
            raise ValueError("init 'file' needs the file's VERTEX lines, and this graph has only edges: "
                             "use odometry or lago")
        return pg.poses
    if method == "odometry":
        return odometry_init(pg)
    if method == "lago":
        return lago_init(pg)
    raise ValueError(f"init must be one of {', '.join(INIT_METHODS)}, got {method!r}")
