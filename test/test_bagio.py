"""lie_estimation.io.bagio: reading both bag forms, writing deterministic MCAP, the fast twist decoder."""

from __future__ import annotations

import numpy as np
import pytest

from lie_estimation import SE2, SE3
from lie_estimation.io import clouds
from lie_estimation.io import messages as M

pytest.importorskip("rosbags")
from lie_estimation.io import bagio as B  # noqa: E402

STORE = B.typestore()


def odom(stamp_ns, twist, cov=None, child="base_link", frame="odom"):
    cov = np.diag(np.arange(1.0, 7.0)) * 0.01 if cov is None else cov
    return M.odometry_message(stamp_ns, twist, cov, pose=SE2.from_xytheta(1, 2, 0.3), frame_id=frame,
                              child_frame_id=child)


def write_sample(path, **kw):
    """Three topics written deliberately out of log-time order."""
    msgs = [
        (B.ODOM_TOPIC, 30, odom(30, np.full(6, 3.0))),
        (B.GROUND_TRUTH_TOPIC, 10, M.pose_stamped(SE3.identity(), 10)),
        (B.ODOM_TOPIC, 10, odom(10, np.full(6, 1.0))),
        (B.LANDMARKS_TOPIC, 20, clouds.landmark_cloud([4], [[1.0, 2.0]], sigma=0.1, stamp_ns=20)),
        (B.ODOM_TOPIC, 20, odom(20, np.full(6, 2.0))),
    ]
    with B.BagWriter(path, **kw) as w:
        for topic, t, msg in msgs:
            w.write(topic, t, msg)
    return msgs


@pytest.mark.parametrize("name", ["bag.mcap", "bagdir"])
def test_write_then_read_both_forms(tmp_path, name):
    path = tmp_path / name
    write_sample(path)
    if name == "bagdir":
        assert (path / "metadata.yaml").is_file() and (path / "bagdir.mcap").is_file()
    else:
        assert path.is_file()
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary left behind
    with B.open_bag(path) as bag:
        assert bag.topics == {
            B.GROUND_TRUTH_TOPIC: B.TopicInfo(B.GROUND_TRUTH_TOPIC, B.POSE_STAMPED, 1),
            B.LANDMARKS_TOPIC: B.TopicInfo(B.LANDMARKS_TOPIC, B.POINT_CLOUD2, 1),
            B.ODOM_TOPIC: B.TopicInfo(B.ODOM_TOPIC, B.ODOMETRY, 3),
        }
        assert (bag.message_count, bag.start_ns, bag.end_ns) == (5, 10, 30)
        raw = list(bag.raw())
        assert [m.log_time_ns for m in raw] == sorted(m.log_time_ns for m in raw)
        assert all(isinstance(m.data, (bytes, memoryview)) for m in raw)
        odoms = [m for m in bag.messages() if m.topic == B.ODOM_TOPIC]
        assert [M.twist_from_message(m.msg).twist[0] for m in odoms] == [1.0, 2.0, 3.0]
        assert [m.log_time_ns for m in bag.raw([B.ODOM_TOPIC], start_ns=15, stop_ns=30)] == [20]
        assert list(bag.raw(["/nothing"])) == []
        (lm,) = bag.messages(B.LANDMARKS_TOPIC)
        np.testing.assert_array_equal(clouds.landmarks_from_cloud(lm.msg, 2).points, [[1.0, 2.0]])


def test_directory_mcap_opened_directly_and_without_metadata(tmp_path):
    path = tmp_path / "rec"
    write_sample(path)
    with B.open_bag(path / "rec.mcap") as bag:
        assert bag.message_count == 5
    (path / "metadata.yaml").unlink()
    with B.open_bag(path) as bag:  # as left by a killed `ros2 bag record`
        assert len(list(bag.raw())) == 5


