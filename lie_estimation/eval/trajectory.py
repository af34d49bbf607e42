"""Timestamped pose trajectories: the container, association with ground truth, and TUM files.

A :class:`Trajectory` is what the evaluation compares: the estimates a tool produced, the ground truth of a bag, or
the dead reckoning of the odometry. It holds SE(2) or SE(3) poses (a batch of shape (N,)), their int64 nanosecond
stamps (strictly increasing) and optionally their covariances in the library's convention: the covariance of the
local tangent perturbation, X = X̂·Exp(τ), τ ~ N(0, P) (``docs/conventions.md``).

:func:`associate` resamples an estimate at the ground-truth times (geodesic interpolation between the two
bracketing estimates, no extrapolation); :func:`write_tum` / :func:`read_tum` exchange trajectories with evo and
the TUM RGB-D tools. The definitions users can check are in ``docs/metrics.md``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from typing import Any, Iterable, Sequence, Union

import numpy as np

from ..io.atomic import atomic_open
from ..lie.base import LieGroup
from ..lie.se2 import SE2
from ..lie.se3 import SE3

__all__ = [
    "Trajectory",
    "Association",
    "associate",
    "dead_reckoning",
    "map_position_covariance",
    "map_rotation_covariance",
    "write_tum",
    "read_tum",
    "DEFAULT_MAX_DT",
]

PathLike = Union[str, "os.PathLike[str]"]

DEFAULT_MAX_DT = 0.2
"""Default association window (s): the farthest a ground-truth time may be from either bracketing estimate."""

_NS = 1_000_000_000


def _check_group(poses: Any) -> None:
    if not isinstance(poses, (SE2, SE3)):
        raise TypeError(f"trajectory poses must be an SE2 or SE3 batch, got {type(poses).__name__}")
    if len(poses.shape) != 1:
        raise ValueError(f"trajectory poses must have batch shape (N,), got {poses.shape}")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses at strictly increasing times.

    Attributes:
        stamps: int64 nanoseconds, shape (N,), strictly increasing.
        poses: an SE2 or SE3 value of batch shape (N,).
        covariances: None, or (N, DoF, DoF) local-tangent covariances (X = X̂·Exp(τ), τ ~ N(0, P)).
    """

    stamps: np.ndarray
    poses: LieGroup
    covariances: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check_group(self.poses)
        raw = np.asarray(self.stamps)
        if raw.ndim != 1:
            raise ValueError(f"stamps must be one-dimensional, got shape {raw.shape}")
        if raw.size and not np.issubdtype(raw.dtype, np.integer):
            # Float seconds would silently lose nanoseconds; make the caller choose the conversion.
            raise TypeError(f"stamps must be integer nanoseconds, got dtype {raw.dtype}")
        stamps = raw.astype(np.int64)
        if stamps.shape[0] != self.poses.shape[0]:
            raise ValueError(f"{stamps.shape[0]} stamps for {self.poses.shape[0]} poses")
        if stamps.size > 1:
            steps = np.diff(stamps)
            if np.any(steps <= 0):
                k = int(np.argmax(steps <= 0))
                raise ValueError(
                    f"stamps must be strictly increasing: stamp {k + 1} ({int(stamps[k + 1])} ns) follows "
                    f"{int(stamps[k])} ns"
                )
        stamps.setflags(write=False)
        object.__setattr__(self, "stamps", stamps)
        if self.covariances is not None:
            n, d = self.poses.shape[0], self.poses.DoF
            P = np.array(self.covariances, dtype=np.float64)
            if P.shape != (n, d, d):
                raise ValueError(f"covariances must have shape ({n}, {d}, {d}), got {P.shape}")
            if not np.all(np.isfinite(P)):
                raise ValueError("covariances contain NaN or Inf")
            P.setflags(write=False)
            object.__setattr__(self, "covariances", P)

    # ------------------------------------------------------------------------------------------------------------
    @classmethod
    def from_sequence(
        cls,
        stamps: Iterable[int],
        poses: Iterable[LieGroup],
        covariances: Iterable[Any] | None = None,
        duplicates: str = "error",
    ) -> "Trajectory":
        """Build from per-sample values (e.g. the estimates a filter emitted one by one).

        Args:
            stamps: nanosecond stamps, one per pose.
            poses: single SE2 or SE3 elements, all of the same group, or one batch of them (shape (n,)).
            covariances: None or one (DoF, DoF) matrix per pose.
            duplicates: ``"error"`` (default) requires strictly increasing stamps; ``"last"`` sorts by stamp (stably)
                and keeps, for each stamp, the sample given last. That is the right choice for the output of a filter
                that rewinds for late measurements: the re-emitted estimate at a stamp supersedes the earlier one.
        """
        st = np.asarray(list(stamps))
        if st.size and not np.issubdtype(st.dtype, np.integer):
            raise TypeError(f"stamps must be integer nanoseconds, got dtype {st.dtype}")
        st = st.astype(np.int64).reshape(-1)
        if isinstance(poses, (SE2, SE3)) and len(poses.shape) == 1:  # one batch: its parameters as they are
            group, params = type(poses), np.asarray(poses.params)
        else:
            ps = list(poses)
            group = type(ps[0]) if ps else None
            if ps and group not in (SE2, SE3):
                raise TypeError(f"poses must be SE2 or SE3 elements, got {group.__name__}")
            for p in ps:
                if type(p) is not group or p.shape != ():
                    raise TypeError(f"every pose must be a single {group.__name__} element")
            params = np.stack([p.params for p in ps]) if ps else np.zeros((0, 0))
        if len(params) != st.size:
            raise ValueError(f"{st.size} stamps for {len(params)} poses")
        if not len(params):
            raise ValueError("a trajectory needs at least one pose")
        if covariances is None or isinstance(covariances, np.ndarray):  # an array: one copy, not n
            P = None if covariances is None else np.array(covariances, dtype=np.float64)
        else:
            P = np.array([np.asarray(c, dtype=np.float64) for c in covariances])
        if P is not None and P.shape[0] != st.size:
            raise ValueError(f"{P.shape[0]} covariances for {st.size} poses")
        if duplicates == "last":
            order = np.argsort(st, kind="stable")
            st, params = st[order], params[order]
            P = None if P is None else P[order]
            # After a stable sort, the last of a run of equal stamps is the sample given last.
            keep = np.append(st[1:] != st[:-1], True)
            st, params = st[keep], params[keep]
            P = None if P is None else P[keep]
        elif duplicates != "error":
            raise ValueError(f"duplicates must be 'error' or 'last', got {duplicates!r}")
        return cls(st, group._wrap(params), P)

    # ------------------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def __getitem__(self, index: Any) -> "Trajectory":
        """A sub-trajectory (slice, boolean mask or increasing index array); an int gives a length-1 trajectory."""
        if isinstance(index, (int, np.integer)):
            index = slice(int(index), int(index) + 1 if int(index) != -1 else None)
        stamps = self.stamps[index]
        P = None if self.covariances is None else self.covariances[index]
        return Trajectory(stamps, self.poses[index], P)

    @property
    def group(self) -> type:
        """SE2 or SE3."""
        return type(self.poses)

    @property
    def times(self) -> np.ndarray:
        """Stamps in seconds (float64; for plotting and rates, not for association)."""
        return self.stamps.astype(np.float64) * 1e-9

    @property
    def positions(self) -> np.ndarray:
        """Positions (N, 2) or (N, 3) in the map frame."""
        return self.poses.translation

    def path_length(self) -> np.ndarray:
        """Cumulative travelled distance along the positions (N,), starting at 0 (m)."""
        steps = np.linalg.norm(np.diff(self.positions, axis=0), axis=-1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def to_se2(self) -> "Trajectory":
        """Planar projection (x, y, yaw); covariances keep the (ρx, ρy, θz) block.

        The yaw is that of R = Rz(yaw)·Ry(pitch)·Rx(roll); the covariance block is exact only for a level pose
        (roll = pitch = 0), which is the case for a ground robot's 3D ground truth up to its small tilt.
        """
        if self.group is SE2:
            return self
        p = self.poses.params
        yaw = self.poses.rotation.to_rpy()[..., 2]
        P = None if self.covariances is None else self.covariances[:, [0, 1, 5]][:, :, [0, 1, 5]]
        return Trajectory(self.stamps, SE2.from_xytheta(p[:, 0], p[:, 1], yaw), P)

    def to_se3(self, planar_variance: float | None = None) -> "Trajectory":
        """Embed a planar trajectory in 3D (z = 0, rotation about z).

        The SE(3) covariance needs variances for z, roll and pitch, which a planar estimate does not have: with
        ``planar_variance`` None the covariances are dropped, otherwise those three get that variance.
        """
        if self.group is SE3:
            return self
        th = self.poses.angle
        n = len(self)
        q = np.zeros((n, 4))
        q[:, 2], q[:, 3] = np.sin(0.5 * th), np.cos(0.5 * th)
        t = np.concatenate([self.poses.translation, np.zeros((n, 1))], axis=1)
        poses = SE3._wrap(np.concatenate([t, q], axis=1))
        P = None
        if self.covariances is not None and planar_variance is not None:
            idx = np.array([0, 1, 5])
            P = np.zeros((n, 6, 6))
            P[:, idx[:, None], idx[None, :]] = self.covariances
            for k in (2, 3, 4):
                P[:, k, k] = planar_variance
        return Trajectory(self.stamps, poses, P)


def map_position_covariance(poses: LieGroup, covariances: Any) -> np.ndarray:
    """Position covariance in the map (parent) frame, (..., dim, dim): R̂ P_ρρ R̂ᵀ.

    This is the position block of ``covariance.to_ros_covariance`` (first order: t = t̂ + R̂ρ).
    """
    P = np.asarray(covariances, dtype=np.float64)
    d = poses.dim
    R = poses.rotation.matrix()
    return R @ P[..., :d, :d] @ np.swapaxes(R, -1, -2)


def map_rotation_covariance(poses: LieGroup, covariances: Any) -> np.ndarray:
    """Rotation-error covariance about the map's fixed axes: (..., 1, 1) for SE2 (θ), (..., 3, 3) R̂ P_θθ R̂ᵀ (SE3)."""
    P = np.asarray(covariances, dtype=np.float64)
    d = poses.dim
    if isinstance(poses, SE2):
        return np.array(P[..., d:, d:])
    R = poses.rotation.matrix()
    return R @ P[..., d:, d:] @ np.swapaxes(R, -1, -2)


# ----------------------------------------------------------------------------------------------------------------
# Association
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Association:
    """An estimate resampled at ground-truth times.

    Attributes:
        est: the estimate at the associated ground-truth stamps (interpolated poses, covariances of the nearer
            bracketing estimate, or None).
        gt: the ground-truth samples that were associated (same stamps as ``est``).
        gt_indices: their indices in the ground-truth trajectory given to :func:`associate`.
        n_unmatched: ground-truth samples without an estimate close enough (before the first estimate, after the
            last, or inside a gap wider than the window).
        max_dt: the window used (s).
    """

    est: Trajectory | None
    gt: Trajectory | None
    gt_indices: np.ndarray
    n_unmatched: int
    max_dt: float

    def __len__(self) -> int:
        return int(self.gt_indices.shape[0])


def associate(est: Trajectory, gt: Trajectory, max_dt: float = DEFAULT_MAX_DT) -> Association:
    """The estimate at each ground-truth time.

    For a ground-truth stamp t, let t_a ≤ t ≤ t_b be the bracketing estimate stamps (t_a = t_b = t when an estimate
    has exactly that stamp). The sample is associated when both exist and t − t_a ≤ max_dt and t_b − t ≤ max_dt;
    the pose is then the geodesic interpolation X_a ⊕ s·(X_b ⊖ X_a), s = (t − t_a)/(t_b − t_a) (constant body
    twist between the two estimates), and the covariance is that of the nearer of the two (t_a on a tie), used
    unchanged: over a window the filter's covariance is not transported. Nothing is extrapolated.

    Args:
        est: the estimate trajectory.
        gt: the ground truth, of the same group (convert with :meth:`Trajectory.to_se2` / ``to_se3`` first).
        max_dt: association window in seconds (default :data:`DEFAULT_MAX_DT`); it must cover the estimate's
            sample period.
    """
    if est.group is not gt.group:
        raise TypeError(
            f"estimate is {est.group.__name__} but ground truth is {gt.group.__name__}; convert one with "
            "Trajectory.to_se2() or to_se3()"
        )
    if not max_dt >= 0.0:
        raise ValueError(f"max_dt must be non-negative, got {max_dt}")
    window = int(round(max_dt * _NS))
    if len(est) == 0 or len(gt) == 0:
        return Association(None, None, np.zeros(0, dtype=np.int64), len(gt), float(max_dt))
    te, tg = est.stamps, gt.stamps
    # b: first estimate at or after t; a: last estimate at or before t.
    b = np.searchsorted(te, tg, side="left")
    exact = (b < te.size) & (te[np.minimum(b, te.size - 1)] == tg)
    a = np.where(exact, b, b - 1)
    ok = (a >= 0) & (b < te.size)
    ac, bc = np.clip(a, 0, te.size - 1), np.clip(b, 0, te.size - 1)
    ok &= (tg - te[ac] <= window) & (te[bc] - tg <= window)
    idx = np.flatnonzero(ok)
    n_unmatched = int(tg.size - idx.size)
    if idx.size == 0:
        return Association(None, None, idx, n_unmatched, float(max_dt))
    a, b, t = ac[idx], bc[idx], tg[idx]
    span = (te[b] - te[a]).astype(np.float64)
    s = np.where(span > 0, (t - te[a]).astype(np.float64) / np.where(span > 0, span, 1.0), 0.0)
    Xa, Xb = est.poses[a], est.poses[b]
    poses = Xa.interpolate(Xb, s)
    # Exact stamps keep the estimate bit for bit (interpolation by 0 would round-trip through Exp/Log).
    params = np.where((s == 0.0)[:, None], Xa.params, poses.params)
    poses = est.group._wrap(np.array(params))
    P = None
    if est.covariances is not None:
        nearer = np.where(te[b] - t < t - te[a], b, a)
        P = est.covariances[nearer]
    return Association(Trajectory(t, poses, P), gt[idx], idx, n_unmatched, float(max_dt))


def dead_reckoning(
    stamps: Iterable[int] | np.ndarray,
    odom_poses: LieGroup | Sequence[LieGroup],
    anchor: LieGroup | None = None,
) -> Trajectory:
    """The map-frame trajectory of odometry alone: X_k = A·O₀⁻¹·O_k.

    ``odom_poses`` are the odometry's own poses (``nav_msgs/Odometry`` pose, frame ``odom``), as a batch (N,) or a
    sequence of single elements; ``anchor`` A (default identity) is the map pose the dead reckoning starts from.
    Give it the initial state the filter was given, so that both start from the same pose and their ATE compare
    what each accumulated. Stamps with duplicates keep the last pose.
    """
    traj = Trajectory.from_sequence(stamps, list(odom_poses), duplicates="last")
    O = traj.poses
    A = type(O).identity() if anchor is None else anchor
    if type(A) is not type(O):
        raise TypeError(f"anchor is {type(A).__name__} but odometry poses are {type(O).__name__}")
    first = O[0].inverse()
    return Trajectory(traj.stamps, A.compose(first).compose(O))


# ----------------------------------------------------------------------------------------------------------------
# TUM files
# ----------------------------------------------------------------------------------------------------------------
def _format_stamp(ns: int) -> str:
    # Integer arithmetic: float seconds would round nanoseconds away for present-day epoch stamps.
    sign = "-" if ns < 0 else ""
    sec, frac = divmod(abs(int(ns)), _NS)
    return f"{sign}{sec}.{frac:09d}"


def _parse_stamp(token: str) -> int:
    try:
        value = Decimal(token)
    except InvalidOperation:
        raise ValueError(f"not a timestamp: {token!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a finite timestamp: {token!r}")
    return int((value * _NS).to_integral_value(rounding=ROUND_HALF_EVEN))


def write_tum(path: PathLike, traj: Trajectory, header: bool = True, *, overwrite: bool = True) -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines (TUM RGB-D format, readable by evo).

    The timestamp is in seconds with 9 decimals (exact nanoseconds); other numbers are written with the shortest
    representation that reads back to the same float64. SE2 poses are written as 3D poses with z = 0 and the
    quaternion of a rotation by θ about z. Covariances are not part of the format. ``header`` adds a first line
    ``# timestamp tx ty tz qx qy qz qw`` (evo skips ``#`` lines). The file is written next to ``path`` and renamed
    into place when complete (:mod:`lie_estimation.io.atomic`); ``overwrite=False`` refuses an existing ``path``.
    """
    traj3 = traj.to_se3()
    p = traj3.poses.params
    lines = ["# timestamp tx ty tz qx qy qz qw\n"] if header else []
    for ns, row in zip(traj3.stamps, p):
        lines.append(_format_stamp(int(ns)) + " " + " ".join(repr(float(v)) for v in row) + "\n")
    with atomic_open(path, "w", encoding="ascii", overwrite=overwrite) as f:
        f.writelines(lines)


def read_tum(path: PathLike, group: type = SE3, quaternion_tolerance: float = 1e-3) -> Trajectory:
    """Read a TUM trajectory file (``timestamp tx ty tz qx qy qz qw`` per line; ``#`` lines and blanks skipped).

    Args:
        path: the file.
        group: SE3 (default) or SE2; SE2 keeps x, y and the yaw of each pose (see :meth:`Trajectory.to_se2`).
        quaternion_tolerance: quaternions are renormalised when their norm is within this of 1 (files often carry
            4-6 decimals); a worse one raises ValueError naming the line.

    Timestamps are parsed as decimals, so 9-decimal stamps come back as the exact nanoseconds. Stamps must be
    strictly increasing.
    """
    if group not in (SE2, SE3):
        raise TypeError(f"group must be SE2 or SE3, got {group!r}")
    stamps: list[int] = []
    rows: list[list[float]] = []
    with open(path, "r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            tokens = text.split()
            if len(tokens) != 8:
                raise ValueError(
                    f"{path}:{lineno}: expected 8 columns (timestamp tx ty tz qx qy qz qw), got {len(tokens)}"
                )
            try:
                stamp = _parse_stamp(tokens[0])
                values = [float(v) for v in tokens[1:]]
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: {exc}") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{path}:{lineno}: NaN or Inf in pose")
            norm = math.sqrt(sum(v * v for v in values[3:]))
            if abs(norm - 1.0) > quaternion_tolerance:
                raise ValueError(f"{path}:{lineno}: quaternion norm {norm:.6g} is not 1")
            values[3:] = [v / norm for v in values[3:]]
            if stamps and stamp <= stamps[-1]:
                raise ValueError(f"{path}:{lineno}: timestamps must be strictly increasing")
            stamps.append(stamp)
            rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no poses")
    traj = Trajectory(np.array(stamps, dtype=np.int64), SE3(np.array(rows)))
    return traj.to_se2() if group is SE2 else traj
