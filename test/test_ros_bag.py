"""Bag I/O: round trips in sqlite3 and mcap, stereo pairs, raw bytes, bad bags."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import CameraInfo, Image

from stereo_dic.errors import BagError
from stereo_dic.ros import topics
from stereo_dic.ros.bag import (
    BagWriter,
    bag_topics,
    header_stamp_ns,
    iter_stereo_pairs,
    message_to_raw,
    raw_to_message,
    read_messages,
    require_topics,
    shift_header_stamp,
    starts_with_header,
)
from stereo_dic.ros.image import array_to_image, image_to_array, stamp_to_ns

STORAGES = ["sqlite3", "mcap"]


def frame(i: int, side: int) -> np.ndarray:
    img = np.zeros((6, 8), np.uint16)
    img[:] = 1000 * side + i
    img[0, 0] = 7  # something not uniform
    return img


def write_stereo_bag(path, storage, stamps_left, stamps_right, **kw) -> None:
    with BagWriter(path, storage=storage, **kw) as bag:
        info = CameraInfo(width=8, height=6, distortion_model="plumb_bob")
        bag.write(topics.LEFT_INFO, info, 0)
        events = [(s, 0, i) for i, s in enumerate(stamps_left)]
        events += [(s, 1, i) for i, s in enumerate(stamps_right)]
        for stamp, side, i in sorted(events):
            topic = topics.RIGHT_IMAGE if side else topics.LEFT_IMAGE
            bag.write(topic, array_to_image(frame(i, side), stamp_ns=stamp), stamp)


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("compress", [False, True])
def test_round_trip_both_storages(tmp_path, storage, compress):
    stamps = [1_000_000_000 + k * 50_000_000 for k in range(4)]
    path = tmp_path / "bag"
    write_stereo_bag(path, storage, stamps, stamps, compress=compress)
    assert bag_topics(path) == {
        topics.LEFT_INFO: ("sensor_msgs/msg/CameraInfo", 1),
        topics.LEFT_IMAGE: ("sensor_msgs/msg/Image", 4),
        topics.RIGHT_IMAGE: ("sensor_msgs/msg/Image", 4),
    }
    msgs = list(read_messages(path, [topics.LEFT_IMAGE]))
    assert [t for t, _, _ in msgs] == [topics.LEFT_IMAGE] * 4
    assert [s for _, s, _ in msgs] == stamps
    for i, (_, _, msg) in enumerate(msgs):
        assert isinstance(msg, Image)
        np.testing.assert_array_equal(image_to_array(msg), frame(i, 0))
    pairs = list(iter_stereo_pairs(path))
    assert [p[0] for p in pairs] == stamps
    for i, (_, left, right) in enumerate(pairs):
        np.testing.assert_array_equal(image_to_array(left), frame(i, 0))
        np.testing.assert_array_equal(image_to_array(right), frame(i, 1))


@pytest.mark.parametrize("storage", STORAGES)
def test_written_bag_matches_the_jazzy_typestore(tmp_path, storage):
    """rosbags (and so ros2 bag) can decode our CDR with the Jazzy definitions."""
    path = tmp_path / "bag"
    write_stereo_bag(path, storage, [5], [5])
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(path) as reader:
        info_conn = next(c for c in reader.connections if c.topic == topics.LEFT_INFO)
        assert info_conn.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        for conn, _, raw in reader.messages():
            decoded = store.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == topics.LEFT_IMAGE:
                assert decoded.encoding == "mono16" and decoded.width == 8
                assert np.array_equal(decoded.data.view(np.uint16).reshape(6, 8), frame(0, 0))


def test_approximate_pairs_and_drops_from_a_bag(tmp_path):
    ms = 1_000_000
    left = [0, 100 * ms, 200 * ms, 300 * ms]
    right = [3 * ms, 150 * ms, 198 * ms, 305 * ms]  # the 150 ms frame has no partner
    path = tmp_path / "bag"
    write_stereo_bag(path, "sqlite3", left, right)
    pairs = list(iter_stereo_pairs(path, slop_s=0.01))
    assert [p[0] for p in pairs] == [0, 200 * ms, 300 * ms]
    got = [(int(image_to_array(a)[1, 1]), int(image_to_array(b)[1, 1])) for _, a, b in pairs]
    assert got == [(0, 1000), (2, 1002), (3, 1003)]
    assert list(iter_stereo_pairs(path)) == []  # exact mode: no equal stamps


def test_missing_topic_names_the_topics_present(tmp_path):
    path = tmp_path / "bag"
    write_stereo_bag(path, "mcap", [1], [1])
    with pytest.raises(BagError, match="no topic /cam/left.*it has: /stereo/left/camera_info"):
        list(iter_stereo_pairs(path, left_topic="/cam/left"))
    with pytest.raises(BagError, match="/nope"):
        require_topics(path, ["/nope"])


def test_unreadable_or_empty_bags_raise_bag_error(tmp_path):
    with pytest.raises(BagError, match="does not exist"):
        bag_topics(tmp_path / "missing")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(BagError, match="not a rosbag2 directory"):
        list(read_messages(tmp_path / "empty_dir"))
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "metadata.yaml").write_text("rosbag2_bagfile_information: [not, a, bag]\n")
    with pytest.raises(BagError, match="cannot read bag"):
        list(read_messages(junk))
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"definitely not mcap")
    with pytest.raises(BagError):
        list(read_messages(bogus))
    with BagWriter(tmp_path / "nothing", storage="sqlite3"):
        pass
    with pytest.raises(BagError, match="no messages"):
        list(read_messages(tmp_path / "nothing"))


def test_writer_refuses_existing_path_and_type_changes(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "out")
    with pytest.raises(BagError, match="unknown bag storage"):
        BagWriter(tmp_path / "x", storage="rosbag1")
    with BagWriter(tmp_path / "typed") as bag:
        bag.write("/t", Image(), 1)
        with pytest.raises(BagError, match="already holds sensor_msgs/msg/Image"):
            bag.write("/t", CameraInfo(), 2)
    with pytest.raises(BagError, match="not open"):
        bag.write("/t", Image(), 3)


def test_raw_bytes_round_trip_for_live_replay():
    msg = array_to_image(frame(3, 1), stamp_ns=42, frame_id="left_camera_optical_frame")
    raw = message_to_raw(msg)
    back = raw_to_message(raw, "sensor_msgs/msg/Image")
    assert back == msg and stamp_to_ns(back.header.stamp) == 42
    with pytest.raises(BagError, match="not installed"):
        raw_to_message(raw, "no_such_pkg/msg/Thing")
    with pytest.raises(BagError, match="cannot deserialise"):
        raw_to_message(raw[:10], "sensor_msgs/msg/Image")


def test_killed_sqlite3_recording_stays_readable(tmp_path):
    """A writer killed mid-run (no close, no metadata.yaml) leaves a readable .db3."""
    path = tmp_path / "killed"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from stereo_dic.ros.bag import BagWriter
        from stereo_dic.ros.image import array_to_image
        bag = BagWriter({str(path)!r}, storage="sqlite3").open()
        for i in range(3):
            bag.write("/stereo/left/image_raw", array_to_image(np.full((4, 4), i, np.uint8)), i)
        os._exit(0)
    """)
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60, env=dict(os.environ))
    assert not (path / "metadata.yaml").exists()
    got = [(stamp, int(image_to_array(m)[0, 0])) for _, stamp, m in read_messages(path)]
    assert got == [(0, 0), (1, 1), (2, 2)]