def test_mcap_package_reads_our_files(tmp_path):
    reader_mod = pytest.importorskip("mcap.reader")
    decoder_mod = pytest.importorskip("mcap_ros2.decoder")
    path = tmp_path / "x.mcap"
    write_sample(path)
    with open(path, "rb") as f:
        reader = reader_mod.make_reader(f, decoder_factories=[decoder_mod.DecoderFactory()])
        stats = reader.get_summary().statistics
        assert stats.message_count == 5
        seen = [(ch.topic, msg.log_time, dec) for _, ch, msg, dec in reader.iter_decoded_messages(log_time_order=True)]
    assert [t for _, t, _ in seen] == [10, 10, 20, 20, 30]
    odom_twists = [d.twist.twist.linear.x for topic, _, d in seen if topic == B.ODOM_TOPIC]
    assert odom_twists == [1.0, 2.0, 3.0]
    gt = next(d for topic, _, d in seen if topic == B.GROUND_TRUTH_TOPIC)
    assert gt.header.frame_id == "map" and gt.pose.orientation.w == 1.0


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_writing_is_deterministic(tmp_path, compression):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    write_sample(a / "x.mcap", compression=compression)
    write_sample(b / "x.mcap", compression=compression)
    assert (a / "x.mcap").read_bytes() == (b / "x.mcap").read_bytes()


def test_compression_makes_a_difference(tmp_path):
    big = [odom(i, np.zeros(6)) for i in range(300)]
    sizes = {}
    for c in ("zstd", "none"):
        with B.BagWriter(tmp_path / f"{c}.mcap", compression=c) as w:
            for i, m in enumerate(big):
                w.write(B.ODOM_TOPIC, i, m)
        sizes[c] = (tmp_path / f"{c}.mcap").stat().st_size
        with B.open_bag(tmp_path / f"{c}.mcap") as bag:
            assert bag.message_count == 300
    assert sizes["zstd"] < sizes["none"] / 3


def test_writer_refuses_to_overwrite_unless_asked(tmp_path):
    path = tmp_path / "x.mcap"
    write_sample(path)
    with pytest.raises(FileExistsError, match="x.mcap"):
        B.BagWriter(path)
    write_sample(path, overwrite=True)
    write_sample(tmp_path / "d")
    write_sample(tmp_path / "d", overwrite=True)
    with B.open_bag(tmp_path / "d") as bag:
        assert bag.message_count == 5


def test_writer_leaves_nothing_on_error(tmp_path):
    with pytest.raises(RuntimeError):
        with B.BagWriter(tmp_path / "x.mcap") as w:
            w.write(B.ODOM_TOPIC, 1, odom(1, np.zeros(6)))
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_writer_checks_topic_types(tmp_path):
    with B.BagWriter(tmp_path / "x.mcap") as w:
        w.write(B.ODOM_TOPIC, 1, odom(1, np.zeros(6)))
        with pytest.raises(ValueError, match="type"):
            w.write(B.ODOM_TOPIC, 2, M.pose_stamped(SE3.identity(), 2))
        assert w.counts == {B.ODOM_TOPIC: 1}


def test_writer_needs_an_existing_directory(tmp_path):
    with pytest.raises(FileNotFoundError):
        B.BagWriter(tmp_path / "missing" / "x.mcap")


