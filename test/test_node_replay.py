"""The live node, fed the bundled bags by a player process, against the offline replay of the same bags.

Three processes per test: the node (``python -m localisation.node``, ``use_sim_time``, reliable inputs), the
bag player (``test/ros_player.py``: raw CDR on /odom and /landmarks plus /clock) and this one, which collects
``/localisation/pose`` and ``/diagnostics``. The player paces itself by the node's answers (one pose per
input message, one message in flight), so delivery is lossless and the node sees the bag's order: its
estimates must then be the offline ones (``lie_estimation.pipelines.replay.replay``) to 1e-9, stamp by stamp.

Every test has its own node process, killed in a ``finally``; the module runs on its own ROS domain.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("rosbags")
pytest.importorskip("localisation.node")

from lie_estimation.eval.metrics import evaluate  # noqa: E402
from lie_estimation.pipelines.replay import ReplayParams, replay  # noqa: E402

from ros_player import (  # noqa: E402
    LOSSLESS_DEPTH,
    POSE_TOPIC,
    REPO,
    RosSession,
    as_int,
    bag_initial_pose,
    domain_id_for,
    fresh_diagnostics,
    node_under_test,
    poses_to_trajectory,
    reliable_qos,
    run_player,
    wait_for_poses,
    write_params,
)

DOMAIN = domain_id_for(__name__)
BAGS = {
    "se2": (REPO / "bags" / "se2_circle.mcap", REPO / "bags" / "se2_circle_map.yaml"),
    "se3": (REPO / "bags" / "se3_figure8.mcap", REPO / "bags" / "se3_figure8_map.yaml"),
}
TOL = 1e-9
START_TIMEOUT = 30.0
PLAY_TIMEOUT = 150.0  # one pass takes ~10 s on the 2-core machine; a loaded one may be several times slower


@pytest.fixture(scope="module")
def session() -> Iterator[RosSession]:
    with RosSession(DOMAIN, "replay_test") as s:
        yield s


@pytest.fixture(scope="module")
def clock(session: RosSession):
    """A /clock publisher of the test process, to move the node's simulated time on after a bag ends."""
    from rosgraph_msgs.msg import Clock

    return session.node.create_publisher(Clock, "/clock", reliable_qos(10))


@pytest.fixture(scope="module")
def offline() -> dict:
    """Offline replay per mode, from the same initial pose list the node gets."""
    out = {}
    for mode, (bag, mp) in BAGS.items():
        init = bag_initial_pose(bag, mode)
        out[mode] = (init, replay(bag, mp, ReplayParams(initial_pose=init)))
    return out


@contextlib.contextmanager
def live_node(session: RosSession, tmp_path: Path, mode: str, **overrides) -> Iterator[tuple]:
    """Start the node for ``mode`` and yield (process, pose collector, diagnostics collector) once its pose
    output has matched our subscriber; the process is killed on the way out, whatever happened."""
    bag, mp = BAGS[mode]
    params = dict(
        mode=mode, landmark_map_file=str(mp), initial_pose=bag_initial_pose(bag, mode), use_sim_time=True,
        input_qos="reliable", input_queue_depth=1000, output_queue_depth=LOSSLESS_DEPTH, publish_tf=False,
        diagnostics_period=0.5,
        # the player paces the bag by the node's poses: a loaded machine makes the node late, not overloaded, and
        # shedding odometry (coalescing) would publish fewer estimates than the offline replay
        coalesce_odometry_after=0,
    )
    params.update(overrides)
    pfile = write_params(tmp_path / "params.yaml", **params)
    with node_under_test(session, pfile, DOMAIN, tmp_path, START_TIMEOUT) as running:
        yield running


def play(tmp_path: Path, mode: str, loops: int = 1) -> dict:
    """Run the player process on the mode's bag, paced by the node's poses; returns its summary."""
    bag, _ = BAGS[mode]
    return run_player([bag, "--topics", "/odom", "/landmarks", "--rate", "0", "--follow", POSE_TOPIC, "--window", "1",
                       "--loops", loops, "--wait-subscribers", "/odom", "/landmarks"], DOMAIN, tmp_path,
                      PLAY_TIMEOUT * loops)


def assert_same_estimates(live, ref, what: str) -> None:
    """Stamp by stamp, the live trajectory equals the offline one (poses and covariances) to TOL."""
    assert len(live) == len(ref), f"{what}: {len(live)} live stamps vs {len(ref)} offline"
    np.testing.assert_array_equal(live.stamps, ref.stamps, err_msg=f"{what}: stamps differ")
    dx = np.abs(live.poses.rminus(ref.poses)).max()
    assert dx <= TOL, f"{what}: pose differs by {dx:.3g} (tangent norm)"
    dP = np.abs(live.covariances - ref.covariances).max()
    assert dP <= TOL, f"{what}: covariance differs by {dP:.3g}"