def test_killed_writer_committing_per_flush_keeps_what_was_flushed(tmp_path):
    """With commit_each=False a killed writer leaves exactly the messages before its last
    flush() (a step's messages are kept whole or not at all)."""
    path = tmp_path / "killed"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from stereo_dic.ros.bag import BagWriter
        from stereo_dic.ros.image import array_to_image
        bag = BagWriter({str(path)!r}, storage="sqlite3", commit_each=False).open()
        for i in range(5):
            bag.write("/stereo/left/image_raw", array_to_image(np.full((4, 4), i, np.uint8)), i)
            if i in (1, 3):
                bag.flush()
        os._exit(0)
    """)
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60, env=dict(os.environ))
    assert [stamp for _, stamp, _ in read_messages(path)] == [0, 1, 2, 3]


@pytest.mark.parametrize("storage", STORAGES)
def test_error_inside_writer_keeps_what_was_written(tmp_path, storage):
    path = tmp_path / "partial"
    with pytest.raises(RuntimeError, match="camera unplugged"):
        with BagWriter(path, storage=storage) as bag:
            bag.write(topics.LEFT_IMAGE, array_to_image(frame(0, 0), stamp_ns=1), 1)
            raise RuntimeError("camera unplugged")
    assert (path / "metadata.yaml").exists()
    assert [s for _, s, _ in read_messages(path)] == [1]


def test_a_header_stamp_is_shifted_in_the_cdr_bytes_as_in_the_message():
    """What ``play --loop`` does to every message of a pass after the first: the bytes equal
    deserialise, shift, serialise (the nanoseconds carried into the seconds both ways)."""
    from stereo_dic.ros.image import ns_to_stamp
    img = array_to_image(np.arange(24, dtype=np.uint8).reshape(4, 6), "mono8",
                         stamp_ns=1_700_000_000_900_000_000, frame_id="left_camera")
    info = CameraInfo()
    info.header.stamp = ns_to_stamp(1_700_000_000_050_000_000)
    info.k = [float(k) for k in range(9)]
    for msg in (img, info):
        raw = message_to_raw(msg)
        for shift in (250_000_000, -120_000_000, 3_000_000_001):
            moved = raw_to_message(raw, f"sensor_msgs/msg/{type(msg).__name__}")
            moved.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp) + shift)
            assert shift_header_stamp(raw, shift) == message_to_raw(moved)
            assert header_stamp_ns(shift_header_stamp(raw, shift)) == (
                stamp_to_ns(msg.header.stamp) + shift)
    assert starts_with_header("sensor_msgs/msg/Image")
    assert starts_with_header("sensor_msgs/msg/CameraInfo")
    assert not starts_with_header("std_msgs/msg/String")
    assert not starts_with_header("diagnostic_msgs/msg/KeyValue")


def test_ctrl_c_inside_deserialisation_is_a_stop_not_a_bad_message(monkeypatch):
    """rclpy's extension turns a KeyboardInterrupt raised while it builds the message into a
    TypeError (measured: 94 % of SIGINTs that land in deserialize_message); `process` must
    still exit 130, and a really bad message still be a BagError."""
    from stereo_dic.ros import bag

    def interrupted(raw, cls):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise TypeError("Unable to convert function return value to a Python type!") from exc
    raw = message_to_raw(CameraInfo())
    monkeypatch.setattr(bag, "deserialize_message", interrupted)
    with pytest.raises(KeyboardInterrupt):
        raw_to_message(raw, "sensor_msgs/msg/CameraInfo")

    def broken(raw, cls):
        raise TypeError("bad CDR")
    monkeypatch.setattr(bag, "deserialize_message", broken)
    with pytest.raises(BagError, match="cannot deserialise"):
        raw_to_message(raw, "sensor_msgs/msg/CameraInfo")
