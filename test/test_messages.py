"""lie_estimation.io.messages: every conversion both ways, on rosbags and rclpy messages, and each malformed input."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from lie_estimation import SE2, SE3, SO3
from lie_estimation.io import clouds
from lie_estimation.io import messages as M

rosbags_typesys = pytest.importorskip("rosbags.typesys")
STORE = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)


def _rclpy_types():
    try:
        import nav_msgs.msg  # noqa: F401
        import sensor_msgs.msg  # noqa: F401
    except ImportError:
        return None
    return M.MessageTypes.rclpy()


RCLPY = _rclpy_types()
KINDS = ["rosbags", pytest.param("rclpy", marks=pytest.mark.skipif(RCLPY is None, reason="no ROS 2 messages"))]


@pytest.fixture(params=KINDS)
def types(request):
    return M.MessageTypes.rosbags(STORE) if request.param == "rosbags" else RCLPY


def cdr_round_trip(msg, msgtype):
    """Through CDR bytes with rosbags (exercises numpy-array fields) when the message is a rosbags one."""
    if hasattr(msg, "__msgtype__"):
        return STORE.deserialize_cdr(STORE.serialize_cdr(msg, msgtype), msgtype)
    return msg


def random_spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + n * np.eye(n)) / n


def assert_same_pose(X, Y, tol=1e-12):
    assert type(X) is type(Y)
    np.testing.assert_allclose(Y.rminus(X), 0.0, atol=tol)


# ---------------------------------------------------------------------------------------------------------------
# time
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789, -1, -1_500_000_000])
def test_stamp_round_trip(types, ns):
    t = M.time_message(ns, types)
    assert 0 <= t.nanosec < 1_000_000_000
    assert M.stamp_to_ns(t) == ns


def test_stamp_out_of_range():
    with pytest.raises(M.MessageError) as e:
        M.time_message(2**31 * 1_000_000_000)
    assert e.value.reason == "bad_stamp"


# ---------------------------------------------------------------------------------------------------------------
# twists
# ---------------------------------------------------------------------------------------------------------------
def test_odometry_twist_round_trip(types):
    rng = np.random.default_rng(1)
    tw = rng.standard_normal(6)
    C = random_spd(rng, 6, 0.01)
    msg = M.odometry_message(1_234_567_890_123, tw, C, pose=SE3.random(rng), types=types)
    assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
    for m in (msg, cdr_round_trip(msg, "nav_msgs/msg/Odometry")):
        r = M.twist_from_message(m)
        assert r.stamp_ns == 1_234_567_890_123
        assert r.frame_id == "base_link"
        np.testing.assert_array_equal(r.twist, tw)
        np.testing.assert_array_equal(r.covariance, C)


def test_twist_with_covariance_stamped_round_trip(types):
    rng = np.random.default_rng(2)
    tw, C = rng.standard_normal(6), random_spd(rng, 6)
    msg = M.twist_with_covariance_stamped(42, tw, C, frame_id="imu", types=types)
    r = M.twist_from_message(cdr_round_trip(msg, "geometry_msgs/msg/TwistWithCovarianceStamped"))
    assert (r.stamp_ns, r.frame_id) == (42, "imu")
    np.testing.assert_array_equal(r.twist, tw)
    np.testing.assert_array_equal(r.covariance, C)


def test_twist_stamped_takes_the_default_covariance(types):
    tw = np.arange(6.0)
    msg = cdr_round_trip(M.twist_stamped(7, tw, types=types), "geometry_msgs/msg/TwistStamped")
    r = M.twist_from_message(msg)
    np.testing.assert_array_equal(r.twist, tw)
    assert r.covariance is None
    var = np.array([1.0, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(M.twist_from_message(msg, default_covariance=var).covariance, np.diag(var))
    full = random_spd(np.random.default_rng(0), 6)
    np.testing.assert_array_equal(M.twist_from_message(msg, default_covariance=full).covariance, full)


@pytest.mark.parametrize("unknown", ["zeros", "minus_one"])
def test_unknown_twist_covariance_falls_back(unknown):
    c = np.zeros(36)
    if unknown == "minus_one":
        c[0] = -1.0
    msg = M.odometry_message(0, np.ones(6), c)
    assert M.twist_from_message(msg).covariance is None
    d = np.full(6, 0.5)
    np.testing.assert_array_equal(M.twist_from_message(msg, d).covariance, np.diag(d))


def _bad_cov(kind):
    C = np.diag(np.arange(1.0, 7.0))
    if kind == "nan":
        C[2, 3] = C[3, 2] = np.nan
    elif kind == "inf":
        C[4, 4] = np.inf
    elif kind == "negative":
        C[1, 1] = -0.1
    elif kind == "asymmetric":
        C[0, 5] = 0.3
    return C


@pytest.mark.parametrize("kind", ["nan", "inf", "negative", "asymmetric"])
def test_bad_twist_covariance_rejected(kind):
    msg = M.odometry_message(0, np.ones(6), _bad_cov(kind))
    with pytest.raises(M.MessageError) as e:
        M.twist_from_message(msg)
    assert e.value.reason == "bad_covariance"


def test_nearly_symmetric_twist_covariance_accepted():
    C = np.diag(np.arange(1.0, 7.0))
    C[0, 1], C[1, 0] = 0.1, 0.1 + 1e-12
    np.testing.assert_array_equal(M.twist_from_message(M.odometry_message(0, np.ones(6), C)).covariance, C)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_twist_rejected(bad):
    tw = np.ones(6)
    tw[4] = bad
    with pytest.raises(M.MessageError) as e:
        M.twist_from_message(M.odometry_message(0, tw, np.eye(6)))
    assert e.value.reason == "nonfinite_twist"


def test_twist_from_unrelated_object_is_malformed():
    with pytest.raises(M.MessageError) as e:
        M.twist_from_message(object())
    assert e.value.reason == "malformed"


def test_planar_twist_picks_vx_vy_wz():
    tw = np.arange(6.0)
    C = np.arange(36.0).reshape(6, 6)
    t, c = M.planar_twist(tw, C)
    np.testing.assert_array_equal(t, [0, 1, 5])
    np.testing.assert_array_equal(c, C[np.ix_([0, 1, 5], [0, 1, 5])])


# ---------------------------------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("G", [SE2, SE3])
def test_pose_with_covariance_round_trip(types, G):
    rng = np.random.default_rng(3)
    for _ in range(5):
        X = G.random(rng)
        P = random_spd(rng, G.DoF, 0.1)
        msg = M.pose_with_covariance_stamped(X, P, 5_000_000_001, types=types)
        assert msg.header.frame_id == "map"
        r = M.pose_from_message(cdr_round_trip(msg, "geometry_msgs/msg/PoseWithCovarianceStamped"), G)
        assert (r.stamp_ns, r.frame_id) == (5_000_000_001, "map")
        assert_same_pose(X, r.pose)
        np.testing.assert_allclose(r.covariance, P, atol=1e-12)


@pytest.mark.parametrize("G", [SE2, SE3])
def test_pose_stamped_round_trip(types, G):
    rng = np.random.default_rng(4)
    X = G.random(rng)
    r = M.pose_from_message(cdr_round_trip(M.pose_stamped(X, 9, types=types), "geometry_msgs/msg/PoseStamped"), G)
    assert r.covariance is None and r.stamp_ns == 9
    assert_same_pose(X, r.pose)


@pytest.mark.parametrize("G", [SE2, SE3])
def test_odometry_pose_round_trip(types, G):
    rng = np.random.default_rng(5)
    X, P = G.random(rng), random_spd(rng, G.DoF, 0.2)
    msg = M.odometry_message(3, np.zeros(6), np.eye(6), pose=X, pose_covariance=P, types=types)
    r = M.pose_from_message(cdr_round_trip(msg, "nav_msgs/msg/Odometry"), G)
    assert r.frame_id == "odom"
    assert_same_pose(X, r.pose)
    np.testing.assert_allclose(r.covariance, P, atol=1e-12)


@pytest.mark.parametrize("theta", [0.0, 0.3, -2.0, math.pi, -math.pi + 1e-9])
def test_se2_is_written_as_a_planar_pose(theta):
    msg = M.pose_stamped(SE2.from_xytheta(1.5, -2.0, theta), 0)
    p, q = msg.pose.position, msg.pose.orientation
    assert (p.x, p.y, p.z) == (1.5, -2.0, 0.0)
    assert q.x == 0.0 and q.y == 0.0 and q.w >= 0.0
    assert math.isclose(q.z**2 + q.w**2, 1.0, rel_tol=1e-15)
    assert math.isclose(2.0 * math.atan2(q.z, q.w), math.atan2(math.sin(theta), math.cos(theta)), abs_tol=1e-12)


def test_se2_pose_covariance_in_ros_rows():
    X = SE2.from_xytheta(0.0, 0.0, 0.0)  # identity rotation: the mapping is the plain index placement
    P = np.array([[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]])
    C = np.asarray(M.pose_with_covariance_stamped(X, P, 0, planar_variance=7.0).pose.covariance).reshape(6, 6)
    np.testing.assert_array_equal(C[np.ix_([0, 1, 5], [0, 1, 5])], P)
    np.testing.assert_array_equal(np.diag(C)[[2, 3, 4]], [7.0, 7.0, 7.0])


def test_se2_read_from_a_3d_pose_projects_yaw():
    rng = np.random.default_rng(6)
    for _ in range(20):
        roll, pitch = rng.uniform(-0.5, 0.5, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        t = rng.standard_normal(3)
        X3 = SE3.from_rotation_translation(SO3.from_rpy(roll, pitch, yaw), t)
        X2 = M.pose_to_element(M.pose_message(X3), SE2)
        R = X3.rotation.matrix()
        np.testing.assert_allclose(X2.translation, t[:2], atol=1e-15)
        # yaw of R = Rz(yaw) Ry(pitch) Rx(roll) is atan2(R10, R00) whatever the roll and pitch
        assert abs(np.angle(np.exp(1j * (float(X2.angle) - math.atan2(R[1, 0], R[0, 0]))))) < 1e-12
        assert abs(np.angle(np.exp(1j * (float(X2.angle) - yaw)))) < 1e-12


def _pose_msg(position=(1.0, 2.0, 3.0), quaternion=(0.0, 0.0, 0.0, 1.0)):
    msg = M.pose_stamped(SE3.identity(), 0)
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = position
    q.x, q.y, q.z, q.w = quaternion
    return msg


@pytest.mark.parametrize(
    "quaternion",
    [(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.1), (np.nan, 0.0, 0.0, 1.0), (0.0, np.inf, 0.0, 1.0),
     (0.5, 0.5, 0.5, 0.51)],
)
@pytest.mark.parametrize("G", [SE2, SE3])
def test_bad_quaternion_rejected(quaternion, G):
    with pytest.raises(M.MessageError) as e:
        M.pose_from_message(_pose_msg(quaternion=quaternion), G)
    assert e.value.reason == "bad_quaternion"


def test_slightly_off_quaternion_is_normalised():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q = q / np.linalg.norm(q) * (1 + 5e-4)
    X = M.pose_from_message(_pose_msg(quaternion=tuple(q)), SE3).pose
    np.testing.assert_allclose(X.quaternion(), q / np.linalg.norm(q), atol=1e-15)


@pytest.mark.parametrize("G", [SE2, SE3])
def test_nonfinite_position_rejected(G):
    with pytest.raises(M.MessageError) as e:
        M.pose_from_message(_pose_msg(position=(0.0, np.nan, 0.0)), G)
    assert e.value.reason == "nonfinite_pose"


def test_nonfinite_pose_covariance_rejected():
    msg = M.pose_with_covariance_stamped(SE3.identity(), np.eye(6), 0)
    msg.pose.covariance[7] = np.nan
    with pytest.raises(M.MessageError) as e:
        M.pose_from_message(msg, SE3)
    assert e.value.reason == "bad_covariance"


def test_unknown_pose_covariance_is_none():
    msg = M.pose_with_covariance_stamped(SE3.identity(), np.zeros((6, 6)), 0)
    assert M.pose_from_message(msg, SE3).covariance is None


def test_pose_builders_reject_batches_and_wrong_covariances():
    with pytest.raises(ValueError):
        M.pose_stamped(SE2.identity((2,)), 0)
    with pytest.raises(ValueError):
        M.pose_with_covariance_stamped(SE2.identity(), np.eye(6), 0)


# ---------------------------------------------------------------------------------------------------------------
# landmark clouds
# ---------------------------------------------------------------------------------------------------------------
def random_landmarks(rng, k, dim):
    ids = rng.choice(10_000, size=k, replace=False).astype(np.uint32)
    pts = rng.uniform(-10, 10, (k, dim))
    covs = np.stack([random_spd(rng, dim, 0.01) for _ in range(k)]) if k else np.zeros((0, dim, dim))
    return ids, pts, covs


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("k", [0, 1, 17])
def test_cloud_round_trip_full_covariance(types, dim, k):
    rng = np.random.default_rng(10 + k + dim)
    ids, pts, covs = random_landmarks(rng, k, dim)
    msg = clouds.landmark_cloud(ids, pts, covs, stamp_ns=77, frame_id="camera", types=types)
    assert msg.width == k and msg.height == 1
    r = clouds.landmarks_from_cloud(cdr_round_trip(msg, "sensor_msgs/msg/PointCloud2"), dim)
    assert (r.stamp_ns, r.frame_id) == (77, "camera")
    assert r.ids.dtype == np.uint32 and r.points.shape == (k, dim) and r.covariances.shape == (k, dim, dim)
    np.testing.assert_array_equal(r.ids, ids)
    np.testing.assert_array_equal(r.points, pts)
    np.testing.assert_array_equal(r.covariances, covs)


@pytest.mark.parametrize("dim", [2, 3])
def test_cloud_round_trip_sigma_and_float32(types, dim):
    rng = np.random.default_rng(20 + dim)
    ids, pts, _ = random_landmarks(rng, 9, dim)
    sigma = rng.uniform(0.01, 0.5, 9)
    msg = clouds.landmark_cloud(ids, pts, sigma=sigma, stamp_ns=1, types=types, point_datatype="float32")
    assert {f.name: f.datatype for f in msg.fields}["x"] == 7
    r = clouds.landmarks_from_cloud(cdr_round_trip(msg, "sensor_msgs/msg/PointCloud2"), dim)
    np.testing.assert_array_equal(r.ids, ids)
    np.testing.assert_array_equal(r.points, pts.astype(np.float32))
    s32 = sigma.astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(r.covariances, s32[:, None, None] ** 2 * np.eye(dim))


def test_scalar_sigma_broadcasts():
    r = clouds.landmarks_from_cloud(clouds.landmark_cloud([1, 2], np.ones((2, 2)), sigma=0.1, stamp_ns=0), 2)
    np.testing.assert_allclose(r.covariances, np.broadcast_to(0.01 * np.eye(2), (2, 2, 2)))


def test_2d_points_written_with_zero_z():
    msg = clouds.landmark_cloud([1], [[3.0, 4.0]], [np.eye(2)], stamp_ns=0)
    r3 = np.frombuffer(bytes(msg.data), dtype="<f8", count=3)
    np.testing.assert_array_equal(r3, [3.0, 4.0, 0.0])


def test_3d_covariance_cloud_reads_as_2d():
    rng = np.random.default_rng(30)
    ids, pts, covs = random_landmarks(rng, 5, 3)
    r = clouds.landmarks_from_cloud(clouds.landmark_cloud(ids, pts, covs, stamp_ns=0), 2)
    np.testing.assert_array_equal(r.points, pts[:, :2])
    np.testing.assert_array_equal(r.covariances, covs[:, :2, :2])


def hand_cloud(types, records, fields, point_step, **overrides):
    """A PointCloud2 from a numpy structured array and an explicit field list (name, offset, datatype, count)."""
    data = np.ascontiguousarray(records).view(np.uint8).reshape(-1) if len(records) else np.zeros(0, np.uint8)
    PF = types["sensor_msgs/msg/PointField"]
    kw = dict(
        header=M.header_message(5, "base_link", types),
        height=1,
        width=len(records),
        fields=[PF(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * len(records),
        data=types.uint8_sequence(data),
        is_dense=True,
    )
    kw.update(overrides)
    return types["sensor_msgs/msg/PointCloud2"](**kw)


def test_cloud_decoded_by_field_offsets(types):
    # Another writer's layout: id first, an extra intensity field, float32 sigma, padding, 48-byte points.
    dt = np.dtype({"names": ["id", "intensity", "z", "y", "x", "sigma"],
                   "formats": ["<u4", "<f4", "<f8", "<f8", "<f8", "<f4"],
                   "offsets": [0, 4, 8, 16, 24, 36], "itemsize": 48})
    rec = np.zeros(3, dt)
    rec["id"] = [5, 9, 4_000_000_000]
    rec["x"], rec["y"], rec["z"] = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]
    rec["sigma"] = [0.5, 0.25, 0.125]
    rec["intensity"] = np.nan  # unused fields are not validated
    fields = [("id", 0, 6, 1), ("intensity", 4, 7, 1), ("z", 8, 8, 1), ("y", 16, 8, 1), ("x", 24, 8, 1),
              ("sigma", 36, 7, 1)]
    r = clouds.landmarks_from_cloud(hand_cloud(types, rec, fields, 48), 3)
    np.testing.assert_array_equal(r.ids, [5, 9, 4_000_000_000])
    np.testing.assert_array_equal(r.points, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])
    np.testing.assert_array_equal(r.covariances[:, 0, 0], [0.25, 0.0625, 0.015625])
    np.testing.assert_array_equal(r.covariances[:, 0, 1], 0.0)


def test_organised_cloud_is_flattened(types):
    msg = clouds.landmark_cloud(np.arange(6), np.arange(12.0).reshape(6, 2), sigma=0.1, stamp_ns=0, types=types)
    msg.height, msg.width = 2, 3
    msg.row_step = 3 * msg.point_step
    r = clouds.landmarks_from_cloud(msg, 2)
    np.testing.assert_array_equal(r.points, np.arange(12.0).reshape(6, 2))


def test_cloud_accepts_bytes_and_lists_for_data():
    msg = clouds.landmark_cloud([1, 2], [[1.0, 2.0], [3.0, 4.0]], sigma=0.1, stamp_ns=0)
    raw = bytes(msg.data)
    for data in (raw, list(raw), bytearray(raw), memoryview(raw)):
        m = copy.copy(msg)
        m.data = data
        np.testing.assert_array_equal(clouds.landmarks_from_cloud(m, 2).points, [[1, 2], [3, 4]])


def _base_cloud(dim=2, k=3, sigma=False):
    rng = np.random.default_rng(40)
    ids, pts, covs = random_landmarks(rng, k, dim)
    if sigma:
        return clouds.landmark_cloud(ids, pts, sigma=0.1, stamp_ns=0)
    return clouds.landmark_cloud(ids, pts, covs, stamp_ns=0)


def _field(msg, name):
    return next(f for f in msg.fields if f.name == name)


def _set_values(msg, name, values):
    """Overwrite one float64 field of every point in a cloud built by landmark_cloud."""
    f = _field(msg, name)
    data = np.array(msg.data, dtype=np.uint8)
    view = np.ndarray((msg.width,), dtype="<f8", buffer=data, offset=f.offset, strides=(msg.point_step,))
    view[:] = values
    msg.data = data


def _drop(msg, name):
    msg.fields = [f for f in msg.fields if f.name != name]


MALFORMED = {
    "missing_x": (lambda m: _drop(m, "x"), "missing_field"),
    "missing_id": (lambda m: _drop(m, "id"), "missing_field"),
    "missing_cov": (lambda m: _drop(m, "cov_xy"), "missing_field"),
    "x_int32": (lambda m: setattr(_field(m, "x"), "datatype", 5), "bad_datatype"),
    "id_float32": (lambda m: setattr(_field(m, "id"), "datatype", 7), "bad_datatype"),
    "cov_float32": (lambda m: setattr(_field(m, "cov_xx"), "datatype", 7), "bad_datatype"),
    "unknown_datatype": (lambda m: setattr(_field(m, "y"), "datatype", 42), "bad_datatype"),
    "count_2": (lambda m: setattr(_field(m, "y"), "count", 2), "bad_count"),
    "count_0": (lambda m: setattr(_field(m, "id"), "count", 0), "bad_count"),
    "duplicate": (lambda m: m.fields.append(copy.copy(_field(m, "x"))), "duplicate_field"),
    "overlap": (lambda m: setattr(_field(m, "y"), "offset", 4), "field_overlap"),
    "point_step_small": (lambda m: (setattr(m, "point_step", 40), setattr(m, "row_step", 40 * m.width)),
                         "point_step"),
    "field_past_point_step": (lambda m: setattr(_field(m, "id"), "offset", m.point_step - 2), "point_step"),
    "row_step": (lambda m: setattr(m, "row_step", m.row_step + 1), "row_step"),
    "data_short": (lambda m: setattr(m, "data", np.array(m.data[:-1], dtype=np.uint8)), "data_length"),
    "data_long": (lambda m: setattr(m, "data", np.concatenate([np.array(m.data, np.uint8), np.zeros(8, np.uint8)])),
                  "data_length"),
    "height_mismatch": (lambda m: setattr(m, "height", 2), "data_length"),
    "huge_count": (lambda m: (setattr(m, "width", 2**31), setattr(m, "height", 2**31)), "too_many_points"),
    "big_endian": (lambda m: setattr(m, "is_bigendian", True), "big_endian"),
    "nan_point": (lambda m: _set_values(m, "y", [0.0, np.nan, 0.0]), "nonfinite_point"),
    "inf_point": (lambda m: _set_values(m, "x", [np.inf, 0.0, 0.0]), "nonfinite_point"),
    "negative_variance": (lambda m: _set_values(m, "cov_yy", [0.1, -0.1, 0.1]), "bad_variance"),
    "zero_variance": (lambda m: _set_values(m, "cov_xx", [0.0, 0.1, 0.1]), "bad_variance"),
    "nan_covariance": (lambda m: _set_values(m, "cov_xy", [0.0, 0.0, np.nan]), "bad_variance"),
    "not_psd": (lambda m: _set_values(m, "cov_xy", [0.0, 10.0, 0.0]), "not_psd"),
    "no_header": (lambda m: delattr(m, "header"), "malformed"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_cloud_rejected_with_reason(case):
    msg = _base_cloud()
    mutate, reason = MALFORMED[case]
    mutate(msg)
    with pytest.raises(M.MessageError) as e:
        clouds.landmarks_from_cloud(msg, 2)
    assert e.value.reason == reason, str(e.value)
    assert reason in M.REASONS


@pytest.mark.parametrize("sigma", [0.0, -0.1, np.nan, np.inf])
def test_bad_sigma_rejected(sigma):
    msg = _base_cloud(sigma=True)
    _set_values(msg, "sigma", [0.1, sigma, 0.1])
    with pytest.raises(M.MessageError) as e:
        clouds.landmarks_from_cloud(msg, 2)
    assert e.value.reason == "bad_variance"


def test_missing_z_and_3d_covariance_for_se3():
    msg = _base_cloud(dim=2)  # has z, but only the three planar cov fields
    with pytest.raises(M.MessageError) as e:
        clouds.landmarks_from_cloud(msg, 3)
    assert e.value.reason == "missing_field" and "cov_zz" in str(e.value)
    msg = _base_cloud(dim=3)
    _drop(msg, "z")
    with pytest.raises(M.MessageError) as e:
        clouds.landmarks_from_cloud(msg, 3)
    assert e.value.reason == "missing_field"


def test_3d_covariance_with_positive_minors_but_negative_determinant():
    C = np.array([[1.0, 0.9, 0.9], [0.9, 1.0, -0.9], [0.9, -0.9, 1.0]])
    assert C[0, 0] > 0 and np.linalg.det(C[:2, :2]) > 0 and np.linalg.det(C) < 0
    msg = clouds.landmark_cloud([1], [[1.0, 2.0, 3.0]], [C], stamp_ns=0, validate=False)
    with pytest.raises(M.MessageError) as e:
        clouds.landmarks_from_cloud(msg, 3)
    assert e.value.reason == "not_psd"


def test_too_many_points_limit_is_a_parameter():
    msg = _base_cloud(k=5)
    assert len(clouds.landmarks_from_cloud(msg, 2, max_points=5).ids) == 5
    with pytest.raises(M.MessageError) as e:
        clouds.landmarks_from_cloud(msg, 2, max_points=4)
    assert e.value.reason == "too_many_points"


def test_random_corruption_only_raises_message_error():
    rng = np.random.default_rng(50)
    base = _base_cloud(dim=3, k=4)
    ok = bad = 0
    for _ in range(400):
        msg = copy.deepcopy(base)
        what = rng.integers(6)
        if what == 0:
            f = msg.fields[rng.integers(len(msg.fields))]
            f.offset = int(rng.integers(0, 200))
        elif what == 1:
            msg.fields[rng.integers(len(msg.fields))].datatype = int(rng.integers(0, 10))
        elif what == 2:
            msg.point_step = int(rng.integers(0, 200))
        elif what == 3:
            msg.data = np.array(msg.data[: rng.integers(0, len(msg.data) + 1)], dtype=np.uint8)
        elif what == 4:
            data = np.array(msg.data, dtype=np.uint8)
            data[rng.integers(len(data), size=8)] = rng.integers(0, 256, size=8)
            msg.data = data
        else:
            msg.width = int(rng.integers(0, 10))
        try:
            clouds.landmarks_from_cloud(msg, 3)
            ok += 1
        except M.MessageError as e:
            assert e.reason in M.REASONS
            bad += 1
    assert ok > 0 and bad > 0


def test_landmark_cloud_checks_inputs():
    with pytest.raises(ValueError):
        clouds.landmark_cloud([1, 2], np.zeros((2, 4)), sigma=0.1, stamp_ns=0)
    with pytest.raises(ValueError):
        clouds.landmark_cloud([1], np.zeros((2, 2)), sigma=0.1, stamp_ns=0)
    with pytest.raises(ValueError):
        clouds.landmark_cloud([1], np.zeros((1, 2)), stamp_ns=0)  # neither covariances nor sigma
    with pytest.raises(ValueError):
        clouds.landmark_cloud([1], [[np.nan, 0.0]], sigma=0.1, stamp_ns=0)
    with pytest.raises(ValueError):
        clouds.landmark_cloud([1], [[0.0, 0.0]], [[[1.0, 2.0], [2.0, 1.0]]], stamp_ns=0)
    with pytest.raises(ValueError):
        clouds.landmark_cloud([-1], [[0.0, 0.0]], sigma=0.1, stamp_ns=0)


def test_message_error_is_a_value_error_with_reason():
    e = M.MessageError("missing_field", "x")
    assert isinstance(e, ValueError) and e.reason == "missing_field" and "x" in str(e)


def test_types_argument_accepts_a_typestore():
    msg = M.pose_stamped(SE3.identity(), 0, types=STORE)
    assert msg.__msgtype__ == "geometry_msgs/msg/PoseStamped"
    with pytest.raises(TypeError):
        M.pose_stamped(SE3.identity(), 0, types=42)


# ---------------------------------------------------------------------------------------------------------------
# the landmark map as a cloud RViz2 draws
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
def test_landmark_map_cloud_has_float32_xyz_and_the_exact_float64_positions(types, dim):
    rng = np.random.default_rng(dim)
    pos = rng.normal(scale=300.0, size=(7, dim))
    ids = np.array([5, 0, 9, 1, 2**32 - 1, 3, 4])
    msg = cdr_round_trip(clouds.landmark_map_cloud(ids, pos, 1_700_000_000_000_000_001, "map", types=types),
                         "sensor_msgs/msg/PointCloud2")
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        (n, o, d, 1) for n, o, d in clouds.MAP_CLOUD_FIELDS]
    assert [f.datatype for f in msg.fields[:3]] == [7, 7, 7]  # PointField.FLOAT32: RViz2's XYZ transformer
    assert msg.point_step == 40 and msg.width == 7 and msg.height == 1 and not msg.is_bigendian
    assert msg.header.frame_id == "map" and M.stamp_to_ns(msg.header.stamp) == 1_700_000_000_000_000_001
    rec = np.frombuffer(bytes(msg.data), dtype=np.dtype({
        "names": ["x", "y", "z", "id", "x64", "y64", "z64"], "offsets": [0, 4, 8, 12, 16, 24, 32],
        "formats": ["<f4", "<f4", "<f4", "<u4", "<f8", "<f8", "<f8"], "itemsize": 40}))
    exact = np.zeros((7, 3))
    exact[:, :dim] = pos
    assert np.array_equal(np.stack([rec["x64"], rec["y64"], rec["z64"]], axis=1), exact)
    assert np.array_equal(np.stack([rec["x"], rec["y"], rec["z"]], axis=1), exact.astype(np.float32))
    assert rec["id"].tolist() == ids.tolist()
