"""A real-time gap in the car's mode, over DDS: the odometry source stalls mid-run, then resumes.

Lockstep hides this case, so here every node runs on the wall clock with the car's parameters
(optcar_ros/config/vehicle.yaml, the pulses on the topic backend) and the mock vehicle in real time,
which stamps odometry with the wall clock. SIGSTOP of the mock is a hung localiser: no odometry for
2 s, then samples stamped 2 s later. The stack must go neutral within pwm_output's watchdog time,
reset the history on the gap, refill it, and drive again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

ROOT = Path(__file__).resolve().parents[2]
VEHICLE = ROOT / "optcar_ros" / "config" / "vehicle.yaml"
# pwm_output's watchdog and the controller's history age limit here: the car's 0.1 s are too tight for a
# shared 2-core CPU that runs the whole stack, the mock vehicle and this probe (the odometry-to-command
# chain alone is 40-60 ms there, and a busy second goes past 0.1 s)
WATCHDOG_S = 0.3
PAUSE_S = 2.0
NEUTRAL = (1500.0, 1500.0)
OVERRIDES = {
    # engaged from the start, as the simulation does (vehicle.yaml starts disengaged, behind a deadman)
    "pwm_output": {"ros__parameters": {"backend": "topic", "watchdog_timeout": WATCHDOG_S,
                                       "engage": {"auto": True, "deadman": "none"}}},
    "mppi_controller": {"ros__parameters": {"model": "dbm", "device": "cpu", "mppi": {"samples": 64},
                                            "output_timeout": 1.0, "max_history_age": WATCHDOG_S}},
    "mock_vehicle": {"ros__parameters": {"lockstep": False, "terrain": "road"}},
}


def env_for(logs: Path) -> dict[str, str]:
    env = os.environ.copy()
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=os.environ["ROS_DOMAIN_ID"],
               OPTCAR_LOG_DIR=str(logs), OPTCAR_PYTHON=sys.executable)
    return env


class Probe:
    """/optcar/pwm, /odom and /optcar/reset as they arrive, with the wall time of arrival."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = rclpy.create_node("gap_probe", context=self.context)
        self.executor.add_node(self.node)
        self.pwm: list[tuple[float, float, float]] = []
        self.odom: list[tuple[float, float]] = []    # (arrival, stamp), wall clock
        self.resets: list[tuple[float, str]] = []
        self.node.create_subscription(JointState, "/optcar/pwm", self._on_pwm, STACK_QOS)
        self.node.create_subscription(Odometry, "/odom", self._on_odom, STACK_QOS)
        self.node.create_subscription(String, "/optcar/reset", lambda m: self.resets.append((time.time(), m.data)),
                                      STACK_QOS)

    def _on_pwm(self, msg):
        _, esc, servo = cv.message_to_pulses(msg)
        self.pwm.append((time.time(), esc, servo))

    def _on_odom(self, msg):
        self.odom.append((time.time(), cv.time_to_seconds(msg.header.stamp)))

    def spin_until(self, predicate, timeout: float, what: str, procs=()) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            for p in procs:
                assert p.poll() is None, f"a process ended while waiting for {what}"
            assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
            self.executor.spin_once(timeout_sec=0.01)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


THROTTLE_US = 1505.0  # a forward pulse: the ESC's neutral is 1500 us


def driving_since(pwm, t: float) -> bool:
    """A forward pulse received after ``t``."""
    return any(esc > THROTTLE_US for t_rx, esc, _ in pwm if t_rx > t)


