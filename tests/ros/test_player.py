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
from std_msgs.msg import Header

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


N_ODOM = 10  # /odom at T0 + 0.02 s * k, each stamped with its log time: 50 Hz driving


def _write_odom_bag(path, spacing_ns=20_000_000):
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=TYPESTORE)
        state = np.zeros(13)
        state[6] = 1.0
        for k in range(N_ODOM):
            t = T0 + spacing_ns * k
            writer.write(odom, t, serialize_message(cv.state_to_odometry(t * 1e-9, state)))
    return path


class SlowStack:
    """Answers each /odom on /answers, stamped with it, after ``think`` s of spinning (a controller slower
    than the bag), except the states in ``silent``."""

    def __init__(self, ros, think, silent=()):
        self.ros, self.think, self.silent = ros, think, set(silent)
        node = ros.node("slow_stack")
        self.states = []  # (arrival steady s, stamp ns)
        node.create_subscription(Odometry, "/odom", lambda m: self.states.append(
            (time.monotonic(), m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)), 100)
        self.answers = node.create_publisher(JointState, "/answers", 100)
        self.clock = []  # (steady s, bag ns)
        node.create_subscription(Clock, "/clock", lambda m: self.clock.append(
            (time.monotonic(), m.clock.sec * 1_000_000_000 + m.clock.nanosec)), 1000)

    def serve(self, player, timeout=20.0, states=None):
        """Spin and answer until the player finishes (or ``states`` states have arrived)."""
        deadline, answered = time.monotonic() + timeout, 0
        while not player.finished and (states is None or len(self.states) < states):
            assert time.monotonic() < deadline, f"the player did not finish within {timeout} s"
            self.ros.executor.spin_once(timeout_sec=0.005)
            if len(self.states) > answered:
                k, answered = answered, answered + 1
                self.ros.spin_for(self.think)
                assert len(self.states) == answered, f"state {k + 1} was played before state {k} was answered"
                if k not in self.silent:
                    sec, nsec = divmod(self.states[k][1], 1_000_000_000)
                    self.answers.publish(JointState(header=Header(stamp=cv.seconds_to_time(sec + nsec * 1e-9))))


def test_lockstep_waits_for_each_answer_and_plays_on_after_a_timeout(ros, tmp_path):
    bag = _write_odom_bag(tmp_path / "bag")
    stack = SlowStack(ros, think=0.1, silent={3})
    player = start_player(ros, bag=str(bag), topics=["/odom"], wait_for=["/odom"], start_delay=0.3,
                          lockstep_topic="/answers", lockstep_timeout=0.4)
    ros.wait_matched(stack.answers)
    stack.serve(player)
    arrivals = np.array([a for a, _ in stack.states])
    stamps = np.array([s for _, s in stack.states])
    assert len(stamps) == N_ODOM and player.lockstep_waits == 1  # state 3 was never answered
    np.testing.assert_array_equal(stamps, T0 + 20_000_000 * np.arange(N_ODOM))
    gaps = np.diff(arrivals)
    # 0.02 s apart in the bag, but each waits for the 0.1 s answer; after the silent state, the 0.4 s timeout
    assert np.all(np.delete(gaps, 3) >= 0.1) and gaps[3] >= 0.4, gaps
    # /clock holds at the played state's log time while the stack thinks: it never runs ahead of it
    for (start, stamp), end in zip(stack.states, list(arrivals[1:]) + [np.inf]):
        during = [c for w, c in stack.clock if start <= w < end]
        assert all(c <= stamp for c in during), (stamp, during)


