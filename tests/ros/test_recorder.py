"""optcar_ros.recorder: record over real DDS (loopback, domain from the env), read back with rosbags and mcap."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from optcar_core.mcap_files import scan_mcap
from optcar_ros import convert as cv
from optcar_ros.recorder import BagRecorder, main

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosbags' parser

ROOT = Path(__file__).resolve().parents[2]
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _state(k):
    s = np.zeros(13)
    s[0], s[1], s[6], s[7] = 0.5 * k, -1.0 * k, 1.0, 2.0 + k  # px, py, qw, vx
    return s


def _publishers(talker):
    odom_pub = talker.create_publisher(Odometry, "/odom", qos_profile_sensor_data)  # best effort, like a sensor
    cmd_pub = talker.create_publisher(JointState, "/optcar/cmd", 10)
    return odom_pub, cmd_pub


def _read_rosbags(bag):
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        topics = {t: i.msgtype for t, i in reader.topics.items()}
        msgs = [(c.topic, ts, reader.deserialize(raw, c.msgtype)) for c, ts, raw in reader.messages()]
    return topics, msgs


def _read_mcap(bag):
    with open(bag / f"{bag.name}.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(schema.name, schema.encoding, channel.topic, channel.message_encoding,
                 TYPESTORE.deserialize_cdr(message.data, schema.name))
                for schema, channel, message in reader.iter_messages()]
    return summary, msgs


def test_records_all_topics_and_both_readers_agree(ros, tmp_path):
    talker, rec_node = ros.node("talker"), ros.node("recorder")
    odom_pub, cmd_pub = _publishers(talker)
    recorder = BagRecorder(rec_node, tmp_path / "bag")
    ros.spin_until(lambda: odom_pub.get_subscription_count() and cmd_pub.get_subscription_count())
    for k in range(5):
        odom_pub.publish(cv.state_to_odometry(100.0 + 0.02 * k, _state(k)))
    for k in range(4):
        cmd_pub.publish(cv.command_to_message(100.0 + 0.02 * k, [1.0 + k, -0.1 * k]))
    # (other topics may appear: a publisher left over from another test in this domain)
    ros.spin_until(lambda: recorder.counts.get("/odom") == 5 and recorder.counts.get("/optcar/cmd") == 4)
    # /rosout and /parameter_events are published by the recorder's own node too: not recorded
    # (compared as a subset: a publisher left over from another test in this domain may be recorded)
    assert recorder.topics.items() >= {"/odom": "nav_msgs/msg/Odometry",
                                       "/optcar/cmd": "sensor_msgs/msg/JointState"}.items()
    assert not {"/rosout", "/parameter_events"} & set(recorder.topics)
    recorder.close()
    recorder.close()  # idempotent
    assert recorder.closed and (tmp_path / "bag" / "metadata.yaml").is_file()

    topics, msgs = _read_rosbags(tmp_path / "bag")
    assert topics == recorder.topics
    odom = [m for t, _, m in msgs if t == "/odom"]
    cmds = [m for t, _, m in msgs if t == "/optcar/cmd"]
    assert [m.pose.pose.position.x for m in odom] == [0.5 * k for k in range(5)]
    assert [m.twist.twist.linear.x for m in odom] == [2.0 + k for k in range(5)]
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in odom][1] == (100, 20_000_000)
    assert [list(m.name) for m in cmds] == [["drive", "steering"]] * 4
    np.testing.assert_array_equal([m.velocity[0] for m in cmds], [1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose([m.position[1] for m in cmds], [0.0, -0.1, -0.2, -0.3])
    # bag timestamps are the recorder node's clock at receipt (wall time here), non-decreasing per topic
    stamps = [ts for t, ts, _ in msgs if t == "/odom"]
    assert stamps == sorted(stamps) and abs(stamps[0] / 1e9 - time.time()) < 60.0

    summary, mmsgs = _read_mcap(tmp_path / "bag")
    names = {(s, enc, topic, menc) for s, enc, topic, menc, _ in mmsgs if topic in ("/odom", "/optcar/cmd")}
    assert names == {("nav_msgs/msg/Odometry", "ros2msg", "/odom", "cdr"),
                     ("sensor_msgs/msg/JointState", "ros2msg", "/optcar/cmd", "cdr")}
    by_topic = {c.topic: summary.statistics.channel_message_counts[cid] for cid, c in summary.channels.items()}
    assert by_topic == recorder.counts and by_topic["/odom"] == 5 and by_topic["/optcar/cmd"] == 4
    assert [m.pose.pose.position.y for _, _, t, _, m in mmsgs if t == "/odom"] == [-1.0 * k for k in range(5)]
    assert summary.statistics.message_count == sum(recorder.counts.values())
    schemas = {s.name: s.data for s in summary.schemas.values()}
    assert b"geometry_msgs/PoseWithCovariance pose" in schemas["nav_msgs/msg/Odometry"]  # a full msgdef
    # Every chunk carries its CRC, so damage to the bag is found when it is read.
    scan = scan_mcap(tmp_path / "bag" / "bag.mcap")
    assert scan.intact and scan.chunks >= 1 and scan.unchecked == 0


def test_rollout_markers_are_left_out_unless_asked(ros, tmp_path):
    """MPPI's ~/rollouts (a MarkerArray of K polylines every step) stays out of an all-topics recording
    by default; an empty exclude list records it; listing it by name records it too."""
    from visualization_msgs.msg import MarkerArray

    talker = ros.node("talker")
    odom_pub, _ = _publishers(talker)
    markers_pub = talker.create_publisher(MarkerArray, "/mppi_controller/rollouts", 10)
    default = BagRecorder(ros.node("rec_default"), tmp_path / "default")
    everything = BagRecorder(ros.node("rec_all"), tmp_path / "all", exclude=[""])
    listed = BagRecorder(ros.node("rec_listed"), tmp_path / "listed", topics=["/mppi_controller/rollouts"])
    # both recorders that want the markers subscribe; the default one never does
    ros.spin_until(lambda: markers_pub.get_subscription_count() == 2 and odom_pub.get_subscription_count() == 2)
    for k in range(3):
        odom_pub.publish(cv.state_to_odometry(100.0 + 0.02 * k, _state(k)))
        markers_pub.publish(MarkerArray())
    ros.spin_until(lambda: default.counts.get("/odom") == 3 and everything.counts.get("/odom") == 3
                   and everything.counts.get("/mppi_controller/rollouts") == 3
                   and listed.counts.get("/mppi_controller/rollouts") == 3)
    ros.spin_for(0.2)
    assert "/mppi_controller/rollouts" not in default.topics and markers_pub.get_subscription_count() == 2
    for recorder in (default, everything, listed):
        recorder.close()
    assert "/mppi_controller/rollouts" not in _read_rosbags(tmp_path / "default")[0]
    assert _read_rosbags(tmp_path / "all")[0]["/mppi_controller/rollouts"] == "visualization_msgs/msg/MarkerArray"


def test_records_listed_topics_once_they_appear_with_compression(ros, tmp_path):
    talker, rec_node = ros.node("talker"), ros.node("recorder")
    odom_pub, _ = _publishers(talker)
    recorder = BagRecorder(rec_node, tmp_path / "bag", topics=["/optcar/cmd", "optcar/pwm"], compression=True)
    ros.spin_until(lambda: recorder.missing == ["/optcar/pwm"])  # /optcar/cmd has a publisher; "optcar/pwm" resolved
    pwm_pub = talker.create_publisher(JointState, "/optcar/pwm", QoSProfile(depth=10))  # appears later
    ros.spin_until(lambda: not recorder.missing, timeout=5.0)  # the 1 s poll picks it up
    ros.spin_until(lambda: pwm_pub.get_subscription_count() > 0)
    for k in range(3):
        pwm_pub.publish(cv.pulses_to_message(float(k), 1500.0 + k, 1400.0 - k))
        odom_pub.publish(cv.state_to_odometry(float(k), _state(k)))  # not listed: not recorded
    ros.spin_until(lambda: recorder.counts.get("/optcar/pwm") == 3)
    recorder.close()

    topics, msgs = _read_rosbags(tmp_path / "bag")
    assert "/odom" not in topics and topics["/optcar/pwm"] == "sensor_msgs/msg/JointState"
    assert [list(m.position) for t, _, m in msgs if t == "/optcar/pwm"] == [[1500.0, 1400.0], [1501.0, 1399.0],
                                                                             [1502.0, 1398.0]]
    summary, mmsgs = _read_mcap(tmp_path / "bag")
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
    scan = scan_mcap(tmp_path / "bag" / "bag.mcap")
    assert scan.intact and scan.unchecked == 0
    assert [m.position[0] for s, _, t, _, m in mmsgs if t == "/optcar/pwm"] == [1500.0, 1501.0, 1502.0]


def test_bag_timestamps_follow_sim_time(ros, tmp_path):
    talker = ros.node("talker")
    rec_node = ros.node("recorder", parameter_overrides=[Parameter("use_sim_time", value=True)])
    clock_pub = talker.create_publisher(Clock, "/clock", 10)
    cmd_pub = talker.create_publisher(JointState, "/optcar/cmd", 10)
    recorder = BagRecorder(rec_node, tmp_path / "bag", topics=["/optcar/cmd"])
    ros.spin_until(lambda: clock_pub.get_subscription_count() and cmd_pub.get_subscription_count())
    sim = cv.seconds_to_time(42.5)
    clock_pub.publish(Clock(clock=sim))
    ros.spin_until(lambda: rec_node.get_clock().now().nanoseconds == 42_500_000_000)
    cmd_pub.publish(cv.command_to_message(42.5, [2.0, 0.1]))
    ros.spin_until(lambda: recorder.counts.get("/optcar/cmd") == 1)
    recorder.close()
    _, msgs = _read_rosbags(tmp_path / "bag")
    assert [(t, ts) for t, ts, _ in msgs] == [("/optcar/cmd", 42_500_000_000)]


def test_close_after_the_node_is_gone_and_refuses_an_existing_bag(ros, tmp_path):
    node = ros.node("recorder")
    recorder = BagRecorder(node, tmp_path / "bag", topics=["/optcar/not_published"])
    node.destroy_node()
    recorder.close()  # still writes a valid (empty) bag
    topics, msgs = _read_rosbags(tmp_path / "bag")
    assert topics == {} and msgs == []
    with pytest.raises(FileExistsError, match=str(tmp_path / "bag")):
        BagRecorder(ros.node("other"), tmp_path / "bag")


def test_main_without_output_dir_fails():
    assert main(["bag_recorder"]) == 2


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_main_in_a_child_process_closes_the_bag_on_a_signal(ros, tmp_path, sig):
    bag, log = tmp_path / "bag", tmp_path / "child.log"
    code = ("import sys; from optcar_ros.recorder import main; "
            f"sys.exit(main(['bag_recorder', '--ros-args', '-p', 'output_dir:={bag}', "
            "'-p', \"topics:=['/optcar/cmd']\"]))")
    talker = ros.node("talker")
    cmd_pub = talker.create_publisher(JointState, "/optcar/cmd", 10)
    with open(log, "w") as err:
        child = subprocess.Popen([sys.executable, "-c", code], env=os.environ.copy(), cwd=ROOT,
                                 stdout=subprocess.DEVNULL, stderr=err)
    try:
        # the child logs when it subscribes; a subscription count could still be a previous child's
        ros.spin_until(lambda: "recording /optcar/cmd" in log.read_text() or child.poll() is not None, timeout=30.0)
        assert child.poll() is None, log.read_text()
        sent = 40
        for k in range(sent):  # 0.8 s at 50 Hz: the reader matches the writer within the first few messages
            cmd_pub.publish(cv.command_to_message(0.02 * k, [float(k), 0.0]))
            ros.spin_until(lambda: True)
            time.sleep(0.02)
        time.sleep(0.3)
        child.send_signal(sig)
        child.wait(timeout=20.0)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == 0, log.read_text()
    _, msgs = _read_rosbags(bag)
    got = [m.velocity[0] for _, _, m in msgs]
    # reliable delivery: once matched, every message arrives, so the bag holds a run ending at the last one
    assert len(got) >= 10 and got == list(np.arange(sent - len(got), sent, dtype=float))
    assert f"wrote {len(got)} messages on 1 topics" in log.read_text()
    summary, _ = _read_mcap(bag)
    assert summary.statistics.message_count == len(got)


# ------------------------------------------------------------------ splitting, crash safety


def _file_spans(files):
    """Each MCAP file's (first, last) log time, read from the file itself (the mcap reader)."""
    spans = []
    for file in files:
        with open(file, "rb") as f:
            times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
        spans.append((min(times), max(times)))
    return spans


