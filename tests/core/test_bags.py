"""optcar_core.bags: writing, reading back with rosbags and with mcap-ros2-support, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from optcar_core.bags import (
    STACK_TOPICS,
    BagError,
    BagWriter,
    command_msg,
    is_bag,
    odometry_msg,
    open_bag,
    read_commands,
    read_odometry,
)

ODOM, CMD = "nav_msgs/msg/Odometry", "sensor_msgs/msg/JointState"


def _states(n: int) -> np.ndarray:
    rng = np.random.default_rng(3)
    s = rng.normal(size=(n, 13))
    s[:, 3:7] /= np.linalg.norm(s[:, 3:7], axis=1, keepdims=True)
    return s


def _write(path, n=300, *, compression=False, stamps=None):
    stamps = np.arange(n) * 0.005 + 100.0 if stamps is None else stamps
    states = _states(n)
    with BagWriter(path, compression=compression) as w:
        for i in range(n):
            w.add("/odom", ODOM, 1_000 + i, odometry_msg(stamps[i], states[i]))
            if i % 4 == 0:
                w.add("/optcar/cmd", CMD, 1_000 + i, command_msg(stamps[i], 0.01 * i, -0.001 * i))
    return stamps, states


@pytest.mark.parametrize("compression", [False, True])
def test_round_trip_rosbags_and_mcap_ros2_agree(tmp_path, compression):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    stamps, states = _write(tmp_path / "bag", compression=compression)
    with open_bag(tmp_path / "bag") as bag:
        assert bag.problems == []
        assert ({t: (i.msgtype, i.count) for t, i in bag.topics.items()}
                == {"/odom": (ODOM, 300), "/optcar/cmd": (CMD, 75)})
        odom = read_odometry(bag)
        cmds = read_commands(bag)
    # Stamps round to the ns in the message, states are float64 on the wire: exact up to that rounding.
    assert_allclose(odom.stamps, stamps, atol=1e-9)
    assert_allclose(odom.states, states, rtol=0, atol=0)
    assert (odom.frame_ids == "odom").all() and (odom.child_frame_ids == "base_link").all()
    # Command i = 0, 4, 8, ...: v = 0.01 i, steer = -0.001 i.
    i = np.arange(0, 300, 4)
    assert_allclose(cmds.actions, np.stack([0.01 * i, -0.001 * i], 1))

    files = list((tmp_path / "bag").glob("*.mcap"))
    assert len(files) == 1
    seen = {"/odom": [], "/optcar/cmd": []}
    with open(files[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            assert schema.name == {"/odom": ODOM, "/optcar/cmd": CMD}[channel.topic]
            seen[channel.topic].append(msg)
    assert len(seen["/odom"]) == 300 and len(seen["/optcar/cmd"]) == 75
    mc = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z,
                    m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
                    m.pose.pose.orientation.w, m.twist.twist.linear.x, m.twist.twist.linear.y,
                    m.twist.twist.linear.z, m.twist.twist.angular.x, m.twist.twist.angular.y,
                    m.twist.twist.angular.z] for m in seen["/odom"]])
    assert_allclose(mc, odom.states, rtol=0, atol=0)
    mc_t = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in seen["/odom"]])
    assert_allclose(mc_t, odom.stamps, atol=1e-9)
    assert_allclose([(m.velocity[0], m.position[1]) for m in seen["/optcar/cmd"]], cmds.actions, rtol=0, atol=0)


def test_single_mcap_file_opens(tmp_path):
    _write(tmp_path / "bag", n=20)
    (file,) = (tmp_path / "bag").glob("*.mcap")
    with open_bag(file) as bag:
        assert bag.topics["/odom"].count == 20
        assert read_odometry(bag).states.shape == (20, 13)


def test_custom_data_round_trip(tmp_path):
    """rosbag2's custom_data goes into metadata.yaml and reads back; a bare .mcap file has none."""
    with BagWriter(tmp_path / "bag", custom_data={"optcar.terrain": "road", "note": "a: b"}) as w:
        w.add("/odom", ODOM, 1_000, odometry_msg(1.0, _states(1)[0]))
    with open_bag(tmp_path / "bag") as bag:
        assert bag.custom_data == {"optcar.terrain": "road", "note": "a: b"}
    (file,) = (tmp_path / "bag").glob("*.mcap")
    with open_bag(file) as bag:
        assert bag.custom_data == {}
    with pytest.raises(BagError, match="strings"):
        BagWriter(tmp_path / "other", custom_data={"seed": 3})


