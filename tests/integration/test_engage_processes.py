"""Engaged or not, over DDS with real processes: pwm_output with the car's parameters file
(config/vehicle.yaml, the topic backend in place of sysfs) starts disengaged, engages through its
``~/engage`` service only with the joystick deadman held, disengages when the deadman is released,
and, killed with SIGKILL and started again (what a supervisor's restart does), comes up disengaged:
neutral pulses while commands and the deadman keep coming, until it is engaged again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState, Joy
from std_msgs.msg import Bool
from std_srvs.srv import SetBool

from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS
from optcar_ros.pwm_output import LATCHED_QOS

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

ROOT = Path(__file__).resolve().parents[2]
VEHICLE = ROOT / "optcar_ros" / "config" / "vehicle.yaml"
NEUTRAL = (1500.0, 1500.0)
DEADMAN = 4          # vehicle.yaml's engage.deadman_button


def start_output(logs: Path, name: str) -> subprocess.Popen:
    env = os.environ.copy()
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"]
    log = open(logs / f"{name}.log", "w")
    # the car's file, then the topic backend (no PWM hardware here) and steady-clock margins for a loaded
    # 2-core machine (the car's 0.2 s deadman timeout tripped there with the joystick messages delayed)
    overlay = logs / "overlay.yaml"
    overlay.write_text("pwm_output:\n  ros__parameters:\n    backend: topic\n    watchdog_timeout: 0.5\n"
                       "    engage: {deadman_timeout: 0.5}\n")
    return subprocess.Popen([sys.executable, "-m", "optcar_ros.pwm_output", "--ros-args", "--params-file", str(VEHICLE),
                             "--params-file", str(overlay)],
                            env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


class Car:
    """The rest of the car in one helper node: states, commands and the joystick at 50 Hz of wall time;
    the pulses and the latched engaged state as they arrive (steady clock)."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = rclpy.create_node("engage_probe", context=self.context)
        self.executor.add_node(self.node)
        n = self.node
        self.state_pub = n.create_publisher(Odometry, "/optcar/state", STACK_QOS)
        self.cmd_pub = n.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
        self.joy_pub = n.create_publisher(Joy, "/joy", STACK_QOS)
        self.pulses: list[tuple[float, tuple[float, float]]] = []
        self.engaged: list[tuple[float, bool]] = []
        n.create_subscription(JointState, "/optcar/pwm",
                              lambda m: self.pulses.append((time.monotonic(), tuple(cv.message_to_pulses(m)[1:]))),
                              STACK_QOS)
        n.create_subscription(Bool, "/pwm_output/engaged",
                              lambda m: self.engaged.append((time.monotonic(), m.data)), LATCHED_QOS)
        self.client = n.create_client(SetBool, "/pwm_output/engage")
        self.k = 0

    def drive(self, seconds: float, *, held: bool, proc: subprocess.Popen) -> None:
        start, k0 = time.monotonic(), self.k
        state = np.zeros(13)
        state[6] = 1.0
        while time.monotonic() < start + seconds:
            assert proc.poll() is None, f"pwm_output ended with status {proc.returncode}"
            stamp = cv.ns_to_time(100 * 10**9 + self.k * 20_000_000)
            self.state_pub.publish(cv.state_to_odometry(stamp, state))
            self.cmd_pub.publish(cv.command_to_message(stamp, (2.0, 0.0)))  # 2 m/s: effort 0.25, 1625 us
            self.joy_pub.publish(Joy(axes=[0.0] * 4, buttons=[int(held and i == DEADMAN) for i in range(8)]))
            self.k += 1
            deadline = start + (self.k - k0) * 0.02
            while time.monotonic() < deadline:
                self.executor.spin_once(timeout_sec=max(0.0, deadline - time.monotonic()))

    def wait_service(self, proc: subprocess.Popen, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while not self.client.service_is_ready():
            assert proc.poll() is None, f"pwm_output ended with status {proc.returncode}"
            assert time.monotonic() < deadline, "no /pwm_output/engage service"
            self.executor.spin_once(timeout_sec=0.05)

    def engage(self, data: bool = True) -> SetBool.Response:
        future = self.client.call_async(SetBool.Request(data=data))
        deadline = time.monotonic() + 10.0
        while not future.done():
            assert time.monotonic() < deadline, "no answer from ~/engage"
            self.executor.spin_once(timeout_sec=0.01)
        return future.result()

    def since(self, t: float) -> list[tuple[float, float]]:
        return [p for s, p in self.pulses if s >= t]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def test_the_car_config_starts_disengaged_and_a_restart_comes_up_disengaged(tmp_path):
    car = Car()
    first = start_output(tmp_path, "pwm_output_1")
    second = None
    try:
        car.wait_service(first)
        t0 = time.monotonic()
        car.drive(1.0, held=True, proc=first)
        assert car.since(t0) and set(car.since(t0)) == {NEUTRAL}, "pulses before any engage must be neutral"
        assert car.engaged and car.engaged[-1][1] is False

        r = car.engage()
        assert r.success, r.message
        t1 = time.monotonic()
        car.drive(1.0, held=True, proc=first)
        assert max(esc for esc, _ in car.since(t1)) == pytest.approx(1625.0)  # 1500 + 0.25 * 500 us
        assert car.engaged[-1][1] is True

        released = time.monotonic()
        car.drive(0.6, held=False, proc=first)
        after = car.pulses[[s >= released for s, _ in car.pulses].index(True):]
        t_neutral = next(s for s, p in after if p == NEUTRAL)
        # a released button disengages on its first message, not after the timeout
        assert t_neutral - released <= 0.3, f"neutral {t_neutral - released:.3f} s after the release"
        assert all(p == NEUTRAL for s, p in after if s > t_neutral)
        assert car.engaged[-1][1] is False
        held_again = time.monotonic()
        car.drive(0.5, held=True, proc=first)
        assert set(car.since(held_again)) == {NEUTRAL}, "holding the deadman again must not re-engage"

        assert car.engage().success
        car.drive(0.5, held=True, proc=first)
        assert car.pulses[-1][1][0] > 1500.0
        first.send_signal(signal.SIGKILL)  # the output process dies while engaged and driving
        first.wait(timeout=10)
        killed = time.monotonic()
        second = start_output(tmp_path, "pwm_output_2")
        # The graph still lists the dead process's endpoints (until its DDS lease ends), so the new one is
        # up once its own latched state arrives; commands and the held deadman flow meanwhile.
        deadline = killed + 90.0
        while not any(s > killed for s, _ in car.engaged):
            assert time.monotonic() < deadline, "no latched state from the restarted pwm_output"
            car.drive(0.1, held=True, proc=second)
        assert [e for s, e in car.engaged if s > killed] == [False]
        restarted = time.monotonic()
        car.drive(1.5, held=True, proc=second)
        assert car.since(restarted) and set(car.since(restarted)) == {NEUTRAL}, \
            "a restarted pwm_output must stay disengaged with commands and the deadman held"
        assert [e for s, e in car.engaged if s > killed] == [False]
        r = car.engage()
        assert r.success, r.message
        again = time.monotonic()
        car.drive(1.0, held=True, proc=second)
        assert max(esc for esc, _ in car.since(again)) == pytest.approx(1625.0)
    finally:
        for proc in (second, first):
            if proc is not None:
                stop(proc)
        car.close()
