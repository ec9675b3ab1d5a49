"""PCA9685: a 16-channel, 12-bit PWM driver on I2C (through smbus2).

Datasheet names used here (NXP PCA9685, rev. 4):

- ``osc``: the internal oscillator, 25 MHz. Every PWM period is 4096 ticks of a prescaled clock:
  ``f = osc / (4096 * (prescale + 1))``, so ``prescale = round(osc / (4096 * f)) - 1`` (section 7.3.5).
  PRE_SCALE can only be written while MODE1.SLEEP is set, and must be at least 3.
- Channel ``n`` has four registers from ``LEDn_ON_L = 0x06 + 4 n``: ON_L, ON_H, OFF_L, OFF_H. The
  output goes high at tick ON and low at tick OFF (12 bits each). Bit 4 of OFF_H means "full off".
- A pulse of ``us`` microseconds is ``ticks = round(us * 1e-6 * f_actual * 4096)`` with the
  frequency ``f_actual`` that the integer prescale really gives, clamped to 0..4095; ON = 0, OFF = ticks.

The init sequence: MODE1 = SLEEP | AI (oscillator off, register auto-increment for block writes);
PRE_SCALE; MODE2 = OUTDRV (totem-pole outputs, which RC servos want); neutral on both channels; wake
(MODE1 = AI); wait 500 us for the oscillator; MODE1 = RESTART | AI (section 7.3.1.1).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from ..control.pwm import PulseRange, Pulses
from . import HardwareError

__all__ = ["PCA9685Config", "PCA9685", "PCA9685Neutral", "MODE1", "MODE2", "PRE_SCALE", "LED0_ON_L",
           "MODE1_RESTART", "MODE1_AI", "MODE1_SLEEP", "MODE2_OUTDRV", "prescale_for", "led_register"]

MODE1, MODE2, LED0_ON_L, PRE_SCALE = 0x00, 0x01, 0x06, 0xFE
MODE1_RESTART, MODE1_AI, MODE1_SLEEP = 0x80, 0x20, 0x10
MODE2_OUTDRV = 0x04
FULL_OFF = 0x10      # bit 4 of LEDn_OFF_H
N_CHANNELS, MAX_TICKS = 16, 4095


def prescale_for(frequency_hz: float, oscillator_hz: float = 25_000_000.0) -> int:
    """``round(osc / (4096 f)) - 1``; at 50 Hz and 25 MHz: 25e6 / 204800 = 122.07 -> 122 - 1 = 121."""
    return round(oscillator_hz / (4096.0 * frequency_hz)) - 1


def led_register(channel: int) -> int:
    """``LEDn_ON_L``, the first of channel n's four registers."""
    return LED0_ON_L + 4 * channel


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class PCA9685Config:
    bus: int = 1                      # /dev/i2c-<bus>
    address: int = 0x40               # 7-bit I2C address
    frequency_hz: float = 50.0
    esc_channel: int = 0
    servo_channel: int = 1
    oscillator_hz: float = 25_000_000.0
    esc_pulses: PulseRange = field(default_factory=PulseRange)    # only neutral_us is used here
    servo_pulses: PulseRange = field(default_factory=PulseRange)
    full_off_on_close: bool = False   # after neutral, stop the pulse train (most ESCs then fail safe)
    neutral_hold_s: float = 0.06      # with full_off_on_close: output neutral this long before stopping

    def __post_init__(self) -> None:
        if not (_is_int(self.bus) and self.bus >= 0):
            raise ValueError(f"PCA9685Config.bus must be an integer >= 0, got {self.bus!r}")
        if not (_is_int(self.address) and 0x03 <= self.address <= 0x77):
            raise ValueError(f"PCA9685Config.address must be a 7-bit I2C address 0x03..0x77, got {self.address!r}")
        for name in ("esc_channel", "servo_channel"):
            if not (_is_int(getattr(self, name)) and 0 <= getattr(self, name) < N_CHANNELS):
                raise ValueError(f"PCA9685Config.{name} must be 0..15, got {getattr(self, name)!r}")
        if self.esc_channel == self.servo_channel:
            raise ValueError(f"PCA9685Config.esc_channel and servo_channel must differ, both are {self.esc_channel}")
        if not isinstance(self.full_off_on_close, bool):
            raise ValueError(f"PCA9685Config.full_off_on_close must be true or false, got {self.full_off_on_close!r}")
        if isinstance(self.neutral_hold_s, bool) or not (isinstance(self.neutral_hold_s, (int, float))
                                                         and 0.0 <= self.neutral_hold_s < math.inf):
            raise ValueError(f"PCA9685Config.neutral_hold_s must be a number of seconds >= 0, "
                             f"got {self.neutral_hold_s!r}")
        for name in ("frequency_hz", "oscillator_hz"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"PCA9685Config.{name} must be positive, got {value!r}")
        prescale = prescale_for(self.frequency_hz, self.oscillator_hz)
        if not 3 <= prescale <= 255:
            raise ValueError(f"PCA9685Config.frequency_hz = {self.frequency_hz} needs PRE_SCALE {prescale}, outside "
                             f"3..255 (about 24..1526 Hz at 25 MHz)")
        for name in ("esc_pulses", "servo_pulses"):
            pulses = getattr(self, name)
            if not isinstance(pulses, PulseRange):
                raise ValueError(f"PCA9685Config.{name} must be a PulseRange, got {pulses!r}")
            if pulses.neutral_us * 1e-6 * self.frequency_hz >= 1.0:
                raise ValueError(f"PCA9685Config.{name}.neutral_us = {pulses.neutral_us} us does not fit in "
                                 f"one period at {self.frequency_hz} Hz")

    @property
    def prescale(self) -> int:
        return prescale_for(self.frequency_hz, self.oscillator_hz)

    @property
    def actual_frequency_hz(self) -> float:
        """``osc / (4096 (prescale + 1))``: 25e6 / (4096 * 122) = 50.0288 Hz for the defaults."""
        return self.oscillator_hz / (4096.0 * (self.prescale + 1))


