"""optcar_ros.player: a small bag written with rosbags, played over real DDS (loopback, domain from the env)."""

import time

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from optcar_ros import convert as cv
from optcar_ros.params import ParameterError
from optcar_ros.player import BagPlayerNode

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosbags' parser

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
T0 = 10_000_000_000  # ns: the bag's first log time
N_CMD = 11  # /optcar/cmd at T0 + 0.1 s * k, k = 0..10: the bag spans 1.0 s


def _write_bag(path):
    """/optcar/cmd (v_cmd = k), 3 /odom and a /clock of the bag's own (never replayed), MCAP."""
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        cmd = writer.add_connection("/optcar/cmd", "sensor_msgs/msg/JointState", typestore=TYPESTORE)
        odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=TYPESTORE)
        clock = writer.add_connection("/clock", "rosgraph_msgs/msg/Clock", typestore=TYPESTORE)
        for k in range(N_CMD):
            t = T0 + 100_000_000 * k
            writer.write(cmd, t, serialize_message(cv.command_to_message(t * 1e-9, [float(k), 0.0])))
        state = np.zeros(13)
        state[6] = 1.0
        for k in range(3):
            writer.write(odom, T0 + 50_000_000 + 300_000_000 * k, serialize_message(cv.state_to_odometry(10.0, state)))
        writer.write(clock, T0, serialize_message(Clock(clock=cv.seconds_to_time(999.0))))
    return path


def start_player(ros, **params):
    """A bag_player node on the test's executor, with these parameters."""
    return ros.node(BagPlayerNode, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


class Listener:
    """Arrival (steady s) and content of /optcar/cmd, /odom and /clock."""

    def __init__(self, node):
        self.cmds, self.odom, self.clock = [], [], []
        node.create_subscription(JointState, "/optcar/cmd", lambda m: self.cmds.append(
            (time.monotonic(), m.velocity[0], cv.time_to_seconds(m.header.stamp))), 100)
        node.create_subscription(Odometry, "/odom", lambda m: self.odom.append(time.monotonic()), 100)
        node.create_subscription(Clock, "/clock", lambda m: self.clock.append(
            (time.monotonic(), m.clock.sec * 1_000_000_000 + m.clock.nanosec)), 1000)


def test_rate_two_plays_in_half_the_wall_time_with_the_bag_clock(ros, tmp_path):
    bag = _write_bag(tmp_path / "bag")
    listener = Listener(ros.node("listener"))
    player = start_player(ros, bag=str(bag), rate=2.0, wait_for=["/optcar/cmd", "/odom", "/clock"], start_delay=0.3)
    ros.spin_until(lambda: player.finished)
    ros.spin_until(lambda: len(listener.cmds) == N_CMD and len(listener.odom) == 3, timeout=2.0)
    arrivals = np.array([a for a, _, _ in listener.cmds])
    # the bag spans 1.0 s of log time; at rate 2 that is 0.5 s of wall time, each step 0.1 / 2 = 0.05 s
    np.testing.assert_allclose(arrivals[-1] - arrivals[0], 0.5, atol=0.06)
    np.testing.assert_allclose(np.diff(arrivals), 0.05, atol=0.03)
    assert [v for _, v, _ in listener.cmds] == [float(k) for k in range(N_CMD)]  # raw CDR bytes, in order
    np.testing.assert_allclose([s for _, _, s in listener.cmds], 10.0 + 0.1 * np.arange(N_CMD), atol=1e-9)
    assert player.counts == {"/odom": 3, "/optcar/cmd": N_CMD}  # the bag's own /clock is not republished
    clock = np.array([c for _, c in listener.clock])
    # /clock is the bag's log time: from T0 to the last message (T0 + 1 s), never backwards, never 999 s
    assert clock[0] == T0 and clock[-1] == T0 + 1_000_000_000 and np.all(np.diff(clock) >= 0)
    # between messages at 100 Hz (wall): about 0.5 s * 100 = 50 ticks, plus one per message
    assert len(clock) >= 35
    # the clock tracks T0 + 2 * (wall - start): half a second of wall time in, it reads about T0 + 1 s
    walls = np.array([w for w, _ in listener.clock])
    np.testing.assert_allclose((clock - T0) * 1e-9, 2.0 * (walls - walls[0]), atol=0.1)


def test_start_offset_topics_and_no_clock(ros, tmp_path):
    bag = _write_bag(tmp_path / "bag")
    listener = Listener(ros.node("listener"))
    player = start_player(ros, bag=str(bag), rate=4.0, start_offset=0.45, topics=["/optcar/cmd"], clock=False,
                        wait_for=["/optcar/cmd"], start_delay=0.3)
    ros.spin_until(lambda: player.finished)
    ros.spin_until(lambda: len(listener.cmds) == 6, timeout=2.0)
    time.sleep(0.1)
    # log times >= T0 + 0.45 s: k = 5..10 (6 messages); no /odom (not listed), no /clock
    assert [v for _, v, _ in listener.cmds] == [5.0, 6.0, 7.0, 8.0, 9.0, 10.0]
    assert listener.odom == [] and listener.clock == [] and player.counts == {"/optcar/cmd": 6}


def test_loop_starts_over(ros, tmp_path):
    bag = _write_bag(tmp_path / "bag")
    listener = Listener(ros.node("listener"))
    player = start_player(ros, bag=str(bag), rate=10.0, loop=True, topics=["/optcar/cmd"], wait_for=["/optcar/cmd"],
                        start_delay=0.3)
    ros.spin_until(lambda: len(listener.cmds) >= 2 * N_CMD + 1, timeout=5.0)
    assert not player.finished and player.loops >= 2
    values = [v for _, v, _ in listener.cmds]
    assert values[:2 * N_CMD + 1] == [float(k) for k in range(N_CMD)] * 2 + [0.0]
    clock = [c for _, c in listener.clock]
    assert min(clock) == T0 and any(b < a for a, b in zip(clock, clock[1:]))  # the clock jumps back on a loop


def test_bad_bag_or_topic_names_them(ros, tmp_path):
    with pytest.raises(ParameterError, match="'bag'"):
        start_player(ros, )
    with pytest.raises(ParameterError, match=str(tmp_path / "nothing")):
        start_player(ros, bag=str(tmp_path / "nothing"))
    bag = _write_bag(tmp_path / "bag")
    with pytest.raises(ValueError, match=rf"bag {bag}: no topic /optcar/pwm"):
        start_player(ros, bag=str(bag), topics=["/optcar/pwm"])
