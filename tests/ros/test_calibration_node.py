"""pwm_output in ``mode: calibrate`` in-process over loopback DDS: against the lockstep mock_vehicle node
(sim time), and with odometry that stops mid-plan."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from ros_graph import DT_NS, NS, collect, diagnostics_of, ns_time, publisher, subscription
from sensor_msgs.msg import JointState

from optcar_core.config import record_from_mapping
from optcar_core.control.pwm import ActuationConfig
from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS, status_name
from optcar_ros.mock_vehicle import MockVehicleNode
from optcar_ros.pwm_output import PwmOutputNode

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosidl's parser

def rolling_state(v: float) -> np.ndarray:
    """A car at the origin heading +x at ``v`` m/s."""
    s = np.zeros(13)
    s[6], s[7] = 1.0, v
    return s


VEHICLE_YAML = Path(__file__).resolve().parents[2] / "optcar_ros" / "config" / "vehicle.yaml"
SERVO_RANGE = [Parameter(f"actuation.servo.pulses.{k}", value=v) for k, v in (("min_us", 1100.0), ("max_us", 1900.0))]
# the car the mock inverts the pulses with: v_full 15 % above the assumed 8 m/s, steer_max 15 % below
# 0.41 rad, the servo's straight ahead 30 us above the assumed 1500 us
TRUE_CAR = [Parameter("actuation.esc.v_full", value=9.2), Parameter("actuation.servo.steer_max", value=0.35),
            Parameter("actuation.servo.pulses.neutral_us", value=1530.0), *SERVO_RANGE]


def calibrate(output, **calibration):
    return [Parameter("mode", value="calibrate"), Parameter("backend", value="topic"),
            Parameter("engage.auto", value=True), Parameter("engage.deadman", value="none"),
            Parameter("calibration.output", value=str(output)), *SERVO_RANGE,
            *[Parameter(f"calibration.{k}", value=v) for k, v in calibration.items()]]


@pytest.mark.slow
def test_calibrate_mode_against_the_lockstep_mock_vehicle_recovers_the_maps(ros, tmp_path):
    out = tmp_path / "calibration"
    # a short plan: 5 levels of 0.5 s settle + 4 s hold, and a last settle: 5 * 4.5 + 0.5 = 23 s of sim time
    pwm = ros.node(PwmOutputNode, parameter_overrides=[
        *calibrate(out, esc_levels=[0.2, 0.4], servo_levels=[-1.0, 0.0, 1.0], hold_s=4.0, settle_s=0.5),
        Parameter("use_sim_time", value=True),
        Parameter("watchdog_timeout", value=1.0)])  # steady clock: a loaded CI machine must not abort it
    plan_s = pwm.calibration.duration
    assert plan_s == pytest.approx(23.0) and [h.kind for h in pwm.calibration.plan[1::2]] == [
        "esc", "esc", "servo", "servo", "servo"]
    mock = ros.node(MockVehicleNode, parameter_overrides=[
        Parameter("odom_topic", value="/optcar/state"),  # no odom_ingest in between: the same message
        Parameter("start_delay", value=0.0), Parameter("seconds", value=plan_s + 1.0),
        Parameter("lockstep_timeout", value=30.0), *TRUE_CAR])
    helper = ros.node("helper")
    diags = collect(helper, DiagnosticArray, "/diagnostics")
    ros.wait_matched(diags.sub, publisher(mock, "/optcar/state"), subscription(pwm, "/optcar/state"),
                     publisher(pwm, "/optcar/pwm"), subscription(mock, "/optcar/pwm"))
    started = time.monotonic()
    ros.spin_until(lambda: pwm.calibration.state == "done" and pwm.calibration_files, timeout=90.0,
                   what="the end of the calibration")
    elapsed = time.monotonic() - started
    ros.spin_until(lambda: mock.finished, timeout=30.0, what="the mock's end")  # neutral keeps it stepping

    # one set of pulses per lockstep step: the mock never waited out its timeout
    assert mock.timeouts == 0 and pwm.watchdog_trips == 0
    assert tuple(mock.vehicle.pulses) == (1500.0, 1500.0)
    # every control step's sample was recorded, from t = 0 to the end of the plan
    assert len(pwm.calibration.samples) == round(plan_s / 0.02) + 1
    files = {name: Path(p) for name, p in pwm.calibration_files.items()}
    assert sorted(files) == ["calibration.png", "calibration.yaml", "samples.csv"]
    assert all(p.parent == out and p.is_file() and p.stat().st_size > 0 for p in files.values())
    block = yaml.safe_load(files["calibration.yaml"].read_text())["/**"]["ros__parameters"]["actuation"]
    fitted = record_from_mapping(ActuationConfig, block)
    # Two ESC levels, 4 s holds: as in tests/core/stack/test_calibration.py, drag, slip and the last of the
    # settling make the fit read a few % low (~4 % here); the assumed 8 m/s is 13 % off
    assert -0.07 < fitted.esc.v_full / 9.2 - 1.0 < 0.0, fitted.esc
    # the terrain plant's spool makes the angle read ~6 % low at full lock, less in between; with three
    # levels the trim comes from the line through -1 and 0, which that curvature moves by ~2 us
    assert -0.08 < fitted.servo.steer_max / 0.35 - 1.0 < 0.0 and abs(fitted.servo.pulses.neutral_us - 1530.0) < 4.0
    assert fitted.esc.pulses == pwm.actuation.esc.pulses and fitted.esc.v_reverse == 2.0  # no reverse sweep
    done = diagnostics_of(diags, status_name("pwm_output"))
    assert any(e.message.startswith("calibrating: hold") for e in done)
    ros.spin_until(lambda: any(e.message.startswith("calibration done")
                               for e in diagnostics_of(diags, status_name("pwm_output"))), what="the final diagnostics")
    assert elapsed < 60.0

    # the file works as a second parameters file after vehicle.yaml
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(VEHICLE_YAML), "--params-file",
                                      str(files["calibration.yaml"])])
    try:
        node = PwmOutputNode(context=context, parameter_overrides=[Parameter("backend", value="topic")])
        try:
            assert node.actuation == fitted and node.mode == "drive"
            assert node.get_parameter("calibration.hold_s").value == 4.0  # vehicle.yaml's commented block
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_stale_odometry_aborts_the_calibration_to_neutral_and_keeps_the_samples(ros, tmp_path):
    out = tmp_path / "aborted"
    pwm = ros.node(PwmOutputNode, parameter_overrides=[
        *calibrate(out, esc_levels=[0.3], servo_levels=[0.0, 0.5], hold_s=5.0, settle_s=0.1),
        Parameter("watchdog_timeout", value=0.2)])
    writes, write = [], pwm._write

    def spy(stamp, p):  # when the node writes (the helper receives the abort's neutral only after the files)
        writes.append((time.monotonic(), tuple(p)))
        write(stamp, p)

    pwm._write = spy
    helper = ros.node("helper")
    state_pub = helper.create_publisher(Odometry, "/optcar/state", STACK_QOS)
    cmd_pub = helper.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
    pulses = collect(helper, JointState, "/optcar/pwm")
    diags = collect(helper, DiagnosticArray, "/diagnostics")
    ros.wait_matched(state_pub, cmd_pub, pulses.sub, diags.sub, subscription(pwm, "/optcar/state"),
                     subscription(pwm, "/optcar/cmd"))
    start, sent = time.monotonic(), 0
    while time.monotonic() < start + 0.6:  # states (and commands, ignored) every 20 ms of wall time
        stamp = ns_time(100 * NS + sent * DT_NS)
        state_pub.publish(cv.state_to_odometry(stamp, rolling_state(0.5)))
        cmd_pub.publish(cv.command_to_message(stamp, (100.0, 1.0)))
        sent += 1
        ros.spin_for(start + sent * 0.02 - time.monotonic())
    last_sent = time.monotonic()
    ros.spin_until(lambda: pwm.calibration.state == "aborted", timeout=5.0, what="the abort")
    ros.spin_until(lambda: any(e.level == "ERROR" for e in diagnostics_of(diags, status_name("pwm_output"))),
                   what="the ERROR diagnostics")
    ros.spin_for(0.3)  # the neutral re-sends

    got = [(t, tuple(m.position)) for t, m in pulses]
    assert (1650.0, 1500.0) in [p for _, p in got]  # the 0.3 effort hold (after 0.1 s of neutral) was played
    # /optcar/cmd (100 m/s, 1 rad) was ignored: the servo stays at neutral and the ESC moves only between
    # neutral and the hold, at most 4000 us/s * 0.02 s = 80 us a write (the slew limit)
    assert all(servo == 1500.0 and 1500.0 <= esc <= 1650.0 for _, (esc, servo) in got)
    steps = [abs(b[1][0] - a[1][0]) for a, b in zip(writes, writes[1:]) if b[1] != (1500.0, 1500.0)]
    assert max(steps) <= 80.0 + 1e-9
    assert pwm.commands == 0
    assert got[-1][1] == (1500.0, 1500.0) and (1650.0, 1500.0) in [p for _, p in writes]
    # watchdog 0.2 s, checked every 10 ms: neutral within ~0.21 s of the last state (0.1 s of slack)
    first_neutral = next(t for t, p in writes if p == (1500.0, 1500.0) and t > last_sent)
    assert first_neutral - last_sent <= 0.2 + 0.1, f"neutral {first_neutral - last_sent:.3f} s after the last state"
    assert all(p == (1500.0, 1500.0) for t, p in writes if t >= first_neutral) and len(writes) > sent + 1
    assert pwm.holding_neutral and pwm.exit_status == 1 and pwm.watchdog_trips == 1
    error = [e for e in diagnostics_of(diags, status_name("pwm_output")) if e.level == "ERROR"][-1]
    assert error.message == "calibration aborted: no fresh state for 0.2 s"
    assert pwm.calibration.result.warnings[0] == "aborted: no fresh state for 0.2 s"
    # the samples so far are written; no calibration.yaml from a partial run
    rows = (out / "samples.csv").read_text().splitlines()
    assert len(rows) == len(pwm.calibration.samples) + 1 and abs(len(rows) - 1 - sent) <= 1
    assert (out / "calibration.png").is_file() and not (out / "calibration.yaml").exists()


def test_the_calibrate_overlay_switches_the_mode_after_vehicle_yaml():
    """config/calibrate.yaml after vehicle.yaml turns calibration on (a later params file overrides an
    earlier one, where -p would not override vehicle.yaml's node-specific mode: drive)."""
    overlay = VEHICLE_YAML.with_name("calibrate.yaml")
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(VEHICLE_YAML), "--params-file", str(overlay)])
    try:
        node = PwmOutputNode(context=context, parameter_overrides=[Parameter("backend", value="topic")])
        try:
            assert node.mode == "calibrate"
            assert node.get_parameter("calibration.output").value == "/data/calibration"
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