def _open_smbus(bus: int) -> Any:
    try:
        import smbus2
    except ImportError:
        raise HardwareError(f"the PCA9685 backend (I2C bus {bus}) needs smbus2: pip install smbus2") from None
    try:
        return smbus2.SMBus(bus)
    except OSError as exc:
        raise HardwareError(f"cannot open I2C bus /dev/i2c-{bus}: {exc.strerror or exc}") from exc


class PCA9685:
    """Two PCA9685 channels (ESC and servo), initialised and at neutral once constructed.

    ``bus`` is an object with the smbus2.SMBus methods ``write_byte_data``, ``read_byte_data``,
    ``write_i2c_block_data`` and ``close``; with None, ``smbus2.SMBus(config.bus)`` is opened. The
    backend owns the bus from then on: ``close()`` closes it."""

    def __init__(self, config: PCA9685Config = PCA9685Config(), *, bus: Any = None,
                 sleep: Callable[[float], None] = time.sleep):
        self.config = config
        self.prescale = config.prescale
        self.frequency_hz = config.actual_frequency_hz
        self._sleep = sleep
        self._neutral = {config.esc_channel: self.ticks(config.esc_pulses.neutral_us),
                         config.servo_channel: self.ticks(config.servo_pulses.neutral_us)}
        self._ticks: dict[int, int] = {}     # channel -> the OFF tick last written
        self._closed = False
        self._bus = _open_smbus(config.bus) if bus is None else bus
        try:
            self._init_chip()
        except BaseException:
            self._closed = True
            try:
                self._bus.close()
            except OSError:
                pass  # the error that stopped the open is the one to report
            raise

    def __repr__(self) -> str:
        c = self.config
        return f"PCA9685(bus={c.bus}, address=0x{c.address:02x}, esc={c.esc_channel}, servo={c.servo_channel})"

    def __enter__(self) -> PCA9685:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def ticks(self, us: float) -> int:
        """The OFF tick of a ``us`` pulse: ``round(us * 1e-6 * f_actual * 4096)`` clamped to 0..4095."""
        return min(MAX_TICKS, max(0, round(us * 1e-6 * self.frequency_hz * 4096.0)))

    def _where(self, what: str) -> str:
        bus, address = self.config.bus, self.config.address
        return f"PCA9685 on I2C bus {bus} (/dev/i2c-{bus}) address 0x{address:02x}, {what}"

    def _channel_name(self, channel: int) -> str:
        return f"channel {channel} (LED{channel}_ON_L 0x{led_register(channel):02x})"

    def _write_reg(self, reg: int, value: int, name: str) -> None:
        try:
            self._bus.write_byte_data(self.config.address, reg, value)
        except OSError as exc:
            raise HardwareError(f"{self._where(f'{name} (0x{reg:02x})')}: write failed: {exc}") from exc

    def _read_reg(self, reg: int, name: str) -> int:
        try:
            return int(self._bus.read_byte_data(self.config.address, reg))
        except OSError as exc:
            raise HardwareError(f"{self._where(f'{name} (0x{reg:02x})')}: read failed: {exc} (is the board "
                                f"powered and at this address? try i2cdetect -y {self.config.bus})") from exc

    def _write_channel(self, channel: int, on: int, off_l: int, off_h: int) -> None:
        try:
            self._bus.write_i2c_block_data(self.config.address, led_register(channel),
                                           [on & 0xFF, on >> 8, off_l, off_h])
        except OSError as exc:
            raise HardwareError(f"{self._where(self._channel_name(channel))}: write failed: {exc}") from exc

    def _set_ticks(self, channel: int, ticks: int) -> None:
        self._write_channel(channel, 0, ticks & 0xFF, ticks >> 8)
        self._ticks[channel] = ticks

    def _init_chip(self) -> None:
        self._read_reg(MODE1, "MODE1")          # is anything there?
        self._write_reg(MODE1, MODE1_SLEEP | MODE1_AI, "MODE1")
        self._write_reg(PRE_SCALE, self.prescale, "PRE_SCALE")
        read_back = self._read_reg(PRE_SCALE, "PRE_SCALE")
        if read_back != self.prescale:
            raise HardwareError(f"{self._where('PRE_SCALE (0xfe)')}: wrote {self.prescale}, read back {read_back}; "
                                f"is this a PCA9685?")
        self._write_reg(MODE2, MODE2_OUTDRV, "MODE2")
        for channel, ticks in self._neutral.items():
            self._set_ticks(channel, ticks)
        self._write_reg(MODE1, MODE1_AI, "MODE1")
        self._sleep(500e-6)
        self._write_reg(MODE1, MODE1_RESTART | MODE1_AI, "MODE1")

    def write(self, pulses: Pulses) -> None:
        """One block write per channel whose tick count changed; a non-finite width gives neutral."""
        if self._closed:
            raise HardwareError(f"{self!r} is closed")
        for channel, us in ((self.config.esc_channel, pulses.esc_us), (self.config.servo_channel, pulses.servo_us)):
            us = float(us)
            ticks = self.ticks(us) if math.isfinite(us) else self._neutral[channel]
            if ticks != self._ticks.get(channel):
                self._set_ticks(channel, ticks)

    def close(self) -> None:
        """Neutral on both channels; with ``full_off_on_close``, neutral held for ``neutral_hold_s`` (so
        the ESC sees it) and then full off; then close the bus. Every step is tried; the first failure
        is raised at the end."""
        if self._closed:
            return
        self._closed = True
        errors: list[HardwareError] = []

        def attempt(step: Callable[[], None]) -> None:
            try:
                step()
            except HardwareError as exc:
                errors.append(exc)

        for channel, ticks in self._neutral.items():
            attempt(lambda: self._set_ticks(channel, ticks))
        if self.config.full_off_on_close:
            if self.config.neutral_hold_s > 0.0:
                self._sleep(self.config.neutral_hold_s)
            for channel in self._neutral:
                attempt(lambda: self._write_channel(channel, 0, 0, FULL_OFF))
        try:
            self._bus.close()
        except OSError as exc:
            errors.append(HardwareError(f"{self._where('closing the bus')}: {exc}"))
        if errors:
            more = f" (and {len(errors) - 1} more failure(s))" if len(errors) > 1 else ""
            raise HardwareError(f"{errors[0]}{more}") from errors[0]


