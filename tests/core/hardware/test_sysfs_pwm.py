import errno
import math
import os
import stat

import pytest
from numpy.testing import assert_allclose

from optcar_core.control.pwm import PulseRange, Pulses
from optcar_core.hardware import HardwareError, PwmBackend, open_backend, sysfs_pwm
from optcar_core.hardware.sysfs_pwm import SysfsPwm, SysfsPwmConfig

FILES = ("period", "duty_cycle", "enable")


def make_chip(root, chip=0, npwm=4):
    """pwmchipN/{export,unexport,npwm} as the kernel presents them (export/unexport read back empty here)."""
    d = root / f"pwmchip{chip}"
    d.mkdir(parents=True)
    (d / "export").write_text("")
    (d / "unexport").write_text("")
    (d / "npwm").write_text(f"{npwm}\n")
    return d


def make_channel(chip_dir, n, *, period=0, duty=0, enable=0):
    """What the kernel creates on export: a freshly exported channel reads period 0, duty 0, enable 0."""
    d = chip_dir / f"pwm{n}"
    d.mkdir()
    for name, value in zip(FILES, (period, duty, enable)):
        (d / name).write_text(f"{value}\n")
    return d


def contents(d):
    return [(d / name).read_text() for name in FILES]


@pytest.fixture
def chip(tmp_path):
    c = make_chip(tmp_path)
    make_channel(c, 0)
    make_channel(c, 1)
    return c


@pytest.fixture
def kernel(monkeypatch):
    """Record every sysfs write as (path relative to the chip, value) and enforce the kernel's rule that
    duty_cycle never exceeds period (the real driver answers EINVAL)."""
    log = []
    original = sysfs_pwm._write_file

    def write(path, value):
        if path.name in ("duty_cycle", "period"):
            period = value if path.name == "period" else int((path.parent / "period").read_text())
            duty = value if path.name == "duty_cycle" else int((path.parent / "duty_cycle").read_text())
            assert duty <= period, f"kernel would reject: {path} = {value} with duty {duty} > period {period}"
        log.append((f"{path.parent.name}/{path.name}", value))
        original(path, value)

    monkeypatch.setattr(sysfs_pwm, "_write_file", write)
    return log


def test_open_write_close_exact_file_contents(tmp_path, chip):
    config = SysfsPwmConfig(root=str(tmp_path), esc_pulses=PulseRange(1520.0, 1200.0, 1900.0))
    pwm = SysfsPwm(config)
    assert isinstance(pwm, PwmBackend)
    # neutral: ESC 1520 us -> 1 520 000 ns, servo 1500 us -> 1 500 000 ns, 50 Hz period 20 000 000 ns
    assert contents(chip / "pwm0") == ["20000000", "1520000", "1"]
    assert contents(chip / "pwm1") == ["20000000", "1500000", "1"]
    pwm.write(Pulses(1600.4, 1399.6))  # 1600.4 us -> 1 600 400 ns
    assert contents(chip / "pwm0") == ["20000000", "1600400", "1"]
    assert contents(chip / "pwm1") == ["20000000", "1399600", "1"]
    pwm.close()
    assert contents(chip / "pwm0") == ["20000000", "1520000", "0"]
    assert contents(chip / "pwm1") == ["20000000", "1500000", "0"]
    # the channels existed before: nothing was exported, so nothing is unexported
    assert (chip / "export").read_text() == "" and (chip / "unexport").read_text() == ""
    pwm.close()  # idempotent
    with pytest.raises(HardwareError, match="closed"):
        pwm.write(Pulses(1500.0, 1500.0))


def test_duty_is_brought_within_the_new_period_before_the_period_is_set(tmp_path, kernel):
    c = make_chip(tmp_path)
    # pwm0 left by another program at 30 ms with a 25 ms duty: the 20 ms period needs duty 0 first
    make_channel(c, 0, period=30_000_000, duty=25_000_000, enable=1)
    make_channel(c, 1)  # fresh: period 0, so the period must come before any non-zero duty
    SysfsPwm(SysfsPwmConfig(root=str(tmp_path), neutral_hold_s=0.0))
    assert kernel == [("pwm0/duty_cycle", 0), ("pwm0/period", 20_000_000), ("pwm0/duty_cycle", 1_500_000),
                      ("pwm0/enable", 1),
                      ("pwm1/period", 20_000_000), ("pwm1/duty_cycle", 1_500_000), ("pwm1/enable", 1)]


