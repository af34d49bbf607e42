"""Trajectory container, association with ground truth, dead reckoning and TUM files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SO3
from lie_estimation.lie import covariance
from lie_estimation.eval.trajectory import (Trajectory, associate, dead_reckoning, map_position_covariance,
                                            map_rotation_covariance, read_tum, write_tum)

NS = 1_000_000_000
EPOCH = 1_700_000_000 * NS + 123_456_789  # a present-day stamp: float seconds cannot hold its nanoseconds


def constant_twist(G, xi, times_s, start=None):
    """X(t) = X0·Exp(t·ξ): the path along which geodesic interpolation is exact."""
    X0 = G.identity() if start is None else start
    return X0.compose(G.exp(np.asarray(times_s)[:, None] * np.asarray(xi)[None, :]))


def stamps_of(times_s):
    return EPOCH + np.round(np.asarray(times_s) * NS).astype(np.int64)


XI = {SE2: [0.4, 0.05, 0.3], SE3: [0.4, 0.05, -0.1, 0.2, -0.1, 0.3]}


# ------------------------------------------------------------------------------------------------------------------
# Container
# ------------------------------------------------------------------------------------------------------------------
def test_rejects_non_increasing_float_and_misshaped_input():
    X = SE2.identity((3,))
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory(np.array([0, 5, 5]), X)
    with pytest.raises(TypeError, match="integer nanoseconds"):
        Trajectory(np.array([0.0, 0.1, 0.2]), X)
    with pytest.raises(ValueError, match="stamps for"):
        Trajectory(np.array([0, 1]), X)
    with pytest.raises(ValueError, match="covariances must have shape"):
        Trajectory(np.array([0, 1, 2]), X, np.zeros((3, 6, 6)))
    with pytest.raises(TypeError):
        Trajectory(np.array([0, 1, 2]), SO3.identity((3,)))


def test_stamps_and_covariances_are_read_only_copies():
    st = np.array([0, 1, 2])
    P = np.stack([np.eye(3)] * 3)
    tr = Trajectory(st, SE2.identity((3,)), P)
    st[0] = 99
    P[0, 0, 0] = 99.0
    assert tr.stamps[0] == 0 and tr.covariances[0, 0, 0] == 1.0
    with pytest.raises(ValueError):
        tr.stamps[0] = 5


def test_from_sequence_last_keeps_the_sample_emitted_last_per_stamp():
    # a filter that rewound: it re-emitted stamps 20 and 30 after a late measurement
    stamps = [10, 20, 30, 20, 30, 40]
    xs = [1.0, 2.0, 3.0, 2.5, 3.5, 4.0]
    tr = Trajectory.from_sequence(stamps, [SE2.from_xytheta(x, 0.0, 0.0) for x in xs],
                                  [np.eye(3) * x for x in xs], duplicates="last")
    np.testing.assert_array_equal(tr.stamps, [10, 20, 30, 40])
    np.testing.assert_allclose(tr.positions[:, 0], [1.0, 2.5, 3.5, 4.0])
    np.testing.assert_allclose(tr.covariances[:, 0, 0], [1.0, 2.5, 3.5, 4.0])
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory.from_sequence(stamps, [SE2.from_xytheta(x, 0.0, 0.0) for x in xs])


def test_from_sequence_takes_one_batch_as_it_takes_its_elements():
    stamps = [10, 20, 30, 20, 30, 40]
    xs = np.array([1.0, 2.0, 3.0, 2.5, 3.5, 4.0])
    batch, covs = SE2.from_xytheta(xs, 0.5 * xs, 0.1 * xs), np.eye(3) * xs[:, None, None]
    a = Trajectory.from_sequence(stamps, batch, covs, duplicates="last")
    b = Trajectory.from_sequence(stamps, list(batch), list(covs), duplicates="last")
    assert np.array_equal(a.stamps, b.stamps) and np.array_equal(a.poses.params, b.poses.params)
    assert np.array_equal(a.covariances, b.covariances) and not np.shares_memory(a.covariances, covs)
    with pytest.raises(ValueError, match="6 stamps for 5 poses"):
        Trajectory.from_sequence(stamps, batch[:5])
    with pytest.raises(ValueError, match="5 covariances for 6 poses"):
        Trajectory.from_sequence(stamps, batch, covs[:5], duplicates="last")
    with pytest.raises(ValueError, match="at least one pose"):
        Trajectory.from_sequence([], batch[:0])


def test_path_length_and_indexing():
    tr = Trajectory(np.arange(4), SE2.from_xytheta([0, 3, 3, 0], [0, 4, 0, 0], 0.0))
    np.testing.assert_allclose(tr.path_length(), [0, 5, 9, 12])
    assert len(tr[1:3]) == 2 and len(tr[-1]) == 1
    assert tr[-1].stamps[0] == 3


def test_planar_conversions_round_trip():
    th = np.array([-3.0, -0.5, 0.0, 1.0, 3.1])
    X = SE2.from_xytheta(np.arange(5.0), -np.arange(5.0), th)
    P = np.stack([np.diag([1.0, 2.0, 3.0]) + 0.1 * k for k in range(5)])
    tr = Trajectory(np.arange(5), X, P)
    tr3 = tr.to_se3(planar_variance=1e-6)
    assert tr3.group is SE3
    np.testing.assert_allclose(tr3.positions[:, 2], 0.0)
    np.testing.assert_allclose(tr3.poses.rotation.to_rpy()[:, 2], th, atol=1e-12)
    back = tr3.to_se2()
    np.testing.assert_allclose(back.poses.params, X.params, atol=1e-12)
    np.testing.assert_allclose(back.covariances, P)
    assert tr.to_se3().covariances is None


# ------------------------------------------------------------------------------------------------------------------
# Association
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [SE2, SE3])
def test_exact_stamps_are_associated_unchanged(G):
    t = np.arange(10) * 0.1
    X = G.random(3, (10,))
    est = Trajectory(stamps_of(t), X)
    assoc = associate(est, Trajectory(stamps_of(t[2:7]), X[2:7]))
    np.testing.assert_array_equal(assoc.est.poses.params, X.params[2:7])
    np.testing.assert_array_equal(assoc.gt_indices, np.arange(5))
    assert assoc.n_unmatched == 0


@pytest.mark.parametrize("G", [SE2, SE3])
def test_interpolation_at_mid_times_follows_a_constant_twist_path(G):
    t_est = np.arange(11) * 0.1
    t_gt = t_est[:-1] + 0.037  # off-centre, so the interpolation fraction matters
    start = G.random(11)
    est = Trajectory(stamps_of(t_est), constant_twist(G, XI[G], t_est, start))
    truth = constant_twist(G, XI[G], t_gt, start)
    assoc = associate(est, Trajectory(stamps_of(t_gt), truth), max_dt=0.1)
    assert len(assoc) == 10
    np.testing.assert_allclose(assoc.est.poses.rminus(truth), 0.0, atol=1e-9)
    np.testing.assert_array_equal(assoc.est.stamps, stamps_of(t_gt))


def test_missing_estimates_leave_ground_truth_unmatched():
    # estimates every 0.1 s with a hole between 1.0 s and 2.0 s; ground truth every 0.05 s from -0.2 s to 3.2 s
    t_est = np.concatenate([np.arange(0, 11) * 0.1, 2.0 + np.arange(0, 11) * 0.1])
    t_gt = np.arange(-4, 65) * 0.05
    est = Trajectory(stamps_of(t_est), constant_twist(SE2, XI[SE2], t_est))
    gt = Trajectory(stamps_of(t_gt), constant_twist(SE2, XI[SE2], t_gt))
    assoc = associate(est, gt, max_dt=0.15)
    matched_t = t_gt[assoc.gt_indices]
    expected = ((t_gt >= -1e-9) & (t_gt <= 1.0 + 1e-9)) | ((t_gt >= 2.0 - 1e-9) & (t_gt <= 3.0 + 1e-9))
    np.testing.assert_array_equal(assoc.gt_indices, np.flatnonzero(expected))
    assert assoc.n_unmatched == int((~expected).sum())
    assert matched_t.min() >= 0.0 and matched_t.max() <= 3.0 + 1e-9  # no extrapolation
    np.testing.assert_array_equal(assoc.gt.stamps, gt.stamps[assoc.gt_indices])


def test_window_is_measured_to_both_bracketing_estimates():
    est = Trajectory(np.array([0, 1_000_000_000]), SE2.from_xytheta([0.0, 1.0], 0.0, 0.0))
    gt = Trajectory(np.array([100_000_000, 500_000_000]), SE2.identity((2,)))
    # 0.1 s is 0.1 s after one estimate but 0.9 s before the other: only a 0.9 s window associates it
    assert len(associate(est, gt, max_dt=0.5)) == 1
    assert len(associate(est, gt, max_dt=0.9)) == 2
    assert len(associate(est, gt, max_dt=0.4)) == 0
    assert associate(est, gt, max_dt=0.4).est is None


def test_covariance_comes_from_the_nearer_estimate():
    P = np.stack([np.eye(3), 2 * np.eye(3), 3 * np.eye(3)])
    est = Trajectory(np.array([0, 100, 200]), SE2.from_xytheta([0.0, 1.0, 2.0], 0.0, 0.0), P)
    gt = Trajectory(np.array([30, 70, 150, 200]), SE2.identity((4,)))
    assoc = associate(est, gt, max_dt=1e-6)
    np.testing.assert_allclose(assoc.est.covariances[:, 0, 0], [1.0, 2.0, 2.0, 3.0])
    np.testing.assert_allclose(assoc.est.positions[:, 0], [0.3, 0.7, 1.5, 2.0], atol=1e-12)


def test_association_needs_one_group():
    est = Trajectory(np.arange(3), SE2.identity((3,)))
    gt = Trajectory(np.arange(3), SE3.identity((3,)))
    with pytest.raises(TypeError, match="to_se2"):
        associate(est, gt)
    assert len(associate(est, gt.to_se2())) == 3


# ------------------------------------------------------------------------------------------------------------------
# Dead reckoning and map-frame covariances
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [SE2, SE3])
def test_dead_reckoning_moves_odometry_into_the_map_frame(G):
    t = np.arange(20) * 0.1
    X = constant_twist(G, XI[G], t, G.random(5))
    odom_origin = G.random(6)  # the odom frame sits somewhere in the map: O_k = Z⁻¹·X_k
    O = odom_origin.inverse().compose(X)
    dr = dead_reckoning(stamps_of(t), O, anchor=X[0])
    np.testing.assert_allclose(dr.poses.rminus(X), 0.0, atol=1e-9)
    dr0 = dead_reckoning(stamps_of(t), list(O))
    np.testing.assert_allclose(dr0.poses[0].params, G.identity().params, atol=1e-12)


def test_map_covariance_rotates_the_body_position_block():
    X = SE2.from_xytheta(1.0, 2.0, math.pi / 2)
    P = np.diag([4.0, 1.0, 0.5])  # along the body x axis, which points along map y
    C = map_position_covariance(X, P)
    np.testing.assert_allclose(C, np.diag([1.0, 4.0]), atol=1e-12)
    np.testing.assert_allclose(map_rotation_covariance(X, P), [[0.5]])
    rng = np.random.default_rng(0)
    Y = SE3.random(rng, (4,))
    A = rng.standard_normal((4, 6, 6))
    Q = A @ np.swapaxes(A, -1, -2)
    ros = covariance.to_ros_covariance(Y, Q)
    np.testing.assert_allclose(map_position_covariance(Y, Q), ros[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(map_rotation_covariance(Y, Q), ros[:, 3:, 3:], atol=1e-12)


# ------------------------------------------------------------------------------------------------------------------
# TUM files
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [SE2, SE3])
def test_tum_round_trip(tmp_path, G):
    rng = np.random.default_rng(7)
    stamps = EPOCH + np.cumsum(rng.integers(1, 10**8, size=50))
    X = G.random(rng, (50,))
    path = tmp_path / "traj.txt"
    write_tum(path, Trajectory(stamps, X))
    back = read_tum(path, group=G)
    assert back.group is G
    np.testing.assert_array_equal(back.stamps, stamps)
    np.testing.assert_allclose(back.poses.rminus(X), 0.0, atol=1e-12)


def test_tum_lines_follow_the_format(tmp_path):
    stamps = np.array([EPOCH, EPOCH + 1])
    X = SE2.from_xytheta([1.5, -2.0], [0.25, 3.0], [0.3, -2.0])
    path = tmp_path / "planar.txt"
    write_tum(path, Trajectory(stamps, X))
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    assert len(lines) == 2
    first = lines[0].split()
    assert first[0] == "1700000000.123456789"
    assert lines[1].split()[0] == "1700000000.123456790"
    values = [float(v) for v in first[1:]]
    assert len(values) == 7
    np.testing.assert_allclose(values, [1.5, 0.25, 0.0, 0.0, 0.0, math.sin(0.15), math.cos(0.15)], atol=1e-15)


def test_read_tum_accepts_comments_blank_lines_and_rounded_quaternions(tmp_path):
    # yaw 90° about z written with 4 decimals (norm 0.99999...), as TUM RGB-D ground truth files are
    path = tmp_path / "gt.txt"
    path.write_text(
        "# ground truth\n"
        "\n"
        "1305031102.175304 1.0 2.0 0.5 0.0 0.0 0.7071 0.7071\n"
        "1305031102.211214 1.1 2.0 0.5 0 0 0 1\n"
    )
    tr = read_tum(path)
    np.testing.assert_array_equal(tr.stamps, [1305031102_175304000, 1305031102_211214000])
    np.testing.assert_allclose(tr.poses[0].rotation.to_rpy(), [0.0, 0.0, math.pi / 2], atol=1e-12)
    planar = read_tum(path, group=SE2)
    np.testing.assert_allclose(planar.poses.angle, [math.pi / 2, 0.0], atol=1e-12)
    np.testing.assert_allclose(planar.positions, [[1.0, 2.0], [1.1, 2.0]])


@pytest.mark.parametrize(
    "line, message",
    [
        ("0.1 1 2 3 0 0 0\n", "8 columns"),
        ("0.1 1 2 3 0 0 0 0.5\n", "quaternion norm"),
        ("abc 1 2 3 0 0 0 1\n", "timestamp"),
        ("0.1 1 2 nan 0 0 0 1\n", "NaN"),
    ],
)
def test_read_tum_names_the_bad_line(tmp_path, line, message):
    path = tmp_path / "bad.txt"
    path.write_text("0.0 0 0 0 0 0 0 1\n" + line)
    with pytest.raises(ValueError, match=message) as info:
        read_tum(path)
    assert ":2:" in str(info.value)


def test_read_tum_rejects_unsorted_stamps(tmp_path):
    path = tmp_path / "unsorted.txt"
    path.write_text("1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="increasing"):
        read_tum(path)


def test_evo_reads_what_we_write(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    rng = np.random.default_rng(3)
    stamps = EPOCH + np.arange(20) * 50_000_000
    X = SE3.random(rng, (20,))
    path = tmp_path / "evo.txt"
    write_tum(path, Trajectory(stamps, X))
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(traj.timestamps, stamps * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.positions_xyz, X.translation, atol=1e-12)
    # evo stores quaternions w-first
    np.testing.assert_allclose(traj.orientations_quat_wxyz[:, [1, 2, 3, 0]], X.quaternion(), atol=1e-12)


def test_empty_trajectories_associate_to_nothing():
    empty = Trajectory(np.zeros(0, dtype=np.int64), SE2.identity((0,)))
    full = Trajectory(np.arange(3), SE2.identity((3,)))
    assoc = associate(empty, full)
    assert len(assoc) == 0 and assoc.n_unmatched == 3 and assoc.est is None
    assert len(associate(full, empty)) == 0
    with pytest.raises(TypeError, match="integer"):
        Trajectory.from_sequence([0.5, 1.5], [SE2.identity(), SE2.identity()])
