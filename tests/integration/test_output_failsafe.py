"""A dead output stage, over DDS: SIGKILL of the process that holds pwm_output, mid-run.

In the simulation (launch_scripts/sim_closed_loop.sh, the car's layout: pwm_output a process of its own)
the pulses on /optcar/pwm must go neutral within pwm_output's watchdog time, through its failsafe
process, and the controller must report ERROR on /diagnostics. The same holds when pwm_output is
composed with other nodes and that whole process is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from optcar_ros import convert as cv
from optcar_ros.common import STACK_QOS, status_name

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

ROOT = Path(__file__).resolve().parents[2]
LAUNCHER = ROOT / "launch_scripts" / "sim_closed_loop.sh"
SIM = yaml.safe_load((ROOT / "optcar_ros" / "config" / "sim.yaml").read_text())
WATCHDOG_S = SIM["pwm_output"]["ros__parameters"]["watchdog_timeout"]        # 1.0 s in sim
OUTPUT_TIMEOUT_S = SIM["mppi_controller"]["ros__parameters"]["output_timeout"]  # 1.0 s in sim
NEUTRAL = (1500.0, 1500.0)


def env_for(logs: Path) -> dict[str, str]:
    env = os.environ.copy()
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"]
    env["OPTCAR_LOG_DIR"] = str(logs)
    env["OPTCAR_PYTHON"] = sys.executable
    return env


def descendants(pid: int) -> dict[int, str]:
    """``{pid: command line}`` of every process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    out, stack = {}, [pid]
    while stack:
        for child in children.get(stack.pop(), []):
            try:
                out[child] = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            stack.append(child)
    return out


def output_process(root_pid: int) -> tuple[int, str]:
    """The process that holds pwm_output: its own, or else the composed one."""
    procs = descendants(root_pid)
    for wanted in ("optcar_ros.pwm_output", "optcar_ros.compose"):
        found = sorted(p for p, cmd in procs.items() if wanted in cmd)
        if found:
            return found[0], wanted
    raise AssertionError(f"no pwm_output process below pid {root_pid}: {procs}")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"