def test_writes_only_on_change_and_clamps_to_the_period(tmp_path, chip, kernel):
    pwm = SysfsPwm(SysfsPwmConfig(root=str(tmp_path), esc_channel=1, servo_channel=0))
    kernel.clear()
    pwm.write(Pulses(1500.0, 1500.0004))   # both round to the neutral 1 500 000 ns: no write
    pwm.write(Pulses(1500.0, 1700.0))      # only the servo (channel 0) changed
    pwm.write(Pulses(1500.0, 1700.0))
    assert kernel == [("pwm0/duty_cycle", 1_700_000)]
    kernel.clear()
    # 25 000 us -> 25 000 000 ns > period -> 20 000 000; -5 us -> 0; NaN -> that channel's neutral
    pwm.write(Pulses(25_000.0, -5.0))
    pwm.write(Pulses(math.nan, -5.0))
    assert kernel == [("pwm1/duty_cycle", 20_000_000), ("pwm0/duty_cycle", 0), ("pwm1/duty_cycle", 1_500_000)]


def test_exports_missing_channels_waits_for_them_and_unexports_only_those(tmp_path, kernel):
    c = make_chip(tmp_path)
    make_channel(c, 0)
    now = [0.0]

    def sleep(seconds):
        # play the kernel: the directory appears one poll after the export
        now[0] += seconds
        kernel.append(("sleep", seconds))
        n = int((c / "export").read_text())
        if not (c / f"pwm{n}").exists():
            make_channel(c, n)

    pwm = SysfsPwm(SysfsPwmConfig(root=str(tmp_path), servo_channel=3), clock=lambda: now[0], sleep=sleep)
    assert ("pwmchip0/export", 3) in kernel and contents(c / "pwm3") == ["20000000", "1500000", "1"]
    assert_allclose(now[0], 0.01)  # one 10 ms poll
    kernel.clear()
    pwm.close()
    # neutral on both, held 60 ms (three 50 Hz periods) before the outputs stop, then unexport pwm3 only
    assert kernel == [("pwm0/duty_cycle", 1_500_000), ("pwm3/duty_cycle", 1_500_000), ("sleep", 0.06),
                      ("pwm0/enable", 0), ("pwm3/enable", 0), ("pwmchip0/unexport", 3)]


def test_export_that_never_appears_times_out_and_releases_what_was_opened(tmp_path, kernel):
    c = make_chip(tmp_path)
    make_channel(c, 0)
    now = [0.0]

    def sleep(seconds):
        now[0] += seconds

    with pytest.raises(HardwareError, match="did not appear within 1.0 s") as info:
        SysfsPwm(SysfsPwmConfig(root=str(tmp_path), neutral_hold_s=0.0), clock=lambda: now[0], sleep=sleep)
    assert str(c / "pwm1") in str(info.value) and str(c / "export") in str(info.value)
    assert 1.0 <= now[0] < 1.05  # bounded: polled for the timeout, not forever
    # channel 0 was opened before the failure: back to neutral and disabled; channel 1 unexported again
    assert contents(c / "pwm0") == ["20000000", "1500000", "0"]
    assert kernel[-1] == ("pwmchip0/unexport", 1)


def test_missing_chip_names_the_path(tmp_path):
    with pytest.raises(HardwareError) as info:
        SysfsPwm(SysfsPwmConfig(root=str(tmp_path), chip=3))
    assert f"no PWM chip at {tmp_path / 'pwmchip3'}" in str(info.value)


def test_a_channel_beyond_npwm_names_the_npwm_file(tmp_path):
    c = make_chip(tmp_path, npwm=2)
    with pytest.raises(HardwareError) as info:
        SysfsPwm(SysfsPwmConfig(root=str(tmp_path), esc_channel=5))
    assert str(c / "npwm") in str(info.value) and "esc_channel = 5" in str(info.value)


