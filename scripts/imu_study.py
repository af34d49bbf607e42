#!/usr/bin/env python3
"""Consistency, accuracy and cost of the IMU filters (issue 17), on the simulated data of
``lie_estimation.pipelines.simulate_imu``. Prints a table and writes a JSON summary (``--output``).

* 3D IMU + landmarks (``imu`` process model, state Bundle(SE23, b_g, b_a)), ``--runs`` Monte Carlo runs of the
  figure-eight: the mean NEES of the 15-dim state (and of the 9-dim extended pose) against the 95% interval of an
  M-run average (χ²(15M)/M; ``eval.consistency.nees_monte_carlo``), the share of epochs inside it, and the share of
  final bias components within 3σ of their truth.
* 2D wheel + gyro + landmarks (``gyro_odometry``) and wheel-only + landmarks on the course with wheel slip, the same
  runs for both: their NEES the same way, ATE (RMS position error) and heading RMSE, gyro-aided against wheel-only;
  and (``2d_no_slip``) the gyro-aided filter's NEES on the course without slip, which its model assumes.
* ``manif``: the scenario of manif's se_2_3_localization example (its beacons, motion, noise and prior).
* ``roll_pitch``: the message's orientation as a roll/pitch reference with sparse landmarks, with and without it
  (``pipelines/imu_roll_pitch.py``; not in the default sections).
* Cost: one IMU prediction (the lean ``FastImuESKF`` of ``make_eskf``, and the generic ``ImuModel.increment`` +
  ``ESKF.predict``) against one rosbags deserialisation of a ``sensor_msgs/msg/Imu``, timed interleaved in this
  run (best of repeats); ``bench/bench_imu.py`` is the same measurement in ``make bench``.

    python scripts/imu_study.py [--runs 50] [--duration 30] [--sections cost,3d,2d,2d_no_slip,manif,roll_pitch]
                                [--output build/imu_study.json] [--force]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import timeit
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from lie_estimation import SE23  # noqa: E402
from lie_estimation.eval.consistency import nees_monte_carlo  # noqa: E402
from lie_estimation.filter.eskf import ESKF  # noqa: E402
from lie_estimation.filter.factory import make_eskf  # noqa: E402
from lie_estimation.filter.imu import ImuModel, imu_state  # noqa: E402
from lie_estimation.io.atomic import write_text  # noqa: E402
from lie_estimation.pipelines.imu_roll_pitch import run_roll_pitch  # noqa: E402
from lie_estimation.pipelines.imu_runs import run_course_2d, run_imu_3d  # noqa: E402
from lie_estimation.pipelines.simulate_imu import (ImuSimConfig, simulate_course_2d, simulate_imu_3d,  # noqa: E402
                                                   simulate_manif_scenario)


def _consistency(nees: list, dof: int) -> dict:
    k = min(len(x) for x in nees)
    mc = nees_monte_carlo(np.stack([x[:k] for x in nees]), dof)
    return {"mean": mc.overall.mean, "dof": dof, "lower": mc.lower, "upper": mc.upper,
            "inside": bool(mc.lower <= mc.overall.mean <= mc.upper), "fraction_of_epochs_inside": mc.fraction_inside}


def study_3d(runs: int, duration: float) -> dict:
    nees, nees_pose, within, pos_rmse = [], [], [], []
    for seed in range(runs):
        run = simulate_imu_3d(ImuSimConfig(duration=duration, imu_rate=100.0, seed=seed))
        r = run_imu_3d(run, seed)
        nees.append(r.nees)
        nees_pose.append(r.nees_pose)
        within.append(np.abs(r.final_error[9:]) <= 3.0 * r.final_sigma[9:])
        pos_rmse.append(float(np.sqrt(np.mean(r.position_error ** 2))))
    w = np.array(within)
    return {"runs": runs, "duration_s": duration, "imu_rate_hz": 100.0, "nees_state": _consistency(nees, 15),
            "nees_pose": _consistency(nees_pose, 9), "bias_within_3sigma": float(w.mean()),
            "gyro_bias_within_3sigma": float(w[:, :3].mean()), "accel_bias_within_3sigma": float(w[:, 3:].mean()),
            "position_rmse_m_mean": float(np.mean(pos_rmse))}


def study_2d(runs: int, duration: float) -> dict:
    out: dict = {}
    res = {m: {"nees": [], "pose": [], "ate": [], "heading": [], "within": []} for m in ("wheel", "gyro")}
    for seed in range(runs):
        run = simulate_course_2d(ImuSimConfig(duration=duration, imu_rate=50.0, landmark_rate=1.0, max_landmarks=2,
                                              seed=seed))
        for mode in ("wheel", "gyro"):
            r = run_course_2d(run, mode, seed)
            d = res[mode]
            d["nees"].append(r.nees)
            d["pose"].append(r.nees_pose)
            d["ate"].append(float(np.sqrt(np.mean(r.position_error ** 2))))
            d["heading"].append(float(np.sqrt(np.mean(r.heading_error ** 2))))
            if mode == "gyro":
                d["within"].append(bool(abs(r.final_error[3]) <= 3.0 * r.final_sigma[3]))
    for mode, d in res.items():
        dof = 4 if mode == "gyro" else 3
        out[mode] = {"nees_state": _consistency(d["nees"], dof), "nees_pose": _consistency(d["pose"], 3),
                     "ate_m_mean": float(np.mean(d["ate"])), "heading_rmse_rad_mean": float(np.mean(d["heading"]))}
        if mode == "gyro":
            out[mode]["gyro_bias_within_3sigma"] = float(np.mean(d["within"]))
    ate_w, ate_g = np.array(res["wheel"]["ate"]), np.array(res["gyro"]["ate"])
    h_w, h_g = np.array(res["wheel"]["heading"]), np.array(res["gyro"]["heading"])
    out.update(runs=runs, duration_s=duration, ate_gyro_better_share=float(np.mean(ate_g < ate_w)),
               heading_gyro_better_share=float(np.mean(h_g < h_w)),
               ate_ratio_gyro_over_wheel=float(ate_g.mean() / ate_w.mean()),
               heading_ratio_gyro_over_wheel=float(h_g.mean() / h_w.mean()))
    return out


def study_2d_no_slip(runs: int, duration: float) -> dict:
    """The gyro-aided filter's consistency on the course without slip (the model's own assumptions)."""
    nees, pose, within = [], [], []
    for seed in range(runs):
        run = simulate_course_2d(ImuSimConfig(duration=duration, imu_rate=50.0, landmark_rate=1.0, max_landmarks=2,
                                              slip_fraction=0.0, seed=seed))
        r = run_course_2d(run, "gyro", seed)
        nees.append(r.nees)
        pose.append(r.nees_pose)
        within.append(bool(abs(r.final_error[3]) <= 3.0 * r.final_sigma[3]))
    return {"runs": runs, "duration_s": duration, "nees_state": _consistency(nees, 4),
            "nees_pose": _consistency(pose, 3), "gyro_bias_within_3sigma": float(np.mean(within))}


def study_manif(runs: int) -> dict:
    """manif's se_2_3_localization scenario (``simulate_manif_scenario``), with its prior (σ 0.0316 m, 0.0316 m/s,
    0.1 rad); manif prints the states step by step and reports no error figure, so these are ours alone."""
    P0 = np.diag(np.concatenate([np.full(3, 1e-3), np.full(3, 1e-3), np.full(3, 1e-2), np.full(6, 1e-18)]))
    nees, pos, rot, final = [], [], [], []
    for seed in range(runs):
        r = run_imu_3d(simulate_manif_scenario(seed), seed, P0)
        nees.append(r.nees_pose)
        pos.append(float(np.sqrt(np.mean(r.position_error ** 2))))
        rot.append(float(np.sqrt(np.mean(r.heading_error ** 2))))
        final.append(float(np.linalg.norm(r.final_error[:3])))
    return {"runs": runs, "nees_pose": _consistency(nees, 9), "position_rmse_m_mean": float(np.mean(pos)),
            "rotation_z_rmse_rad_mean": float(np.mean(rot)), "final_position_error_m_mean": float(np.mean(final))}


def study_roll_pitch(runs: int, duration: float) -> dict:
    """The roll/pitch reference (``imu_orientation_reference: roll_pitch``) with sparse landmarks (one reading every
    10 s, at most 2 landmarks), a gyro bias spread of 0.02 rad/s and an AHRS of σ 0.01 rad at 10 Hz
    (``pipelines/imu_roll_pitch.py``): RMS roll/pitch error and share within 3σ, with and without the reference."""
    out: dict = {"with": {"rms": [], "within": []}, "without": {"rms": [], "within": []}}
    for seed in range(runs):
        run = simulate_imu_3d(ImuSimConfig(duration=duration, imu_rate=100.0, landmark_rate=0.1, max_landmarks=2,
                                           gyro_bias_sigma=2e-2, seed=seed))
        for key, reference in (("with", True), ("without", False)):
            r = run_roll_pitch(run, reference, seed)
            out[key]["rms"].append(r.rms)
            out[key]["within"].append(r.within_3sigma)
    summary = {k: {"rms_rad_mean": float(np.mean(v["rms"])), "rms_rad_max": float(np.max(v["rms"])),
                   "within_3sigma_mean": float(np.mean(v["within"]))} for k, v in out.items()}
    return {"runs": runs, "duration_s": duration, "ahrs_sigma_rad": 0.01, **summary,
            "with_better_share": float(np.mean(np.array(out["with"]["rms"]) < np.array(out["without"]["rms"])))}


def cost() -> dict:
    from rosbags.typesys import Stores, get_typestore  # deferred: rosbags

    store = get_typestore(Stores.ROS2_JAZZY)
    Imu = store.types["sensor_msgs/msg/Imu"]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    Quat, Vec = store.types["geometry_msgs/msg/Quaternion"], store.types["geometry_msgs/msg/Vector3"]
    msg = Imu(Header(Time(1, 2), "imu_link"), Quat(0.0, 0.0, 0.0, 1.0), np.zeros(9), Vec(0.01, 0.02, 0.3),
              np.zeros(9), Vec(0.1, 0.2, 9.8), np.zeros(9))
    data = store.serialize_cdr(msg, "sensor_msgs/msg/Imu")
    X, P = imu_state(SE23.identity(), np.eye(9) * 1e-2, 1e-2, 1e-1)
    lean = make_eskf(X, P, process_model=ImuModel())  # the lean FastImuESKF (filter/fast_imu.py)
    generic = ESKF(X, P, process_model=ImuModel())
    reading = np.array([0.1, 0.2, 9.8, 0.01, 0.02, 0.3])

    def predict(eskf: ESKF) -> tuple:
        saved = eskf.save_state()

        def step() -> None:
            eskf.restore_state(saved)
            eskf.predict_twist(reading, None, 0.005)
        return step, lambda: eskf.restore_state(saved)

    (p_lean, r_lean), (p_gen, r_gen) = predict(lean), predict(generic)
    fns = {"deserialise": lambda: store.deserialize_cdr(data, "sensor_msgs/msg/Imu"), "predict": p_lean,
           "restore": r_lean, "predict_generic": p_gen, "restore_generic": r_gen}
    best = {k: float("inf") for k in fns}
    for _ in range(7):  # interleaved repeats, best of each
        for k, f in fns.items():
            best[k] = min(best[k], timeit.timeit(f, number=300) / 300)
    step = best["predict"] - best["restore"]
    step_generic = best["predict_generic"] - best["restore_generic"]
    return {"imu_predict_us": step * 1e6, "imu_predict_generic_us": step_generic * 1e6,
            "rosbags_imu_deserialise_us": best["deserialise"] * 1e6, "filter": type(lean).__name__,
            "ratio": step / best["deserialise"], "target": "<= 1.0", "met": bool(step <= best["deserialise"])}


def main(argv: list | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--runs-2d", type=int, default=None, help="2D runs (default: --runs)")
    ap.add_argument("--duration-2d", type=float, default=60.0)
    ap.add_argument("--output", type=Path, default=None)
    ap.add_argument("--force", action="store_true", help="replace an existing --output")
    ap.add_argument("--sections", default="cost,3d,2d,2d_no_slip,manif",
                    help="comma-separated: cost, 3d, 2d, 2d_no_slip, manif, roll_pitch")
    a = ap.parse_args(argv)
    if a.runs < 1:
        ap.error("--runs must be >= 1")
    if a.output is not None and a.output.exists() and not a.force:
        ap.error(f"{a.output} exists (use --force to replace it)")
    t0 = time.time()
    runs_2d = a.runs if a.runs_2d is None else a.runs_2d
    sections = {"cost": cost, "3d": lambda: study_3d(a.runs, a.duration),
                "2d": lambda: study_2d(runs_2d, a.duration_2d),
                "2d_no_slip": lambda: study_2d_no_slip(runs_2d, a.duration_2d), "manif": lambda: study_manif(a.runs),
                "roll_pitch": lambda: study_roll_pitch(a.runs, a.duration)}
    result: dict = {}
    for name in a.sections.split(","):
        if name not in sections:
            ap.error(f"unknown section {name!r}; known: {', '.join(sections)}")
        result[name] = sections[name]()
        print(f"{name}:", json.dumps(result[name]), flush=True)
    result["seconds"] = time.time() - t0
    if a.output is not None:
        a.output.parent.mkdir(parents=True, exist_ok=True)
        write_text(a.output, json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
