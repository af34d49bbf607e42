"""Mapping accuracy study (issue 16): offline map error against GTSAM on the same factor graph, live map error
against offline, over simulated seeds; real data (Lost in the Woods, UTIAS dataset3) against the surveyed map.

    python scripts/mapping_study.py sim --group se2 --seeds 20 [--json OUT.json]
    python scripts/mapping_study.py sim --group se3 --seeds 20
    python scripts/mapping_study.py real OUT2D/... --params OUT2D/params.yaml --map OUT2D/map.yaml

``sim``: per seed a simulated run (se2: circle, se3: figure8; 30 s (--duration), odometry 50 Hz, landmarks 10 Hz, 30 random
landmarks), then (a) ``localisation map``'s pipeline (our LM) and GTSAM's LM from the same initial values on the
same graph (every factor a ``gtsam.CustomFactor`` with the residual and whitening of ours: motion
Log(X_i⁻¹X_j) − u, landmark X_i⁻¹·b − y, prior Log(X̄⁻¹X_0)), map RMSE after the rigid alignment for both;
(b) live mapping (``replay`` with ``mapping: true`` from no map): its final map RMSE, and the NEES of its
trajectory with the first pose as the frame (initial_sigma 1e-6: the map frame is the first pose, so the world-frame
prior uncertainty is not counted twice). ``real``: the map of a real bag offline and live against the survey
(aligned), and ``replay`` on the saved map against ``replay`` on the surveyed map (ATE, se2/se3-aligned).

GTSAM is only in the bench venv (bench/README.md); without it the GTSAM column reads n/a. Its factors are Python
callbacks, so GTSAM's time here (~30 s per 30-s run) is not a speed comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lie_estimation.eval.consistency import nees, nees_monte_carlo  # noqa: E402
from lie_estimation.eval.maps import in_truth_frame, map_error, match_by_position  # noqa: E402
from lie_estimation.eval.trajectory import associate  # noqa: E402
from lie_estimation.lie import GROUPS  # noqa: E402
from lie_estimation.lie.se2 import SE2  # noqa: E402
from lie_estimation.pipelines.mapping import map_bag  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402
from lie_estimation.pipelines.simulate import IdlessSimulationConfig, SimulationConfig, simulate  # noqa: E402
from lie_estimation.pipelines.smooth import smooth_bag  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from lie_estimation.smoothing.factors import LandmarkFactors, MotionFactors, PriorFactors  # noqa: E402
from lie_estimation.smoothing.solver import SolverOptions, optimize  # noqa: E402


# ---------------------------------------------------------------------------------------------------------------
# GTSAM on our graph
# ---------------------------------------------------------------------------------------------------------------
def _perm(group: type) -> np.ndarray:
    """Our tangent order → GTSAM's: SE2 (x, y, θ) both; SE3 ours (ρ, θ), GTSAM (ω, v)."""
    return np.arange(3) if group is SE2 else np.array([3, 4, 5, 0, 1, 2])


