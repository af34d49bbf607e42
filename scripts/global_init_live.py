"""Live node with ``global_localisation`` on a bundled bag played at N× real time, against the offline replay with
``initial_pose: auto`` (the same code path): ATE of each, their ratio, the node's commit and diagnostics.

    PYTHONPATH=.:/tmp/pp_<name> python scripts/global_init_live.py [--mode se2|se3] [--rate 20] [--domain 42]

Runs the node (``python -m localisation.node``) and the bag player (test/ros_player.py) as child processes on
loopback discovery; prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "test"))

from ros_player import (DiagnosticsCollector, PoseCollector, RosSession, bag_initial_pose, node_command,  # noqa
                        poses_to_trajectory, read_log, start_process, stop_process, wait_until, write_params)

from lie_estimation.eval.metrics import evaluate  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402

BAGS = {"se2": (REPO / "bags" / "se2_circle.mcap", REPO / "bags" / "se2_circle_map.yaml"),
        "se3": (REPO / "bags" / "se3_figure8.mcap", REPO / "bags" / "se3_figure8_map.yaml")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", default="se2", choices=tuple(BAGS))
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--domain", type=int, default=42)
    ap.add_argument("--start", default="auto", choices=("auto", "ground_truth"),
                    help="ground_truth: the node given the bag's first ground-truth pose (the baseline)")
    a = ap.parse_args(argv)
    bag, mp = BAGS[a.mode]
    off = replay(bag, mp, ReplayParams(mode=a.mode, initial_pose="auto"))
    with tempfile.TemporaryDirectory() as tmp, RosSession(a.domain, "global_live") as session:
        tmp = Path(tmp)
        start = ({"global_localisation": True} if a.start == "auto"
                 else {"initial_pose": bag_initial_pose(bag, a.mode)})
        pfile = write_params(tmp / "params.yaml", mode=a.mode, landmark_map_file=str(mp), **start,
                             use_sim_time=True, input_qos="reliable", input_queue_depth=1000,
                             output_queue_depth=1000, publish_tf=False, diagnostics_period=0.5)
        poses = PoseCollector(session.node, "/localisation/pose")
        diags = DiagnosticsCollector(session.node)
        node = start_process(node_command(pfile), a.domain, tmp, "node")
        try:
            wait_until(lambda: poses.publisher_count() > 0, 60, what="the node's pose topic", alive=node)
            cmd = [sys.executable, str(REPO / "test" / "ros_player.py"), str(bag), "--topics", "/odom", "/landmarks",
                   "--rate", str(a.rate), "--wait-subscribers", "/odom", "/landmarks"]
            t0 = time.monotonic()
            player = start_process(cmd, a.domain, tmp, "player")
            player.wait(600)
            stop_process(player)
            wall = time.monotonic() - t0
            last = [len(poses), time.monotonic()]

            def quiet() -> bool:
                if len(poses) > last[0]:
                    last[:] = [len(poses), time.monotonic()]
                return time.monotonic() - last[1] > 3.0
            wait_until(quiet, 120, what="the node to finish")
            raw = poses.poses()
            latest = diags.latest("localisation")
            keep = ("odometry", "landmark", "too_late", "coalesced", "dropped", "lost", "queue", "accepted", "gated",
                    "relocalisations", "status")
            last_diagnostics = None if latest is None else {
                "level": latest[1], "message": latest[2],
                **{k: v for k, v in latest[3].items() if any(w in k for w in keep)}}
        finally:
            stop_process(node)
            err = read_log(node)[1]
    live = poses_to_trajectory(raw.last_per_stamp(), a.mode)
    rep = evaluate(live, off.bag.ground_truth, max_dt=off.params.max_dt)
    commit_line = next((ln for ln in err.splitlines() if "global localisation committed" in ln), None)
    out = {"mode": a.mode, "start": a.start, "rate": a.rate, "player_wall_s": wall, "live_poses": len(raw),
           "offline_estimates": len(off.run.estimates), "live_ate_m": rep.ate_position,
           "offline_auto_ate_m": off.report.ate_position, "ratio": rep.ate_position / off.report.ate_position,
           "offline_commit_s": off.start.get("commit_time_s"),
           "live_first_pose_s": (int(live.stamps[0]) - int(off.bag.events[0].stamp_ns)) * 1e-9,
           "node_log_commit": commit_line, "node_diagnostics": last_diagnostics,
           "node_warnings": [ln for ln in err.splitlines() if "WARN" in ln or "ERROR" in ln][:20]}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