def test_open_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.mcap"):
        B.open_bag(tmp_path / "nowhere.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(ValueError, match="junk.mcap"):
        B.open_bag(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.mcap"):
        B.open_bag(empty)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(ValueError, match="notes.txt"):
        B.open_bag(text)
    with pytest.raises(ValueError, match="emptydir"):
        (tmp_path / "emptydir").mkdir()
        B.open_bag(tmp_path / "emptydir")


def test_truncated_bag_is_read_up_to_the_cut(tmp_path):
    # a recording killed before it closed has no summary or end magic: its complete records are still read
    # (the bundled bags' cuts, compressed or not, are in test_inputs.py)
    path = tmp_path / "x.mcap"
    with B.BagWriter(path, compression="none") as w:
        for i in range(200):
            w.write(B.ODOM_TOPIC, i, odom(i, np.zeros(6)))
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with B.open_bag(cut) as bag:
        got = list(bag.raw())
        assert "cut.mcap is incomplete" in bag.truncation and f"read {len(got)} messages" in bag.truncation
    assert 90 <= len(got) < 200 and [m.log_time_ns for m in got] == list(range(len(got)))


def test_unknown_types_are_taken_from_the_bag(tmp_path):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("float64 value\nstring label\n", "my_pkg/msg/Reading"))
    Reading = store.types["my_pkg/msg/Reading"]
    path = tmp_path / "custom.mcap"
    with B.BagWriter(path, typestore=store) as w:
        w.write("/custom", 5, Reading(value=2.5, label="abc"))
    with B.open_bag(path) as bag:
        (m,) = bag.messages()
    assert (m.msg.value, m.msg.label) == (2.5, "abc")
    assert "my_pkg/msg/Reading" not in B.typestore().types  # the shared store was left alone


def test_custom_data_is_stored(tmp_path):
    path = tmp_path / "d"
    with B.BagWriter(path) as w:
        w.set_custom_data("key", "value")
        w.write(B.ODOM_TOPIC, 1, odom(1, np.zeros(6)))
    assert "key: value" in (path / "metadata.yaml").read_text()


# ---------------------------------------------------------------------------------------------------------------
# fast twist decoder
# ---------------------------------------------------------------------------------------------------------------
def _reference(data, msgtype, default=None):
    return M.twist_from_message(STORE.deserialize_cdr(data, msgtype), default)


def _assert_same(a, b):
    assert (a.stamp_ns, a.frame_id) == (b.stamp_ns, b.frame_id)
    np.testing.assert_array_equal(a.twist, b.twist)
    if b.covariance is None:
        assert a.covariance is None
    else:
        np.testing.assert_array_equal(a.covariance, b.covariance)


@pytest.mark.parametrize("little_endian", [True, False])
def test_fast_decoder_matches_rosbags_for_every_string_length(little_endian):
    rng = np.random.default_rng(0)
    for n1 in range(0, 10):
        for n2 in range(0, 10):
            A = rng.standard_normal((6, 6))
            C = A @ A.T
            tw = rng.standard_normal(6)
            stamp = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9))
            cases = [
                (B.ODOMETRY, odom(stamp, tw, C, child="c" * n2, frame="f" * n1)),
                (B.TWIST_WITH_COVARIANCE_STAMPED, M.twist_with_covariance_stamped(stamp, tw, C, frame_id="f" * n1)),
                (B.TWIST_STAMPED, M.twist_stamped(stamp, tw, frame_id="é" * n1)),
            ]
            for msgtype, msg in cases:
                data = bytes(STORE.serialize_cdr(msg, msgtype, little_endian=little_endian))
                _assert_same(B.decode_twist_cdr(data, msgtype), _reference(data, msgtype))
                _assert_same(B.TwistDecoder(msgtype, np.eye(6))(data), _reference(data, msgtype, np.eye(6)))


def test_fast_decoder_reads_rclpy_serialised_messages():
    pytest.importorskip("nav_msgs.msg")
    from rclpy.serialization import serialize_message

    types = M.MessageTypes.rclpy()
    rng = np.random.default_rng(1)
    tw, C = rng.standard_normal(6), np.diag(rng.uniform(0.1, 1, 6))
    msg = M.odometry_message(123_456_789_012, tw, C, pose=SE3.random(rng), child_frame_id="base_footprint",
                             types=types)
    data = serialize_message(msg)
    r = B.decode_twist_cdr(data)
    assert (r.stamp_ns, r.frame_id) == (123_456_789_012, "base_footprint")
    np.testing.assert_array_equal(r.twist, tw)
    np.testing.assert_array_equal(r.covariance, C)


