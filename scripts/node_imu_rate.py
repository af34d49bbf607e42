"""Does the live node keep up with a 1 kHz IMU and 20 Hz landmarks (issue 17's target)? A simulated 3D IMU bag
(pipelines/simulate_imu.py, figure-eight, ``--imu-rate`` and ``--landmark-rate``) played at ``--rate`` × real time
into the node (``imu_model: imu``, its default input QoS, the wall clock) by test/ros_player.py, as separate
processes on loopback discovery; run once, alone (2 cores):

    PYTHONPATH=.:/tmp/pp_<name> python scripts/node_imu_rate.py [--duration 10] [--imu-rate 1000]
        [--landmark-rate 20] [--rate 1.0] [--domain 93]

The player paces each message by sleeping, and on a loaded 2-core machine its sleeps overshoot: ``--rate 1``
offered about 800 Hz here, ``--rate 1.3`` about 1.1 kHz (``offered_imu_hz`` says what it was); ``--rate 100``
floods (3.5 kHz), which shows the node's own throughput (``node_processed_hz``).

Prints one JSON line: messages sent, received, accepted and lost per input (sent − received: shed in the
keep-last queue or in transport); the IMU rate the player achieved (``offered_imu_hz``: a Python publisher on a
loaded machine may not reach 1 kHz) and the rate the node published its poses at (``node_processed_hz``); poses
published against the inputs; the backlog (seconds from the end of the play to the node's last pose); the node's
CPU seconds per second of data at the IMU rate (> 1: one core cannot keep up) and per message, against the CPU
time per message of the filter alone (the replay's Timeline on the same events); and the accuracy of the live
trajectory against the replay's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "test"))

from ros_player import (RosSession, as_int, bag_initial_pose, fresh_diagnostics, node_under_test,  # noqa: E402
                        poses_to_trajectory, run_player, write_params)

from lie_estimation.eval.metrics import evaluate  # noqa: E402
from lie_estimation.filter.assembly import make_filter  # noqa: E402
from lie_estimation.filter.params import initial_state  # noqa: E402
from lie_estimation.lie.se3 import SE3  # noqa: E402
from lie_estimation.sensors.landmarks import LandmarkMap  # noqa: E402
from lie_estimation.pipelines.imu_bag import map_dict, write_imu_bag  # noqa: E402
from lie_estimation.pipelines.params import ReplayParams  # noqa: E402
from lie_estimation.pipelines.replay import replay  # noqa: E402
from lie_estimation.pipelines.simulate_imu import ImuSimConfig, simulate_imu_3d  # noqa: E402


def group_cpu_seconds(pgid: int) -> float:
    """User + system CPU seconds of every live process in the process group ``pgid`` (the node re-execs)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:  # fields after the name: state ppid pgrp ...; utime, stime are 14th, 15th
            total += (int(fields[11]) + int(fields[12])) / tick
    return total


