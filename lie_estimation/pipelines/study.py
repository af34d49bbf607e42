"""The research runner of the model-variant study in ``docs/datasets.md``: the ESKF over an imported dataset bag
with a chosen landmark model and state augmentation, evaluated against ground truth.

Users evaluate with ``localisation replay``, whose parameters hold what the study settled on (self-calibration,
``lie_estimation.filter.calibration``). This runner keeps the study reproducible: one pass over the bag, the same
:class:`~lie_estimation.filter.timeline.Timeline`, :class:`~lie_estimation.filter.eskf.ESKF` and
:func:`lie_estimation.eval.metrics.evaluate`, plus the knobs of the study that are not user parameters (covariance
scales, a lateral-velocity σ, per-landmark range and bearing bias states, odometry-bias states, a range cut). It
reads Cartesian and polar clouds (paper section V-C for the bias states), not stereo pixel clouds.

    python -m lie_estimation.pipelines.study OUTDIR [--model polar|cartesian] [--max-range R] [--range-bias S]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..io import bagio
from ..lie.bundle import Bundle
from ..filter.factory import make_eskf
from ..filter.params import initial_state, pose_element
from ..filter.process import BiasedTwistModel, BodyTwistModel
from ..sensors.cartesian import CartesianLandmarkModel
from ..sensors.landmarks import LandmarkMap
from ..io.clouds import landmarks_from_cloud
from ..io.polar_clouds import is_polar_cloud, polar_landmarks_from_cloud
from ..io.messages import MessageError, pose_from_message
from ..eval.metrics import evaluate
from ..eval.plots import plot_run
from .params import ReplayParams
from .replay import dead_reckoning
from ..lie.rn import Rn
from ..lie.se2 import SE2
from ..lie.se3 import SE3
from ..filter.timeline import LandmarkEvent, OdometryEvent, Timeline
from ..eval.trajectory import Trajectory
from ..sensors.polar import BiasedPolarLandmarkModel, PolarLandmarkModel

__all__ = ["DatasetEvents", "Variant", "read_events", "run", "main"]


@dataclasses.dataclass
class DatasetEvents:
    """A bag's odometry and landmark events (log-time order), ground truth and what the clouds were."""

    events: list
    ground_truth: Optional[Trajectory]
    polar: bool
    malformed: int
    read_time: float


def read_events(path: str | Path, dim: int, params: ReplayParams, group: type) -> DatasetEvents:
    """One pass over the bag: odometry (fast CDR decoder), landmark clouds (polar or Cartesian), ground truth."""
    t0 = time.perf_counter()
    events: list = []
    gts, gtp = [], []
    malformed = 0
    polar = None
    with bagio.open_bag(path) as bag:
        topics = bag.topics
        for name in (params.odom_topic, params.landmarks_topic):
            if name not in topics:
                raise ValueError(f"{path}: topic {name} not in the bag")
        decode = bagio.TwistDecoder(topics[params.odom_topic].msgtype,
                                    None if params.twist_covariance is None else np.diag(params.twist_covariance))
        wanted = [params.odom_topic, params.landmarks_topic]
        if params.ground_truth_topic in topics:
            wanted.append(params.ground_truth_topic)
        for raw in bag.raw(wanted):
            try:
                if raw.topic == params.odom_topic:
                    r = decode(raw.data)
                    if r.covariance is None:
                        raise MessageError("no_covariance")
                    events.append(OdometryEvent(r.stamp_ns, r.twist, r.covariance))
                elif raw.topic == params.landmarks_topic:
                    msg = bag.deserialize(raw.data, raw.msgtype)
                    p = is_polar_cloud(msg)
                    if polar is None:
                        polar = p
                    elif p != polar:
                        raise MessageError("mixed_field_sets")
                    lm = polar_landmarks_from_cloud(msg, dim) if p else landmarks_from_cloud(msg, dim)
                    events.append(LandmarkEvent(lm.stamp_ns, lm.ids.astype(np.int64), lm.points, lm.covariances))
                else:
                    r = pose_from_message(bag.deserialize(raw.data, raw.msgtype), SE3)
                    gts.append(r.stamp_ns)
                    gtp.append(r.pose.params)
            except (MessageError, ValueError):
                malformed += 1
    gt = None
    if gts:
        gt = Trajectory(np.asarray(gts, dtype=np.int64), SE3(np.asarray(gtp)))
        gt = gt.to_se2() if group is SE2 else gt
    return DatasetEvents(events, gt, bool(polar), malformed, time.perf_counter() - t0)


def restrict_range(events: Sequence, max_range: float, polar: bool) -> list:
    """The events with landmark readings at range ≥ max_range removed (the course's restricted variants)."""
    out = []
    for e in events:
        if isinstance(e, LandmarkEvent) and len(e.ids):
            pts = np.asarray(e.points)
            r = pts[:, 0] if polar else np.linalg.norm(pts, axis=1)
            keep = r < max_range
            e = LandmarkEvent(e.stamp_ns, np.asarray(e.ids)[keep], pts[keep], np.asarray(e.covariances)[keep])
        out.append(e)
    return out


