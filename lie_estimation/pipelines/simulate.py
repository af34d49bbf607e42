"""Scenario simulator: ground-truth trajectories, noisy odometry and landmark readings, written as schema bags.

``simulate(SimulationConfig(...))`` returns a :class:`Simulation` held in memory (Monte Carlo tests use it
directly); :meth:`Simulation.write_bag` and :meth:`Simulation.write_map` write the MCAP bag and the map YAML of
``docs/bag_schema.md``. ``localisation simulate`` is the command-line front end. The scenarios' true
trajectories and the portable numerics are in :mod:`lie_estimation.pipelines.scenarios`.

Time grid. Odometry ticks are t_k = t_0 + k/odom_rate, k = 0..N. The body motion over (t_{k-1}, t_k] is
u_k = Log(X_{k-1}⁻¹ X_k) (X the true pose), so the interval-averaged twist u_k·odom_rate integrates exactly:
X_k = X_{k-1}·Exp(u_k/odom_rate).

Odometry noise (the *per-sample* convention). The /odom message stamped t_k carries
twist_k = u_k·odom_rate + n_k with n_k ~ N(0, Σ) independent per message, and Σ in twist.covariance: Σ is the
covariance of the twist as reported in one message, not a noise density. A filter predicting with this message over
dt = t_k − t_{k-1} therefore sees tangent noise dt·n_k, covariance W = dt²·Σ. (Under the *density* convention
the same data would be described by a spectral density Q = Σ·dt, with W = Q·dt.) The message at t_0 only anchors
time (it carries the first interval's twist). The pose of /odom is dead reckoning, D_0 = X_0 (odom and map frames
coincide at t_0), D_k = D_{k-1}·Exp(twist_k·dt); its covariance is left zero.

Landmark readings are taken every odom_rate/landmark_rate ticks (the ratio must be an integer), at the same stamp
as an odometry message, which the bag stores first. Reading j sees the landmarks b_i within range and field of view
and reports y_i = X⁻¹·b_i + m_i, m_i ~ N(0, R_i), R_i = σ_t² I + (σ_r² − σ_t²) û ûᵀ (û the true direction, σ_t =
landmark_sigma, σ_r = landmark_sigma·(1 + landmark_range_factor·range)). Outliers replace y_i by X⁻¹·b_i plus a
random direction times outlier_magnitude, keeping the nominal R_i; dropouts remove whole messages.

Determinism: one numpy Generator per random stream, spawned from ``seed``, and every stream is drawn the same way
whatever the other options are, so a run with outliers differs from the clean run by the outliers only.

Portability: the same config gives the same numbers, to the bit, on every machine, because the bundled bags are
compared byte for byte. numpy's float64 tan, arctan2, sin, cos, exp and log loops, and libm behind the math module,
are chosen by CPU feature (numpy's AVX-512 tan differs from the others by 1-2 ulp on 25 of the 6001 poses of the
circle bag), and so are BLAS/LAPACK kernels. So every transcendental function here comes from the PORTABLE back
end of ``_math`` (mpmath), the groups' Exp and Log run on it (``_math.evaluate_portable``), and everything else is
IEEE arithmetic and sqrt, which round the same everywhere: the landmark noise is applied through the closed-form
square root of R (no Cholesky, no einsum), an SE(2) pose's quaternion comes from half-angle identities. The random
draws are numpy's (integer arithmetic; the normal ziggurat's rare tail goes through libm's log1p, which glibc does
not dispatch by CPU).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io import bagio, clouds, messages
from ..io.atomic import write_text
from ..lie import GROUPS
from ..lie.kernels import PORTABLE as _P
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..filter.association import NO_ID
from .kidnap import Kidnap, kidnap_truth
from .sim_clutter import with_clutter
from .scenarios import SCENARIOS, layout_box, norm, portable_exp, portable_log, true_trajectory

__all__ = ["SCENARIOS", "GROUPS", "SimulationConfig", "IdlessSimulationConfig", "LandmarkObservation", "Simulation",
           "simulate", "map_yaml"]

_STREAMS = ("layout", "motion", "odometry", "landmark_noise", "outliers", "dropout", "odom_dropout", "unmapped",
            "clutter")  # spawned children depend on their index only: appending leaves the others' draws alone


@dataclass(frozen=True)
class SimulationConfig:
    """Every parameter of a simulated run (all SI units; angles of the sensor in degrees)."""

    scenario: str = "circle"
    """circle (constant twist, the paper's example), figure8 (lemniscate; climbing and banking in se3), random_walk."""
    group: str = "se2"
    duration: float = 60.0
    seed: int = 0
    odom_rate: float = 100.0
    landmark_rate: float = 10.0
    """Must divide odom_rate: readings are taken at odometry ticks."""
    ground_truth_rate: float | None = None
    """Defaults to odom_rate; must divide it."""
    start_time: float = 1_700_000_000.0
    """Stamp of the first message, seconds since the epoch (fixed, so bags are reproducible)."""

    speed: float = 1.0
    radius: float = 5.0
    """Circle radius; figure8 half-width; random_walk soft boundary around the start."""
    climb: float = 0.0
    """se3 circle: vertical speed (a helix); ignored otherwise."""

    odom_sigma_v: float = 0.2
    """Per-message standard deviation of each linear twist component (m/s)."""
    odom_sigma_w: float = 0.1
    """Per-message standard deviation of each angular twist component (rad/s)."""

    landmarks: int = 30
    """Number of landmarks of the random layout (the grid layout fills the box instead)."""
    layout: str = "random"
    grid_spacing: float = 4.0
    box: tuple[float, ...] | None = None
    """(xmin, ymin, xmax, ymax) or, for se3, (xmin, ymin, zmin, xmax, ymax, zmax); default: trajectory + margin."""
    margin: float = 3.0
    unmapped: float = 0.0
    """Fraction of landmarks left out of the map (observed, with ids the map does not know)."""

    range_min: float = 0.1
    range_max: float = 8.0
    fov: float = 180.0
    """Horizontal field of view, full angle in degrees (360: all around)."""
    vfov: float = 180.0
    """Vertical field of view (se3), full angle in degrees."""
    landmark_sigma: float = 0.05
    landmark_range_factor: float = 0.05
    landmark_covariance: str = "full"
    """full: the cov_* fields; sigma: the single sigma field (needs landmark_range_factor 0)."""
    outliers: float = 0.0
    outlier_magnitude: float = 2.0
    dropout: float = 0.0
    """Probability that a landmark message is not published."""
    odom_dropout: float = 0.0
    """Probability that an odometry message is not published (the odometer keeps integrating)."""
    landmark_latency: float = 0.0
    """Log time minus stamp of the landmark messages (s): they are recorded late by this much."""

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent parameter."""
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}, got {self.scenario!r}")
        if self.group not in GROUPS:
            raise ValueError(f"group must be one of {', '.join(GROUPS)}, got {self.group!r}")
        positive = ("duration", "odom_rate", "landmark_rate", "speed", "radius", "range_max", "landmark_sigma")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        nonneg = ("odom_sigma_v", "odom_sigma_w", "landmark_range_factor", "range_min", "outlier_magnitude",
                  "landmark_latency", "margin")
        for name in nonneg:
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        for name in ("outliers", "dropout", "odom_dropout", "unmapped"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a fraction in [0, 1], got {v}")
        if not (0 < self.fov <= 360 and 0 < self.vfov <= 180):
            raise ValueError("fov must be in (0, 360] and vfov in (0, 180] degrees")
        if self.range_min >= self.range_max:
            raise ValueError("range_min must be below range_max")
        if self.layout not in ("random", "grid"):
            raise ValueError(f"layout must be random or grid, got {self.layout!r}")
        if self.layout == "random" and self.landmarks < 1:
            raise ValueError("landmarks must be at least 1")
        if self.layout == "grid" and not self.grid_spacing > 0:
            raise ValueError("grid_spacing must be positive")
        if self.landmark_covariance not in ("full", "sigma"):
            raise ValueError(f"landmark_covariance must be full or sigma, got {self.landmark_covariance!r}")
        if self.landmark_covariance == "sigma" and self.landmark_range_factor != 0:
            raise ValueError("landmark_covariance 'sigma' is isotropic: set landmark_range_factor to 0")
        self._ratio(self.landmark_rate, "landmark_rate")
        self._ratio(self.ground_truth_rate or self.odom_rate, "ground_truth_rate")
        n = self.ticks()
        if not 1 <= n <= 10_000_000:
            raise ValueError(f"duration * odom_rate must give 1 to 1e7 odometry intervals, got {n}")
        if self.box is not None:
            d = GROUPS[self.group].dim
            if len(self.box) != 2 * d or any(lo >= hi for lo, hi in zip(self.box[:d], self.box[d:])):
                raise ValueError(f"box must be {2 * d} numbers (mins then maxes), each min below its max")
        if not 0 <= self.start_time < 2**31 - 1 - self.duration - 1:
            raise ValueError("start_time must be within builtin_interfaces/Time range")

    def _ratio(self, rate: float, name: str) -> int:
        r = self.odom_rate / rate
        n = round(r)
        if n < 1 or abs(r - n) > 1e-9 * r:
            raise ValueError(f"{name} ({rate} Hz) must divide odom_rate ({self.odom_rate} Hz) a whole number of times")
        return n

    def ticks(self) -> int:
        """Number N of odometry intervals (N + 1 odometry messages before dropouts)."""
        return int(round(self.duration * self.odom_rate))


@dataclass(frozen=True)
class IdlessSimulationConfig(SimulationConfig):
    """A :class:`SimulationConfig` with the id-less and clutter options (docs/mapping.md). A subclass, so that every
    plain config, its draws and its bag (whose provenance is ``asdict`` of the config) are as they always were."""

    clutter: float = 0.0
    """False readings per message, as a fraction of its true ones (Poisson mean), uniform in range and field of
    view, isotropic nominal noise, id NO_ID; appended after the true readings."""
    no_ids: bool = False
    """Write every reading's id as NO_ID (2³²−1: a reading without id); the truth stays in ``readings``."""

    def validate(self) -> None:
        super().validate()
        if not (math.isfinite(self.clutter) and 0.0 <= self.clutter <= 10.0):
            raise ValueError(f"clutter must be in [0, 10] (false readings per true reading), got {self.clutter}")

@dataclass
class LandmarkObservation:
    """One landmark reading as simulated (``published`` False if it was dropped)."""

    stamp_ns: int
    log_time_ns: int
    tick: int
    ids: np.ndarray
    points: np.ndarray
    covariances: np.ndarray
    outlier: np.ndarray
    published: bool
    clutter: int = 0
    """How many of the last readings are clutter (false readings, id NO_ID)."""


@dataclass
class Simulation:
    """A simulated run; arrays are indexed by odometry tick k = 0..N unless said otherwise."""

    config: SimulationConfig
    group: type
    stamps_ns: np.ndarray
    truth: Any
    """True poses X_k (a batch of the group, shape (N+1,))."""
    true_twists: np.ndarray
    """(N+1, 6) u_k·odom_rate in ROS order (vx, vy, vz, wx, wy, wz); row 0 repeats row 1 (anchor message)."""
    twists: np.ndarray
    """(N+1, 6) twists as written in /odom (true + noise)."""
    twist_covariance: np.ndarray
    """(6, 6) Σ written in every /odom message (per-sample convention, see the module docstring)."""
    dead_reckoning: Any
    odom_published: np.ndarray
    ground_truth_ticks: np.ndarray
    landmark_ids: np.ndarray
    landmark_positions: np.ndarray
    mapped: np.ndarray
    """(M,) bool: the landmark is written to the map YAML."""
    readings: list[LandmarkObservation] = field(default_factory=list)
    kidnap: Kidnap | None = None
    """The kidnap applied to the true poses (:mod:`lie_estimation.pipelines.kidnap`), None without one."""

    def map_dict(self) -> dict:
        """The map YAML content: ``frame_id: map`` and the mapped landmarks."""
        return {
            "frame_id": "map",
            "landmarks": [
                {"id": int(i), "position": [float(v) for v in p]}
                for i, p, m in zip(self.landmark_ids, self.landmark_positions, self.mapped)
                if m
            ],
        }

    def write_map(self, path: str | os.PathLike, overwrite: bool = False) -> None:
        """Write the landmark map YAML."""
        p = Path(path)
        if p.exists() and not overwrite:
            raise FileExistsError(f"{p} exists (pass overwrite=True / --force to replace it)")
        write_text(p, map_yaml(self.map_dict(), self.config), overwrite=overwrite)

    def write_bag(self, path: str | os.PathLike, overwrite: bool = False, compression: str = "zstd") -> dict[str, int]:
        """Write /odom, /landmarks and /ground_truth; returns the message count per topic."""
        store = bagio.typestore()
        types = messages.MessageTypes.rosbags(store)
        ser = store.serialize_cdr
        cfg = self.config
        events: list[tuple[int, int, int, str, str, Any]] = []
        seq = 0

        cov = self.twist_covariance
        dead_reckoning, truth = _message_poses(self.dead_reckoning), _message_poses(self.truth)
        for k in np.flatnonzero(self.odom_published):
            msg = messages.odometry_message(
                int(self.stamps_ns[k]), self.twists[k], cov, pose=dead_reckoning[int(k)], types=types
            )
            events.append((int(self.stamps_ns[k]), 0, seq, bagio.ODOM_TOPIC, bagio.ODOMETRY, ser(msg, bagio.ODOMETRY)))
            seq += 1
        for k in self.ground_truth_ticks:
            msg = messages.pose_stamped(truth[int(k)], int(self.stamps_ns[k]), messages.MAP_FRAME, types)
            events.append(
                (int(self.stamps_ns[k]), 1, seq, bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED,
                 ser(msg, bagio.POSE_STAMPED))
            )
            seq += 1
        for r in self.readings:
            if not r.published:
                continue
            rids = np.full(len(r.ids), NO_ID, dtype=np.uint32) if getattr(cfg, "no_ids", False) else r.ids
            if cfg.landmark_covariance == "full":
                msg = clouds.landmark_cloud(rids, r.points, r.covariances, stamp_ns=r.stamp_ns, types=types)
            else:
                msg = clouds.landmark_cloud(
                    rids, r.points, sigma=cfg.landmark_sigma, stamp_ns=r.stamp_ns, types=types
                )
            data = ser(msg, bagio.POINT_CLOUD2)
            events.append((r.log_time_ns, 2, seq, bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2, data))
            seq += 1
        events.sort(key=lambda e: e[:3])

        with bagio.BagWriter(path, compression=compression, overwrite=overwrite) as w:
            w.add_topic(bagio.ODOM_TOPIC, bagio.ODOMETRY)
            w.add_topic(bagio.LANDMARKS_TOPIC, bagio.POINT_CLOUD2)
            w.add_topic(bagio.GROUND_TRUTH_TOPIC, bagio.POSE_STAMPED)
            w.set_custom_data("localisation.simulate", json.dumps(dataclasses.asdict(cfg), sort_keys=True))
            if self.kidnap is not None:
                w.set_custom_data("localisation.simulate.kidnap", json.dumps(dataclasses.asdict(self.kidnap)))
            for t, _, _, topic, msgtype, data in events:
                w.write_raw(topic, t, data, msgtype)
            return dict(w.counts)


def map_yaml(content: dict, config: SimulationConfig | None = None) -> str:
    """Map dict -> YAML text (one landmark per line), with a provenance comment when ``config`` is given."""
    import yaml

    head = ""
    if config is not None:
        head = (
            f"# Landmark map written by `localisation simulate` (scenario {config.scenario}, group {config.group}, "
            f"seed {config.seed}).\n"
        )
    body = yaml.safe_dump({"frame_id": content["frame_id"]}, sort_keys=False)
    lines = ["landmarks:"] + [
        "- " + yaml.safe_dump(lm, sort_keys=False, default_flow_style=True, width=1 << 20).strip()
        for lm in content["landmarks"]
    ]
    if not content["landmarks"]:
        lines = ["landmarks: []"]
    return head + body + "\n".join(lines) + "\n"


def _message_poses(X: Any) -> Any:
    """The poses as written to the messages. An SE2 becomes the SE3 with the yaw quaternion (0, 0, sin θ/2, cos θ/2),
    cos θ/2 >= 0, from the half-angle identities (sqrt and division: no libm call, unlike messages.pose_message),
    each in the form without cancellation on its half circle."""
    if isinstance(X, SE3):
        return X
    p = X.params
    c, s = p[..., 2], p[..., 3]
    w_pos = np.sqrt(0.5 * (1.0 + c))  # >= sqrt(1/2) where used
    z_neg = np.copysign(np.sqrt(0.5 * (1.0 - c)), s)
    right = c >= 0.0
    q = np.zeros(p.shape[:-1] + (7,))
    q[..., :2] = p[..., :2]
    with np.errstate(divide="ignore", invalid="ignore"):  # z_neg is 0 only at θ = 0, where it is not used
        q[..., 5] = np.where(right, s / (2.0 * w_pos), z_neg)
        q[..., 6] = np.where(right, w_pos, s / (2.0 * z_neg))
    return SE3._wrap(q)


# ---------------------------------------------------------------------------------------------------------------
# Simulation
# ---------------------------------------------------------------------------------------------------------------
def _as_ros_twist(u: np.ndarray, G: type) -> np.ndarray:
    out = np.zeros(u.shape[:-1] + (6,))
    if G is SE2:
        out[..., [0, 1, 5]] = u
    else:
        out[...] = u
    return out


def _landmark_field(cfg: SimulationConfig, G: type, truth: Any, rng: np.random.Generator) -> np.ndarray:
    d = G.dim
    lo, hi = layout_box(cfg, truth)
    if cfg.layout == "random":
        pts = lo + (hi - lo) * rng.random((cfg.landmarks, d))
    else:
        axes = [np.arange(lo[i], hi[i] + 1e-9, cfg.grid_spacing) for i in range(d)]
        pts = np.stack([g.reshape(-1) for g in np.meshgrid(*axes, indexing="ij")], axis=-1)
    # Rounded so the map YAML is short and exactly the truth the simulation used.
    return np.round(pts, 4) + 0.0


def simulate(config: SimulationConfig, kidnap: Kidnap | None = None) -> Simulation:
    """Run a scenario; deterministic for a given config (including its seed). ``kidnap`` (off by default) moves the
    true pose at its time without the odometry showing it (:mod:`lie_estimation.pipelines.kidnap`)."""
    cfg = config
    cfg.validate()
    G = GROUPS[cfg.group]
    seeds = np.random.SeedSequence(cfg.seed).spawn(len(_STREAMS))
    streams = {name: np.random.default_rng(s) for name, s in zip(_STREAMS, seeds)}
    n = cfg.ticks()
    rate = cfg.odom_rate
    dt = 1.0 / rate
    k = np.arange(n + 1)
    t = k * dt
    t0 = int(round(cfg.start_time * 1e9))
    stamps = t0 + np.round(k * (1e9 / rate)).astype(np.int64)

    truth = true_trajectory(cfg.scenario, G, t, streams["motion"], speed=cfg.speed, radius=cfg.radius,
                            climb=cfg.climb, odom_rate=cfg.odom_rate)

    u = portable_log(truth[:-1].between(truth[1:]))  # (N, DoF): motion over (t_{k-1}, t_k]
    true_tw = _as_ros_twist(np.concatenate([u[:1], u]) * rate, G)
    sv, sw = cfg.odom_sigma_v * cfg.odom_sigma_v, cfg.odom_sigma_w * cfg.odom_sigma_w
    var = np.array([sv, sv, sv, sw, sw, sw]) if G is SE3 else np.array([sv, sv, 0.0, 0.0, 0.0, sw])
    Sigma = np.diag(var)
    noise = streams["odometry"].standard_normal((n + 1, 6)) * np.sqrt(var)
    twists = true_tw + noise

    steps = portable_exp(G, twists[1:, [0, 1, 5]] * dt if G is SE2 else twists[1:] * dt)
    dr = np.empty_like(truth.params)
    D = truth[0]
    dr[0] = D.params
    for i in range(n):
        D = D @ steps[i]
        dr[i + 1] = D.params
    dead_reckoning = G(dr)

    odom_published = streams["odom_dropout"].random(n + 1) >= cfg.odom_dropout
    odom_published[0] = True  # the anchor: without it a filter cannot know the first interval
    gt_ticks = k[:: cfg._ratio(cfg.ground_truth_rate or rate, "ground_truth_rate")]
    if kidnap is not None:  # after the odometry, which does not see the jump; no random draw
        truth = kidnap_truth(G, truth, t, kidnap.validated(cfg.duration))

    positions = _landmark_field(cfg, G, truth, streams["layout"])
    m = len(positions)
    ids = np.arange(m, dtype=np.uint32)
    mapped = streams["unmapped"].random(m) >= cfg.unmapped

    readings = []
    step = cfg._ratio(cfg.landmark_rate, "landmark_rate")
    # |bearing| <= half_fov <=> x >= |p_xy| cos(half_fov); |elevation| <= half_vfov <=> |p_xy| >= r cos(half_vfov)
    cos_half_fov = _P.cos(math.radians(cfg.fov) / 2)
    cos_half_vfov = _P.cos(math.radians(cfg.vfov) / 2)
    latency = int(round(cfg.landmark_latency * 1e9))
    d = G.dim
    eye = np.eye(d)
    st = cfg.landmark_sigma
    for tick in range(step, n + 1, step):
        X = truth[tick]
        # Every stream is drawn for all landmarks, visible or not, so runs stay aligned across options.
        z = streams["landmark_noise"].standard_normal((m, d))
        out_u = streams["outliers"].random(m)
        out_dir = streams["outliers"].standard_normal((m, d))
        published = bool(streams["dropout"].random() >= cfg.dropout)

        p = X.inverse().act(positions)
        r = norm(p)
        vis = (r >= cfg.range_min) & (r <= cfg.range_max)
        if cfg.fov < 360 or (d == 3 and cfg.vfov < 180):
            horizontal = norm(p[:, :2])
            if cfg.fov < 360:
                vis &= p[:, 0] >= horizontal * cos_half_fov
            if d == 3 and cfg.vfov < 180:
                vis &= horizontal >= r * cos_half_vfov
        idx = np.flatnonzero(vis)
        pv, rv = p[idx], r[idx]
        uhat = pv / rv[:, None]
        sr = st * (1 + cfg.landmark_range_factor * rv)
        R = st * st * eye + (sr * sr - st * st)[:, None, None] * uhat[:, :, None] * uhat[:, None, :]
        # m = S z with S = σ_t I + (σ_r - σ_t) û ûᵀ, the symmetric square root of R (S² = R as ûᵀû = 1)
        zi = z[idx]
        uz = uhat[:, 0] * zi[:, 0] + uhat[:, 1] * zi[:, 1]
        if d == 3:
            uz = uz + uhat[:, 2] * zi[:, 2]
        y = pv + st * zi + ((sr - st) * uz)[:, None] * uhat
        outlier = out_u[idx] < cfg.outliers
        if outlier.any():
            dirs = out_dir[idx][outlier]
            dirs /= norm(dirs)[:, None]
            y[outlier] = pv[outlier] + cfg.outlier_magnitude * dirs
        rids, y, R, outlier, n_clutter = with_clutter(cfg, d, ids[idx], y, R, outlier, st, streams["clutter"])
        readings.append(
            LandmarkObservation(
                stamp_ns=int(stamps[tick]),
                log_time_ns=int(stamps[tick]) + latency,
                tick=tick,
                ids=rids,
                points=y,
                covariances=R,
                outlier=outlier,
                published=published,
                clutter=n_clutter,
            )
        )

    return Simulation(
        config=cfg,
        group=G,
        stamps_ns=stamps,
        truth=truth,
        true_twists=true_tw,
        twists=twists,
        twist_covariance=Sigma,
        dead_reckoning=dead_reckoning,
        odom_published=odom_published,
        ground_truth_ticks=gt_ticks,
        landmark_ids=ids,
        landmark_positions=positions,
        mapped=mapped,
        readings=readings,
        kidnap=kidnap,
    )
