"""Measure the global initialisation and the kidnap recovery (issue 15) on simulated bags, and optionally on the
imported real datasets; prints a table and writes the figures as JSON.

    PYTHONPATH=. python scripts/global_init_study.py OUT.json [--seeds 20] [--duration 30] [--force]
        [--real-2d DIR] [--real-3d DIR]

Per seed and group (se2, se3; scenarios circle, figure8, random_walk in turn; a fresh random landmark layout):

* ``replay`` started from the ground truth and with ``initial_pose: auto``: the commit time (s after the first
  message), the error of the committed pose (position, angle), the ATE of the auto run over its committed part and
  the ground-truth-started run's ATE over the same span; relocalisations on these clean runs (false ``lost``);
* kidnapped (``Kidnap(12 s, jump)``, a jump of 1-3 m and 0.5-2.5 rad drawn from the seed): the detection delay
  (lost − kidnap), the recovery delay (re-commit − kidnap), the error at the re-commit, and the ATE after the
  recovery against the same kidnapped bag's filter restarted from the true pose at the kidnap (a perfect
  relocalisation), against the un-kidnapped runs on the same path (``Kidnap(whole_path=True)``: the whole path
  moved, no jump, started from its ground truth), with the kidnapped run's landmarks (the like-for-like baseline:
  after the kidnap time the same readings, noise included) and with the landmarks the simulator lays out for the
  moved path (another layout: the simulator spreads them over the path's bounding box, which the move changes),
  against the kidnapped bag's filter told of the kidnap (its estimate moved with the truth, its covariance and
  history kept) and against the original un-kidnapped run (after the jump it sees other landmarks).

``--real-2d`` / ``--real-3d``: the directories written by ``localisation import utias-2d`` / ``utias-stereo``
(replayed with their params.yaml, ``initial_pose`` ground_truth and auto).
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

from lie_estimation.eval.trajectory import associate
from lie_estimation.io.atomic import write_text
from lie_estimation.pipelines.kidnap import Kidnap, baseline_config
from lie_estimation.filter.assembly import make_filter
from lie_estimation.filter.params import initial_state
from lie_estimation.lie import GROUPS
from lie_estimation.pipelines.replay import ReplayParams, read_bag, replay, run_filter
from lie_estimation.sensors.landmarks import LandmarkMap
from lie_estimation.pipelines.simulate import SimulationConfig, simulate

SCENARIOS = ("circle", "figure8", "random_walk")
KIDNAP_TIME = 12.0


def ate_from(est, gt, t_from: int, max_dt: float = 0.2) -> float:
    """Position RMSE of the estimate at the ground-truth stamps at or after ``t_from`` (ns)."""
    keep = est.stamps >= t_from
    if not keep.any():
        return float("nan")
    a = associate(est[np.flatnonzero(keep)], gt, max_dt)
    if a.est is None:
        return float("nan")
    e = a.est.positions - a.gt.positions
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def pose_error(est, gt, t: int) -> tuple[float, float]:
    """(position, angle) error of the first estimate at or after t against the ground truth at its stamp."""
    i = int(np.searchsorted(est.stamps, t))
    j = int(np.argmin(np.abs(gt.stamps - est.stamps[i])))
    tau = gt.poses[j].between(est.poses[i]).log()
    d = est.group.dim
    return float(np.linalg.norm(est.positions[i] - gt.positions[j])), float(np.linalg.norm(tau[d:]))


def oracle_from(bag: Path, mp: Path, params: ReplayParams, t_from: int):
    """The filter started from the ground truth at the first ground-truth stamp at or after ``t_from`` on the
    events from there: what a perfect relocalisation at that instant would give."""
    group = GROUPS[params.mode]
    lm = LandmarkMap.from_yaml(mp)
    ev = read_bag(bag, lm, params, group)
    gt = ev.ground_truth
    j = int(np.searchsorted(gt.stamps, t_from))
    _, P0 = initial_state(group, params, gt)
    events = [e for e in ev.events if e.stamp_ns >= gt.stamps[j]]
    return run_filter(events, make_filter(group, params, lm, gt.poses[j], P0)).estimates


def informed_from(bag: Path, mp: Path, params: ReplayParams, t_kidnap: int, K):
    """The filter started from the ground truth on the kidnapped bag and told of the kidnap: at the last odometry
    before ``t_kidnap`` (ns) its estimate is moved by the kidnap's move ``K`` (X̂ → K·X̂, a left product, which
    leaves the local error X̂⁻¹X and so its covariance unchanged) and it goes on with its covariance. The filter
    that was not kidnapped: same readings, same noise, same landmarks, its history kept."""
    group = GROUPS[params.mode]
    lm = LandmarkMap.from_yaml(mp)
    ev = read_bag(bag, lm, dataclasses.replace(params, initial_pose="ground_truth"), group)
    X0, P0 = initial_state(group, dataclasses.replace(params, initial_pose="ground_truth"), ev.ground_truth)
    i = max(k for k, e in enumerate(ev.events) if e.stamp_ns < t_kidnap and hasattr(e, "twist"))
    first = make_filter(group, params, lm, X0, P0)
    run_filter(ev.events[:i + 1], first)
    second = make_filter(group, params, lm, K @ first.eskf.X, first.eskf.P)
    return run_filter(ev.events[i:], second).estimates


def run_bag(bag: Path, mp: Path, params: ReplayParams):
    r = replay(bag, mp, params)
    return r, r.run.estimates, r.bag.ground_truth


def sim_case(tmp: Path, group: str, seed: int, duration: float, **sensor) -> dict:
    cfg = SimulationConfig(group=group, seed=seed, duration=duration, scenario=SCENARIOS[seed % 3], **sensor)
    sim = simulate(cfg)
    bag, mp = tmp / f"{group}{seed}", tmp / f"{group}{seed}.yaml"
    sim.write_bag(bag, overwrite=True)
    sim.write_map(mp, overwrite=True)
    _, est_gt, gt = run_bag(bag, mp, ReplayParams(mode=group, initial_pose="ground_truth"))
    t0 = time.perf_counter()
    r, est, _ = run_bag(bag, mp, ReplayParams(mode=group, initial_pose="auto"))
    out = {"group": group, "seed": seed, "scenario": cfg.scenario, "auto_replay_s": time.perf_counter() - t0,
           "commit_time_s": r.start.get("commit_time_s"), "relocalisations": r.start.get("relocalisations")}
    if len(est):
        t_c = int(est.stamps[0])
        out["commit_error_m"], out["commit_error_rad"] = pose_error(est, gt, t_c)
        out["ate_auto"] = ate_from(est, gt, t_c)
        out["ate_gt_same_span"] = ate_from(est_gt, gt, t_c)
        out["ate_ratio"] = out["ate_auto"] / out["ate_gt_same_span"]
    # the kidnapped run
    rng = np.random.default_rng(1000 + seed)
    dist, ang = rng.uniform(1.0, 3.0), rng.uniform(0.5, 2.5) * rng.choice([-1, 1])
    phi = rng.uniform(-np.pi, np.pi)
    kid = Kidnap(KIDNAP_TIME, (dist * np.cos(phi), dist * np.sin(phi), ang))
    ksim = simulate(cfg, kid)
    kbag, kmp = tmp / f"k{group}{seed}", tmp / f"k{group}{seed}.yaml"
    ksim.write_bag(kbag, overwrite=True)
    ksim.write_map(kmp, overwrite=True)
    kr, kest, kgt = run_bag(kbag, kmp, ReplayParams(mode=group, initial_pose="auto"))
    lost, rec = kr.start.get("lost_at_s") or [], kr.start.get("recovered_at_s") or []
    out["kidnap_jump"] = list(kid.jump)
    out["kidnap_detect_s"] = lost[0] - KIDNAP_TIME if lost else None
    out["kidnap_recover_s"] = rec[0] - KIDNAP_TIME if rec else None
    out["kidnap_relocalisations"] = kr.start.get("relocalisations")
    if rec:
        t_r = int(ksim.stamps_ns[0] + rec[0] * 1e9)
        out["recovery_error_m"], out["recovery_error_rad"] = pose_error(kest, kgt, t_r)
        out["ate_after_recovery"] = ate_from(kest, kgt, t_r)
        out["ate_clean_same_span"] = ate_from(est, gt, t_r)
        # the un-kidnapped run sees other landmarks after the jump: the like-for-like baseline is the same
        # kidnapped bag with the filter restarted from the true pose at the kidnap (a perfect relocalisation)
        t_k = int(ksim.stamps_ns[0] + KIDNAP_TIME * 1e9)
        out["ate_oracle_same_span"] = ate_from(oracle_from(kbag, kmp, ReplayParams(mode=group), t_k), kgt, t_r)
        out["kidnap_ate_ratio"] = out["ate_after_recovery"] / out["ate_oracle_same_span"]
        out["kidnap_ate_ratio_vs_clean_run"] = out["ate_after_recovery"] / out["ate_clean_same_span"]
        # an un-kidnapped run on the kidnapped run's path: the whole path moved by the kidnap's move (no jump),
        # started from its ground truth; after the kidnap time it is the kidnapped run's path, landmarks and all
        msim = simulate(cfg, dataclasses.replace(kid, whole_path=True))
        mbag, mmp = tmp / f"m{group}{seed}", tmp / f"m{group}{seed}.yaml"
        msim.write_bag(mbag, overwrite=True)
        msim.write_map(mmp, overwrite=True)
        _, mest, mgt = run_bag(mbag, mmp, ReplayParams(mode=group, initial_pose="ground_truth"))
        out["ate_moved_clean_same_span"] = ate_from(mest, mgt, t_r)
        # the same, with the kidnapped run's landmarks (the simulator lays them out over the path's bounding box,
        # which the move changes): after the kidnap time the same readings, noise included
        ssim = simulate(baseline_config(cfg, ksim.truth), dataclasses.replace(kid, whole_path=True))
        assert np.array_equal(ssim.landmark_positions, ksim.landmark_positions)
        sbag, smp = tmp / f"s{group}{seed}", tmp / f"s{group}{seed}.yaml"
        ssim.write_bag(sbag, overwrite=True)
        ssim.write_map(smp, overwrite=True)
        _, sest, sgt = run_bag(sbag, smp, ReplayParams(mode=group, initial_pose="ground_truth"))
        out["ate_same_landmarks_clean_same_span"] = ate_from(sest, sgt, t_r)
        out["kidnap_ate_ratio_vs_same_landmarks_clean_run"] = (out["ate_after_recovery"]
                                                               / out["ate_same_landmarks_clean_same_span"])
        # the kidnapped bag with a filter told of the kidnap (its history kept): the like-for-like un-kidnapped run
        kk = int(np.searchsorted(ksim.stamps_ns, t_k))
        K = ksim.truth[kk] @ sim.truth[kk].inverse()
        out["ate_informed_same_span"] = ate_from(informed_from(kbag, kmp, ReplayParams(mode=group), t_k, K), kgt, t_r)
        out["kidnap_ate_ratio_vs_informed_run"] = out["ate_after_recovery"] / out["ate_informed_same_span"]
        out["kidnap_ate_ratio_vs_moved_clean_run"] = out["ate_after_recovery"] / out["ate_moved_clean_same_span"]
    return out


def real_case(directory: Path) -> dict:
    bag = next(directory.glob("*.mcap"))
    base = ReplayParams.from_yaml(directory / "params.yaml")
    _, est_gt, gt = run_bag(bag, directory / "map.yaml", dataclasses.replace(base, initial_pose="ground_truth"))
    r, est, _ = run_bag(bag, directory / "map.yaml", dataclasses.replace(base, initial_pose="auto"))
    t_c = int(est.stamps[0])
    out = {"bag": str(bag), "commit_time_s": r.start.get("commit_time_s"),
           "relocalisations": r.start.get("relocalisations"),
           "ate_gt_whole": ate_from(est_gt, gt, int(est_gt.stamps[0])), "ate_auto": ate_from(est, gt, t_c),
           "ate_gt_same_span": ate_from(est_gt, gt, t_c)}
    out["commit_error_m"], out["commit_error_rad"] = pose_error(est, gt, t_c)
    out["ate_ratio"] = out["ate_auto"] / out["ate_gt_same_span"]
    return out


def _median(values) -> float:
    return float(np.median(list(values)))


def summary(rows: list, group: str) -> dict:
    rs = [r for r in rows if r["group"] == group]
    ok = [r for r in rs if r["commit_time_s"] is not None]
    within = [r for r in ok if r["commit_time_s"] <= 5.0]
    wrong = [r for r in ok if r["commit_error_m"] > 0.5 or r["commit_error_rad"] > 0.2]
    kid = [r for r in rs if r["kidnap_detect_s"] is not None]
    krec = [r for r in rs if r["kidnap_recover_s"] is not None]
    kwrong = [r for r in krec if r["recovery_error_m"] > 0.5 or r["recovery_error_rad"] > 0.2]
    return {
        "runs": len(rs), "committed_within_5s": len(within), "max_commit_time_s": max(r["commit_time_s"] for r in ok),
        "wrong_commits": len(wrong), "max_ate_ratio": max(r["ate_ratio"] for r in ok),
        "median_ate_ratio": float(np.median([r["ate_ratio"] for r in ok])),
        "false_lost_clean_runs": sum(1 for r in rs if r["relocalisations"]),
        "kidnaps_detected_within_5s": sum(1 for r in kid if r["kidnap_detect_s"] <= 5.0),
        "kidnaps_recovered_within_10s": sum(1 for r in krec if r["kidnap_recover_s"] <= 10.0),
        "max_detect_s": max((r["kidnap_detect_s"] for r in kid), default=None),
        "max_recover_s": max((r["kidnap_recover_s"] for r in krec), default=None),
        "wrong_recoveries": len(kwrong),
        "max_kidnap_ate_ratio": max((r["kidnap_ate_ratio"] for r in krec), default=None),
        "median_kidnap_ate_ratio": float(np.median([r["kidnap_ate_ratio"] for r in krec])) if krec else None,
        "max_kidnap_ate_ratio_vs_clean_run": max((r["kidnap_ate_ratio_vs_clean_run"] for r in krec), default=None),
        "max_kidnap_ate_ratio_vs_moved_clean_run": max((r["kidnap_ate_ratio_vs_moved_clean_run"] for r in krec),
                                                       default=None),
        "median_kidnap_ate_ratio_vs_moved_clean_run": float(np.median([r["kidnap_ate_ratio_vs_moved_clean_run"]
                                                                       for r in krec])) if krec else None,
        **{f"{f}_kidnap_ate_ratio_vs_{b}": (f_(r[f"kidnap_ate_ratio_vs_{b}"] for r in krec) if krec else None)
           for b in ("same_landmarks_clean_run", "informed_run") for f, f_ in (("max", max), ("median", _median))},
        **{f"kidnap_ate_ratio_vs_{b}_above_1.2": sum(1 for r in krec if r[f"kidnap_ate_ratio_vs_{b}"] > 1.2)
           for b in ("same_landmarks_clean_run", "informed_run", "moved_clean_run")},
        "max_auto_replay_s": max(r["auto_replay_s"] for r in rs),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--groups", default="se2,se3")
    ap.add_argument("--real-2d", type=Path)
    ap.add_argument("--real-3d", type=Path)
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--range-max", type=float, help="the simulated sensor's range (default the simulator's, 8 m)")
    ap.add_argument("--fov", type=float, help="its field of view in degrees (default 180)")
    a = ap.parse_args(argv)
    if a.out.exists() and not a.force:
        print(f"{a.out} exists (use --force)", file=sys.stderr)
        return 2
    rows = []
    result: dict = {"command": " ".join(sys.argv), "rows": rows}
    with tempfile.TemporaryDirectory() as tmp:
        for group in a.groups.split(","):
            for seed in range(a.seeds):
                sensor = {k: v for k, v in (("range_max", a.range_max), ("fov", a.fov)) if v is not None}
                row = sim_case(Path(tmp), group, seed, a.duration, **sensor)
                rows.append(row)
                print(json.dumps(row), flush=True)
            result[f"summary_{group}"] = summary(rows, group)
            print(group, json.dumps(result[f"summary_{group}"], indent=1), flush=True)
    for name, d in (("real_2d", a.real_2d), ("real_3d", a.real_3d)):
        if d is not None:
            result[name] = real_case(d)
            print(name, json.dumps(result[name], indent=1), flush=True)
    write_text(a.out, json.dumps(result, indent=1, default=float), overwrite=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
