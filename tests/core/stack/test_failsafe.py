"""The output stage's failsafe: the decision logic on a fake clock, and the real process over a pipe
writing neutral into sysfs-like files when its output process is killed (SIGKILL) or stopped (SIGSTOP)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from optcar_core.hardware import HardwareError, open_neutral_writer
from optcar_core.stack.failsafe import BYE, Event, FailsafeConfig, FailsafeMonitor

CONFIG = FailsafeConfig(timeout=0.1, resend_s=0.05, hold_s=0.2)


def test_beats_keep_it_armed_and_a_silence_longer_than_the_timeout_writes_neutral():
    m = FailsafeMonitor(CONFIG, now=0.0)
    for k in range(1, 20):
        d = m.update(k * 0.01, beats=[k])
        assert not d.write_neutral and not d.done and d.event is None
    assert m.last_stamp_ns == 19
    assert not m.update(0.29).write_neutral                # 0.1 s since the last beat: still fresh
    d = m.update(0.2901)
    assert d.write_neutral and d.event is Event.HUNG
    assert not m.update(0.32).write_neutral                 # resend_s = 0.05
    assert m.update(0.341).write_neutral
    d = m.update(0.35, beats=[20])
    assert d.event is Event.BACK and not d.write_neutral and m.last_stamp_ns == 20
    assert not m.update(0.44).write_neutral


def test_an_output_process_that_never_beats_is_covered_from_the_start():
    m = FailsafeMonitor(CONFIG, now=5.0)
    assert not m.update(5.1).write_neutral
    assert m.update(5.1001).event is Event.HUNG


def test_end_of_file_writes_neutral_at_once_holds_it_and_then_ends():
    tick = 1 / 64  # binary fractions: the arithmetic below is exact
    m = FailsafeMonitor(FailsafeConfig(timeout=8 * tick, resend_s=4 * tick, hold_s=16 * tick), now=0.0)
    m.update(tick, beats=[7])
    d = m.update(2 * tick, eof=True)
    assert d.write_neutral and d.event is Event.DIED and not d.done
    written = [2]
    for k in range(3, 100):
        d = m.update(k * tick, eof=True)
        if d.write_neutral:
            written.append(k)
        if d.done:
            break
    assert written == [2, 6, 10, 14] and k == 18  # every resend_s from the death, until hold_s is over
    assert m.last_stamp_ns == 7


def test_a_goodbye_ends_it_without_writing():
    m = FailsafeMonitor(CONFIG, now=0.0)
    d = m.update(0.01, beats=[3, BYE])
    assert d.done and not d.write_neutral and d.event is Event.BYE


def test_wait_is_never_longer_than_the_next_decision():
    m = FailsafeMonitor(CONFIG, now=0.0)
    assert 0.0 < m.wait(0.0) <= 0.1 + 1e-3
    m.update(0.2)
    assert m.wait(0.2) <= 0.05 + 1e-3


@pytest.mark.parametrize("field, value", [("timeout", 0.0), ("resend_s", -1.0), ("hold_s", float("nan")),
                                          ("timeout", True)])
def test_config_is_checked_and_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"FailsafeConfig.{field}"):
        FailsafeConfig(**{field: value})


@pytest.mark.parametrize("field, value, message", [
    ("timeout", 0.0, "FailsafeConfig.timeout must be a number in [0.001, 10], got 0.0"),
    ("resend_s", 20.0, "FailsafeConfig.resend_s must be a number in [0.001, 10], got 20.0"),
    ("hold_s", -0.5, "FailsafeConfig.hold_s must be a number in [0, 60], got -0.5"),
])
def test_a_time_out_of_its_bounds_names_the_field_the_range_and_the_value(field, value, message):
    with pytest.raises(ValueError) as info:
        FailsafeConfig(**{field: value})
    assert str(info.value) == message
    assert FailsafeConfig(hold_s=0.0).hold_s == 0.0  # exit at once after the death


def test_the_bounds_are_the_ranges_pwm_output_declared_for_the_parameters_it_passes():
    from optcar_core.config import Bounds, field_bounds

    # pwm_output's former ranges of watchdog_timeout, neutral_resend and failsafe_hold, which it passes as
    # timeout, resend_s and hold_s
    assert field_bounds(FailsafeConfig) == {"timeout": Bounds(0.001, 10.0), "resend_s": Bounds(0.001, 10.0),
                                            "hold_s": Bounds(0.0, 60.0)}


# ------------------------------------------------------------------ the process, on sysfs-like files

NEUTRAL_NS, DRIVE_NS = 1_500_000, 1_800_000


def _fake_chip(root: Path) -> dict[str, Path]:
    files = {}
    for name, channel in (("esc", 0), ("servo", 1)):
        d = root / "pwmchip0" / f"pwm{channel}"
        d.mkdir(parents=True)
        (d / "duty_cycle").write_text(str(NEUTRAL_NS))
        files[name] = d / "duty_cycle"
    return files


PARENT = """
import sys, time
from optcar_core.stack.failsafe import FailsafeConfig, FailsafeLink, failsafe_command
root = sys.argv[1]
pulses = {"neutral_us": 1500.0, "min_us": 1000.0, "max_us": 2000.0}
options = {"root": root, "chip": 0, "esc_channel": 0, "servo_channel": 1, "esc_pulses": pulses, "servo_pulses": pulses}
link = FailsafeLink(failsafe_command(), {"backend": "sysfs", "options": options},
                    FailsafeConfig(timeout=0.2, resend_s=0.05, hold_s=0.3))
