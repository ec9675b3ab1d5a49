"""Engaged or not, in-process over loopback DDS: pwm_output starts disengaged (neutral pulses), engages
only through ``~/engage`` with its deadman held, disengages on a lost deadman, a silent heartbeat, stale
odometry or a controller ERROR and stays so; teleop wins the mux while its commands are fresh; a new
pwm_output (a restart) comes up disengaged; the teleop node maps /joy to rate-limited commands."""

from __future__ import annotations

import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from ros_graph import DT_NS, NS, collect, diagnostics_of, ns_time, subscription
from sensor_msgs.msg import JointState, Joy
from std_msgs.msg import Bool
from std_srvs.srv import SetBool

from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS, status_name
from optcar_ros.params import ParameterError
from optcar_ros.pwm_output import APPLIED_TOPIC, LATCHED_QOS, TELEOP_TOPIC, PwmOutputNode
from optcar_ros.teleop import TeleopNode

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

T0_NS = 100 * NS
NEUTRAL = (1500.0, 1500.0)


def still_state(stamp):
    import numpy as np

    s = np.zeros(13)
    s[6] = 1.0
    return cv.state_to_odometry(stamp, s)


class Bench:
    """pwm_output and a helper that plays the rest of the car: states, commands, joy, diagnostics."""

    def __init__(self, ros, params, *, name="helper"):
        self.ros = ros
        self.pwm = ros.node(PwmOutputNode, parameter_overrides=[Parameter("watchdog_timeout", value=0.3),
                                                                Parameter("failsafe", value=False), *params])
        h = self.helper = ros.node(name)
        self.state_pub = h.create_publisher(Odometry, "/optcar/state", STACK_QOS)
        self.cmd_pub = h.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
        self.teleop_pub = h.create_publisher(JointState, TELEOP_TOPIC, STACK_QOS)
        self.joy_pub = h.create_publisher(Joy, "/joy", STACK_QOS)
        self.beat_pub = h.create_publisher(Bool, "/optcar/heartbeat", STACK_QOS)
        self.diag_pub = h.create_publisher(DiagnosticArray, "/diagnostics", STACK_QOS)
        self.pulses = collect(h, JointState, "/optcar/pwm")
        self.applied = collect(h, JointState, APPLIED_TOPIC)
        self.engaged = collect(h, Bool, "/pwm_output/engaged", LATCHED_QOS)
        self.client = h.create_client(SetBool, "/pwm_output/engage")
        ros.wait_matched(self.state_pub, self.cmd_pub, self.teleop_pub, self.pulses.sub, self.applied.sub,
                         subscription(self.pwm, "/optcar/state"), subscription(self.pwm, "/optcar/cmd"))
        ros.spin_until(lambda: self.client.service_is_ready(), what="the ~/engage service")
        self.k = 0

    def run(self, seconds, *, command=(1.0, 0.2), teleop=None, joy=None, beat=None, state=True):
        """Every 20 ms of wall time for ``seconds``: a state, the command, and what else is given."""
        start, k0 = time.monotonic(), self.k
        while time.monotonic() < start + seconds:
            stamp = ns_time(T0_NS + self.k * DT_NS)
            if state:
                self.state_pub.publish(still_state(stamp))
            if command is not None:
                self.cmd_pub.publish(cv.command_to_message(stamp, command))
            if teleop is not None:
                self.teleop_pub.publish(cv.command_to_message(stamp, teleop))
            if joy is not None:
                self.joy_pub.publish(Joy(axes=[0.0] * 4, buttons=[int(joy == i) for i in range(8)]))
            if beat is not None:
                self.beat_pub.publish(Bool(data=beat))
            self.k += 1
            self.ros.spin_for(start + (self.k - k0) * 0.02 - time.monotonic())

    def engage(self, data=True):
        future = self.client.call_async(SetBool.Request(data=data))
        self.ros.spin_until(future.done, what="the ~/engage answer")
        return future.result()

    def since(self, n):
        return [tuple(m.position) for _, m in self.pulses[n:]]

    def applied_since(self, n):
        """The commands pwm_output acted on, (v_cmd, steer), from the n-th."""
        return [tuple(cv.message_to_command(m)[1]) for _, m in self.applied[n:]]


