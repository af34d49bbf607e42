"""Offline replay: run the ESKF over a bag in the project's schema and evaluate it against ground truth.

The pipeline has three stages, kept apart so that each can be timed and reused:

1. :func:`read_bag` decodes the odometry, landmark and ground-truth topics into events (the I/O; malformed
   messages are counted, never fatal);
2. :func:`run_filter` feeds the events, in log-time order, through a :class:`~lie_estimation.filter.timeline.Timeline`
   around an :class:`~lie_estimation.filter.eskf.ESKF` — the same objects and the same order as the live node;
3. :func:`replay` adds the dead reckoning and the metrics (:func:`lie_estimation.eval.metrics.evaluate`).

Parameters (:class:`ReplayParams`) come from a YAML file with the keys documented on the class; the command line
front end is ``localisation replay`` (``lie_estimation/cli/replay.py``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from ..eval.metrics import evaluate
from ..eval.trajectory import Trajectory
from ..filter.adaptation import noise_summary
from ..filter.assembly import calibration_estimate, make_filter
from ..filter.auto_start import describe_start, make_auto_filter, resolve_start
from ..filter.params import ParameterValueError, initial_state
from ..filter.timeline import Estimate, LandmarkEvent, OdometryEvent, Timeline, stack_estimates
from ..io import bagio
from ..io.cdr import pose_stamped_cdr
from ..io.clouds import decode_landmarks
from ..io.messages import MessageError, MessageTypes, pose_from_message, pose_with_covariance_stamped
from ..lie import se2 as _se2
from ..lie import se3 as _se3
from ..lie.bundle import Bundle
from ..lie.kernels import SCALAR
from ..lie.se2 import SE2
from ..lie.se23 import SE23
from ..lie.se3 import SE3
from ..sensors.base import model_for_field_set
from ..sensors.landmarks import LandmarkMap
from .imu_inputs import alignment_of, imu_events, imu_notes
from .inputs import bag_landmark_dimension, choose_group, cloud_dimension
from .params import InputMismatchError, ReplayParams

__all__ = [
    "ReplayParams", "ParameterValueError", "InputMismatchError", "BagEvents", "FilterRun", "ReplayResult",
    "read_bag", "run_filter", "replay", "write_output", "choose_group", "rejection_summary",
    "bag_landmark_dimension", "cloud_dimension",
]

REPLAY_BATCH = 256
"""Odometry (IMU) messages the replay's Timeline holds for one batched prediction, for a filter that batches
(``ESKF.batch_predictions``: the ``imu`` model's; filter/imu_batch.py). The node predicts each message at once."""

Progress = Optional[Callable[[str, float], None]]
"""Called as progress(stage, fraction done) now and then, for a progress bar."""


# ----------------------------------------------------------------------------------------------------------------
# Stage 1: the bag
# ----------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class BagEvents:
    """What :func:`read_bag` decoded: filter events in log-time order, ground truth, and counts."""

    events: list
    ground_truth: Optional[Trajectory]
    counts: dict
    messages: int
    unknown_ids: set
    landmark_frames: set
    field_set: str
    """The landmark clouds' PointCloud2 field set (:func:`lie_estimation.io.clouds.field_set_of`: ``cartesian``,
    ``polar``, ``stereo`` or a plug-in's), which names the landmark model (``cartesian`` when there are none)."""
    read_time: float
    truncation: Optional[str] = None
    """How much of a damaged bag could not be read (:attr:`lie_estimation.io.bagio.Bag.truncation`), None if whole."""
    landmarks_read: bool = True
    """Whether the landmark topic was read (False: no map or no such topic, dead reckoning)."""

    @property
    def polar(self) -> bool:
        """The landmark clouds are range and bearing (and elevation)."""
        return self.field_set == "polar"

    @property
    def stereo(self) -> bool:
        """The landmark clouds are stereo pixel quadruples (points (k, 4))."""
        return self.field_set == "stereo"


def _have(topics: dict) -> str:
    return ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(topics.items())) or "none"