def gtsam_landmarks(graph, group: type) -> tuple[dict, float]:
    """Optimise ``graph`` (at its initial values) with GTSAM's LM; ({id: position}, seconds)."""
    import gtsam

    se2 = group is SE2
    P = gtsam.Pose2 if se2 else gtsam.Pose3
    perm = _perm(group)
    D = group.DoF
    sym = {}

    def key(k):
        if k not in sym:
            sym[k] = gtsam.symbol("x", k[1]) if k[0] == "x" else gtsam.symbol("l", k[1])
        return sym[k]

    def pose(params):
        M = group(params).matrix()
        return gtsam.Pose2(M[0, 2], M[1, 2], np.arctan2(M[1, 0], M[0, 0])) if se2 else gtsam.Pose3(M)

    values = gtsam.Values()
    for k in graph.keys():
        v = graph.value(k)
        if k[0] == "x":
            values.insert(key(k), pose(v.params))
        else:
            values.insert(key(k), np.asarray(v.params, dtype=np.float64))
    fg = gtsam.NonlinearFactorGraph()

    def between_log(a, b):
        """Log(a⁻¹b) in GTSAM order and its Jacobians wrt a and b (GTSAM's tangents)."""
        Ha, Hb = np.zeros((D, D), order="F"), np.zeros((D, D), order="F")
        E = a.between(b, Ha, Hb)
        HL = np.zeros((D, D), order="F")
        r = P.Logmap(E, HL)
        return r, HL @ Ha, HL @ Hb

    for batch in graph.factors:
        L = batch.sqrt_info
        if isinstance(batch, MotionFactors):
            for f, (ki, kj) in enumerate(zip(*batch.keys)):
                u = batch.increments[f][perm]
                noise = gtsam.noiseModel.Gaussian.SqrtInformation(L[f][:, perm])

                def err(this, vals, H, u=u):
                    a, b = vals.atPose2(this.keys()[0]) if se2 else vals.atPose3(this.keys()[0]), None
                    b = vals.atPose2(this.keys()[1]) if se2 else vals.atPose3(this.keys()[1])
                    r, Ja, Jb = between_log(a, b)
                    if H is not None:
                        H[0], H[1] = Ja, Jb
                    return r - u
                fg.add(gtsam.CustomFactor(noise, [key(ki), key(kj)], err))
        elif isinstance(batch, PriorFactors):
            for f, (k,) in enumerate(zip(*batch.keys)):
                mean = pose(batch.mean[f].params if batch.mean.shape else batch.mean.params)
                noise = gtsam.noiseModel.Gaussian.SqrtInformation(L[f][:, perm])

                def err(this, vals, H, mean=mean):
                    x = vals.atPose2(this.keys()[0]) if se2 else vals.atPose3(this.keys()[0])
                    r, _, Jx = between_log(mean, x)
                    if H is not None:
                        H[0] = Jx
                    return r
                fg.add(gtsam.CustomFactor(noise, [key(k)], err))
        elif isinstance(batch, LandmarkFactors):
            d = group.dim
            for f, (kx, kb) in enumerate(zip(*batch.keys)):
                y = batch.points[f]
                noise = gtsam.noiseModel.Gaussian.SqrtInformation(L[f])

                def err(this, vals, H, y=y):
                    x = vals.atPose2(this.keys()[0]) if se2 else vals.atPose3(this.keys()[0])
                    b = vals.atVector(this.keys()[1])
                    Dx, Db = np.zeros((d, D), order="F"), np.zeros((d, d), order="F")
                    q = x.transformTo(b, Dx, Db)
                    if H is not None:
                        H[0], H[1] = Dx, Db
                    return q - y
                fg.add(gtsam.CustomFactor(noise, [key(kx), key(kb)], err))
        else:
            raise TypeError(f"no GTSAM form for {type(batch).__name__}")
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-5)
    params.setAbsoluteErrorTol(1e-5)
    t = time.perf_counter()
    out = gtsam.LevenbergMarquardtOptimizer(fg, values, params).optimize()
    seconds = time.perf_counter() - t
    return {k[1]: np.asarray(out.atVector(sym[k])) for k in sym if k[0] == "b"}, seconds