def test_starts_disengaged_engages_with_the_deadman_and_a_release_latches_disengaged(ros):
    b = Bench(ros, [Parameter("engage.deadman_button", value=4), Parameter("engage.deadman_timeout", value=0.2)])
    diags = collect(b.helper, DiagnosticArray, "/diagnostics")
    b.run(0.4)  # fresh states and commands, no engage: neutral on every command
    assert b.pulses and set(b.since(0)) == {NEUTRAL}
    # disengaged since start-up is no fault: OK, so that a health check of the output stage stays green
    # (the 1 Hz engage status; the watchdog's WARN before the first state is another status)
    ros.spin_until(lambda: any(e.message == "disengaged: not engaged since start-up"
                               for e in diagnostics_of(diags, status_name("pwm_output"))), timeout=3.0,
                   what="pwm_output's engage status")
    first = [e for e in diagnostics_of(diags, status_name("pwm_output")) if e.message.startswith("disengaged")][0]
    assert (first.level, first.values["engaged"], first.values["engage_reason"]) == \
        ("OK", "False", "not engaged since start-up")
    ros.spin_until(lambda: b.engaged, what="the latched state")
    assert b.engaged[-1][1].data is False
    r = b.engage()
    assert not r.success and r.message == "not engaged: no deadman (joy) message yet"
    b.run(0.1, joy=3)  # another button: not held
    assert b.engage().message == "not engaged: deadman (joy) not held"
    b.run(0.1, joy=4)
    r = b.engage()
    assert r.success and r.message == "engaged"
    n = len(b.pulses)
    b.run(0.3, joy=4)
    # v_cmd 1 m/s: effort 1 / 8 = 0.125, 1500 + 0.125 * 500 = 1562.5 us (after the 80 us/step slew)
    assert b.since(n)[-1][0] == pytest.approx(1562.5) and b.since(n)[-1][1] > 1500.0
    assert b.engaged[-1][1].data is True
    released = time.monotonic()
    n = len(b.pulses)
    b.run(0.3, joy=3)  # the deadman released
    t_neutral = next(t for t, m in b.pulses[n:] if tuple(m.position) == NEUTRAL)
    assert t_neutral - released < 0.1  # within a tick or two of the first released message
    assert b.engaged[-1][1].data is False and b.pwm.gate.state.reason == "disengaged: deadman (joy) not held"
    n = len(b.pulses)
    b.run(0.3, joy=4)  # held again: stays disengaged until engaged again
    assert set(b.since(n)) == {NEUTRAL}
    assert b.engage().success
    n = len(b.pulses)
    b.run(0.2, joy=4)
    assert b.since(n)[-1][0] > 1500.0


def test_a_silent_heartbeat_disengages_within_the_deadman_timeout(ros):
    b = Bench(ros, [Parameter("engage.deadman", value="heartbeat"), Parameter("engage.deadman_timeout", value=0.15)])
    diags = collect(b.helper, DiagnosticArray, "/diagnostics")
    b.run(0.1, beat=True)
    assert b.engage().success
    b.run(0.2, beat=True)
    stopped = time.monotonic()
    n = len(b.pulses)
    b.run(0.4)  # states and commands go on, the heartbeat stops
    t_neutral = next(t for t, m in b.pulses[n:] if tuple(m.position) == NEUTRAL)
    assert t_neutral - stopped <= 0.15 + 0.1, f"neutral {t_neutral - stopped:.3f} s after the last heartbeat"
    assert "deadman (heartbeat) silent for" in b.pwm.gate.state.reason
    ros.spin_until(lambda: any(e.values.get("engaged") == "False" and e.level == "WARN"
                               for e in diagnostics_of(diags, status_name("pwm_output"))), what="the diagnostics")


def test_stale_odometry_and_a_controller_error_disengage_and_stay_so(ros):
    b = Bench(ros, [Parameter("engage.deadman", value="none")])
    b.run(0.1)
    assert b.engage().success
    b.run(0.5, state=False)  # odometry stops for longer than watchdog_timeout (0.3 s)
    assert not b.pwm.gate.engaged and b.pwm.gate.state.reason == "disengaged: odometry (/optcar/state) stale"
    n = len(b.pulses)
    b.run(0.3)  # odometry is back: still disengaged
    assert set(b.since(n)) == {NEUTRAL}
    assert b.engage().success
    b.run(0.1)
    b.diag_pub.publish(cv.diagnostics_to_message(ns_time(0), status_name("mppi_controller"), "ERROR", "model failed",
                                                 {}))
    ros.spin_until(lambda: not b.pwm.gate.engaged, what="the disengage on the controller's ERROR")
    assert b.pwm.gate.state.reason == "disengaged: the controller reports ERROR"
    assert b.engage().message == "not engaged: the controller reports ERROR"
    b.diag_pub.publish(cv.diagnostics_to_message(ns_time(0), status_name("mppi_controller"), "OK", "ok", {}))
    ros.spin_until(lambda: b.pwm.controller_level == "OK", what="the controller's OK")
    assert b.engage().success