def filter_cpu_seconds(off, map_path: Path) -> float:
    """CPU seconds of the replay's filter alone (a fresh Timeline as the node builds it) over the bag's events."""
    params = off.params
    X0, P0 = initial_state(SE3, params, None)
    timeline = make_filter(SE3, params, LandmarkMap.from_yaml(map_path), X0, P0, monitor=True)
    t0 = time.process_time()
    for e in off.bag.events:
        timeline.add(e)
    timeline.flush()
    return time.process_time() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of data")
    ap.add_argument("--imu-rate", type=float, default=1000.0)
    ap.add_argument("--landmark-rate", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=1.0, help="play at RATE x real time")
    ap.add_argument("--domain", type=int, default=93)
    a = ap.parse_args(argv)
    if not a.rate > 0:
        ap.error("--rate must be > 0 (a large one plays as fast as the player can)")
    cfg = ImuSimConfig(duration=a.duration, imu_rate=a.imu_rate, landmark_rate=a.landmark_rate, seed=0)
    keys = dict(imu_model="imu", imu_gyro_noise_density=cfg.gyro_noise_density,
                imu_accel_noise_density=cfg.accel_noise_density, imu_gyro_bias_density=cfg.gyro_bias_density,
                imu_accel_bias_density=cfg.accel_bias_density, imu_gyro_bias_sigma=cfg.gyro_bias_sigma,
                imu_accel_bias_sigma=cfg.accel_bias_sigma, imu_velocity_sigma=3.0,
                initial_sigma=[0.1, 0.1, 0.1, 0.02, 0.02, 0.02])
    with tempfile.TemporaryDirectory() as tmp, RosSession(a.domain, "imu_rate") as session:
        tmp = Path(tmp)
        bag, mp = tmp / "imu.mcap", tmp / "map.yaml"
        run = simulate_imu_3d(cfg)
        write_imu_bag(run, bag)
        mp.write_text(yaml.safe_dump(map_dict(run)))
        init = bag_initial_pose(bag, "se3")
        off = replay(bag, mp, ReplayParams(mode="se3", initial_pose=init, **keys))
        n_imu, n_lm = off.bag.counts["imu"], off.bag.counts["landmark_messages"]
        filter_cpu = filter_cpu_seconds(off, mp)
        pfile = write_params(tmp / "params.yaml", mode="se3", landmark_map_file=str(mp), initial_pose=init,
                             publish_tf=False, diagnostics_period=1.0, **keys)
        with node_under_test(session, pfile, a.domain, tmp, 60.0) as (proc, poses, diags):
            cpu0 = group_cpu_seconds(proc.pid)
            t0 = time.monotonic()
            # no /clock (the node on the wall clock; the bag's stamps are in its past): half the publications
            stats = run_player([bag, "--topics", "/imu", "/landmarks", "--rate", a.rate, "--no-clock",
                                "--wait-subscribers", "/imu", "/landmarks"], a.domain, tmp,
                               60 + 20 * a.duration / a.rate)
            t_played = time.monotonic()
            last = [len(poses), time.monotonic()]
            while time.monotonic() - last[1] < 3.0:  # until the poses stop coming for 3 s
                time.sleep(0.05)
                if len(poses) != last[0]:
                    last[:] = [len(poses), time.monotonic()]
            cpu1 = group_cpu_seconds(proc.pid)
            raw = poses.poses()
            t_end = int(off.run.estimates.stamps[-1])
            counts = fresh_diagnostics(diags, lambda v: float(v.get("filter_time_s", 0)) * 1e9 >= t_end, 30,
                                       alive=proc)
    backlog = float(raw.received[-1] - t_played) if len(raw) else float("nan")
    live = poses_to_trajectory(raw.last_per_stamp(), "se3")
    rep = evaluate(live, off.bag.ground_truth, max_dt=off.params.max_dt)
    sent = stats["sent"]
    out = {
        "imu_rate_hz": a.imu_rate, "landmark_rate_hz": a.landmark_rate, "duration_s": a.duration, "rate": a.rate,
        "play_wall_s": round(t_played - t0, 3), "player_lagged_s": round(t_played - t0 - a.duration / a.rate, 3),
        "imu": {"sent": sent["/imu"], "received": as_int(counts, "imu_received"),
                "accepted": as_int(counts, "imu_accepted"), "lost_event": as_int(counts, "imu_lost"),
                "missing_from_stamps": as_int(counts, "imu_missing"),
                "lost": sent["/imu"] - as_int(counts, "imu_received")},
        "landmarks": {"sent": sent["/landmarks"], "received": as_int(counts, "landmark_messages_received"),
                      "accepted_updates": as_int(counts, "landmarks_accepted"),
                      "dropped_too_late": as_int(counts, "dropped_too_late"),
                      "lost": sent["/landmarks"] - as_int(counts, "landmark_messages_received")},
        "offered_imu_hz": round(sent["/imu"] / (t_played - t0), 1),
        "node_processed_hz": round((len(raw) - 1) / float(raw.received[-1] - raw.received[0]), 1) if len(raw) > 1
        else None,
        "poses_published": len(raw), "poses_expected": n_imu + n_lm,
        "backlog_s": round(backlog, 3),
        # CPU per second of data at the IMU rate (> 1: one core cannot keep up), from the CPU per message
        "node_cpu_s_per_data_s": round((cpu1 - cpu0) / max(as_int(counts, "imu_received"), 1) * a.imu_rate, 3),
        "node_cpu_ms_per_imu": round(1e3 * (cpu1 - cpu0) / max(as_int(counts, "imu_received"), 1), 4),
        # CPU per input message: the node's (receiving, decoding, ordering, filtering, publishing) and the filter's
        "node_cpu_ms_per_message": round(1e3 * (cpu1 - cpu0) / max(len(raw), 1), 4),
        "filter_cpu_ms_per_message": round(1e3 * filter_cpu / max(n_imu + n_lm, 1), 4),
        "ate_live_m": round(rep.ate_position, 5), "ate_replay_m": round(off.report.ate_position, 5),
        "rejected_total": as_int(counts, "rejected_total"), "late_reapplied": as_int(counts, "late_reapplied"),
        "load_average_1min": os.getloadavg()[0],
    }
    out["real_time_factor_possible"] = round(1.0 / out["node_cpu_s_per_data_s"], 3) if out[
        "node_cpu_s_per_data_s"] else None
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
