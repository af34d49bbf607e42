"""g2o pose-graph files: VERTEX_SE2 / EDGE_SE2 and VERTEX_SE3:QUAT / EDGE_SE3:QUAT.

Lines: ``VERTEX_SE2 id x y θ``, ``EDGE_SE2 i j dx dy dθ`` + 6 upper-triangular information entries (order x, y, θ);
``VERTEX_SE3:QUAT id x y z qx qy qz qw``, ``EDGE_SE3:QUAT i j dx dy dz qx qy qz qw`` + 21 entries (order x, y, z,
rx, ry, rz). Both orders are the library's tangent order (ρ, θ), so the information is used as is, on the
tangent-space error Log(Z⁻¹X_i⁻¹X_j). ``FIX id`` marks fixed vertices; other tags are errors (they would change
the problem silently). Errors name the file and the line. A file of EDGE lines only is a graph without vertex
values, which an initialisation (``smoothing.init``: odometry, lago) provides.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional, TextIO

import numpy as np

from ..io.atomic import write_text
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from .factors import BetweenFactors
from .graph import Graph

__all__ = ["PoseGraph", "read_g2o", "write_g2o", "G2oError"]

_TAGS = {"VERTEX_SE2": (SE2, 1 + 3), "EDGE_SE2": (SE2, 2 + 3 + 6),
         "VERTEX_SE3:QUAT": (SE3, 1 + 7), "EDGE_SE3:QUAT": (SE3, 2 + 7 + 21)}

_SUFFIX = {SE2: "_SE2", SE3: "_SE3:QUAT"}


class G2oError(ValueError):
    """A malformed g2o file; the message starts with ``path:line:``."""


@dataclasses.dataclass
class PoseGraph:
    """A pose graph as read: vertex ids (in the order of the VERTEX lines, or increasing for a file of edges
    only), poses (None when the file has no VERTEX lines), edges (index pairs into the vertices), measurements,
    information matrices, fixed vertex ids."""

    group: type
    ids: np.ndarray
    poses: object
    edges: np.ndarray
    measurements: object
    information: np.ndarray
    fixed: set

    def __len__(self) -> int:
        return len(self.ids)

    def index(self) -> dict:
        return {int(v): i for i, v in enumerate(self.ids)}

    def graph(self, poses: Optional[object] = None, fix_first: bool = True) -> Graph:
        """A :class:`Graph` with one variable per vertex (keys = vertex ids) and one BetweenFactors batch.
        Vertices listed by FIX are fixed; with none, ``fix_first`` fixes the first vertex (the gauge)."""
        poses = self._poses(poses)
        g = Graph()
        fixed = np.array([int(v) in self.fixed for v in self.ids])
        if not fixed.any() and fix_first and len(fixed):
            fixed[0] = True
        g.add_variables([int(v) for v in self.ids], poses, fixed=fixed)
        if len(self.edges):
            g.add(BetweenFactors(self.group, [int(v) for v in self.ids[self.edges[:, 0]]],
                                 [int(v) for v in self.ids[self.edges[:, 1]]], self.measurements,
                                 information=self.information))
        return g

    @property
    def has_vertices(self) -> bool:
        """Whether the file gave vertex values (VERTEX lines); without them an initialisation must."""
        return self.poses is not None

    def _poses(self, poses: Optional[object]) -> object:
        if poses is not None:
            return poses
        if self.poses is None:
            raise ValueError("the graph has no vertex values (the file has only EDGE lines): "
                             "initialise them (odometry or lago)")
        return self.poses

    def chi2(self, poses: object) -> float:
        """Σ rᵀΩr over the edges at ``poses`` (tangent-space error)."""
        return self.graph(poses).chi2()


def _upper_to_full(v: np.ndarray, m: int) -> np.ndarray:
    iu = np.triu_indices(m)
    M = np.zeros(v.shape[:-1] + (m, m))
    M[..., iu[0], iu[1]] = v
    M[..., iu[1], iu[0]] = v
    return M


_ID_RANGE = 2**63
"""Vertex ids are stored as int64."""


def _vertex_id(text: str, where: str, what: str) -> int:
    """An integer id from its token: '12', or '12.0' / '1.2e1' as some writers print it; in int64's range."""
    try:
        v = int(text)
    except ValueError:
        try:
            f = float(text)
        except ValueError:
            raise G2oError(f"{where}: {what} {text!r} is not an integer") from None
        if not f.is_integer():
            raise G2oError(f"{where}: {what} {text!r} is not an integer") from None
        v = int(f)
    if not -_ID_RANGE <= v < _ID_RANGE:
        raise G2oError(f"{where}: {what} {text} is out of range (ids are 64-bit integers)")
    return v