# ---------------------------------------------------------------------------------------------------------------
# Simulated seeds
# ---------------------------------------------------------------------------------------------------------------
def sim_seed(group: str, seed: int, work: Path, use_gtsam: bool, duration: float = 30.0) -> dict:
    cfg = SimulationConfig(scenario="circle" if group == "se2" else "figure8", group=group, duration=duration,
                           odom_rate=50.0, seed=seed)
    sim = simulate(cfg)
    bag, truth = work / f"{group}_{seed}.mcap", work / f"{group}_{seed}_map.yaml"
    sim.write_bag(bag, overwrite=True)
    sim.write_map(truth, overwrite=True)
    ref = LandmarkMap.from_file(truth)
    params = ReplayParams(mode=group)
    row = {"seed": seed}
    t = time.perf_counter()
    ours = map_bag(bag, params, reference=ref)
    row["offline_rmse"], row["offline_s"] = ours.error.rmse, time.perf_counter() - t
    row["landmarks"] = ours.error.common
    if use_gtsam:
        start = smooth_bag(bag, None, params, options=SolverOptions(max_iterations=0), mode=group)
        ref_graph_lms, seconds = gtsam_landmarks(start.graph, start.group)
        row["gtsam_rmse"], row["gtsam_s"] = map_error(ref_graph_lms, ref).rmse, seconds
        # ours on the very same start (what map_bag did, checked)
        optimize(start.graph, SolverOptions())
        lms = {k[1]: start.graph.value(k).params for k in start.graph.keys() if k[0] == "b"}
        row["ours_same_start_rmse"] = map_error(lms, ref).rmse
        common = sorted(set(lms) & set(ref_graph_lms))
        row["ours_vs_gtsam_max_m"] = float(max(np.linalg.norm(lms[j] - ref_graph_lms[j]) for j in common))
    live_params = ReplayParams(mode=group, mapping=True, initial_sigma=1e-6)
    t = time.perf_counter()
    live = replay(bag, None, live_params)
    row["live_s"] = time.perf_counter() - t
    est = dict(zip(live.filter.landmark_ids, live.filter.landmarks))
    row["live_rmse"] = map_error(est, ref).rmse
    row["live_nees"] = live.report.to_dict()["nees"]["mean"]
    row["live_ate"] = live.report.ate_position
    assoc = associate(live.run.estimates, live.bag.ground_truth, live_params.max_dt)
    row["_nees"] = nees(assoc.est.poses, assoc.est.covariances, assoc.gt.poses)  # per epoch, for the MC test
    return row


def run_sim(args: argparse.Namespace) -> dict:
    try:
        import gtsam  # noqa: F401
        use_gtsam = not args.no_gtsam
    except ImportError:
        use_gtsam = False
        print("gtsam not importable: the GTSAM column reads n/a", file=sys.stderr)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in range(args.seeds):
            row = sim_seed(args.group, seed, Path(d), use_gtsam, args.duration)
            rows.append(row)
            print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()
                              if not k.startswith("_")}), flush=True)
    # the Monte Carlo NEES test (eval/consistency.py): the runs share their epochs (same duration and rates)
    k = min(len(r["_nees"]) for r in rows)
    mc = nees_monte_carlo(np.stack([r.pop("_nees")[:k] for r in rows]), GROUPS[args.group].DoF)
    off = np.array([r["offline_rmse"] for r in rows])
    live = np.array([r["live_rmse"] for r in rows])
    out = {"group": args.group, "seeds": args.seeds, "offline_rmse_mean": float(off.mean()),
           "live_rmse_mean": float(live.mean()), "live_over_offline_mean": float((live / off).mean()),
           "live_over_offline_max": float((live / off).max()),
           "live_nees_mean": float(np.mean([r["live_nees"] for r in rows])),
           "live_nees_mc": {"mean": mc.overall.mean, "interval": [mc.lower, mc.upper], "verdict":
                            mc.overall.verdict, "fraction_of_epochs_inside": mc.fraction_inside, "epochs": k}}
    if use_gtsam:
        g = np.array([r["gtsam_rmse"] for r in rows])
        out.update(gtsam_rmse_mean=float(g.mean()), ours_over_gtsam_mean=float((off / g).mean()),
                   ours_over_gtsam_max=float((off / g).max()),
                   ours_vs_gtsam_landmark_max_m=float(max(r["ours_vs_gtsam_max_m"] for r in rows)))
    print(json.dumps(out, indent=2))
    return {"summary": out, "rows": rows}


# ---------------------------------------------------------------------------------------------------------------
# Real data
# ---------------------------------------------------------------------------------------------------------------
def strip_ids(bag: Path, out: Path, topic: str) -> int:
    """A copy of ``bag`` whose landmark readings on ``topic`` carry no id (the id field set to NO_ID in every
    point, the rest of each cloud byte for byte); returns the number of clouds changed."""
    from rosbags.highlevel import AnyReader

    from lie_estimation.filter.association import NO_ID
    from lie_estimation.io.bag_write import BagWriter

    n = 0
    with AnyReader([bag]) as reader, BagWriter(out) as writer:
        for c in reader.connections:
            writer.add_topic(c.topic, c.msgtype)
        for c, t, raw in reader.messages():
            if c.topic == topic:
                msg = reader.deserialize(raw, c.msgtype)
                off = next(f.offset for f in msg.fields if f.name == "id")
                data = np.array(msg.data, dtype=np.uint8).reshape(-1, msg.point_step)
                data[:, off:off + 4] = np.frombuffer(np.uint32(NO_ID).tobytes(), dtype=np.uint8)
                msg.data = data.reshape(-1)
                raw = reader.typestore.serialize_cdr(msg, c.msgtype)
                n += 1
            writer.write_raw(c.topic, t, raw, c.msgtype)
    return n