def test_lockstep_never_plays_faster_than_the_rate(ros, tmp_path):
    bag = _write_odom_bag(tmp_path / "bag", spacing_ns=100_000_000)  # 0.9 s of driving
    stack = SlowStack(ros, think=0.0)
    player = start_player(ros, bag=str(bag), rate=2.0, topics=["/odom"], wait_for=["/odom"], start_delay=0.3,
                          lockstep_topic="/answers")
    sent, odom = [], player.publishers_by_topic["/odom"]

    class Timed:  # the player's own publish times: its pace, free of the delivery's delays on a busy machine
        def publish(self, raw):
            sent.append(time.monotonic())
            odom.publish(raw)

    player.publishers_by_topic["/odom"] = Timed()
    ros.wait_matched(stack.answers)
    stack.serve(player)
    # answered at once, so the bag's timing at rate 2 sets the pace: state k goes out 0.1 s / 2 = 0.05 s x k
    # after the first, never sooner (the arrivals would also carry the delivery's delays on a busy machine)
    assert len(stack.states) == len(sent) == N_ODOM and player.lockstep_waits == 0
    ahead = (np.arange(N_ODOM) * 0.05) - (np.array(sent) - sent[0])
    assert ahead.max() <= 2e-3, f"state {ahead.argmax()} went out {ahead.max():.3f} s before its time"
    assert sent[-1] - sent[0] <= 0.45 + 0.15  # and not held back for long (the bound is loose for a busy CPU)


def test_lockstep_starts_over_with_a_loop(ros, tmp_path):
    bag = _write_odom_bag(tmp_path / "bag")
    stack = SlowStack(ros, think=0.05)
    player = start_player(ros, bag=str(bag), loop=True, topics=["/odom"], wait_for=["/odom"], start_delay=0.3,
                          lockstep_topic="/answers")
    ros.wait_matched(stack.answers)
    # the second pass's stamps are older than the first pass's answers: each must still wait for its own
    stack.serve(player, states=N_ODOM + 4)
    assert player.loops == 1 and player.lockstep_waits == 0
    assert np.all(np.diff([a for a, _ in stack.states]) >= 0.05)


def test_lockstep_needs_a_message_type_with_a_header(ros, tmp_path):
    bag = _write_odom_bag(tmp_path / "bag")
    with pytest.raises(ParameterError, match="lockstep_type.*std_msgs/msg/String has no header"):
        start_player(ros, bag=str(bag), lockstep_topic="/answers", lockstep_type="std_msgs/msg/String")
    with pytest.raises(ParameterError, match="lockstep_type.*'nope/msg/Nothing'"):
        start_player(ros, bag=str(bag), lockstep_topic="/answers", lockstep_type="nope/msg/Nothing")


def test_a_latched_topic_is_played_latched_so_a_transient_local_subscriber_gets_it(ros, tmp_path):
    """/optcar/reference (the controller subscribes it transient-local) is played transient-local, and so
    is a topic whose recorded publishers were all transient-local; /odom stays volatile. A subscriber that
    joins after the message went out still gets it."""
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    from optcar_ros.common import REFERENCE_QOS

    never = QosTime(sec=0, nsec=0)
    latched = Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
                  durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
                  liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
                  avoid_ros_namespace_conventions=False)
    path = tmp_path / "bag"
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        ref = writer.add_connection("/optcar/reference", "nav_msgs/msg/Path", typestore=TYPESTORE)
        ctrl = writer.add_connection("/mppi_controller/reference", "nav_msgs/msg/Path", typestore=TYPESTORE,
                                     offered_qos_profiles=[latched])
        odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=TYPESTORE)
        line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
        writer.write(ref, T0, serialize_message(cv.path_to_message(10.0, line)))
        writer.write(ctrl, T0, serialize_message(cv.path_to_message(10.0, line)))
        state = np.zeros(13)
        state[6] = 1.0
        writer.write(odom, T0 + 10_000_000, serialize_message(cv.state_to_odometry(10.0, state)))
    player = start_player(ros, bag=str(path), clock=False, start_delay=0.0)
    durability = {t: p.qos_profile.durability for t, p in player.publishers_by_topic.items()}
    assert durability == {"/optcar/reference": DurabilityPolicy.TRANSIENT_LOCAL,
                          "/mppi_controller/reference": DurabilityPolicy.TRANSIENT_LOCAL,
                          "/odom": DurabilityPolicy.VOLATILE}
    ros.spin_until(lambda: player.finished)
    got = []
    ros.node("late").create_subscription(PathMsg, "/optcar/reference", got.append, REFERENCE_QOS)
    ros.spin_until(lambda: len(got) == 1, timeout=5.0, what="the latched /optcar/reference")
    assert len(got[0].poses) == 3
