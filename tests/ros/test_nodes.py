"""The stack's nodes in-process over loopback DDS: each test runs the node(s) under test and a helper
node on one executor of its own context, feeds inputs, spins until the outputs arrive (with a
wall-clock deadline) and checks them."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from ros_graph import DT_NS, NS, collect, diagnostics_of, ns_time, publisher, stamp_ns, subscription
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float32MultiArray, String

from optcar_core.geometry import quat_from_yaw, yaw_from_quat
from optcar_core.reference import ReferencePath
from optcar_core.stack.history import HistorySnapshot, pack
from optcar_core.stack.odometry import DropReason, ResetReason
from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS, status_name
from optcar_ros.history_buffer import HistoryBufferNode
from optcar_ros.mock_vehicle import MockVehicleNode
from optcar_ros.mppi_controller import MppiControllerNode
from optcar_ros.odom_ingest import OdomIngestNode
from optcar_ros.pwm_output import PwmOutputNode

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosidl's parser

T0_NS = 100 * NS    # the first grid stamp of the fed odometry: 100 s = grid index 5000
# pwm_output engaged as in the simulation (sim.yaml): no operator, no deadman
SIM_ENGAGED = [Parameter("engage.auto", value=True), Parameter("engage.deadman", value="none")]
INGEST, CONTROLLER = status_name("odom_ingest"), status_name("mppi_controller")  # their diagnostics statuses


def set_sim_time(ros, clock_pub, t_ns, nodes):
    """Publish /clock (best-effort readers: re-sent until every node's clock shows it, for up to 10 s)."""
    for _ in range(20):
        clock_pub.publish(Clock(clock=ns_time(t_ns)))
        try:
            ros.spin_until(lambda: all(n.get_clock().now().nanoseconds == t_ns for n in nodes), timeout=0.5)
            return
        except AssertionError:
            continue
    raise AssertionError(f"no node clock reached /clock {t_ns} ns")


def line_state(k: int, *, yaw=0.5, v=2.0, x0=3.0, y0=-1.0) -> np.ndarray:
    """The 13-D state at grid step ``k`` of a car driving straight at ``v`` m/s with heading ``yaw``."""
    s = np.zeros(13)
    d = v * k * 0.02
    s[0], s[1] = x0 + d * math.cos(yaw), y0 + d * math.sin(yaw)
    s[3:7] = quat_from_yaw(np.array(yaw))
    s[7] = v
    return s


# --------------------------------------------------------------------------- odom_ingest


def test_odom_ingest_passes_good_samples_drops_bad_ones_and_signals_a_jump(ros):
    ingest = ros.node(OdomIngestNode, parameter_overrides=[Parameter("use_sim_time", value=True),
                                                           Parameter("diagnostics_period", value=0.01)])
    helper = ros.node("helper")
    odom_pub = helper.create_publisher(Odometry, "/odom", qos_profile_sensor_data)
    clock_pub = helper.create_publisher(Clock, "/clock", 10)
    states, resets = collect(helper, Odometry, "/optcar/state"), collect(helper, String, "/optcar/reset")
    diags = collect(helper, DiagnosticArray, "/diagnostics")
    ros.wait_matched(odom_pub, subscription(ingest, "/odom"), clock_pub, states.sub, resets.sub, diags.sub,
                     publisher(ingest, "/optcar/state"), publisher(ingest, "/optcar/reset"))

    def feed(k, state, *, at=None, nan=False):
        """Odometry stamped at grid step ``k`` while the sim clock shows step ``at`` (default ``k``)."""
        set_sim_time(ros, clock_pub, T0_NS + (k if at is None else at) * DT_NS, [ingest])
        msg = cv.state_to_odometry(ns_time(T0_NS + k * DT_NS), state)
        if nan:
            msg.pose.pose.position.x = float("nan")
        received = ingest.ingest.counts.received
        odom_pub.publish(msg)
        ros.spin_until(lambda: ingest.ingest.counts.received == received + 1, what=f"/odom sample {k}")

    for k in range(10):
        feed(k, line_state(k))
    feed(10, line_state(10), nan=True)      # dropped: non-finite
    feed(5, line_state(5), at=9)            # dropped: out of order (0.1 s behind, not a clock jump)
    for k in range(10, 15):
        feed(k, line_state(k))
    ros.spin_until(lambda: len(states) == 15, what="15 grid states")

    # on the grid at 50 Hz: every good sample comes out unchanged, with its own stamp
    assert [stamp_ns(m.header.stamp) for _, m in states] == [T0_NS + k * DT_NS for k in range(15)]
    np.testing.assert_allclose([cv.odometry_to_sample(m).state for _, m in states],
                               [line_state(k) for k in range(15)], rtol=0, atol=1e-12)
    assert {(m.header.frame_id, m.child_frame_id) for _, m in states} == {("odom", "base_link")}
    counts = ingest.ingest.counts
    assert (counts.received, counts.accepted, counts.published) == (17, 15, 15)
    assert counts.dropped[DropReason.NON_FINITE] == 1 and counts.dropped[DropReason.OUT_OF_ORDER] == 1
    assert sum(counts.dropped.values()) == 2 and not resets
    ros.spin_until(lambda: any(e.values["received"] == "17" for e in diagnostics_of(diags, INGEST)),
                   what="the diagnostics after the last sample")
    last = diagnostics_of(diags, INGEST)[-1]
    assert last.level == "WARN" and last.message == "2 samples dropped"
    assert {k: last.values[k] for k in ("dropped", "dropped_non_finite", "dropped_out_of_order", "published",
                                        "resets")} == {"dropped": "2", "dropped_non_finite": "1",
                                                       "dropped_out_of_order": "1", "published": "15", "resets": "0"}

    # a 5 m pose step: a localisation jump, held until confirm = 3 samples agree; then the reset, and
    # the new segment from the first jumped sample
    jumped = [line_state(k, x0=8.0) for k in range(15, 18)]
    for k, state in zip(range(15, 17), jumped):
        feed(k, state)
    ros.spin_for(0.1)
    assert not resets and len(states) == 15 and ingest.ingest.pending == 2
    feed(17, jumped[2])
    ros.spin_until(lambda: resets and len(states) == 18, what="the reset and the jumped states")
    assert [m.data for _, m in resets] == ["localisation_jump"]
    assert ingest.ingest.counts.resets[ResetReason.LOCALISATION_JUMP] == 1
    np.testing.assert_allclose([cv.odometry_to_sample(m).state for _, m in states[15:]], jumped, atol=1e-12)


# --------------------------------------------------------------------------- history_buffer



def test_odom_ingest_judges_the_localisers_rate_and_reports_when_it_stops(ros):
    """10 Hz odometry against health.min_rate = 20 Hz is a WARN once a whole window (1 s) has passed;
    with no sample for a window the node's timer reports an ERROR (no sample comes to bring it)."""
    ingest = ros.node(OdomIngestNode, parameter_overrides=[
        Parameter("use_sim_time", value=True), Parameter("diagnostics_period", value=0.05),
        Parameter("max_gap", value=1.0), Parameter("health.min_rate", value=20.0)])
    helper = ros.node("helper")
    odom_pub = helper.create_publisher(Odometry, "/odom", qos_profile_sensor_data)
    clock_pub = helper.create_publisher(Clock, "/clock", 10)
    diags = collect(helper, DiagnosticArray, "/diagnostics")
    ros.wait_matched(odom_pub, subscription(ingest, "/odom"), clock_pub, diags.sub)
    for k in range(0, 16, 5):  # grid steps 0, 5, 10, 15: 0.1 s apart, 0 .. 1.5 s
        set_sim_time(ros, clock_pub, T0_NS + k * DT_NS, [ingest])
        received = ingest.ingest.counts.received
        odom_pub.publish(cv.state_to_odometry(ns_time(T0_NS + k * DT_NS), line_state(k)))
        ros.spin_until(lambda: ingest.ingest.counts.received == received + 1, what=f"/odom sample {k}")
    ros.spin_until(lambda: any(e.values["received"] == "4" for e in diagnostics_of(diags, INGEST)),
                   what="the diagnostics after the last sample")
    assert ingest.ingest.counts.accepted == 4
    # Only 0.3 s since the first sample: the rate is not judged yet.
    last = diagnostics_of(diags, INGEST)[-1]
    assert last.level == "OK" and last.values["rate_hz"] == "nan", last
    for k in range(20, 61, 5):  # on to 1.2 s
        set_sim_time(ros, clock_pub, T0_NS + k * DT_NS, [ingest])
        received = ingest.ingest.counts.received
        odom_pub.publish(cv.state_to_odometry(ns_time(T0_NS + k * DT_NS), line_state(k)))
        ros.spin_until(lambda: ingest.ingest.counts.received == received + 1, what=f"/odom sample {k}")
    ros.spin_until(lambda: diagnostics_of(diags, INGEST)[-1].values["received"] == "13",
                   what="the diagnostics after the last sample")
    last = diagnostics_of(diags, INGEST)[-1]
    # (0.2, 1.2] s holds the samples at 0.3 ... 1.2 s: 10 of them in 1 s, 10 Hz.
    assert last.level == "WARN" and last.values["rate_hz"] == "10.0", last
    assert last.message == "odometry at 10.0 Hz (min_rate 20); 0 samples dropped"
    # The localiser stops; the clock goes on to 1.2 + 1.1 s.
    before = len(diagnostics_of(diags, INGEST))
    for k in range(65, 116, 5):
        set_sim_time(ros, clock_pub, T0_NS + k * DT_NS, [ingest])
    ros.spin_until(lambda: diagnostics_of(diags, INGEST)[-1].level == "ERROR",
                   what="the ERROR of a stopped localiser")
    last = diagnostics_of(diags, INGEST)[-1]
    assert len(diagnostics_of(diags, INGEST)) > before
    assert last.message == "no odometry for over 1 s; 0 samples dropped" and last.values["rate_hz"] == "0.0"


def test_history_buffer_grows_holds_commands_becomes_valid_and_clears_on_reset(ros):
    buffer = ros.node(HistoryBufferNode, parameter_overrides=[Parameter("steps", value=5)])
    helper = ros.node("helper")
    state_pub = helper.create_publisher(Odometry, "/optcar/state", STACK_QOS)
    cmd_pub = helper.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
    reset_pub = helper.create_publisher(String, "/optcar/reset", STACK_QOS)
    histories = collect(helper, Float32MultiArray, "/optcar/history")
    valid = collect(helper, Bool, "/optcar/history_valid")
    ros.wait_matched(state_pub, cmd_pub, reset_pub, histories.sub, valid.sub, subscription(buffer, "/optcar/state"),
                     subscription(buffer, "/optcar/cmd"), subscription(buffer, "/optcar/reset"))

    def state(k):
        ros_stamp = ns_time(T0_NS + k * DT_NS)
        n = len(histories)
        state_pub.publish(cv.state_to_odometry(ros_stamp, line_state(k)))
        ros.spin_until(lambda: len(histories) == n + 1 and len(valid) == n + 1, what=f"the history after state {k}")
        return histories[-1][1], valid[-1][1].data

    def command(k, action):
        n = buffer.assembler.counts["commands"]
        cmd_pub.publish(cv.command_to_message(ns_time(T0_NS + k * DT_NS), action))
        ros.spin_until(lambda: buffer.assembler.counts["commands"] == n + 1, what=f"command {k}")

    action = {k: np.array([1.0 + k, 0.01 * k]) for k in range(8) if k != 3}  # none planned from state 3
    for k in range(8):
        msg, ok = state(k)
        stamp, packed = cv.message_to_history(msg)
        n = min(k, 5)
        assert stamp == (T0_NS + k * DT_NS) / NS and packed.shape == (n + 1, 15)
        rows = range(k - n, k)
        np.testing.assert_allclose(packed[:n, :13], np.reshape([line_state(j) for j in rows], (n, 13)),
                                   atol=1e-5)  # float32
        np.testing.assert_allclose(packed[n, :13], line_state(k), atol=1e-5)
        assert np.all(packed[n, 13:] == 0.0)
        # zero-order hold: state 3 holds command 2
        held = [action.get(j, action.get(j - 1)) for j in rows]
        np.testing.assert_allclose(packed[:n, 13:].reshape(-1, 2), np.reshape(held, (-1, 2)), rtol=1e-6)
        assert ok == (k >= 5)
        if k in action:
            command(k, action[k])

    reset_pub.publish(String(data="localisation_jump"))
    ros.spin_until(lambda: buffer.resets == 1, what="the reset")
    msg, ok = state(8)
    _, packed = cv.message_to_history(msg)
    assert packed.shape == (1, 15) and not ok
    msg, ok = state(9)  # the pending commands were cleared with the history: state 8 holds neutral
    _, packed = cv.message_to_history(msg)
    assert packed.shape == (2, 15) and np.all(packed[0, 13:] == 0.0) and not ok


@pytest.mark.parametrize("topic", ["/optcar/cmd", "/optcar/cmd_applied"])
def test_history_buffer_takes_a_waiting_command_before_a_waiting_state(ros, topic):
    """Command k (planned from state k) and state k + 1 both queued before the buffer's executor runs (a
    busy CPU): state k must enter the history with command k. Taken the other way round, it held
    command k - 1 instead (zero-order hold), and a lockstep run's TTE varied from run to run. The same
    holds for the commands that pwm_output acted on (``command_topic``, what the car and the
    simulation record)."""
    buffer = ros.node(HistoryBufferNode, parameter_overrides=[Parameter("steps", value=5),
                                                              Parameter("command_topic", value=topic)])
    helper = ros.node("helper")
    state_pub = helper.create_publisher(Odometry, "/optcar/state", STACK_QOS)
    cmd_pub = helper.create_publisher(JointState, topic, STACK_QOS)
    histories = collect(helper, Float32MultiArray, "/optcar/history")
    ros.wait_matched(state_pub, cmd_pub, histories.sub, subscription(buffer, "/optcar/state"),
                     subscription(buffer, topic))
    state_pub.publish(cv.state_to_odometry(ns_time(T0_NS), line_state(0)))
    ros.spin_until(lambda: len(histories) == 1, what="the history after state 0")
    for k in range(4):
        action = (1.0 + k, 0.01 * (k + 1))
        state_pub.publish(cv.state_to_odometry(ns_time(T0_NS + (k + 1) * DT_NS), line_state(k + 1)))
        cmd_pub.publish(cv.command_to_message(ns_time(T0_NS + k * DT_NS), action))  # published later, same wait
        time.sleep(0.1)  # both are in the buffer's queues before it spins
        ros.spin_until(lambda: len(histories) == k + 2, what=f"the history after state {k + 1}")
        _, packed = cv.message_to_history(histories[-1][1])
        # rows 0..k are states 0..k, each with the command planned from it
        np.testing.assert_allclose(packed[k, 13:], action, rtol=1e-6, err_msg=f"state {k} held the wrong command")


def test_a_localisation_jump_through_odom_ingest_clears_the_history(ros):
    ingest = ros.node(OdomIngestNode, parameter_overrides=[Parameter("max_age", value=0.0)])
    buffer = ros.node(HistoryBufferNode, parameter_overrides=[Parameter("steps", value=5)])
    helper = ros.node("helper")
    odom_pub = helper.create_publisher(Odometry, "/odom", qos_profile_sensor_data)
    histories = collect(helper, Float32MultiArray, "/optcar/history")
    ros.wait_matched(odom_pub, subscription(ingest, "/odom"), histories.sub, publisher(ingest, "/optcar/state"),
                     publisher(ingest, "/optcar/reset"), subscription(buffer, "/optcar/reset"))

    def feed(k, state, *, held=False):
        n, received = len(histories), ingest.ingest.counts.received
        odom_pub.publish(cv.state_to_odometry(ns_time(T0_NS + k * DT_NS), state))
        if held:  # a discontinuity awaiting confirmation: nothing reaches the buffer
            ros.spin_until(lambda: ingest.ingest.counts.received > received, what=f"odometry {k}")
            ros.spin_for(0.05)
            assert len(histories) == n
            return
        ros.spin_until(lambda: len(histories) > n, what=f"the history after odometry {k}")
        ros.spin_for(0.02)  # let a reset published with the state arrive too

    for k in range(8):
        feed(k, line_state(k))
    _, packed = cv.message_to_history(histories[-1][1])
    assert packed.shape == (6, 15)
    for k in range(8, 12):  # the same line, 5 m further along x: confirmed by its third sample (k = 10)
        feed(k, line_state(k, x0=8.0), held=k < 10)
    ros.spin_until(lambda: cv.message_to_history(histories[-1][1])[0] == (T0_NS + 11 * DT_NS) / NS)
    assert ingest.ingest.counts.resets[ResetReason.LOCALISATION_JUMP] == 1 and buffer.resets == 1
    after = [cv.message_to_history(m)[1] for _, m in histories[8:]]
    # the reset reached the buffer before the jumped state: rows restart from it, none spans the jump
    assert [len(p) for p in after] == [1, 2, 3, 4]
    for p in after:
        np.testing.assert_allclose(p[:, 0], [line_state(k, x0=8.0)[0] for k in range(8, 8 + len(p))], atol=1e-5)


# --------------------------------------------------------------------------- mppi_controller


def packed_history(n: int, *, v=0.0):
    """``n`` rows of a car at the figure-8 start pose (A = 8.3, at rest), then the current state."""
    start = ReferencePath.figure8(amplitude=8.3).start_pose()
    s = np.zeros(13)
    s[0], s[1] = start.x, start.y
    s[3:7] = quat_from_yaw(np.array(start.yaw))
    s[7] = v
    snapshot = HistorySnapshot(np.arange(n) * 0.02, np.tile(s, (n, 1)), np.zeros((n, 2)), n * 0.02, s, False)
    return pack(snapshot)


def test_mppi_controller_neutral_until_min_history_then_drives_and_survives_a_failing_step(ros, monkeypatch):
    controller = ros.node(MppiControllerNode, parameter_overrides=[
        Parameter("trigger", value="history"), Parameter("model", value="dbm"), Parameter("sysid", value="target"),
        Parameter("mppi.samples", value=32), Parameter("mppi.horizon", value=20), Parameter("history", value=10),
        Parameter("min_history", value=3), Parameter("diagnostics_every", value=1),
        Parameter("output_timeout", value=0.0)])  # alone here: no output stage to watch
    helper = ros.node("helper")
    history_pub = helper.create_publisher(Float32MultiArray, "/optcar/history", STACK_QOS)
    cmds, diags = collect(helper, JointState, "/optcar/cmd"), collect(helper, DiagnosticArray, "/diagnostics")
    ros.wait_matched(history_pub, subscription(controller, "/optcar/history"), cmds.sub, diags.sub)

    def step(n):
        """Publish a history of ``n`` rows; return the command and the diagnostics it gave."""
        t = ns_time(T0_NS + n * DT_NS)
        c, d = len(cmds), len(diagnostics_of(diags, CONTROLLER))
        history_pub.publish(cv.history_to_message(t, packed_history(n)))
        ros.spin_until(lambda: len(cmds) == c + 1 and len(diagnostics_of(diags, CONTROLLER)) == d + 1,
                       what=f"the command for history {n}")
        msg = cmds[-1][1]
        assert stamp_ns(msg.header.stamp) == stamp_ns(t)  # stamped with the history's current stamp
        return cv.message_to_command(msg)[1], diagnostics_of(diags, CONTROLLER)[-1]

    for n in range(3):
        action, diag = step(n)
        assert np.all(action == 0.0)
        assert diag.level == "WARN" and diag.message == f"history {n}/3 steps"
    action, diag = step(3)
    assert diag.level == "OK" and action[0] > 0.0  # from rest along the figure-8: forward
    assert {"loop_p50_ms", "loop_p99_ms", "deadline_misses", "steps", "errors", "history_valid", "model"} \
        <= set(diag.values)
    assert diag.values["model"] == "dbm" and diag.values["errors"] == "0" and diag.values["steps"] == "4"
    assert diag.values["history_valid"] == "False" and float(diag.values["loop_p50_ms"]) > 0.0

    def fail(*args, **kwargs):
        raise RuntimeError("injected MPPI failure")

    monkeypatch.setattr(controller.runtime.mppi, "step", fail)
    action, diag = step(4)
    assert np.all(action == 0.0)
    assert diag.level == "ERROR" and "injected MPPI failure" in diag.message and diag.values["errors"] == "1"
    monkeypatch.undo()
    action, diag = step(10)
    assert diag.level == "OK" and action[0] > 0.0 and diag.values["history_valid"] == "True"
    assert controller.runtime.errors == 1 and controller.steps == 6


# --------------------------------------------------------------------------- pwm_output



def test_mppi_controller_reports_error_and_commands_neutral_while_the_output_heartbeat_is_gone(ros):
    """WARN before pwm_output's first heartbeat on /optcar/output, OK while it beats, ERROR (published
    from the steady timer, with no control step needed) and neutral once it stops for output_timeout,
    OK again when it is back."""
    controller = ros.node(MppiControllerNode, parameter_overrides=[
        Parameter("trigger", value="history"), Parameter("model", value="dbm"), Parameter("sysid", value="target"),
        Parameter("mppi.samples", value=32), Parameter("mppi.horizon", value=20), Parameter("history", value=10),
        Parameter("min_history", value=3), Parameter("diagnostics_every", value=1),
        Parameter("output_timeout", value=0.3)])
    helper = ros.node("helper")
    history_pub = helper.create_publisher(Float32MultiArray, "/optcar/history", STACK_QOS)
    beat_pub = helper.create_publisher(JointState, "/optcar/output", STACK_QOS)
    cmds, diags = collect(helper, JointState, "/optcar/cmd"), collect(helper, DiagnosticArray, "/diagnostics")
    ros.wait_matched(history_pub, subscription(controller, "/optcar/history"), beat_pub,
                     subscription(controller, "/optcar/output"), cmds.sub, diags.sub)

    def step(n=5):
        c, d = len(cmds), len(diagnostics_of(diags, CONTROLLER))
        history_pub.publish(cv.history_to_message(ns_time(T0_NS + n * DT_NS), packed_history(n)))
        ros.spin_until(lambda: len(cmds) == c + 1 and len(diagnostics_of(diags, CONTROLLER)) > d,
                       what="a command and its diagnostics")
        return cv.message_to_command(cmds[-1][1])[1], diagnostics_of(diags, CONTROLLER)[-1]

    last_beat = [0.0]

    def beat_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            beat_pub.publish(cv.pulses_to_message(0.0, 1500.0, 1500.0))
            last_beat[0] = time.monotonic()
            ros.spin_for(0.05)

    action, diag = step()
    assert diag.level == "WARN" and "no output stage yet" in diag.message and action[0] > 0.0  # it still plans
    beat_for(0.3)
    action, diag = step()
    assert diag.level == "OK" and action[0] > 0.0 and diag.values["output"] == "alive"
    ros.spin_until(lambda: diagnostics_of(diags, CONTROLLER)[-1].level == "ERROR", timeout=3.0,
                   what="the ERROR without a control step")
    took = time.monotonic() - last_beat[0]
    error = diagnostics_of(diags, CONTROLLER)[-1]
    assert 0.29 <= took < 1.0 and "output stage gone" in error.message and error.values["output_losses"] == "1"
    action, diag = step()
    assert np.all(action == 0.0) and diag.level == "ERROR"
    beat_for(0.2)
    action, diag = step()
    assert diag.level == "OK" and action[0] > 0.0

def test_pwm_output_clamps_to_the_calibrated_range_and_goes_neutral_when_commands_stop(ros):
    pwm = ros.node(PwmOutputNode, parameter_overrides=[*SIM_ENGAGED,
        Parameter("watchdog_timeout", value=0.1),
        Parameter("actuation.servo.pulses.min_us", value=1100.0),
        Parameter("actuation.servo.pulses.max_us", value=1900.0)])
    helper = ros.node("helper")
    cmd_pub = helper.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
    state_pub = helper.create_publisher(Odometry, "/optcar/state", STACK_QOS)
    pulses = collect(helper, JointState, "/optcar/pwm")
    ros.wait_matched(cmd_pub, state_pub, pulses.sub, subscription(pwm, "/optcar/cmd"),
                     subscription(pwm, "/optcar/state"))

    def run(seconds, *, command):
        """Publish a state (and the command) every 20 ms of wall time for ``seconds``; the last send time."""
        k, start, last = 0, time.monotonic(), None
        while time.monotonic() < start + seconds:
            stamp = ns_time(T0_NS + k * DT_NS)
            state_pub.publish(cv.state_to_odometry(stamp, line_state(0, v=0.0)))
            if command is not None:
                cmd_pub.publish(cv.command_to_message(stamp, command))
                last = (time.monotonic(), stamp)
            k += 1
            ros.spin_for(start + k * 0.02 - time.monotonic())
        return last

    sent_at, last_stamp = run(0.8, command=(100.0, 1.0))  # 100 m/s and 1 rad: far beyond the maps
    driving = [m for _, m in pulses]
    esc = np.array([m.position[0] for m in driving])
    servo = np.array([m.position[1] for m in driving])
    assert len(driving) >= 20 and pwm.commands >= 30
    assert np.all((esc >= 1000.0) & (esc <= 2000.0)) and np.all((servo >= 1100.0) & (servo <= 1900.0))
    # slew 4000 us/s = 80 us per 20 ms step: full throttle after 7 steps, then held at max_us
    assert esc.max() == 2000.0 and esc[-1] == 2000.0 and servo[-1] == 1900.0
    n = len(pulses)
    run(0.3, command=None)  # states keep coming, commands stop
    neutral = [(t, m) for t, m in pulses[n:] if tuple(m.position) == (1500.0, 1500.0)]
    assert neutral, [tuple(m.position) for _, m in pulses[n:]]
    first_t, first = neutral[0]
    assert first_t - sent_at <= 0.15, f"neutral {first_t - sent_at:.3f} s after the last command"
    assert all(tuple(m.position) == (1500.0, 1500.0) for t, m in pulses[n:] if t >= first_t)
    assert stamp_ns(first.header.stamp) == stamp_ns(last_stamp)  # not the next step's: lockstep-safe
    assert pwm.watchdog_trips == 1 and pwm.holding_neutral


def test_pwm_output_takes_a_waiting_state_before_a_waiting_command(ros):
    """A state and the command planned from it, both queued before pwm_output's executor runs (a busy CPU):
    the command's PD step must see that state's speed, not the one before it. With the command taken first,
    a lockstep run's PD loop saw a state one step old now and then, and its TTE grew 30-fold under load."""
    pwm = ros.node(PwmOutputNode, parameter_overrides=[*SIM_ENGAGED, Parameter("watchdog_timeout", value=5.0)])
    helper = ros.node("helper")
    cmd_pub = helper.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
    state_pub = helper.create_publisher(Odometry, "/optcar/state", STACK_QOS)
    ros.wait_matched(cmd_pub, state_pub, subscription(pwm, "/optcar/cmd"), subscription(pwm, "/optcar/state"))
    seen = []
    on_command = pwm.on_command
    pwm.on_command = lambda msg: (seen.append(pwm.v_measured), on_command(msg))
    subscription(pwm, "/optcar/cmd").callback = pwm.on_command
    for k, v in enumerate((1.0, 2.5, 3.5)):
        stamp = ns_time(T0_NS + k * DT_NS)
        state_pub.publish(cv.state_to_odometry(stamp, line_state(k, v=v)))
        cmd_pub.publish(cv.command_to_message(stamp, (v, 0.0)))
        time.sleep(0.1)  # both are in pwm_output's queues before it spins
        ros.spin_until(lambda: len(seen) == k + 1, what=f"command {k}")
        assert seen[-1] == v, f"command {k} ran its PD step with the speed {seen[-1]} (its state's is {v})"


# --------------------------------------------------------------------------- mock_vehicle


def test_mock_vehicle_starts_when_connected_and_steps_once_per_current_pulses(ros):
    mock = ros.node(MockVehicleNode, parameter_overrides=[
        Parameter("seconds", value=0.1), Parameter("start_delay", value=0.0),
        Parameter("lockstep_timeout", value=60.0)])
    helper = ros.node("helper")
    odom, clock = collect(helper, Odometry, "/odom"), collect(helper, Clock, "/clock")
    ros.wait_matched(odom.sub, clock.sub, publisher(mock, "/odom"))
    ros.spin_for(0.3)  # /odom is subscribed, but no /optcar/pwm publisher yet: it waits
    assert not mock.started and not odom and not clock
    pwm_pub = helper.create_publisher(JointState, "/optcar/pwm", STACK_QOS)
    ros.wait_matched(pwm_pub, subscription(mock, "/optcar/pwm"))
    ros.spin_until(lambda: odom and clock, what="the t = 0 odometry and clock")
    assert mock.started and mock.steps == 0 and stamp_ns(clock[-1][1].clock) == 0
    start = ReferencePath.figure8(amplitude=8.3).start_pose()
    s0 = cv.odometry_to_sample(odom[-1][1])
    assert s0.stamp == 0.0 and (s0.frame_id, s0.child_frame_id) == ("odom", "base_link")
    np.testing.assert_allclose([s0.state[0], s0.state[1], yaw_from_quat(s0.state[3:7])], list(start), atol=1e-9)

    def pulse(stamp_s, esc=1650.0, servo=1550.0):
        pwm_pub.publish(cv.pulses_to_message(stamp_s, esc, servo))

    for k in range(3):
        pulse(0.02 * k)  # stamped at the current step
        ros.spin_until(lambda: mock.steps == k + 1 and len(odom) == k + 2 and len(clock) == k + 2,
                       what=f"step {k + 1}")
        assert stamp_ns(clock[-1][1].clock) == (k + 1) * DT_NS and stamp_ns(odom[-1][1].header.stamp) == (k + 1) * DT_NS
    pulse(0.02, esc=1500.0, servo=1500.0)  # an old stamp (now t = 0.06): held, but time does not move
    ros.spin_for(0.3)
    assert mock.steps == 3 and len(clock) == 4 and mock.vehicle.time == pytest.approx(0.06)
    assert tuple(mock.vehicle.pulses) == (1500.0, 1500.0)
    pulse(1.5, esc=2000.0, servo=2000.0)  # after the current step: another run's stack; refused, not held
    ros.spin_for(0.3)
    assert mock.steps == 3 and mock.foreign == 1 and tuple(mock.vehicle.pulses) == (1500.0, 1500.0)
    for k in range(3, 5):
        pulse(0.02 * k)
        ros.spin_until(lambda: mock.steps == k + 1 and len(odom) == k + 2, what=f"step {k + 1}")
    assert mock.finished and mock.timeouts == 0 and mock.vehicle.time == pytest.approx(0.1)
    # the odometry is the plant's trajectory (no noise): the car moved under the forward pulses
    truth = [s for _, s in mock.vehicle.trajectory]
    np.testing.assert_allclose([cv.odometry_to_sample(m).state for _, m in odom], truth, atol=1e-12)
    assert truth[-1][7] > 0.0
    pulse(0.1)  # the run is over: nothing advances
    ros.spin_for(0.2)
    assert mock.steps == 5 and len(odom) == 6