def read_bag(
    path: str | Path, landmark_map: Optional[LandmarkMap], params: ReplayParams, group: type,
    progress: Progress = None
) -> BagEvents:
    """Decode the bag's schema topics into timeline events (odometry, landmarks) and the ground truth.

    Without a map (``landmark_map`` None) the landmark topic is not read: the events are odometry alone (dead
    reckoning). A bag without the landmark topic is read the same way.
    """
    t0 = time.perf_counter()
    bag = bagio.open_bag(path)
    with bag:
        topics = bag.topics
        imu_only = params.imu_model == "imu"  # the IMU drives the prediction: no odometry needed (imu_inputs.py)
        if params.odom_topic not in topics and not imu_only:
            raise ValueError(f"{path}: required topic {params.odom_topic} not in the bag (it has: {_have(topics)})"
                             + (f"; {bag.truncation}" if bag.truncation else ""))
        use_landmarks = landmark_map is not None and params.landmarks_topic in topics
        if landmark_map is None:
            landmark_map = LandmarkMap([], dim=group.dim)
        odom_type = topics[params.odom_topic].msgtype if params.odom_topic in topics else bagio.ODOMETRY
        if odom_type not in (bagio.ODOMETRY, bagio.TWIST_WITH_COVARIANCE_STAMPED, bagio.TWIST_STAMPED):
            raise ValueError(f"{path}: {params.odom_topic} has type {odom_type}, not an odometry or twist message")
        default_cov = None if params.twist_covariance is None else np.diag(params.twist_covariance)
        if odom_type == bagio.TWIST_STAMPED and default_cov is None:
            raise ValueError(f"{params.odom_topic} is TwistStamped (no covariance): set twist_covariance")
        decode_twist = bagio.TwistDecoder(odom_type, default_cov)
        gt_topic = params.ground_truth_topic if params.ground_truth_topic in topics else None
        gt_type = topics[gt_topic].msgtype if gt_topic else None
        wanted = ([params.odom_topic] * (params.odom_topic in topics)
                  + ([params.landmarks_topic] if use_landmarks else [])
                  + ([gt_topic] if gt_topic else []))
        counts = {"odometry": 0, "landmark_messages": 0, "ground_truth": 0, "malformed": 0,
                  "malformed_odometry": 0, "malformed_landmarks": 0, "malformed_ground_truth": 0}
        events: list = []
        gt_stamps: list = []
        gt_params: list = []
        unknown: set = set()
        frames: set = set()
        field_sets: set = set()
        floor = None if params.twist_variance_floor is None else np.asarray(params.twist_variance_floor, float)
        floored: tuple = (None, None)
        known = set(int(i) for i in landmark_map.ids)
        messages = 0
        dim = landmark_map.dim
        total = max(1, sum(topics[t].count for t in wanted))
        for raw in bag.raw(wanted):
            messages += 1
            if progress is not None and not messages & 1023:
                progress("reading", messages / total)
            try:
                if raw.topic == params.odom_topic:
                    r = decode_twist(raw.data)
                    if r.covariance is None:
                        raise MessageError("no_covariance", "odometry twist without covariance")
                    cov = r.covariance
                    if floor is not None:
                        # the decoder reuses one read-only array while the bytes repeat: floor each array once
                        if cov is not floored[0]:
                            c = np.array(cov)
                            c[np.diag_indices(6)] = np.maximum(np.diag(c), floor)
                            c.setflags(write=False)
                            floored = (cov, c)
                        cov = floored[1]
                    events.append(OdometryEvent(r.stamp_ns, r.twist, cov))
                    counts["odometry"] += 1
                elif raw.topic == params.landmarks_topic:
                    # decoded by the decoder of the field set it carries (docs/bag_schema.md), the model's name
                    field_set, lm = decode_landmarks(bag.deserialize(raw.data, raw.msgtype), dim)
                    field_sets.add(field_set)
                    unknown.update(int(i) for i in lm.ids if int(i) not in known)
                    frames.add(lm.frame_id)
                    events.append(LandmarkEvent(lm.stamp_ns, lm.ids, lm.points, lm.covariances))
                    counts["landmark_messages"] += 1
                else:
                    p = None
                    if gt_type == bagio.POSE_STAMPED:
                        try:
                            stamp, p = pose_stamped_cdr(raw.data)
                        except MessageError:
                            pass
                    if p is None:
                        r = pose_from_message(bag.deserialize(raw.data, raw.msgtype), SE3)
                        stamp, p = r.stamp_ns, r.pose.params
                    gt_stamps.append(stamp)
                    gt_params.append(p)  # validated below, all at once
                    counts["ground_truth"] += 1
            except (MessageError, ValueError):
                counts["malformed"] += 1
                counts["malformed_" + ("odometry" if raw.topic == params.odom_topic else
                                       "landmarks" if raw.topic == params.landmarks_topic else "ground_truth")] += 1
        truncation = bag.truncation
    if params.imu_model is not None:  # the IMU's predictions in place of the odometry's (pipelines/imu_inputs.py)
        events, imu_counts = imu_events(path, params, events)
        counts.update(imu_counts)
    ground_truth = None
    if gt_stamps:
        stamps = np.asarray(gt_stamps, dtype=np.int64)
        p = np.asarray(gt_params, dtype=np.float64)
        q = np.linalg.norm(p[:, 3:], axis=1)
        good = np.isfinite(p).all(axis=1) & (np.abs(q - 1.0) <= 1e-6)
        counts["malformed"] += int(np.count_nonzero(~good))
        counts["malformed_ground_truth"] += int(np.count_nonzero(~good))
        counts["ground_truth"] -= int(np.count_nonzero(~good))
        order = np.argsort(stamps[good], kind="stable")
        stamps, p = stamps[good][order], p[good][order]
        keep = np.concatenate([[True], np.diff(stamps) > 0])  # the schema asks for unique stamps; keep the first
        if keep.any() and len(stamps):
            traj = Trajectory(stamps[keep], SE3(p[keep]))
            ground_truth = traj.to_se2() if group is SE2 else traj
    if len(field_sets) > 1:
        raise ValueError(f"{path}: {params.landmarks_topic} mixes landmark field sets "
                         f"({', '.join(sorted(field_sets))})")
    field_set = field_sets.pop() if field_sets else "cartesian"
    if field_set == "stereo" and dim != 3:
        raise ValueError(f"{path}: stereo pixel clouds need a 3D map (SE3), the map is {dim}D")
    return BagEvents(events, ground_truth, counts, messages, unknown, frames, field_set, time.perf_counter() - t0,
                     truncation, use_landmarks)