@dataclasses.dataclass(frozen=True)
class Variant:
    """How the filter models the data (``docs/datasets.md``).

    range_bias_sigma: prior σ [m] of a constant range bias per landmark, estimated in the state (0: none).
    bearing_bias_sigma: same for a constant bearing bias per landmark [rad] (0: none; needs range_bias_sigma).
    odom_bias_sigma / odom_bias_density: prior σ and random-walk PSD of an additive odometry-twist bias
        (vx, vy, ω) (None: no odometry-bias states).
    odom_scale: factor on the odometry covariance (1: the stated variances).
    landmark_scale: factor on the landmark covariances.
    lateral_sigma: σ [m/s] of a sideways body velocity added to the odometry covariance (0: none; the stated
        noise of a wheeled robot has none, but the body frame of the ground truth need not be the wheels' frame).
    """

    range_bias_sigma: float = 0.0
    bearing_bias_sigma: float = 0.0
    odom_bias_sigma: Optional[Sequence[float]] = None
    odom_bias_density: Any = 0.0
    odom_scale: float = 1.0
    landmark_scale: float = 1.0
    lateral_sigma: float = 0.0


def _build(group: type, params: ReplayParams, lmap: LandmarkMap, X0: Any, P0: np.ndarray, polar: bool,
           variant: Variant) -> tuple[Timeline, int]:
    """The ESKF in its Timeline for ``variant``; returns it and the pose's DoF (the first block)."""
    S = pose_element(group, params.sensor_extrinsic, "sensor_extrinsic")
    blocks, covs = [X0], [P0]
    odom_block = lm_block = bb_block = None
    if variant.odom_bias_sigma is not None:
        odom_block = len(blocks)
        blocks.append(Rn(np.zeros(group.DoF)))
        covs.append(np.diag(np.broadcast_to(np.asarray(variant.odom_bias_sigma, float), (group.DoF,)) ** 2))
    if variant.range_bias_sigma > 0:
        lm_block = len(blocks)
        blocks.append(Rn(np.zeros(len(lmap))))
        covs.append(variant.range_bias_sigma ** 2 * np.eye(len(lmap)))
        if variant.bearing_bias_sigma > 0:
            bb_block = len(blocks)
            blocks.append(Rn(np.zeros(len(lmap))))
            covs.append(variant.bearing_bias_sigma ** 2 * np.eye(len(lmap)))
    bundle = len(blocks) > 1
    if bundle:
        X = Bundle(*blocks)
        n = sum(c.shape[0] for c in covs)
        P = np.zeros((n, n))
        o = 0
        for c in covs:
            P[o:o + c.shape[0], o:o + c.shape[0]] = c
            o += c.shape[0]
    else:
        X, P = X0, P0
    if lm_block is not None:
        if not polar:
            raise ValueError("landmark bias states need the polar model")
        model: Any = BiasedPolarLandmarkModel(BiasedPolarLandmarkModel.index_from_map(lmap), S, pose_block=0,
                                              bias_block=lm_block, bearing_bias_block=bb_block)
    elif polar:
        model = PolarLandmarkModel(S)
    else:
        model = CartesianLandmarkModel(S)
    if odom_block is not None:
        process: Any = BiasedTwistModel(variant.odom_bias_density, pose_block=0, bias_block=odom_block)
    else:
        process = BodyTwistModel(0)
    eskf = make_eskf(X, P, gate_probability=params.gate_probability, landmark_model=model, process_model=process)
    return Timeline(eskf, lmap, lag=params.lag, noise=params.noise), group.DoF


def _scaled(events: Sequence, odom_scale: float, landmark_scale: float, lateral_sigma: float = 0.0) -> list:
    if odom_scale == 1.0 and landmark_scale == 1.0 and lateral_sigma == 0.0:
        return list(events)
    out = []
    for e in events:
        if isinstance(e, OdometryEvent):
            C = np.array(e.covariance, dtype=np.float64).reshape(6, 6) * odom_scale
            C[1, 1] += lateral_sigma ** 2
            C.setflags(write=False)
            e = OdometryEvent(e.stamp_ns, e.twist, C)
        else:
            e = LandmarkEvent(e.stamp_ns, e.ids, e.points, np.asarray(e.covariances) * landmark_scale)
        out.append(e)
    return out