def _metadata(bag):
    import yaml

    return yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def _check_one_bag(bag, files):
    """A split bag is one rosbag2 bag: one metadata.yaml listing every file with the count and time
    range that the file holds, and a second reader (rosbags' AnyReader) reads it as one bag."""
    meta = _metadata(bag)
    assert [bag / p for p in meta["relative_file_paths"]] == files == [bag / f["path"] for f in meta["files"]]
    assert sorted(bag.iterdir()) == sorted(files + [bag / "metadata.yaml"])  # no other bag directory, no stray file
    for entry, (first, last) in zip(meta["files"], _file_spans(files)):
        with open(bag / entry["path"], "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == entry["message_count"] >= 1
        assert entry["starting_time"]["nanoseconds_since_epoch"] == first
        assert entry["duration"]["nanoseconds"] == last - first
    assert meta["message_count"] == sum(f["message_count"] for f in meta["files"])
    _, msgs = _read_rosbags(bag)
    assert len(msgs) == meta["message_count"]
    return msgs


def test_split_by_size_gives_one_bag_of_several_files(ros, tmp_path):
    talker, rec_node = ros.node("talker"), ros.node("recorder")
    odom_pub, _ = _publishers(talker)
    # An Odometry is about 0.75 kB of CDR (two 36-double covariances), so 60 of them are about 45 kB.
    # A file's fixed part (header, the Odometry schema text, the summary) is about 5-8 kB, and it may
    # reach the file before the first message, so the limit must be well above it: 20 kB gives 3-6 files.
    bag = tmp_path / "bag"
    recorder = BagRecorder(rec_node, bag, topics=["/odom"], split_size_mb=0.02, chunk_bytes=1024)
    ros.spin_until(lambda: odom_pub.get_subscription_count())
    sent = 60
    for k in range(sent):
        odom_pub.publish(cv.state_to_odometry(float(k), _state(k)))
        ros.spin_until(lambda: recorder.counts["/odom"] == k + 1)
    recorder.close()
    files = recorder.files
    assert files == [bag / "bag.mcap"] + [bag / f"bag_{k}.mcap" for k in range(1, len(files))]
    assert 2 <= len(files) <= 10
    msgs = _check_one_bag(bag, files)
    assert [m.pose.pose.position.x for _, _, m in msgs] == [0.5 * k for k in range(sent)]
    for file in files:
        # the limit, plus the message written when it was crossed, plus the summary (schema text, indexes, ~5 kB)
        assert file.stat().st_size < 0.02e6 + 1000 + 8000


def test_split_by_duration_under_sim_time(ros, tmp_path):
    talker = ros.node("talker")
    rec_node = ros.node("recorder", parameter_overrides=[Parameter("use_sim_time", value=True)])
    clock_pub = talker.create_publisher(Clock, "/clock", 10)
    cmd_pub = talker.create_publisher(JointState, "/optcar/cmd", 10)
    bag = tmp_path / "bag"
    recorder = BagRecorder(rec_node, bag, topics=["/optcar/cmd"], split_seconds=1.0)
    ros.spin_until(lambda: clock_pub.get_subscription_count() and cmd_pub.get_subscription_count())
    # 25 commands at 0.1 s sim-time steps from t = 0.0 to 2.4 s: files [0, 1), [1, 2), [2, 2.4]
    for k in range(25):
        clock_pub.publish(Clock(clock=cv.seconds_to_time(0.1 * k + 1e-4)))
        ros.spin_until(lambda: rec_node.get_clock().now().nanoseconds == round((0.1 * k + 1e-4) * 1e9))
        cmd_pub.publish(cv.command_to_message(0.1 * k, [float(k), 0.0]))
        ros.spin_until(lambda: recorder.counts["/optcar/cmd"] == k + 1)
    recorder.close()
    assert len(recorder.files) == 3
    msgs = _check_one_bag(bag, recorder.files)
    assert [m.velocity[0] for _, _, m in msgs] == [float(k) for k in range(25)]
    spans = _file_spans(recorder.files)
    starts = [s * 1e-9 for s, _ in spans]
    np.testing.assert_allclose(starts, [0.0001, 1.0001, 2.0001], atol=1e-6)  # each file starts at a split
    assert all(e - s < 1_000_000_000 for s, e in spans)
    meta = _metadata(bag)
    assert meta["starting_time"]["nanoseconds_since_epoch"] == spans[0][0]
    assert meta["duration"]["nanoseconds"] == spans[-1][1] - spans[0][0]


def _child(tmp_path, *params):
    bag, log = tmp_path / "bag", tmp_path / "child.log"
    args = ["bag_recorder", "--ros-args", "-p", f"output_dir:={bag}", "-p", "topics:=['/optcar/cmd']"]
    for p in params:
        args += ["-p", p]
    code = f"import sys; from optcar_ros.recorder import main; sys.exit(main({args!r}))"
    with open(log, "w") as err:
        child = subprocess.Popen([sys.executable, "-c", code], env=os.environ.copy(), cwd=ROOT,
                                 stdout=subprocess.DEVNULL, stderr=err)
    return child, bag, log


def test_sigkill_leaves_a_streamable_prefix(ros, tmp_path):
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    child, bag, log = _child(tmp_path, "flush_seconds:=0.2")
    talker = ros.node("talker")
    cmd_pub = talker.create_publisher(JointState, "/optcar/cmd", 10)
    try:
        ros.spin_until(lambda: "recording /optcar/cmd" in log.read_text() or child.poll() is not None, timeout=30.0)
        assert child.poll() is None, log.read_text()
        sent = 40
        for k in range(sent):
            cmd_pub.publish(cv.command_to_message(0.02 * k, [float(k), 0.0]))
            ros.spin_until(lambda: True)
            time.sleep(0.02)
        time.sleep(0.8)  # several flush periods: everything received is on disk
        child.kill()
        child.wait(timeout=10.0)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()  # a crash: the bag was never closed
    got = []
    with open(bag / "bag.mcap", "rb") as f:
        try:
            # streaming, in file order: the log-time-ordered mode buffers to the end and yields nothing
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                got.append(TYPESTORE.deserialize_cdr(message.data, "sensor_msgs/msg/JointState").velocity[0])
        except (McapError, EOFError, ValueError):
            pass  # the file ends without a footer (or inside a record): the end of the readable prefix
    # everything received up to 0.8 s before the kill is in complete chunks
    assert len(got) >= 10 and got == list(np.arange(sent - len(got), sent, dtype=float))
    # The flushed chunks carry their CRC; the bag reads as truncated, never as whole.
    scan = scan_mcap(bag / "bag.mcap")
    assert scan.chunks >= 1 and scan.unchecked == 0 and [d.kind for d in scan.damage] == ["truncated"]