# ----------------------------------------------------------------------------------------------------------------
# Stage 2: the filter
# ----------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class FilterRun:
    """The estimates of :func:`run_filter` (one per processed event, revisions last) and the counters."""

    estimates: Trajectory
    nis: tuple
    counters: dict
    run_time: float
    raw: list
    calibration: Optional[dict] = None
    """The self-calibration states at the end (:func:`calibration_estimate`), None without them."""
    noise: Optional[dict] = None
    """The noise scales in use at the end and the innovation whiteness (:func:`noise_summary`), None if the
    filter has no monitor."""


def run_filter(events: Sequence, timeline: Timeline, progress: Progress = None) -> FilterRun:
    """Feed the events one by one, as a live node receives them, and collect every estimate."""
    t0 = time.perf_counter()
    out: list[Estimate] = []
    add = timeline.add
    n = max(1, len(events))
    for i, ev in enumerate(events):
        out.extend(add(ev))
        if progress is not None and not i & 1023:
            progress("filter", i / n)
    out.extend(timeline.flush())
    run_time = time.perf_counter() - t0
    nis_values, nis_dofs = [], []
    for e in out:
        if not e.revised:
            for c in e.corrections:
                if c.accepted:
                    nis_values.append(c.d2)
                    nis_dofs.append(c.dof)
    stamps = [e.stamp_ns for e in out]
    group = timeline.eskf.group
    if out:
        params, P = stack_estimates(out)
        if issubclass(group, Bundle) and group.types[0] is SE23:  # the IMU filter: the SE3 pose of the extended pose
            idx = [0, 1, 2, 6, 7, 8]
            poses, covs = SE3(params[:, :7]), P[:, idx][:, :, idx]  # the Bundle's parameters start with SE23's
        elif issubclass(group, Bundle):  # a self-calibrating filter: report the pose (block 0) and its marginal
            k = group.types[0].DoF
            poses, covs = group.types[0](params[:, group._param_slices[0]]), P[:, :k, :k]
        else:
            poses, covs = group(params), P
    if issubclass(group, Bundle):
        group = SE3 if group.types[0] is SE23 else group.types[0]
    if out:
        est = Trajectory.from_sequence(stamps, poses, covs, duplicates="last")
    else:
        est = Trajectory(np.zeros(0, dtype=np.int64), group.identity((0,)), np.zeros((0, group.DoF, group.DoF)))
    counters = dict(timeline.eskf.stats.as_dict())
    counters.update({f"timeline_{k}": v for k, v in timeline.stats.as_dict().items()})
    return FilterRun(est, (np.asarray(nis_values), np.asarray(nis_dofs, dtype=int)), counters, run_time, out,
                     calibration_estimate(timeline), noise_summary(timeline.eskf))