def test_a_read_only_file_raises_naming_it(tmp_path, chip, monkeypatch):
    enable = chip / "pwm1" / "enable"
    enable.chmod(0o444)
    if os.geteuid() == 0:
        # root ignores mode bits; emulate the kernel's EACCES for a file without write permission
        real_open = os.open

        def open_checked(path, flags, *args, **kwargs):
            if flags & os.O_WRONLY and not os.stat(path).st_mode & stat.S_IWUSR:
                raise PermissionError(errno.EACCES, "Permission denied", str(path))
            return real_open(path, flags, *args, **kwargs)

        monkeypatch.setattr(os, "open", open_checked)
    with pytest.raises(HardwareError) as info:
        SysfsPwm(SysfsPwmConfig(root=str(tmp_path), neutral_hold_s=0.0))
    message = str(info.value)
    assert f"cannot write 1 to {enable}: Permission denied" in message and "udev" in message
    # pwm0 was fully opened before pwm1 failed, and is released again
    assert contents(chip / "pwm0") == ["20000000", "1500000", "0"]


def test_a_failed_write_names_the_file_and_is_retried(tmp_path, chip):
    pwm = SysfsPwm(SysfsPwmConfig(root=str(tmp_path), neutral_hold_s=0.0))
    duty = chip / "pwm1" / "duty_cycle"
    duty.unlink()
    duty.mkdir()  # opening it for writing now fails (EISDIR)
    with pytest.raises(HardwareError, match=f"cannot write 1600000 to {duty}"):
        pwm.write(Pulses(1500.0, 1600.0))
    duty.rmdir()
    duty.write_text("1500000")
    pwm.write(Pulses(1500.0, 1600.0))  # the failed value was not cached as written
    assert duty.read_text() == "1600000"


def test_close_tries_every_step_and_raises_the_first_failure(tmp_path, chip):
    pwm = SysfsPwm(SysfsPwmConfig(root=str(tmp_path), neutral_hold_s=0.0))
    pwm.write(Pulses(1700.0, 1700.0))
    bad = chip / "pwm0" / "duty_cycle"
    bad.unlink()
    bad.mkdir()
    with pytest.raises(HardwareError, match=f"{bad}"):
        pwm.close()
    assert (chip / "pwm0" / "enable").read_text() == "0"        # still disabled after the failed duty write
    assert contents(chip / "pwm1") == ["20000000", "1500000", "0"]


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="period_ns"):
        SysfsPwmConfig(period_ns=0)
    with pytest.raises(ValueError, match="esc_channel and servo_channel"):
        SysfsPwmConfig(esc_channel=2, servo_channel=2)
    with pytest.raises(ValueError, match="esc_pulses.neutral_us = 1500.0 us"):
        SysfsPwmConfig(period_ns=1_000_000)  # 1 ms cannot hold a 1.5 ms neutral pulse
    with pytest.raises(ValueError, match="chip"):
        SysfsPwmConfig(chip=-1)
    with pytest.raises(ValueError, match="neutral_hold_s"):
        SysfsPwmConfig(neutral_hold_s=-0.1)


def test_open_backend_sysfs_and_its_errors(tmp_path, chip):
    pwm = open_backend("sysfs", root=str(tmp_path), esc_pulses={"neutral_us": 1480.0, "min_us": 1000.0,
                                                                "max_us": 2000.0})
    assert isinstance(pwm, SysfsPwm) and contents(chip / "pwm0")[1] == "1480000"
    pwm.close()
    with pytest.raises(ValueError, match="unknown option.*frequency_hz.*valid: root"):
        open_backend("sysfs", root=str(tmp_path), frequency_hz=50.0)
    with pytest.raises(ValueError, match="unknown PWM backend kind 'gpio'; valid: sysfs, pca9685"):
        open_backend("gpio")
    with pytest.raises(ValueError, match="optcar_ros"):
        open_backend("topic")


def test_the_failsafe_handle_writes_only_the_neutral_duty_cycles(tmp_path):
    from optcar_core.hardware import open_neutral_writer

    for ch in (0, 1):
        d = tmp_path / "pwmchip0" / f"pwm{ch}"
        d.mkdir(parents=True)
        for name, value in (("duty_cycle", "1800000"), ("period", "20000000"), ("enable", "1")):
            (d / name).write_text(value)
    failsafe = open_neutral_writer("sysfs", root=str(tmp_path), servo_pulses={"neutral_us": 1520.0})
    failsafe.write_neutral(0)
    chan = tmp_path / "pwmchip0"
    assert (chan / "pwm0" / "duty_cycle").read_text() == "1500000"
    assert (chan / "pwm1" / "duty_cycle").read_text() == "1520000"
    assert (chan / "pwm0" / "enable").read_text() == "1" and (chan / "pwm0" / "period").read_text() == "20000000"