def test_is_bag_knows_directories_and_mcap_files(tmp_path):
    _write(tmp_path / "bag", n=5)
    (file,) = (tmp_path / "bag").glob("*.mcap")
    (tmp_path / "notes.txt").write_text("x")
    assert is_bag(tmp_path / "bag") and is_bag(file)
    assert not is_bag(tmp_path) and not is_bag(tmp_path / "notes.txt") and not is_bag(tmp_path / "missing")


def test_missing_topic_wrong_type_and_empty_bag_name_bag_and_topic(tmp_path):
    _write(tmp_path / "bag", n=8)
    with open_bag(tmp_path / "bag") as bag:
        with pytest.raises(BagError, match=r"bag .*bag: topic /optcar/state .* is missing"):
            read_odometry(bag, "/optcar/state")
        with pytest.raises(BagError, match=r"topic /optcar/cmd has type sensor_msgs/msg/JointState, expected nav_msgs"):
            read_odometry(bag, "/optcar/cmd")
    with BagWriter(tmp_path / "empty"):
        pass
    with open_bag(tmp_path / "empty") as bag:
        assert bag.topics == {}
        with pytest.raises(BagError, match=r"empty: topic /odom .*missing \(topics: none\)"):
            read_odometry(bag)
    with pytest.raises(BagError, match="no such file"):
        open_bag(tmp_path / "nowhere")
    (tmp_path / "plain").mkdir()
    with pytest.raises(BagError, match="not a rosbag2 directory"):
        open_bag(tmp_path / "plain")


def test_truncated_mcap_reads_the_readable_prefix(tmp_path):
    n = 6000  # about 4.3 MB of odometry: several MCAP chunks
    stamps, states = _write(tmp_path / "bag", n=n)
    (file,) = (tmp_path / "bag").glob("*.mcap")
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    with open_bag(tmp_path / "bag") as bag:
        assert any("truncated or damaged" in p and str(file) in p for p in bag.problems)
        assert not bag.intact and [d.kind for d in bag.damage] == ["truncated"]
        odom = read_odometry(bag)
    # The messages before the cut: a prefix of what was written, fewer than all of them.
    k = odom.stamps.size
    assert 0 < k < n
    assert_allclose(odom.states, states[:k], rtol=0, atol=0)
    assert_allclose(odom.stamps, stamps[:k], atol=1e-9)


def test_reordered_stamps_are_reported(tmp_path):
    stamps = np.arange(40) * 0.005
    stamps[[10, 11]] = stamps[[11, 10]]
    _write(tmp_path / "bag", n=40, stamps=stamps)
    with open_bag(tmp_path / "bag") as bag:
        read_odometry(bag)
        assert any("/odom: 1 of 40 messages have a header stamp at or before" in p for p in bag.problems)


def test_bad_commands_are_skipped_and_counted(tmp_path):
    from optcar_core.bags import typestore

    T = typestore().types
    with BagWriter(tmp_path / "bag") as w:
        w.add("/optcar/cmd", CMD, 1, command_msg(1.0, 2.0, 0.1))
        w.add("/optcar/cmd", CMD, 2, T[CMD](header=command_msg(1.02, 0, 0).header, name=["esc"],
                                            position=np.zeros(1), velocity=np.zeros(1), effort=np.zeros(0)))
        with pytest.raises(BagError, match="type sensor_msgs/msg/JointState, got a nav_msgs/msg/Odometry"):
            w.add("/optcar/cmd", ODOM, 3, odometry_msg(1.0, _states(1)[0]))
    with open_bag(tmp_path / "bag") as bag:
        cmds = read_commands(bag)
        assert_allclose(cmds.actions, [[2.0, 0.1]])
        assert any("skipped 1 JointState" in p and "/optcar/cmd" in p for p in bag.problems)