_COMPOSE = {SE2: _se2._compose, SE3: _se3._compose}


def dead_reckoning(events: Sequence, X0: Any, group: type) -> Optional[Trajectory]:
    """The odometry twists integrated from X0 with the filter's interval rule (twist at t_k over (t_{k-1}, t_k])."""
    odo = [e for e in events if isinstance(e, OdometryEvent)]
    if len(odo) < 2:
        return None
    odo.sort(key=lambda e: e.stamp_ns)
    stamps = np.array([e.stamp_ns for e in odo], dtype=np.int64)
    tw = np.stack([np.asarray(e.twist, dtype=np.float64) for e in odo])
    if group is SE2 and tw.shape[1] == 6:
        tw = tw[:, [0, 1, 5]]
    dt = np.diff(stamps) * 1e-9
    # One Exp per step in a batch, then the running product X ∘ E (eqs. 155, 171) on Python floats: the group's own
    # component kernel, which is what X @ E runs for single elements, without the dispatch of each product.
    compose = _COMPOSE[group]
    x = tuple(X0.params.tolist())
    params = [x]
    for e in group.exp(tw[1:] * dt[:, None]).params.tolist():
        x = compose(SCALAR, *x, *e)
        params.append(x)
    params = np.array(params)
    keep = np.concatenate([[True], np.diff(stamps) > 0])
    return Trajectory(stamps[keep], group(params[keep]))


# ----------------------------------------------------------------------------------------------------------------
# Stage 3: everything together
# ----------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class ReplayResult:
    params: ReplayParams
    group: type
    landmark_map: LandmarkMap
    bag: BagEvents
    run: FilterRun
    dead_reckoning: Optional[Trajectory]
    report: Any
    total_time: float
    dead_reckoning_only: bool = False
    """No landmark was used (no map, or no landmark topic in the bag): the estimate is dead reckoning."""
    notes: list = dataclasses.field(default_factory=list)
    """Lines the report must show first (dead reckoning, a truncated bag)."""
    rejections: dict = dataclasses.field(default_factory=dict)
    """:func:`rejection_summary` of the run."""
    filter: Any = None
    """The filter at the end of the run (with ``mapping``, a :class:`~lie_estimation.filter.mapping.MappingFilter`
    holding the landmarks it built)."""
    start: dict = dataclasses.field(default_factory=dict)
    """How the run started (:func:`lie_estimation.filter.auto_start.describe_start`): ``start`` and, for ``auto``,
    ``commit_time_s``, ``relocalisations``, the lost and recovery times."""


def rejection_summary(bag: BagEvents, counters: dict) -> dict:
    """What share of the inputs the run did not use, by reason (``docs/metrics.md``, "Rejected inputs").

    Two fractions, of landmark *readings* (one per landmark in a cloud: gated, invalid, unknown id) and of
    *messages* (malformed, dropped as too late, invalid odometry), and ``rejected_fraction``, the larger one.
    ``no_reading_accepted`` is true when landmark readings were offered and none was accepted (always an error).
    """
    accepted = int(counters.get("accepted", 0))
    rejected_readings = {k: int(counters.get(k, 0)) for k in ("gated", "invalid", "unknown_id")}
    offered = accepted + sum(rejected_readings.values())
    messages = int(bag.messages)
    rejected_messages = {"malformed": int(bag.counts.get("malformed", 0)),
                         "dropped_too_late": int(counters.get("timeline_too_late", 0)),
                         "invalid_odometry": int(counters.get("timeline_invalid_odometry", 0))}
    f_readings = sum(rejected_readings.values()) / offered if offered else 0.0
    f_messages = min(1.0, sum(rejected_messages.values()) / messages) if messages else 0.0
    landmark_messages = int(bag.counts.get("landmark_messages", 0)) + int(bag.counts.get("malformed_landmarks", 0))
    return {
        "landmark_readings": offered,
        "accepted_readings": accepted,
        "rejected_readings": rejected_readings,
        "readings_rejected_fraction": f_readings,
        "messages": messages,
        "rejected_messages": rejected_messages,
        "messages_rejected_fraction": f_messages,
        "rejected_fraction": max(f_readings, f_messages),
        # readings existed (decoded, or in clouds that could not be decoded or came too late) and none was used
        "no_reading_accepted": bool(bag.landmarks_read and accepted == 0 and landmark_messages > 0 and (
            offered > 0 or bag.counts.get("malformed_landmarks", 0) > 0 or rejected_messages["dropped_too_late"] > 0)),
    }