class PCA9685Neutral:
    """The failsafe's handle on the two channels (``optcar_core.stack.failsafe``): its own bus handle,
    opened when the failsafe is armed, and one block write of the neutral ticks per channel. No chip
    initialisation: the output process did that, and re-initialising would glitch both outputs."""

    def __init__(self, config: PCA9685Config = PCA9685Config(), *, bus: Any = None):
        self.config = config
        frequency = config.actual_frequency_hz
        self._neutral = {c: min(MAX_TICKS, max(0, round(p.neutral_us * 1e-6 * frequency * 4096.0)))
                         for c, p in ((config.esc_channel, config.esc_pulses),
                                      (config.servo_channel, config.servo_pulses))}
        self._bus = _open_smbus(config.bus) if bus is None else bus

    def __repr__(self) -> str:
        return f"PCA9685Neutral(bus={self.config.bus}, address=0x{self.config.address:02x})"

    def write_neutral(self, stamp_ns: int = 0) -> None:
        """Both channels to their neutral ticks; both are tried, the first failure is raised."""
        errors: list[HardwareError] = []
        for channel, ticks in self._neutral.items():
            try:
                self._bus.write_i2c_block_data(self.config.address, led_register(channel),
                                               [0, 0, ticks & 0xFF, ticks >> 8])
            except OSError as exc:
                errors.append(HardwareError(f"failsafe: PCA9685 on I2C bus {self.config.bus} address "
                                            f"0x{self.config.address:02x}, channel {channel}: write failed: {exc}"))
        if errors:
            raise errors[0]

    def close(self) -> None:
        try:
            self._bus.close()
        except OSError:
            pass