def test_a_2s_odometry_stall_in_car_mode_gives_neutral_within_the_watchdog_then_a_reset_and_driving_again(tmp_path):
    overrides = tmp_path / "overrides.yaml"
    overrides.write_text(yaml.safe_dump(OVERRIDES))
    env = env_for(tmp_path)
    stack = subprocess.Popen(["bash", str(ROOT / "launch_scripts" / "vehicle.sh"), "--params", str(VEHICLE),
                              "--params-file", str(overrides)], cwd=ROOT, env=env,
                             stdout=(tmp_path / "stack.log").open("w"), stderr=subprocess.STDOUT)
    mock = subprocess.Popen([sys.executable, "-m", "optcar_ros.mock_vehicle", "--ros-args", "--params-file",
                             str(VEHICLE), "--params-file", str(overrides)], cwd=ROOT, env=env,
                            stdout=(tmp_path / "mock.log").open("w"), stderr=subprocess.STDOUT)
    probe = Probe()
    procs = (stack, mock)
    try:
        probe.spin_until(lambda: driving_since(probe.pwm, 0.0), 180, "the car driving", procs)
        probe.spin_for(2.0)
        assert driving_since(probe.pwm, time.time() - 0.5), probe.pwm[-5:]
        mock.send_signal(signal.SIGSTOP)
        t_stop = time.time()
        probe.spin_for(PAUSE_S)
        mock.send_signal(signal.SIGCONT)
        t_cont = time.time()
        probe.spin_until(lambda: driving_since(probe.pwm, t_cont + 0.05), 30, "driving again after the stall", procs)
        probe.spin_for(1.0)
        # and it keeps driving: no latched neutral. On a busy 2-core machine one late state can trip the
        # 0.3 s watchdog for a moment, so "driving" is a forward pulse in some half second of the next 5 s.
        probe.spin_until(lambda: driving_since(probe.pwm, time.time() - 0.5), 5,
                         "driving on after the stall (not latched at neutral)", procs)
    finally:
        probe.close()
        mock.send_signal(signal.SIGCONT)
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=60)
    log = (tmp_path / "stack.log").read_text()
    # The last real sample came just before the stop. pwm_output's watchdog (no fresh state for WATCHDOG_S,
    # checked every 10 ms) must hold neutral from t_last + WATCHDOG_S + one tick on (plus DDS and scheduling):
    # no pulse but neutral after that, until the odometry comes back. (A neutral pulse may come earlier too:
    # the controller's own, for a history that is briefly stale on a busy machine.)
    t_last = max(t for t, _ in probe.odom if t <= t_stop)
    during = [(t, esc, servo) for t, esc, servo in probe.pwm if t_stop < t <= t_cont]
    t_quiet = max((t for t, esc, servo in during if (esc, servo) != NEUTRAL), default=t_last)
    print(f"\nodometry stalled {PAUSE_S} s: the last pulse other than neutral {(t_quiet - t_last) * 1e3:.0f} ms after "
          f"the last sample (watchdog {WATCHDOG_S * 1e3:.0f} ms)", file=sys.stderr)
    assert t_quiet - t_last <= WATCHDOG_S + 0.2, [p for p in during if p[0] >= t_last][:20]
    held = [t for t, esc, servo in during if t >= t_quiet and (esc, servo) == NEUTRAL]
    assert held and held[-1] > t_cont - 0.5, f"neutral not held while the odometry was away\n{log[-3000:]}"
    # the resumed samples carry the wall clock (a 2 s gap), not the plant's time of the stall. One sample
    # may have been stamped just before SIGSTOP and sent after SIGCONT (it was in flight): skip those.
    after = [(t, s) for t, s in probe.odom if t > t_cont and s > t_stop]
    assert after and abs(after[0][1] - after[0][0]) < 0.5, after[:3]
    assert after[0][1] - t_last > PAUSE_S - 0.2
    # the gap reset the history once, after the resume (confirmed by consistent samples). A later gap of
    # its own (this 2-core machine stalling the mock for more than max_gap under a full test run) is
    # another event, rightly reset too. The odometry stamps tell them apart: this stall's resets are
    # those that arrive before the first later sample whose stamp jumps more than max_gap.
    max_gap = yaml.safe_load(VEHICLE.read_text())["odom_ingest"]["ros__parameters"]["max_gap"]
    later_gaps = [t for (t, s), (_, s_prev) in zip(after[1:], after) if s - s_prev > max_gap]
    t_next_gap = later_gaps[0] if later_gaps else float("inf")
    gap_resets = [t for t, reason in probe.resets if reason == "gap" and t_stop < t <= t_next_gap]
    assert len(gap_resets) == 1 and gap_resets[0] > t_cont, (probe.resets, later_gaps[:3], log[-3000:])
    t_driving = next(t for t, esc, _ in probe.pwm if t > t_cont and esc > THROTTLE_US)
    print(f"history reset {gap_resets[0] - t_cont:.2f} s and driving {t_driving - t_cont:.2f} s after the resume",
          file=sys.stderr)
