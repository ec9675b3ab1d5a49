"""optcar_core.mcap_files: chunk CRCs written by the project's writer, damage found and read around."""

from __future__ import annotations

import numpy as np
import pytest

from optcar_core.bags import BagWriter, command_msg, odometry_msg
from optcar_core.mcap_files import Damage, scan_mcap

ODOM, CMD = "nav_msgs/msg/Odometry", "sensor_msgs/msg/JointState"
N = 6000  # about 4.3 MB of odometry: five MCAP chunks of 1 MiB uncompressed


def write_bag(path, *, compression=False, n=N):
    """200 Hz odometry (x = 0.01 i) and 50 Hz commands, log time 1 s + 5 ms i; returns the .mcap file."""
    state = np.zeros(13)
    state[6] = 1.0
    with BagWriter(path, compression=compression) as w:
        for i in range(n):
            state[0] = 0.01 * i
            w.add("/odom", ODOM, 10**9 + 5_000_000 * i, odometry_msg(1.0 + 0.005 * i, state))
            if i % 4 == 0:
                w.add("/optcar/cmd", CMD, 10**9 + 5_000_000 * i, command_msg(1.0 + 0.005 * i, 1.0, 0.0))
    (file,) = path.glob("*.mcap")
    return file


def chunks(file):
    """``[(record offset, data offset, Chunk, {channel id: messages})]`` of the file's chunks."""
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    out = []
    with open(file, "rb") as f:
        start = 0
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                data_at = start + 9 + 8 + 8 + 8 + 4 + 4 + len(record.compression) + 8
                out.append((start, data_at, record, {}))
            elif isinstance(record, MessageIndex) and out:
                out[-1][3][record.channel_id] = len(record.records)
            start = f.tell()
    return out


def flip(file, offset):
    data = bytearray(file.read_bytes())
    data[offset] ^= 0x5A
    file.write_bytes(bytes(data))