def run_real(args: argparse.Namespace) -> dict:
    params = ReplayParams.from_yaml(args.params)
    survey = LandmarkMap.from_file(args.map)
    original = args.bag
    if args.no_ids:  # the same run, the ids removed: association on (docs/mapping.md)
        work = Path(tempfile.mkdtemp())
        stripped = work / "no_ids.mcap"
        print(f"{strip_ids(args.bag, stripped, params.landmarks_topic)} clouds stripped of their ids", flush=True)
        args = argparse.Namespace(**{**vars(args), "bag": stripped})
    align = "se2" if survey.dim == 2 else "se3"
    t = time.perf_counter()
    off = map_bag(args.bag, params, reference=survey)
    out = {"bag": str(args.bag), "offline_rmse": off.error.rmse, "offline_max": off.error.max,
           "landmarks": off.error.common, "offline_s": time.perf_counter() - t,
           "smoothed_ate": off.smooth.report.ate_position}
    with tempfile.TemporaryDirectory() as d:
        saved = Path(d) / "map.yaml"
        off.write(saved)
        ev = dataclasses.replace(params, alignment=align)
        # id-less readings are associated against a map only with mapping on (known landmarks stay fixed)
        on = dataclasses.replace(ev, mapping=True) if args.no_ids else ev
        on_saved = replay(args.bag, saved, on).report.ate_position
        on_survey = replay(original, survey, ev).report.ate_position  # the run with ids on the survey
        out.update(ate_on_saved=on_saved, ate_on_survey=on_survey, ate_ratio=on_saved / on_survey)
        if args.no_ids:
            out["ate_on_survey_no_ids"] = replay(args.bag, survey, on).report.ate_position
    if not args.no_live:
        live_params = dataclasses.replace(params, mapping=True)
        t = time.perf_counter()
        live = replay(args.bag, LandmarkMap({}, dim=survey.dim), live_params)
        est = dict(zip(live.filter.landmark_ids, live.filter.landmarks))
        if args.no_ids:  # automatic ids: matched to the survey's by position, in the ground truth's frame
            match = match_by_position(in_truth_frame(est, live.run.estimates, live.bag.ground_truth), survey)
            est = {match[k]: v for k, v in est.items() if k in match}
            out.update(live_spurious=len(live.filter.landmark_ids) - len(est), live_counts=live.filter.counts)
        e = map_error(est, survey)
        out.update(live_rmse=e.rmse, live_landmarks=e.common, live_s=time.perf_counter() - t,
                   live_ate=live.report.ate_position)
    print(json.dumps(out, indent=2))
    return out


# ---------------------------------------------------------------------------------------------------------------
# Id-less readings with clutter
# ---------------------------------------------------------------------------------------------------------------
def _delayed(events: list) -> list:
    """The events with each landmark id's readings in its first CONFIRMATIONS-1 messages removed."""
    from lie_estimation.filter.association import CONFIRMATIONS
    from lie_estimation.filter.timeline import LandmarkEvent

    seen: dict = {}
    out = []
    for e in events:
        if not isinstance(e, LandmarkEvent):
            out.append(e)
            continue
        ids = np.asarray(e.ids).reshape(-1)
        keep = np.array([seen.get(int(j), 0) >= CONFIRMATIONS - 1 for j in ids], dtype=bool)
        for j in ids:
            seen[int(j)] = seen.get(int(j), 0) + 1
        if keep.any():
            C = np.asarray(e.covariances)
            cov = C[keep] if C.ndim >= 1 and C.shape[:1] == (len(ids),) else C
            out.append(LandmarkEvent(e.stamp_ns, ids[keep], np.asarray(e.points)[keep], cov))
    return out