def run(
    outdir: str | Path,
    *,
    variant: Variant = Variant(),
    max_range: Optional[float] = None,
    data: Optional[DatasetEvents] = None,
    params: Optional[ReplayParams] = None,
) -> dict:
    """Filter an imported dataset (OUTDIR with its .mcap, map.yaml, params.yaml) and evaluate it.

    Returns a dict of the figures (ATE, heading/rotation RMSE, mean NEES, dead reckoning, counts, times), the
    :class:`~lie_estimation.eval.metrics.Report` under ``"report"`` and the estimate under ``"estimate"``.
    """
    outdir = Path(outdir)
    bags = sorted(outdir.glob("*.mcap"))
    if len(bags) != 1:
        raise FileNotFoundError(f"{outdir}: expected exactly one .mcap, found {len(bags)}")
    lmap = LandmarkMap.from_yaml(outdir / "map.yaml")
    params = params or ReplayParams.from_yaml(outdir / "params.yaml")
    group = SE2 if (params.mode or ("se2" if lmap.dim == 2 else "se3")) == "se2" else SE3
    t0 = time.perf_counter()
    data = data or read_events(bags[0], lmap.dim, params, group)
    events = data.events if max_range is None else restrict_range(data.events, max_range, data.polar)
    events = _scaled(events, variant.odom_scale, variant.landmark_scale, variant.lateral_sigma)
    X0, P0 = initial_state(group, params, data.ground_truth)
    tl, k = _build(group, params, lmap, X0, P0, data.polar, variant)
    t1 = time.perf_counter()
    estimates = []
    for e in events:
        estimates.extend(tl.add(e))
    estimates.extend(tl.flush())
    filter_time = time.perf_counter() - t1
    kept = [e for e in estimates if not e.revised]
    nis, dofs = [], []
    for e in kept:
        for c in e.corrections:
            if c.accepted:
                nis.append(c.d2)
                dofs.append(c.dof)
    poses, covs = [], []
    for e in kept:
        X, P = e.X, e.P
        poses.append((X.elements[0] if isinstance(X, Bundle) else X).params)
        covs.append(P[:k, :k])
    est = Trajectory.from_sequence([e.stamp_ns for e in kept], group(np.stack(poses)), np.stack(covs),
                                   duplicates="last")
    dr = dead_reckoning(data.events, X0, group)
    stats = tl.eskf.stats.as_dict()
    report = evaluate(est, data.ground_truth, max_dt=params.max_dt, rpe_distance=params.rpe_distance,
                      alignment=params.alignment, nis=(np.asarray(nis), np.asarray(dofs, dtype=int)),
                      dead_reckoning=dr, counters=stats, run_time=time.perf_counter() - t0)
    final = tl.eskf.X
    biases = None
    if isinstance(final, Bundle) and variant.range_bias_sigma > 0:
        biases = final.elements[-1 if variant.bearing_bias_sigma == 0 else -2].params.tolist()
    return {
        "model": "polar" if data.polar else "cartesian",
        "max_range": max_range,
        "variant": dataclasses.asdict(variant),
        "ate_m": report.ate_position,
        "rotation_rmse_rad": report.ate_rotation,
        "mean_nees": None if report.nees is None else report.nees.mean,
        "dead_reckoning_ate_m": report.dead_reckoning_ate_position,
        "accepted": stats["accepted"],
        "gated": stats["gated"],
        "malformed": data.malformed,
        "read_time_s": data.read_time,
        "filter_time_s": filter_time,
        "range_biases_m": biases,
        "report": report,
        "estimate": est,
        "ground_truth": data.ground_truth,
        "dead_reckoning": dr,
    }


def _figures(res: dict) -> dict:
    return {k: v for k, v in res.items() if k not in ("report", "estimate", "ground_truth", "dead_reckoning")}


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lie_estimation.pipelines.study", description=__doc__.split("\n")[0])
    p.add_argument("outdir", type=Path, help="directory written by `localisation import`")
    p.add_argument("--max-range", type=float, help="use only readings with range < R [m]")
    p.add_argument("--range-bias", type=float, default=0.0, metavar="SIGMA",
                   help="estimate a constant range bias per landmark with prior sigma [m]")
    p.add_argument("--bearing-bias", type=float, default=0.0, metavar="SIGMA",
                   help="also a constant bearing bias per landmark with prior sigma [rad]")
    p.add_argument("--odom-bias", type=float, nargs=3, metavar=("SV", "SVY", "SW"),
                   help="estimate an additive odometry bias (vx, vy, w) with these prior sigmas")
    p.add_argument("--odom-bias-density", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("QV", "QVY", "QW"),
                   help="random-walk PSD of the odometry bias")
    p.add_argument("--odom-scale", type=float, default=1.0, help="factor on the odometry covariance")
    p.add_argument("--landmark-scale", type=float, default=1.0, help="factor on the landmark covariances")
    p.add_argument("--lateral-sigma", type=float, default=0.0, metavar="SIGMA",
                   help="add a sideways-velocity noise of this sigma [m/s] to the odometry covariance")
    p.add_argument("--plot", type=Path, metavar="FIG.png", help="trajectory, errors with bounds and NEES")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = p.parse_args(argv)
    v = Variant(a.range_bias, a.bearing_bias, a.odom_bias, tuple(a.odom_bias_density), a.odom_scale,
                a.landmark_scale, a.lateral_sigma)
    res = run(a.outdir, variant=v, max_range=a.max_range)
    if a.plot is not None:
        plot_run(a.plot, res["estimate"], res["ground_truth"], report=res["report"],
                 dead_reckoning=res["dead_reckoning"], title=f"{a.outdir.name}: ESKF ({res['model']} model)")
    if a.json:
        print(json.dumps(_figures(res), indent=2, default=float))
    else:
        print(res["report"].table())
        print(json.dumps(_figures(res), default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