@pytest.mark.parametrize("compression", [False, True])
def test_the_writer_fills_in_every_chunk_crc(tmp_path, compression):
    import zlib

    from optcar_core.mcap_files import _decompress

    file = write_bag(tmp_path / "bag", compression=compression)
    found = chunks(file)
    assert len(found) >= 5
    for _, _, chunk, _ in found:
        assert chunk.uncompressed_crc != 0 and chunk.uncompressed_crc == zlib.crc32(_decompress(chunk))
    scan = scan_mcap(file)
    assert scan.intact and scan.chunks == len(found) and scan.unchecked == 0 and scan.damage == []
    full = scan_mcap(file, decode=True)
    assert full.counts == {"/odom": N, "/optcar/cmd": N // 4}
    assert full.topics == {"/odom": ODOM, "/optcar/cmd": CMD}


@pytest.mark.parametrize("compression", [False, True])
def test_a_flipped_byte_in_a_chunk_damages_that_chunk_only(tmp_path, compression):
    file = write_bag(tmp_path / "bag", compression=compression)
    found = chunks(file)
    offset, data_at, chunk, index = found[2]
    flip(file, data_at + len(chunk.data) // 2)
    for decode in (False, True):
        scan = scan_mcap(file, decode=decode)
        (damage,) = scan.damage
        assert damage.kind == "chunk" and damage.chunk == 2 and damage.offset == offset
        assert damage.file == str(file)
        assert (damage.start_ns, damage.end_ns) == (chunk.message_start_time, chunk.message_end_time)
        # Channel 1 is /odom, 2 is /optcar/cmd (the order of their first messages).
        assert damage.messages == {"/odom": index[1], "/optcar/cmd": index[2]}
        assert scan.complete and not scan.intact
    assert scan.counts == {"/odom": N - index[1], "/optcar/cmd": N // 4 - index[2]}
    text = damage.describe()
    assert str(file) in text and "chunk 2" in text and f"{index[1]} /odom" in text
    if not compression:
        assert "CRC mismatch" in text


def test_messages_of_the_intact_chunks_come_back_in_order(tmp_path):
    file = write_bag(tmp_path / "bag")
    found = chunks(file)
    _, data_at, chunk, _ = found[1]
    flip(file, data_at + 100)
    got = []
    scan_mcap(file, on_message=lambda topic, t, data: got.append(t), topics={"/odom"})
    t = np.array(got)
    lost = (t >= chunk.message_start_time) & (t <= chunk.message_end_time)
    assert not lost.any() and np.all(np.diff(t) > 0)
    every = 10**9 + 5_000_000 * np.arange(N)
    kept = every[(every < chunk.message_start_time) | (every > chunk.message_end_time)]
    assert np.array_equal(t, kept)


def test_a_truncated_file_is_read_up_to_the_cut(tmp_path):
    file = write_bag(tmp_path / "bag")
    found = chunks(file)
    cut = found[3][0] + 1000  # inside chunk 3
    file.write_bytes(file.read_bytes()[:cut])
    scan = scan_mcap(file, decode=True)
    (damage,) = scan.damage
    assert damage.kind == "truncated" and damage.offset == found[3][0] and damage.messages is None
    assert damage.start_ns == found[2][2].message_end_time  # lost: what was logged after chunk 2
    assert not scan.complete and scan.chunks == 3
    assert scan.counts["/odom"] == sum(c[3][1] for c in found[:3])
    assert "truncated" in damage.describe() and "inside a record" in damage.detail


def test_chunks_without_crc_are_counted_as_unchecked(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from optcar_core.bags import typestore

    with Writer(tmp_path / "plain", version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/odom", ODOM, typestore=typestore())
        state = np.zeros(13)
        state[6] = 1.0
        for i in range(10):
            w.write(conn, 1000 + i, typestore().serialize_cdr(odometry_msg(0.02 * i, state), ODOM))
    (file,) = (tmp_path / "plain").glob("*.mcap")
    scan = scan_mcap(file, decode=True)
    assert scan.intact and scan.chunks == 1 and scan.unchecked == 1 and scan.counts == {"/odom": 10}


def test_not_an_mcap_file(tmp_path):
    file = tmp_path / "x.mcap"
    file.write_bytes(b"this is not an MCAP file")
    (damage,) = scan_mcap(file).damage
    assert damage.kind == "truncated" and damage.offset == 0 and "MCAP magic" in damage.detail


def test_damage_kind_is_checked():
    with pytest.raises(ValueError, match="Damage.kind"):
        Damage("f.mcap", "scratched", "?")


# --- splitting: several MCAP files, one bag ---------------------------------------------------------


def _split_bag(path, *, every=100, n=350, crash=False):
    """``n`` odometry messages (x = i, log time 1 s + 10 ms i) into one bag, a new file every ``every``."""
    from optcar_core.bags import typestore
    from optcar_core.mcap_files import rosbag2_writer

    writer = rosbag2_writer(path)
    writer.open()
    odom = writer.add_connection("/odom", ODOM, typestore=typestore())
    cmd = writer.add_connection("/optcar/cmd", CMD, typestore=typestore())
    state = np.zeros(13)
    state[6] = 1.0
    for i in range(n):
        if i and i % every == 0:
            writer.split()
        state[0] = float(i)
        t = 10**9 + 10_000_000 * i
        writer.write(odom, t, typestore().serialize_cdr(odometry_msg(t * 1e-9, state), ODOM))
        if i % 5 == 0:
            writer.write(cmd, t, typestore().serialize_cdr(command_msg(t * 1e-9, float(i), 0.0), CMD))
    if not crash:
        writer.close()
    else:
        writer.storage.bio.flush()  # the open file as a crash leaves it: no summary, no footer
    return writer.files


def test_a_split_bag_is_one_bag_to_a_second_reader(tmp_path):
    import yaml
    from rosbags.highlevel import AnyReader

    from optcar_core.bags import open_bag, typestore

    bag = tmp_path / "bag"
    files = _split_bag(bag)
    assert [f.name for f in files] == ["bag.mcap", "bag_1.mcap", "bag_2.mcap", "bag_3.mcap"]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["relative_file_paths"] == [f.name for f in files]
    # per file, what rosbag2 writes: its start, span and message count (100 odometry + 20 commands a file)
    assert [(f["path"], f["message_count"], f["starting_time"]["nanoseconds_since_epoch"], f["duration"]["nanoseconds"])
            for f in meta["files"]] == [(files[k].name, 120 if k < 3 else 60, 10**9 + k * 10**9,
                                         990_000_000 if k < 3 else 490_000_000) for k in range(4)]
    assert meta["message_count"] == 420 and meta["duration"]["nanoseconds"] == 3_490_000_000
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]} == {
        "/odom": 350, "/optcar/cmd": 70}
    with AnyReader([bag], default_typestore=typestore()) as reader:  # rosbags' reader: one bag, every message
        got = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    odom = [m.pose.pose.position.x for topic, _, m in got if topic == "/odom"]
    assert odom == [float(i) for i in range(350)] and sum(topic == "/optcar/cmd" for topic, _, _ in got) == 70
    assert [t for _, t, _ in got] == sorted(t for _, t, _ in got)
    with open_bag(bag) as b:  # the project's reader agrees, and finds nothing wrong
        assert b.intact and not b.problems
        assert {t: i.count for t, i in b.topics.items()} == {"/odom": 350, "/optcar/cmd": 70}


def test_a_split_bag_cut_off_keeps_its_closed_files(tmp_path):
    import yaml
    from rosbags.highlevel import AnyReader

    from optcar_core.bags import open_bag, typestore

    bag = tmp_path / "bag"
    files = _split_bag(bag, crash=True)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["relative_file_paths"] == [f.name for f in files[:-1]]  # written at the last split
    with AnyReader([bag], default_typestore=typestore()) as reader:
        assert sum(1 for _ in reader.messages()) == 360
    with open_bag(bag) as b:  # the open file is read around (no footer): what reached the disk is kept
        assert not b.intact and b.topics["/odom"].count >= 300