class Probe:
    """A helper node: /optcar/pwm, /diagnostics and /clock as they arrive, on the steady clock."""

    def __init__(self, proc: subprocess.Popen | None = None):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = rclpy.create_node("failsafe_probe", context=self.context)
        self.executor.add_node(self.node)
        self.proc = proc
        self.pwm: list[tuple[float, float, float]] = []
        self.diags: list[tuple[float, cv.DiagnosticEntry]] = []
        self.sim_t: float | None = None
        self.pwm_sub = self.node.create_subscription(JointState, "/optcar/pwm", self._on_pwm, STACK_QOS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, STACK_QOS)
        self.node.create_subscription(Clock, "/clock", lambda m: setattr(self, "sim_t", cv.time_to_seconds(m.clock)),
                                      10)

    def _on_pwm(self, msg):
        _, esc, servo = cv.message_to_pulses(msg)
        self.pwm.append((time.monotonic(), esc, servo))

    def _on_diag(self, msg):
        now = time.monotonic()
        self.diags += [(now, e) for e in cv.message_to_diagnostics(msg)]

    def spin_until(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert self.proc is None or self.proc.poll() is None, f"the run ended while waiting for {what}"
            assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
            self.executor.spin_once(timeout_sec=0.01)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def last_values(self, name: str) -> dict[str, str]:
        found = [e.values for _, e in self.diags if e.name == name]
        return found[-1] if found else {}

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def first_neutral_after(pwm, t_kill: float) -> tuple[float, list]:
    after = [p for p in pwm if p[0] > t_kill]
    neutral = [t for t, esc, servo in after if (esc, servo) == NEUTRAL]
    assert neutral, f"no neutral pulses after the kill; last pulses: {after[-5:] or pwm[-5:]}"
    return neutral[0], [p for p in after if p[0] > neutral[0] and (p[1], p[2]) != NEUTRAL]


def test_sigkill_of_the_output_process_mid_run_gives_neutral_within_the_1s_watchdog_and_a_controller_error(tmp_path):
    logs, out = tmp_path / "logs", tmp_path / "run"
    logs.mkdir()
    proc = subprocess.Popen(["bash", str(LAUNCHER), "--terrain", "road", "--speed", "4", "--seconds", "60",
                             "--model", "dbm", "--samples", "64", "--out", str(out)], cwd=ROOT, env=env_for(logs),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    probe = Probe(proc)
    try:
        probe.spin_until(lambda: probe.pwm_sub.get_publisher_count() >= 2, 300, "two /optcar/pwm publishers")
        probe.spin_until(lambda: probe.sim_t is not None and probe.sim_t >= 2.0 and probe.pwm
                         and probe.pwm[-1][1] > 1600.0, 300, "2 s of simulated driving with throttle on")
        pid, what = output_process(proc.pid)
        assert what == "optcar_ros.pwm_output", "pwm_output is not a process of its own (the car's layout)"
        failsafe_pid = int(probe.last_values(status_name("pwm_output")).get("failsafe_pid", "0"))
        throttle = probe.pwm[-1][1]
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        probe.spin_until(lambda: any(t > t_kill and e.name == status_name("mppi_controller") and e.level == "ERROR"
                                     for t, e in probe.diags), OUTPUT_TIMEOUT_S + 5.0, "the controller's ERROR")
        probe.spin_for(1.0)
        t_neutral, driving_after = first_neutral_after(probe.pwm, t_kill)
        errors = [(t, e) for t, e in probe.diags
                  if t > t_kill and e.name == status_name("mppi_controller") and e.level == "ERROR"]
        t_error, error = errors[0]
        print(f"\nkill -9 {what} (pid {pid}) at {throttle:.0f} us: neutral after {(t_neutral - t_kill) * 1e3:.0f} ms, "
              f"controller ERROR after {t_error - t_kill:.2f} s: {error.message}", file=sys.stderr)
        assert t_neutral - t_kill <= WATCHDOG_S
        assert driving_after == [], "pulses other than neutral after the failsafe's neutral"
        assert "output stage gone" in error.message and error.values["output"] == "gone"
        assert t_error - t_kill <= OUTPUT_TIMEOUT_S + 1.0
        # the failsafe holds neutral a while (failsafe_hold, 1 s) and then exits: no process is left behind
        assert failsafe_pid > 0
        deadline = time.monotonic() + 10.0
        while alive(failsafe_pid):
            assert time.monotonic() < deadline, f"the failsafe (pid {failsafe_pid}) is still running"
            time.sleep(0.1)
    finally:
        probe.close()
        proc.terminate()  # the launcher's trap stops the rest
        stdout, stderr = proc.communicate(timeout=120)
    stack_log = (logs / "stack.log").read_text()
    assert "pwm_output (pid" in stack_log and "ended with signal SIGKILL" in stack_log, stack_log[-3000:]


def test_sigkill_of_a_composed_process_holding_pwm_output_gives_neutral_within_its_watchdog_time(tmp_path):
    """``--apart ''``: pwm_output composed with another node, as the simulation ran it before."""
    params = tmp_path / "params.yaml"
    # engaged as in the simulation (sim.yaml): pwm_output starts disengaged otherwise
    params.write_text("pwm_output:\n  ros__parameters:\n    backend: topic\n    watchdog_timeout: 0.5\n"
                      "    engage: {auto: true, deadman: none}\n")
    proc = subprocess.Popen([sys.executable, "-m", "optcar_ros.compose", "--nodes", "odom_ingest,pwm_output",
                             "--apart", "", "--ros-args", "--params-file", str(params)], cwd=ROOT,
                            env=env_for(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # its log (and its failsafe's, which shares the pipe) read as it comes: a full pipe would block a writer
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(proc.stdout), daemon=True)
    reader.start()
    probe = Probe(proc)
    cmd_pub = probe.node.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
    state_pub = probe.node.create_publisher(Odometry, "/optcar/state", STACK_QOS)
    state = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] + [0.0] * 6
    try:
        def drive_until(predicate, timeout, what):
            deadline = time.monotonic() + timeout
            while not predicate():
                assert proc.poll() is None, f"the composed process ended while waiting for {what}"
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                t = time.time()
                state_pub.publish(cv.state_to_odometry(t, state))
                cmd_pub.publish(cv.command_to_message(t, (4.0, 0.2)))
                probe.spin_for(0.02)

        # pwm_output's and its failsafe's publishers on /optcar/pwm, both seen by the probe. The probe seeing
        # the failsafe's writer does not mean that writer has matched the probe's reader yet (discovery runs
        # both ways, and the failsafe only ever publishes neutral): drive 2 s more before the kill.
        probe.spin_until(lambda: probe.pwm_sub.get_publisher_count() >= 2, 120, "two /optcar/pwm publishers")
        seen_both = time.monotonic()
        drive_until(lambda: probe.pwm and probe.pwm[-1][1] >= 1740.0 and time.monotonic() - seen_both >= 2.0, 60,
                    "throttle on /optcar/pwm")
        pid, what = output_process(os.getpid())
        assert pid == proc.pid and what == "optcar_ros.compose"
        throttle = probe.pwm[-1][1]
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        probe.spin_for(1.5)
        t_neutral, driving_after = first_neutral_after(probe.pwm, t_kill)
        print(f"\nkill -9 of the composed process at {throttle:.0f} us: neutral after "
              f"{(t_neutral - t_kill) * 1e3:.0f} ms", file=sys.stderr)
        assert t_neutral - t_kill <= 0.5, probe.pwm[-20:]
        assert driving_after == [], (t_kill, t_neutral, driving_after)
    finally:
        probe.close()
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        reader.join(timeout=30)  # EOF once the failsafe, the pipe's last writer, has exited
    assert any("the output process died" in line for line in log), "".join(log[-20:])