def test_fast_decoder_cache_follows_changing_covariances():
    dec = B.TwistDecoder(B.ODOMETRY, default_covariance=np.full(6, 9.0))
    covs = [np.eye(6), np.eye(6), 2 * np.eye(6), np.zeros((6, 6)), np.eye(6)]
    out = [dec(bytes(STORE.serialize_cdr(odom(i, np.zeros(6), c), B.ODOMETRY))).covariance for i, c in enumerate(covs)]
    np.testing.assert_array_equal(out[0], np.eye(6))
    assert out[1] is out[0]  # the same bytes are validated once
    np.testing.assert_array_equal(out[2], 2 * np.eye(6))
    np.testing.assert_array_equal(out[3], np.diag(np.full(6, 9.0)))
    np.testing.assert_array_equal(out[4], np.eye(6))
    assert not out[0].flags.writeable


@pytest.mark.parametrize("case", ["truncated", "header", "nan_twist", "bad_cov", "short"])
def test_fast_decoder_errors(case):
    tw = np.ones(6)
    cov = np.eye(6)
    if case == "nan_twist":
        tw[2] = np.nan
    if case == "bad_cov":
        cov[3, 3] = -1.0
    data = bytes(STORE.serialize_cdr(odom(1, tw, cov), B.ODOMETRY))
    if case == "truncated":
        data = data[:-8]
    elif case == "header":
        data = b"\x00\x07" + data[2:]
    elif case == "short":
        data = data[:10]
    with pytest.raises(M.MessageError) as e:
        B.decode_twist_cdr(data)
    expected = {"nan_twist": "nonfinite_twist", "bad_cov": "bad_covariance"}.get(case, "bad_cdr")
    assert e.value.reason == expected
    with pytest.raises(ValueError):
        B.TwistDecoder("sensor_msgs/msg/Imu")


def test_fast_decoder_never_raises_anything_else():
    rng = np.random.default_rng(2)
    base = bytearray(STORE.serialize_cdr(odom(1, np.ones(6)), B.ODOMETRY))
    for _ in range(500):
        data = bytearray(base)
        if rng.random() < 0.5:
            data = data[: rng.integers(0, len(data))]
        else:
            idx = rng.integers(0, len(data), size=4)
            data[idx[0]] = int(rng.integers(0, 256))
            data[4 + 8 : 4 + 12] = int(rng.integers(0, 2**32)).to_bytes(4, "little")
        try:
            B.decode_twist_cdr(bytes(data))
        except M.MessageError as e:
            assert e.reason in M.REASONS


@pytest.mark.parametrize("compression", ["ZSTD", "LZ4", "NONE"])
def test_reads_mcap_written_by_other_tools(tmp_path, compression):
    # The mcap package's ROS 2 writer stands in for ros2 bag / Foxglove output: CRCs, other chunk compressions.
    writer_mod = pytest.importorskip("mcap_ros2.writer")
    from mcap.writer import CompressionType

    text, _ = STORE.generate_msgdef(B.ODOMETRY, ros_version=2)
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = writer_mod.Writer(f, compression=getattr(CompressionType, compression))
        schema = w.register_msgdef(B.ODOMETRY, text)
        for i in (2, 0, 1):
            w.write_message(B.ODOM_TOPIC, schema, {
                "header": {"stamp": {"sec": 1, "nanosec": i}, "frame_id": "odom"},
                "child_frame_id": "base_link",
                "twist": {"twist": {"linear": {"x": float(i)}}, "covariance": [0.0] * 36},
            }, log_time=10 + i, publish_time=10 + i)
        w.finish()
    with B.open_bag(path) as bag:
        assert bag.topics[B.ODOM_TOPIC].count == 3
        got = [(m.log_time_ns, B.decode_twist_cdr(m.data)) for m in bag.raw()]
    assert [t for t, _ in got] == [10, 11, 12]
    assert [r.twist[0] for _, r in got] == [0.0, 1.0, 2.0]
    assert [r.stamp_ns for _, r in got] == [1_000_000_000, 1_000_000_001, 1_000_000_002]
    assert all(r.covariance is None for _, r in got)