def test_stack_topics_types_are_in_the_typestore():
    from optcar_core.bags import typestore

    assert STACK_TOPICS["/odom"] == ODOM and STACK_TOPICS["/optcar/cmd"] == CMD
    missing = [t for t in STACK_TOPICS.values() if t not in typestore().fielddefs]
    assert missing == []


def test_sqlite3_bags_read_like_mcap(tmp_path):
    """A rosbag2 sqlite3 bag (what older `ros2 bag record` writes) reads through the same Bag API."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from optcar_core.bags import typestore

    store = typestore()
    n = 40
    states = _states(n)
    with Writer(tmp_path / "sq", version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        odom = writer.add_connection("/odom", ODOM, typestore=store)
        for i in range(n):
            raw = store.serialize_cdr(odometry_msg(100.0 + 0.02 * i, states[i]), ODOM)
            writer.write(odom, 1_000 + i, raw)
    with open_bag(tmp_path / "sq") as bag:
        assert bag.topics["/odom"].count == n
        arrays = read_odometry(bag)
    assert_allclose(arrays.stamps, 100.0 + 0.02 * np.arange(n), atol=1e-9)
    assert_allclose(arrays.states[:, :3], states[:, :3])


def _chunk_offsets(file):
    """``[(record offset, offset of its compressed data, Chunk)]`` of the file's chunks."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    out, start = [], 0
    with open(file, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                out.append((start, start + 9 + 8 + 8 + 8 + 4 + 4 + len(record.compression) + 8, record))
            start = f.tell()
    return out


@pytest.mark.parametrize("compression", [False, True])
def test_a_byte_flipped_chunk_is_damage_and_the_other_chunks_are_read(tmp_path, compression):
    n = 6000
    stamps, states = _write(tmp_path / "bag", n=n, compression=compression)
    (file,) = (tmp_path / "bag").glob("*.mcap")
    found = _chunk_offsets(file)
    offset, data_at, chunk = found[1]
    data = bytearray(file.read_bytes())
    data[data_at + len(chunk.data) // 3] ^= 0xFF
    file.write_bytes(bytes(data))
    with open_bag(tmp_path / "bag") as bag:
        assert not bag.intact
        (damage,) = bag.damage
        assert (damage.kind, damage.chunk, damage.offset, damage.file) == ("chunk", 1, offset, str(file))
        assert any(f"bag file {file}: chunk 1 (at byte {offset}" in p for p in bag.problems)
        odom = read_odometry(bag)
        cmds = read_commands(bag)
    # Log time 1000 + i ns: the lost messages are exactly those of the damaged chunk's span.
    t = 1_000 + np.arange(n)
    kept = (t < chunk.message_start_time) | (t > chunk.message_end_time)
    assert damage.messages["/odom"] == n - kept.sum() > 0
    assert_allclose(odom.states, states[kept], rtol=0, atol=0)
    assert_allclose(odom.stamps, stamps[kept], atol=1e-9)
    assert cmds.stamps.size == n // 4 - damage.messages["/optcar/cmd"]  # (a chunk may end between a pair)


def test_an_intact_bag_is_verified_and_read_through_rosbags(tmp_path):
    _write(tmp_path / "bag", n=3000, compression=True)
    with open_bag(tmp_path / "bag") as bag:
        assert bag.intact and bag.damage == [] and bag.problems == []
        (scan,) = bag.scans
        assert scan.chunks >= 2 and scan.unchecked == 0 and scan.complete
        assert type(bag._source).__name__ == "_RosbagsSource"