def idless_seed(group: str, seed: int, work: Path, clutter: float, duration: float) -> dict:
    """One simulated world driven with ids and without (plus clutter): association correctness, spurious
    landmarks, ATE ratio. A reading is correct when it updates the landmark it came from (an automatic id counts
    as the true landmark most of its readings came from), or, for clutter, when it updates nothing."""
    from lie_estimation.filter.association import NO_ID, TENTATIVE_TIMEOUT
    from lie_estimation.filter.assembly import make_filter
    from lie_estimation.pipelines.replay import initial_state, read_bag, run_filter

    base = dict(scenario="circle" if group == "se2" else "figure8", group=group, duration=duration,
                odom_rate=50.0, seed=seed)
    row = {"seed": seed}
    ref = None
    for name, extra in (("ids", {}), ("idless", {"clutter": clutter, "no_ids": True})):
        sim = simulate(IdlessSimulationConfig(**base, **extra) if extra else SimulationConfig(**base))
        bag = work / f"{group}_{seed}_{name}.mcap"
        sim.write_bag(bag, overwrite=True)
        if ref is None:
            ref = LandmarkMap.from_arrays(sim.landmark_ids, sim.landmark_positions)
        params = ReplayParams(mode=group, mapping=True, initial_sigma=1e-6)
        G = SE2 if group == "se2" else __import__("lie_estimation.lie.se3", fromlist=["SE3"]).SE3
        ev = read_bag(bag, LandmarkMap({}, dim=G.dim), params, G)
        X0, P0 = initial_state(G, params, ev.ground_truth)
        final: dict = {}  # event key -> its last estimate (relabelling revises the sightings' corrections)
        tl = make_filter(G, params, LandmarkMap({}, dim=G.dim), X0, P0,
                         callback=lambda e: final.__setitem__(e.event_key, e) if e.kind == "landmarks" else None)
        run = run_filter(ev.events, tl)
        got = [final[k] for k in sorted(final)]
        f = tl.eskf
        from lie_estimation.eval.metrics import evaluate
        rep = evaluate(run.estimates, ev.ground_truth)
        row[f"{name}_ate"] = rep.ate_position
        row[f"{name}_landmarks"] = len(f.landmark_ids)
        if name == "ids":
            row["ids_map_rmse"] = map_error(dict(zip(f.landmark_ids, f.landmarks)), ref).rmse
            # the control: the same run with ids, less each landmark's first CONFIRMATIONS-1 sightings (what the
            # id-less run spends in the tentative list), to tell the association's cost from that delay's
            ctl = make_filter(G, params, LandmarkMap({}, dim=G.dim), X0, P0)
            row["delayed_ate"] = evaluate(run_filter(_delayed(ev.events), ctl).estimates,
                                          ev.ground_truth).ate_position
        else:
            readings = [r for r in sim.readings if r.published]
            alive = set(f.landmark_ids)
            votes: dict = {}
            pairs = []  # (truth, landmark it updated or created, message, reason)
            added_at: dict = {}
            for n, (r, e) in enumerate(zip(readings, got)):
                truth = list(r.ids[:len(r.ids) - r.clutter]) + [-1] * r.clutter
                for t, c in zip(truth, e.corrections):
                    assigned = c.id if c.reason in ("accepted", "gated", "added") and c.id != NO_ID else None
                    if assigned is not None and assigned not in alive:  # a landmark removed again (pruned)
                        assigned = None
                    if c.reason == "added" and assigned is not None:
                        added_at[assigned] = n
                    pairs.append((int(t), assigned, n, c.reason))
                    if assigned is not None and t >= 0:
                        votes.setdefault(assigned, {}).setdefault(int(t), 0)
                        votes[assigned][int(t)] += 1
            owner = {a: max(v, key=v.get) for a, v in votes.items()}
            first_added = {}  # truth -> message at which its landmark entered the state
            for a, t in owner.items():
                first_added[t] = min(first_added.get(t, 1 << 60), added_at.get(a, 1 << 60))

            def deferred(t: int, n: int, reason: str) -> bool:
                """A true reading held in the tentative list is associated correctly when its own landmark is
                promoted from there: it enters the state at this message or within TENTATIVE_TIMEOUT after."""
                return reason == "tentative" and t >= 0 and 0 <= first_added.get(t, -1) - n <= TENTATIVE_TIMEOUT

            ok_strict = sum(1 for t, a, _, _ in pairs if (a is None and t < 0) or (a is not None and owner.get(a) == t))
            ok = ok_strict + sum(1 for t, a, n, why in pairs if a is None and deferred(t, n, why))
            used = [(t, a) for t, a, _, _ in pairs if a is not None]
            row["readings"], row["clutter_readings"] = len(pairs), sum(1 for t, *_ in pairs if t < 0)
            row["correct_fraction_all"] = ok / len(pairs)
            row["correct_fraction_strict"] = ok_strict / len(pairs)
            row["correct_fraction_used"] = sum(1 for t, a in used if owner.get(a) == t) / max(1, len(used))
            row["unused_true_readings"] = sum(1 for t, a, n, why in pairs if a is None and t >= 0
                                              and not deferred(t, n, why))
            row["spurious_landmarks"] = sum(1 for a in f.landmark_ids
                                            if a not in owner or sum(votes.get(a, {}).values()) < 3)
            row["duplicate_landmarks"] = len(owner) - len(set(owner.values()))
            row["counts"] = f.counts
            est = {owner[a]: b for a, b in zip(f.landmark_ids, f.landmarks) if a in owner}
            row["idless_map_rmse"] = map_error(est, ref).rmse
    row["ate_ratio"] = row["idless_ate"] / row["ids_ate"]
    row["ate_ratio_vs_delayed"] = row["idless_ate"] / row["delayed_ate"]
    return row