def test_teleop_wins_the_mux_while_fresh_and_autonomy_returns_after_the_timeout(ros):
    b = Bench(ros, [Parameter("engage.deadman", value="none"), Parameter("mux.teleop_timeout", value=0.1)])
    b.run(0.1)
    # Disengaged: neutral pulses, and (0, 0) as the command acted on, whatever autonomy asked for.
    b.ros.spin_until(lambda: len(b.applied) > 0, what="the applied commands")
    assert set(b.applied_since(0)) == {(0.0, 0.0)}
    assert b.engage().success
    m = len(b.applied)
    b.run(0.3, command=(1.0, 0.2))
    assert b.since(0)[-1][1] > 1500.0  # autonomy steers left: servo above neutral
    assert b.applied_since(m)[-1] == pytest.approx((1.0, 0.2))
    n, m = len(b.pulses), len(b.applied)
    b.run(0.4, command=(1.0, 0.2), teleop=(0.5, -0.2))
    # teleop steers right: -0.2 / 0.41 of the default 500 us half-range below neutral = 1256.1 us once
    # slewed (6000 us/s: 120 us per 20 ms step)
    assert b.since(n)[-1][1] == pytest.approx(1500.0 - 0.2 / 0.41 * 500.0)
    assert b.pwm.refused["autonomy"] > 10 and b.pwm.mux.active == "teleop"
    # What the history records is teleop's command, not autonomy's refused one.
    assert b.applied_since(m)[-1] == pytest.approx((0.5, -0.2)) and (1.0, 0.2) not in b.applied_since(m)[3:]
    n = len(b.pulses)
    b.run(0.4, command=(1.0, 0.2))  # teleop released: autonomy again after 0.1 s
    assert b.since(n)[-1][1] == pytest.approx(1500.0 + 0.2 / 0.41 * 500.0)
    assert b.pwm.mux.active == "autonomy" and b.pwm.mux.switches == 2


def test_teleop_alone_drives_without_any_autonomy_command(ros):
    b = Bench(ros, [Parameter("engage.deadman", value="none")])
    b.run(0.1, command=None, teleop=(1.0, 0.0))
    assert b.engage().success
    n = len(b.pulses)
    b.run(0.3, command=None, teleop=(1.0, 0.0))
    assert b.since(n)[-1][0] == pytest.approx(1562.5)


def test_a_restarted_pwm_output_comes_up_disengaged(ros):
    b = Bench(ros, [Parameter("engage.deadman", value="none")])
    b.run(0.1)
    assert b.engage().success
    b.run(0.3)
    assert max(esc for esc, _ in b.since(0)) > 1500.0
    ros.executor.remove_node(b.pwm)
    ros.nodes.remove(b.pwm)
    b.pwm.destroy_node()  # the process is gone; its supervisor starts a new one
    again = Bench(ros, [Parameter("engage.deadman", value="none")], name="helper2")
    again.run(0.4)
    assert again.pulses and set(again.since(0)) == {NEUTRAL}
    ros.spin_until(lambda: again.engaged, what="the new latched state")
    assert [m.data for _, m in again.engaged] == [False]
    assert again.engage().success
    n = len(again.pulses)
    again.run(0.3)
    assert max(esc for esc, _ in again.since(n)) > 1500.0


@pytest.mark.parametrize("param, value, match", [
    ("engage.auto", True, "parameter 'engage.auto' true is for the simulation only \\(backend 'topic'\\), "
                          "got backend 'sysfs'"),
    ("engage.deadman", "none", "parameter 'engage.deadman' 'none' is for the simulation only"),
])
def test_the_simulations_engage_settings_are_refused_on_hardware(ros, param, value, match):
    with pytest.raises(ParameterError, match=match):
        ros.node(PwmOutputNode, parameter_overrides=[Parameter("backend", value="sysfs"),
                                                     Parameter(param, value=value)])


def test_teleop_node_publishes_rate_limited_commands_only_while_its_deadman_is_held(ros):
    teleop = ros.node(TeleopNode, parameter_overrides=[
        Parameter("deadman_button", value=5), Parameter("speed_max", value=2.0), Parameter("speed_slew", value=1.0),
        Parameter("deadzone", value=0.0), Parameter("rate_hz", value=50.0)])
    helper = ros.node("helper")
    joy_pub = helper.create_publisher(Joy, "/joy", STACK_QOS)
    got = collect(helper, JointState, TELEOP_TOPIC)
    ros.wait_matched(joy_pub, got.sub, subscription(teleop, "/joy"))

    def joy(seconds, held):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            joy_pub.publish(Joy(axes=[0.0, 1.0, 0.0, 0.0], buttons=[0, 0, 0, 0, 0, int(held)]))
            ros.spin_for(0.02)

    joy(0.3, held=False)
    assert got == []
    joy(0.5, held=True)
    v = [cv.message_to_command(m)[1][0] for _, m in got]
    # slew 1 m/s per s: at most 1.0 * dt per tick, so about 0.5 m/s after 0.5 s, far from the 2 m/s target
    assert len(v) >= 10 and all(b >= a for a, b in zip(v, v[1:]))
    assert 0.2 < v[-1] < 0.8 and all(b - a <= 1.0 * 0.02 * 5 + 1e-9 for a, b in zip(v, v[1:]))
    n = len(got)
    joy(0.3, held=False)
    ros.spin_for(0.05)
    assert len(got) <= n + 1  # at most one already under way when released