def replay(
    bag_path: str | Path,
    map_path: str | Path | LandmarkMap | None,
    params: ReplayParams | None = None,
    progress: Progress = None,
) -> ReplayResult:
    """Read, filter and evaluate one bag; raises FileNotFoundError/ValueError with a clear message on bad input.

    ``map_path`` None, or a bag without the landmark topic, is a dead-reckoning replay: the filter runs on the
    odometry alone (:attr:`ReplayResult.dead_reckoning_only`, said in :attr:`ReplayResult.notes`).
    """

    params = params or ReplayParams()
    if map_path is None or isinstance(map_path, LandmarkMap):
        landmark_map = map_path
    else:
        landmark_map = LandmarkMap.from_yaml(map_path)
    t0 = time.perf_counter()  # after the map: its loading is not part of the messages/s
    cloud = bag_landmark_dimension(bag_path, params)
    group = choose_group(params, landmark_map, map_path, cloud, params.landmarks_topic)
    if params.mapping and landmark_map is None:  # live mapping from nothing: every landmark is new
        landmark_map = LandmarkMap([], dim=group.dim)
    # the start: the default (initial_pose null) is auto where it can work; an explicit auto that cannot fails here,
    # before the bag is read, and again once it is known whether any landmark reading was decoded
    resolve_start(params, landmark_map, group.dim)
    bag = read_bag(bag_path, landmark_map, params, group, progress)
    start, start_note = resolve_start(params, landmark_map, group.dim, landmarks=bag.landmarks_read)
    notes: list = []
    if bag.truncation:
        notes.append(f"warning: {bag.truncation}")
    if not bag.landmarks_read:
        why = (f"no {params.landmarks_topic} topic in the bag" if landmark_map is not None
               else "no landmark map given" + ("" if cloud is None else
                                               f" ({params.landmarks_topic} is in the bag but not used)"))
        notes.append(f"dead reckoning: {why}; the estimate is the odometry integrated from the initial pose")
        if landmark_map is None:
            landmark_map = LandmarkMap([], dim=group.dim)
    if bag.counts["odometry"] == 0 and not (params.imu_model == "imu" and bag.counts.get("imu")):
        raise ValueError(f"{bag_path}: no valid odometry message on {params.odom_topic}")
    if bag.unknown_ids and not params.mapping:
        ids = sorted(bag.unknown_ids)
        shown = ", ".join(map(str, ids[:10])) + (" ..." if len(ids) > 10 else "")
        raise ValueError(
            f"the map {map_path} is missing landmark id(s) seen in the bag: {shown} ({len(ids)} in all); "
            "use the map the bag was recorded with"
        )
    sensor_frames = bag.landmark_frames - {bagio.BASE_FRAME, ""}
    if sensor_frames and params.sensor_extrinsic is None:
        raise ValueError(
            f"landmark clouds are in frame(s) {', '.join(sorted(sensor_frames))}, not {bagio.BASE_FRAME}: "
            "set sensor_extrinsic (the base_link -> sensor pose) in the parameters"
        )
    X0, P0 = initial_state(group, dataclasses.replace(params, initial_pose=start), bag.ground_truth)
    model = model_for_field_set(bag.field_set)
    alignment = None
    notes += imu_notes(bag.counts) if params.imu_model is not None else []
    if params.imu_model == "imu" and params.imu_static_alignment:  # docs/eskf.md, "IMU"
        alignment = alignment_of(bag.events, params)
        notes.append("static alignment: " + ("no stationary first second, the priors are used" if alignment is None
                                              else f"roll {alignment.roll:.4f}, pitch {alignment.pitch:.4f} rad and "
                                              f"the gyro bias from {alignment.n} readings"))
    auto = start == "auto"
    timeline = (make_auto_filter(group, params, landmark_map, model) if auto
                else make_filter(group, params, landmark_map, X0, P0, model=model, imu_alignment=alignment,
                                 monitor=True))
    if type(timeline) is Timeline and getattr(timeline.eskf, "batch_predictions", False):  # offline: IMU runs together
        timeline.batch = REPLAY_BATCH
    run = run_filter(bag.events, timeline, progress)
    start_line, start_info = describe_start(start, timeline, bag.events[0].stamp_ns if bag.events else None)
    notes += [start_line] + ([start_note] if start_note else [])
    if start_note:
        start_info["fallback"] = start_note
    if params.imu_model is not None:  # IMU events: no twists to dead-reckon
        dr = None
    elif auto and len(run.estimates):  # dead reckoning from the commit: the same start as the estimate
        t_c = int(run.estimates.stamps[0])
        dr = dead_reckoning([e for e in bag.events if e.stamp_ns >= t_c], run.estimates.poses[0], group)
    else:
        dr = dead_reckoning(bag.events, X0, group)
    counters = dict(run.counters)
    counters.update({k: v for k, v in start_info.items() if isinstance(v, (int, float)) and k != "start"})
    if params.mapping:  # live mapping's counters and the landmarks it holds (lie_estimation.filter.mapping)
        counters.update(timeline.eskf.counts, landmarks_in_state=len(timeline.eskf.landmark_ids))
    counters["malformed_messages"] = bag.counts["malformed"]
    total = time.perf_counter() - t0
    report = evaluate(
        run.estimates, bag.ground_truth, max_dt=params.max_dt, rpe_distance=params.rpe_distance,
        alignment=params.alignment, nis=run.nis, dead_reckoning=dr, counters=counters,
        messages=bag.messages, run_time=total,
    )
    return ReplayResult(params, group, landmark_map, bag, run, dr, report, total, not bag.landmarks_read, notes,
                        rejection_summary(bag, run.counters), timeline.eskf, start_info)