@pytest.mark.parametrize("mode", ["se2", "se3"])
def test_live_estimates_equal_offline_replay(session, clock, offline, tmp_path, mode):
    _, off = offline[mode]
    ref = off.run.estimates
    n_events = len(off.run.raw)
    with live_node(session, tmp_path, mode) as (proc, poses, diags):
        stats = play(tmp_path, mode)
        assert stats["stalls"] == 0, stats
        wait_for_poses(poses, n_events, proc)
        counts = fresh_diagnostics(
            diags, lambda v: as_int(v, "odometry_received") + as_int(v, "landmark_messages_received")
            == sum(stats["sent"].values()), 20, clock=clock, clock_from_ns=int(ref.stamps[-1]), alive=proc)
        raw = poses.poses()

    # Lossless, and every message was used: nothing rejected, dropped, reset or re-applied out of order.
    assert stats["sent"] == {"/odom": off.bag.counts["odometry"], "/landmarks": off.bag.counts["landmark_messages"]}
    assert as_int(counts, "odometry_received") == off.bag.counts["odometry"]
    assert as_int(counts, "landmark_messages_received") == off.bag.counts["landmark_messages"]
    for key in ("rejected_total", "dropped_too_late", "time_jump_resets", "late_reapplied"):
        assert as_int(counts, key) == 0, (key, counts)
    assert as_int(counts, "landmarks_accepted") == off.run.counters["accepted"]
    assert as_int(counts, "landmarks_gated") == off.run.counters["gated"]
    assert len(raw) == n_events, "one pose per input message"
    assert set(raw.frames) == {"map"}
    assert np.all(np.diff(raw.stamps) >= 0), "the live output never goes back in time"

    live = poses_to_trajectory(raw.last_per_stamp(), mode)
    assert_same_estimates(live, ref, mode)

    # Same accuracy, measured the same way; and it is real localisation, far better than dead reckoning.
    rep = evaluate(live, off.bag.ground_truth, max_dt=off.params.max_dt, rpe_distance=off.params.rpe_distance,
                   dead_reckoning=off.dead_reckoning)
    assert rep.n_associated == off.report.n_associated > 5000
    assert rep.ate_position == pytest.approx(off.report.ate_position, rel=1e-9, abs=1e-12)
    assert rep.ate_rotation == pytest.approx(off.report.ate_rotation, rel=1e-9, abs=1e-12)
    assert rep.ate_position <= 0.2 * rep.dead_reckoning_ate_position
    # The offline replay from the ground truth's own first pose (initial_pose: ground_truth) is the same run.
    default = replay(*BAGS[mode], ReplayParams(initial_pose="ground_truth"))
    assert rep.ate_position == pytest.approx(default.report.ate_position, rel=1e-6)


def test_bag_loop_resets_and_localises_the_second_pass(session, clock, offline, tmp_path):
    mode = "se2"
    _, off = offline[mode]
    ref = off.run.estimates
    n_events = len(off.run.raw)
    with live_node(session, tmp_path, mode) as (proc, poses, diags):
        stats = play(tmp_path, mode, loops=2)
        assert stats["loops"] == 2 and stats["stalls"] == 0, stats
        wait_for_poses(poses, 2 * n_events, proc)
        counts = fresh_diagnostics(
            diags, lambda v: as_int(v, "odometry_received") == 2 * off.bag.counts["odometry"]
            and as_int(v, "landmark_messages_received") == 2 * off.bag.counts["landmark_messages"], 20,
            clock=clock, clock_from_ns=int(ref.stamps[-1]), alive=proc)
        raw = poses.poses()
        status = diags.latest("localisation:")

    assert as_int(counts, "time_jump_resets") == 1, counts
    assert as_int(counts, "rejected_total") == 0, counts
    # WARN is expected here ("no odometry received": the clock ran on after the bag); ERROR would be a bad state.
    assert status[1] < 2, f"diagnostics level {status[1]}: {status[2]}"
    # The output jumps back exactly once, where the second pass starts.
    back = np.flatnonzero(np.diff(raw.stamps) < 0)
    assert len(back) == 1, f"{len(back)} backwards jumps in the output"
    split = int(back[0]) + 1
    assert split == n_events
    first = poses_to_trajectory(raw.select(slice(0, split)).last_per_stamp(), mode)
    second = poses_to_trajectory(raw.select(slice(split, None)).last_per_stamp(), mode)
    # The reset returns to the configured initial state, so the second pass is the first one again.
    assert_same_estimates(first, ref, "first pass")
    assert_same_estimates(second, ref, "second pass")
    rep = evaluate(second, off.bag.ground_truth, max_dt=off.params.max_dt, dead_reckoning=off.dead_reckoning)
    assert rep.ate_position == pytest.approx(off.report.ate_position, rel=1e-9)
    assert rep.ate_position <= 0.2 * rep.dead_reckoning_ate_position