def read_g2o(path: str | Path) -> PoseGraph:
    """Read a 2D or 3D g2o pose graph (not both in one file).

    A file with only EDGE lines (as the SE-Sync and Cartan-Sync benchmarks ship them) gives one vertex per id the
    edges name, in increasing order, and ``poses`` None: an initialisation (``odometry``, ``lago``) supplies them.
    A file with VERTEX lines must define every vertex its edges and FIX lines name.
    """
    path = Path(path)
    group = None
    vid, vpar, vlines, eij, epar, fixed, fix_lines, lines = [], [], [], [], [], {}, {}, []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            tag = tok[0]
            where = f"{path}:{lineno}"
            if tag == "FIX":
                for t in tok[1:]:
                    try:
                        v = int(t)
                    except ValueError:
                        raise G2oError(f"{where}: FIX needs integer vertex ids, got {t!r}") from None
                    fix_lines.setdefault(v, lineno)
                continue
            if tag not in _TAGS:
                raise G2oError(f"{where}: unsupported element {tag!r} (supported: {', '.join(_TAGS)}, FIX)")
            g, n = _TAGS[tag]
            if group is None:
                group = g
            elif group is not g:
                raise G2oError(f"{where}: {tag} in a {'2D' if group is SE2 else '3D'} graph (mixed dimensions)")
            if len(tok) - 1 != n:
                raise G2oError(f"{where}: {tag} needs {n} numbers, got {len(tok) - 1}")
            k = 1 if tag.startswith("VERTEX") else 2
            ids = [_vertex_id(t, where, "vertex id") for t in tok[1:1 + k]]
            try:
                nums = [float(t) for t in tok[1 + k:]]
            except ValueError as e:
                raise G2oError(f"{where}: {tag}: not a number ({e})") from None
            if not np.all(np.isfinite(nums)):
                raise G2oError(f"{where}: {tag}: NaN or Inf")
            if k == 1:
                vid.append(ids[0])
                vpar.append(nums)
                vlines.append(lineno)
            else:
                eij.append((ids[0], ids[1]))
                epar.append(nums)
                lines.append(lineno)
    if group is None:
        raise G2oError(f"{path}: no vertex or edge found")
    have_vertices = bool(vid)
    if len(set(vid)) != len(vid):
        seen = set()
        for v, ln in zip(vid, vlines):
            if v in seen:
                raise G2oError(f"{path}:{ln}: vertex {v} defined twice")
            seen.add(v)
    if not have_vertices:  # edges only: the vertices are the ids the edges name
        vid = sorted({v for e in eij for v in e})
    ids = np.array(vid, dtype=np.int64)
    index = {v: i for i, v in enumerate(vid)}
    E = np.zeros((len(eij), 2), dtype=np.int64)
    for k, (i, j) in enumerate(eij):
        if i not in index or j not in index:
            raise G2oError(f"{path}:{lines[k]}: edge refers to undefined vertex {i if i not in index else j}")
        E[k] = index[i], index[j]
    for v, ln in sorted(fix_lines.items(), key=lambda item: item[1]):
        if v not in index:
            raise G2oError(f"{path}:{ln}: FIX names vertex {v}, which the graph does not have")
        fixed[v] = ln
    P = np.array(epar, dtype=np.float64).reshape(len(eij), _TAGS["EDGE" + _SUFFIX[group]][1] - 2)
    V = np.array(vpar, dtype=np.float64).reshape(len(vpar), _TAGS["VERTEX" + _SUFFIX[group]][1] - 1)
    m = group.DoF
    if group is SE2:
        poses = SE2.from_xytheta(V[:, 0], V[:, 1], V[:, 2]) if len(V) else None
        meas = SE2.from_xytheta(P[:, 0], P[:, 1], P[:, 2]) if len(P) else SE2.identity((0,))
        info = _upper_to_full(P[:, 3:], m)
    else:
        poses = _se3(V, path, "vertex", vid) if len(V) else None
        meas = _se3(P[:, :7], path, "edge", lines) if len(P) else SE3.identity((0,))
        info = _upper_to_full(P[:, 7:], m)
    if len(info):
        bad = np.linalg.eigvalsh(info)[:, 0] <= 0
        if bad.any():
            raise G2oError(f"{path}:{lines[int(np.argmax(bad))]}: information matrix is not positive definite")
    return PoseGraph(group, ids, poses, E, meas, info, set(fixed))


def _se3(rows: np.ndarray, path: Path, what: str, where: list) -> SE3:
    q = np.linalg.norm(rows[:, 3:7], axis=1)
    bad = np.abs(q - 1.0) > 1e-3
    if bad.any():
        i = int(np.argmax(bad))
        label = f"{path}:{where[i]}" if what == "edge" else f"{path}: vertex {where[i]}"
        raise G2oError(f"{label}: quaternion norm {q[i]:.6g} is not 1")
    p = rows.copy()
    p[:, 3:7] /= q[:, None]  # g2o files print quaternions with ~6 digits
    p[:, 3:7] *= np.where(p[:, 6:7] < 0, -1.0, 1.0)
    return SE3(p)


def write_g2o(path: str | Path | TextIO, pg: PoseGraph, poses: Optional[object] = None) -> None:
    """Write the graph with vertices at ``poses`` (default: the graph's) and the edges as read."""
    poses = pg._poses(poses)
    out = []
    iu = np.triu_indices(pg.group.DoF)
    if pg.group is SE2:
        P = poses.params
        th = np.arctan2(P[:, 3], P[:, 2])
        for v, x, y, t in zip(pg.ids, P[:, 0], P[:, 1], th):
            out.append(f"VERTEX_SE2 {v} {x:.17g} {y:.17g} {t:.17g}")
        M = pg.measurements.params
        mth = np.arctan2(M[:, 3], M[:, 2])
        for (i, j), m, t, I in zip(pg.edges, M, mth, pg.information):
            nums = " ".join(f"{x:.17g}" for x in (m[0], m[1], t, *I[iu]))
            out.append(f"EDGE_SE2 {pg.ids[i]} {pg.ids[j]} {nums}")
    else:
        for v, p in zip(pg.ids, poses.params):
            out.append(f"VERTEX_SE3:QUAT {v} " + " ".join(f"{x:.17g}" for x in p))
        for (i, j), m, I in zip(pg.edges, pg.measurements.params, pg.information):
            nums = " ".join(f"{x:.17g}" for x in (*m, *I[iu]))
            out.append(f"EDGE_SE3:QUAT {pg.ids[i]} {pg.ids[j]} {nums}")
    for v in sorted(pg.fixed):
        out.append(f"FIX {v}")
    text = "\n".join(out) + "\n"
    if hasattr(path, "write"):
        path.write(text)
    else:
        write_text(path, text)  # staged and renamed into place