for ch in (0, 1):  # the output process drives
    open(f"{root}/pwmchip0/pwm{ch}/duty_cycle", "w").write("1800000")
print(link.pid, flush=True)
while True:
    link.beat(123)
    time.sleep(0.01)
"""


def _start_parent(root: Path) -> tuple[subprocess.Popen, int]:
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(root)], stdout=subprocess.PIPE, text=True)
    line = parent.stdout.readline()
    assert line.strip().isdigit(), f"the parent did not arm its failsafe: {line!r}"
    return parent, int(line)


def _wait_for(predicate, timeout: float) -> float:
    start = time.monotonic()
    while not predicate():
        assert time.monotonic() - start < timeout, f"not within {timeout} s"
        time.sleep(0.002)
    return time.monotonic() - start


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_sigkill_of_the_output_process_gives_neutral_within_50_ms_and_the_failsafe_then_exits(tmp_path):
    files = _fake_chip(tmp_path)
    parent, failsafe_pid = _start_parent(tmp_path)
    try:
        assert all(f.read_text() == str(DRIVE_NS) for f in files.values())
        time.sleep(0.3)
        assert all(f.read_text() == str(DRIVE_NS) for f in files.values())  # beating: the failsafe stays out
        parent.kill()
        took = _wait_for(lambda: all(f.read_text() == str(NEUTRAL_NS) for f in files.values()), 1.0)
        print(f"\nneutral {took * 1e3:.1f} ms after SIGKILL", file=sys.stderr)
        assert took < 0.05
        _wait_for(lambda: _gone(failsafe_pid), 3.0)  # hold_s = 0.3, then it exits (reaped by init)
    finally:
        parent.kill()
        parent.wait()


def test_a_stopped_output_process_gives_neutral_after_the_heartbeat_timeout_and_re_arms(tmp_path):
    files = _fake_chip(tmp_path)
    parent, failsafe_pid = _start_parent(tmp_path)
    try:
        parent.send_signal(signal.SIGSTOP)
        took = _wait_for(lambda: files["esc"].read_text() == str(NEUTRAL_NS), 2.0)
        print(f"\nneutral {took * 1e3:.0f} ms after SIGSTOP (timeout 200 ms)", file=sys.stderr)
        assert 0.15 < took < 0.6
        parent.send_signal(signal.SIGCONT)
        time.sleep(0.3)
        assert not _gone(failsafe_pid)  # armed again, not exited
    finally:
        parent.kill()
        parent.wait()
    _wait_for(lambda: _gone(failsafe_pid), 3.0)


def test_the_failsafe_refuses_to_arm_on_missing_channels(tmp_path):
    with pytest.raises(HardwareError, match="pwmchip0/pwm0/duty_cycle is missing"):
        open_neutral_writer("sysfs", root=str(tmp_path), chip=0)


def test_a_failsafe_that_cannot_arm_stops_the_link_with_its_reason(tmp_path):
    from optcar_core.stack.failsafe import FailsafeError, FailsafeLink, failsafe_command

    with pytest.raises(FailsafeError, match="exited with status 2 before it was ready"):
        FailsafeLink(failsafe_command(), {"backend": "sysfs", "options": {"root": str(tmp_path)}}, CONFIG,
                     ready_timeout=30.0)
