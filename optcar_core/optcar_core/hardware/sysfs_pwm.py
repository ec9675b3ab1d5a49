"""Linux sysfs PWM (``/sys/class/pwm/pwmchipN/pwmM``), as on a Jetson's 40-pin header.

Each channel directory holds ``period``, ``duty_cycle`` (both in ns) and ``enable``. A channel that is
not exported yet is exported by writing ``M`` to ``pwmchipN/export``; the kernel then creates
``pwmM/`` (and udev may fix its permissions a little later, hence the bounded wait). The kernel
rejects any ``duty_cycle > period``, so a channel's period is set only after its duty has been
brought within it.

A pulse of ``us`` microseconds is ``duty_cycle = round(us * 1000)`` ns, clamped to ``[0, period]``.
"""

from __future__ import annotations

import errno
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..control.pwm import PulseRange, Pulses
from . import HardwareError

__all__ = ["SysfsPwmConfig", "SysfsPwm", "SysfsNeutral"]


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class SysfsPwmConfig:
    root: str = "/sys/class/pwm"
    chip: int = 0
    esc_channel: int = 0
    servo_channel: int = 1
    period_ns: int = 20_000_000                       # 50 Hz
    esc_pulses: PulseRange = field(default_factory=PulseRange)    # only neutral_us is used here
    servo_pulses: PulseRange = field(default_factory=PulseRange)
    export_timeout_s: float = 1.0                     # wait for pwmM/ to appear (and become writable)
    neutral_hold_s: float = 0.06                      # at close: output neutral this long before disabling

    def __post_init__(self) -> None:
        for name in ("chip", "esc_channel", "servo_channel"):
            if not (_is_int(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"SysfsPwmConfig.{name} must be an integer >= 0, got {getattr(self, name)!r}")
        if self.esc_channel == self.servo_channel:
            raise ValueError(f"SysfsPwmConfig.esc_channel and servo_channel must differ, both are {self.esc_channel}")
        if not (_is_int(self.period_ns) and self.period_ns > 0):
            raise ValueError(f"SysfsPwmConfig.period_ns must be a positive integer, got {self.period_ns!r}")
        for name in ("export_timeout_s", "neutral_hold_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.0 <= value < math.inf):
                raise ValueError(f"SysfsPwmConfig.{name} must be a number of seconds >= 0, got {value!r}")
        for name in ("esc_pulses", "servo_pulses"):
            pulses = getattr(self, name)
            if not isinstance(pulses, PulseRange):
                raise ValueError(f"SysfsPwmConfig.{name} must be a PulseRange, got {pulses!r}")
            if pulses.neutral_us * 1000.0 > self.period_ns:
                raise ValueError(f"SysfsPwmConfig.{name}.neutral_us = {pulses.neutral_us} us does not fit in "
                                 f"period_ns = {self.period_ns}")


def _write_file(path: Path, value: int) -> None:
    """One ``write(2)`` of the decimal value: sysfs reports the driver's verdict on that call."""
    text = str(value).encode("ascii")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_TRUNC)
        try:
            if os.write(fd, text) != len(text):
                raise OSError(errno.EIO, "short write")
        finally:
            os.close(fd)
    except OSError as exc:
        hint = ""
        if isinstance(exc, PermissionError):
            hint = " (run as root, or give your user's group write access with a udev rule)"
        raise HardwareError(f"cannot write {value} to {path}: {exc.strerror or exc}{hint}") from exc


def _to_ns(us: float, period_ns: int) -> int:
    return min(period_ns, max(0, round(us * 1000.0)))


def _read_int(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


class SysfsPwm:
    """Two sysfs PWM channels (ESC and servo), at neutral and enabled once constructed.

    ``clock`` and ``sleep`` pace the bounded wait after an export (tests inject fakes; the fake
    ``sleep`` can play the kernel and create the channel directory)."""

    def __init__(self, config: SysfsPwmConfig = SysfsPwmConfig(), *,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.config = config
        self.chip_dir = Path(config.root) / f"pwmchip{config.chip}"
        self._clock, self._sleep = clock, sleep
        self._neutral = {config.esc_channel: _to_ns(config.esc_pulses.neutral_us, config.period_ns),
                         config.servo_channel: _to_ns(config.servo_pulses.neutral_us, config.period_ns)}
        self._duty: dict[int, int] = {}      # channel -> the duty_cycle last written (ns)
        self._enabled: list[int] = []        # channels this object enabled
        self._exported: list[int] = []       # channels this object exported (and will unexport)
        self._closed = False
        if not self.chip_dir.is_dir():
            raise HardwareError(f"no PWM chip at {self.chip_dir} (is the PWM pin enabled in the device tree, "
                                f"e.g. with jetson-io on a Jetson?)")
        self._check_channel_count()
        try:
            for channel in (config.esc_channel, config.servo_channel):
                self._open_channel(channel)
        except BaseException:
            self._closed = True
            try:
                self._release()
            except HardwareError:
                pass  # the error that stopped the open is the one to report
            raise

    def __repr__(self) -> str:
        c = self.config
        return f"SysfsPwm({self.chip_dir}, esc=pwm{c.esc_channel}, servo=pwm{c.servo_channel})"

    def __enter__(self) -> SysfsPwm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def channel_dir(self, channel: int) -> Path:
        return self.chip_dir / f"pwm{channel}"

    def _duty_ns(self, us: float, channel: int) -> int:
        return _to_ns(us, self.config.period_ns) if math.isfinite(us) else self._neutral[channel]

    def _check_channel_count(self) -> None:
        npwm_file = self.chip_dir / "npwm"
        npwm = _read_int(npwm_file)
        if npwm is None:
            return
        for name in ("esc_channel", "servo_channel"):
            channel = getattr(self.config, name)
            if channel >= npwm:
                raise HardwareError(f"{self.chip_dir} has {npwm} channel(s) ({npwm_file}), "
                                    f"so {name} = {channel} does not exist")

    def _export(self, channel: int) -> None:
        export = self.chip_dir / "export"
        try:
            _write_file(export, channel)
        except HardwareError as exc:
            # EBUSY: someone else exported it meanwhile; then it is theirs to unexport.
            if isinstance(exc.__cause__, OSError) and exc.__cause__.errno == errno.EBUSY \
                    and self.channel_dir(channel).is_dir():
                return
            raise
        self._exported.append(channel)
        period = self.channel_dir(channel) / "period"
        deadline = self._clock() + self.config.export_timeout_s
        while not (period.exists() and os.access(period, os.W_OK)):
            if self._clock() >= deadline:
                if period.exists():
                    return  # not writable yet: the write below reports the exact file
                raise HardwareError(f"wrote {channel} to {export} but {self.channel_dir(channel)} did not "
                                    f"appear within {self.config.export_timeout_s} s")
            self._sleep(0.01)

    def _open_channel(self, channel: int) -> None:
        d = self.channel_dir(channel)
        if not d.is_dir():
            self._export(channel)
        period = self.config.period_ns
        current = _read_int(d / "duty_cycle")
        if current is None or current > period:
            _write_file(d / "duty_cycle", 0)
        _write_file(d / "period", period)
        neutral = self._neutral[channel]
        _write_file(d / "duty_cycle", neutral)
        self._duty[channel] = neutral
        _write_file(d / "enable", 1)
        self._enabled.append(channel)

    def write(self, pulses: Pulses) -> None:
        """Set both duty cycles; a file is written only when its value changes. A non-finite width
        gives that channel's neutral."""
        if self._closed:
            raise HardwareError(f"{self!r} is closed")
        for channel, us in ((self.config.esc_channel, pulses.esc_us), (self.config.servo_channel, pulses.servo_us)):
            duty = self._duty_ns(float(us), channel)
            if duty != self._duty.get(channel):
                _write_file(self.channel_dir(channel) / "duty_cycle", duty)
                self._duty[channel] = duty

    def close(self) -> None:
        """Neutral duty, held for ``neutral_hold_s`` (a new duty only takes effect at the next period, and
        an ESC should see neutral before its signal stops), ``enable = 0``, and unexport the channels
        this object exported. Every step is tried; the first failure is raised at the end."""
        if self._closed:
            return
        self._closed = True
        self._release()

    def _release(self) -> None:
        errors: list[HardwareError] = []

        def attempt(path: Path, value: int) -> None:
            try:
                _write_file(path, value)
            except HardwareError as exc:
                errors.append(exc)

        for channel in self._enabled:
            attempt(self.channel_dir(channel) / "duty_cycle", self._neutral[channel])
        if self._enabled and self.config.neutral_hold_s > 0.0:
            self._sleep(self.config.neutral_hold_s)
        for channel in self._enabled:
            attempt(self.channel_dir(channel) / "enable", 0)
        for channel in self._exported:
            attempt(self.chip_dir / "unexport", channel)
        self._enabled, self._exported = [], []
        if errors:
            more = f" (and {len(errors) - 1} more failure(s))" if len(errors) > 1 else ""
            raise HardwareError(f"{errors[0]}{more}") from errors[0].__cause__


class SysfsNeutral:
    """The failsafe's handle on the two channels (``optcar_core.stack.failsafe``): it only writes their
    neutral duty cycle. No export, period or enable: the output process owns the channels, and the
    failsafe is armed after that process has opened them, so a missing or read-only ``duty_cycle`` is
    an error now rather than at the moment neutral is needed."""

    def __init__(self, config: SysfsPwmConfig = SysfsPwmConfig()):
        self.config = config
        chip_dir = Path(config.root) / f"pwmchip{config.chip}"
        channels = ((config.esc_channel, config.esc_pulses), (config.servo_channel, config.servo_pulses))
        self._files = {chip_dir / f"pwm{c}" / "duty_cycle": _to_ns(p.neutral_us, config.period_ns) for c, p in channels}
        for path in self._files:
            if not os.access(path, os.W_OK):
                raise HardwareError(f"failsafe: {path} is missing or not writable (is the channel exported and "
                                    f"enabled by the output process?)")

    def __repr__(self) -> str:
        return f"SysfsNeutral({', '.join(str(p) for p in self._files)})"

    def write_neutral(self, stamp_ns: int = 0) -> None:
        """Both duty cycles to neutral; both are tried, the first failure is raised."""
        errors: list[HardwareError] = []
        for path, duty in self._files.items():
            try:
                _write_file(path, duty)
            except HardwareError as exc:
                errors.append(exc)
        if errors:
            raise errors[0]

    def close(self) -> None:
        pass