def write_output(result: ReplayResult, bag_path: str | Path, out_path: str | Path, overwrite: bool = True) -> None:
    """Copy the input bag with the estimates on /localisation/pose (:func:`write_estimates`)."""
    write_estimates(bag_path, out_path, result.run.estimates, overwrite=overwrite)


def write_estimates(bag_path: str | Path, out_path: str | Path, est: Trajectory, overwrite: bool = True) -> None:
    """Copy every topic of the input bag and add ``est`` on /localisation/pose (PoseWithCovarianceStamped in
    ``map``), in log-time order, each estimate logged at its stamp.

    An estimate topic already in the input (a previous result) is replaced, not interleaved with the new one.
    The input's rosbag2 custom_data, MCAP metadata records and attachments are copied. Written through
    :class:`bagio.BagWriter`: staged next to ``out_path`` and renamed into place when complete.
    """

    types = MessageTypes.rosbags(bagio.typestore())
    extras = bagio.read_extras(bag_path)
    with bagio.open_bag(bag_path) as src, bagio.BagWriter(out_path, overwrite=overwrite) as out:
        out.copy_extras(extras)
        out.add_topic(bagio.POSE_TOPIC, bagio.POSE_WITH_COVARIANCE_STAMPED)
        k = 0

        def flush_until(t: int) -> None:
            nonlocal k
            while k < len(est) and int(est.stamps[k]) <= t:
                stamp = int(est.stamps[k])
                msg = pose_with_covariance_stamped(est.poses[k], est.covariances[k], stamp, types=types)
                out.write(bagio.POSE_TOPIC, stamp, msg)
                k += 1

        kept = [t for t in src.topics if t != bagio.POSE_TOPIC]
        for raw in src.raw(kept):
            out.write_raw(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
            flush_until(raw.log_time_ns)
        flush_until(np.iinfo(np.int64).max)