def run_idless(args: argparse.Namespace) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in range(args.seeds):
            row = idless_seed(args.group, seed, Path(d), args.clutter, args.duration)
            rows.append(row)
            print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    keys = ("correct_fraction_all", "correct_fraction_strict", "correct_fraction_used", "ate_ratio",
            "ate_ratio_vs_delayed", "spurious_landmarks",
            "duplicate_landmarks", "idless_map_rmse", "ids_map_rmse")
    out = {"group": args.group, "seeds": args.seeds, "clutter": args.clutter,
           **{f"{k}_mean": float(np.mean([r[k] for r in rows])) for k in keys},
           "correct_fraction_all_min": float(min(r["correct_fraction_all"] for r in rows)),
           "ate_ratio_max": float(max(r["ate_ratio"] for r in rows)),
           "ate_ratio_vs_delayed_max": float(max(r["ate_ratio_vs_delayed"] for r in rows)),
           "ate_ratio_pooled": float(sum(r["idless_ate"] for r in rows) / sum(r["ids_ate"] for r in rows)),
           "spurious_landmarks_total": int(sum(r["spurious_landmarks"] for r in rows))}
    print(json.dumps(out, indent=2))
    return {"summary": out, "rows": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("sim")
    s.add_argument("--group", choices=("se2", "se3"), default="se2")
    s.add_argument("--seeds", type=int, default=20)
    s.add_argument("--no-gtsam", action="store_true")
    s.add_argument("--duration", type=float, default=30.0, help="seconds per run (default 30)")
    s.add_argument("--json", type=Path)
    i = sub.add_parser("idless")
    i.add_argument("--group", choices=("se2", "se3"), default="se2")
    i.add_argument("--seeds", type=int, default=10)
    i.add_argument("--clutter", type=float, default=0.05)
    i.add_argument("--duration", type=float, default=30.0)
    i.add_argument("--json", type=Path)
    r = sub.add_parser("real")
    r.add_argument("bag", type=Path)
    r.add_argument("--params", type=Path, required=True)
    r.add_argument("--map", type=Path, required=True)
    r.add_argument("--no-live", action="store_true")
    r.add_argument("--no-ids", action="store_true", help="strip the readings' ids first (association on)")
    r.add_argument("--json", type=Path)
    args = ap.parse_args()
    result = {"sim": run_sim, "idless": run_idless, "real": run_real}[args.what](args)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
