"""The actuation chain below MPPI: a PD velocity loop and the ESC and servo pulse-width maps.

MPPI commands ``[v_cmd, steer]``. On the car these become two RC pulse widths:

- **ESC.** A normalised drive effort ``e`` in [-1, 1] maps linearly to a pulse width:
  neutral at ``e = 0``, ``max_us`` at ``e = 1`` and ``min_us`` at ``e = -1``. Each half has its own
  slope, because RC calibrations are rarely symmetric.
- **PD velocity loop.** ``e = v_cmd / v_full + kp (v_cmd - v) + kd d(v_cmd - v)/dt``, where
  ``v_full`` is the speed that full forward effort gives in steady state: the feedforward. ``e`` is
  clamped to [-1, 1].
- **Servo.** The steering angle maps linearly onto [min_us, max_us] with ``steer_max`` at the ends.
- **Reversal.** ``reversed: true`` on either map mirrors it about neutral (effort ``e`` or angle
  ``a`` gives the pulse of ``-e`` or ``-a``), for an ESC or a servo mounted or wired the other way
  round, which is common. The inverses (``esc_effort``, ``servo_angle``) mirror back, so the mock
  vehicle and ``optcar bag to-dataset`` read reversed pulses right.
- **Slew limits.** Both pulse widths are limited in microseconds per second, and then hard-clamped
  to the calibrated range whatever the input (a non-finite input gives neutral).

The mock vehicle inverts the maps: a pulse gives back the effort or the angle, and the plant is
driven with the wheel-speed set-point ``e * v_full`` (``e * v_reverse`` below neutral).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from ..config import bounded, check_bounds

__all__ = ["PulseRange", "EscMap", "ServoMap", "PDVelocityGains", "ActuationConfig", "Pulses", "PwmController",
           "slew_toward", "esc_effort", "servo_angle", "plant_command"]


PULSE_US = (500.0, 2500.0)        # what a servo or ESC signal can be, microseconds
SLEW_US_PER_S = (1.0, 1e6)         # pulse slew limits, microseconds per second


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


@dataclass(frozen=True)
class PulseRange:
    """A calibrated pulse range in microseconds: ``min_us < neutral_us < max_us``."""

    neutral_us: float = bounded(1500.0, *PULSE_US)
    min_us: float = bounded(1000.0, *PULSE_US)
    max_us: float = bounded(2000.0, *PULSE_US)

    def __post_init__(self) -> None:
        check_bounds(self)
        if not (_finite(self.neutral_us, self.min_us, self.max_us) and self.min_us < self.neutral_us < self.max_us):
            raise ValueError(f"PulseRange needs min_us < neutral_us < max_us, got {self.min_us!r}, "
                             f"{self.neutral_us!r}, {self.max_us!r}")

    def clamp(self, us: float) -> float:
        return self.neutral_us if not math.isfinite(us) else min(self.max_us, max(self.min_us, us))

    def from_unit(self, x: float) -> float:
        """The pulse for ``x`` in [-1, 1]: neutral at 0, each half scaled to its own end (non-finite: neutral)."""
        if not math.isfinite(x):
            return self.neutral_us
        x = min(1.0, max(-1.0, x))
        half = (self.max_us - self.neutral_us) if x >= 0.0 else (self.neutral_us - self.min_us)
        return self.clamp(self.neutral_us + x * half)

    def to_unit(self, us: float) -> float:
        """The inverse of ``from_unit`` (the pulse clamped to the range first)."""
        us = self.clamp(us)
        half = (self.max_us - self.neutral_us) if us >= self.neutral_us else (self.neutral_us - self.min_us)
        return (us - self.neutral_us) / half


@dataclass(frozen=True)
class EscMap:
    pulses: PulseRange = field(default_factory=PulseRange)
    v_full: float = bounded(8.0, 0.1, 100.0)     # m/s at full forward effort, steady state (the feedforward scale)
    v_reverse: float = bounded(2.0, 0.1, 100.0)  # m/s at full reverse effort
    slew_us_per_s: float = bounded(4000.0, *SLEW_US_PER_S)
    reversed: bool = False     # forward effort gives pulses below neutral (an ESC wired the other way)

    def __post_init__(self) -> None:
        check_bounds(self)
        if not isinstance(self.reversed, bool):
            raise ValueError(f"EscMap.reversed must be true or false, got {self.reversed!r}")

    @property
    def sign(self) -> float:
        return -1.0 if self.reversed else 1.0

    def to_us(self, effort: float) -> float:
        return self.pulses.from_unit(self.sign * effort)


@dataclass(frozen=True)
class ServoMap:
    pulses: PulseRange = field(default_factory=PulseRange)
    steer_max: float = bounded(0.41, 0.01, 1.5)  # rad at max_us (and -steer_max at min_us)
    slew_us_per_s: float = bounded(6000.0, *SLEW_US_PER_S)
    reversed: bool = False     # a left (positive) angle gives pulses below neutral: a reversed servo

    def __post_init__(self) -> None:
        check_bounds(self)
        if not isinstance(self.reversed, bool):
            raise ValueError(f"ServoMap.reversed must be true or false, got {self.reversed!r}")

    @property
    def sign(self) -> float:
        return -1.0 if self.reversed else 1.0

    def to_us(self, angle: float) -> float:
        return self.pulses.from_unit(self.sign * angle / self.steer_max)


@dataclass(frozen=True)
class PDVelocityGains:
    # kp: effort per m/s of speed error: 0 leaves the feedforward alone, which is what the
    # DBM's wheel model assumes (d_w = v_cmd); with kp > 0 the speed loop becomes stiffer than MPPI
    # predicts. Raise it a little on a car whose ESC calibration (v_full) is off.
    kp: float = bounded(0.0, 0.0, 100.0)
    kd: float = bounded(0.0, 0.0, 100.0)  # effort per m/s^2

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclass(frozen=True)
class ActuationConfig:
    esc: EscMap = field(default_factory=EscMap)
    servo: ServoMap = field(default_factory=ServoMap)
    gains: PDVelocityGains = field(default_factory=PDVelocityGains)


class Pulses(NamedTuple):
    esc_us: float
    servo_us: float


class PwmController:
    """The stateful chain: PD loop, maps and slew limits. ``neutral()`` forgets the loop's history."""

    def __init__(self, config: ActuationConfig = ActuationConfig()):
        self.config = config
        self.neutral()

    def neutral(self) -> Pulses:
        c = self.config
        self._last = Pulses(c.esc.pulses.neutral_us, c.servo.pulses.neutral_us)
        self._last_error: float | None = None
        return self._last

    def update(self, v_cmd: float, steer: float, v_measured: float, dt: float) -> Pulses:
        c = self.config
        if not (math.isfinite(v_cmd) and math.isfinite(v_measured) and dt > 0.0):
            self._last_error = None
            target = Pulses(c.esc.pulses.neutral_us, self._last.servo_us)
        else:
            error = v_cmd - v_measured
            d_error = 0.0 if self._last_error is None else (error - self._last_error) / dt
            self._last_error = error
            scale = c.esc.v_full if v_cmd >= 0.0 else c.esc.v_reverse
            effort = v_cmd / scale + c.gains.kp * error + c.gains.kd * d_error
            target = Pulses(c.esc.to_us(effort), c.servo.to_us(steer))
        self._last = slew_toward(self._last, target, dt, c)
        return self._last


def slew_toward(previous: Pulses, target: Pulses, dt: float, config: ActuationConfig) -> Pulses:
    """``target`` as far as the slew limits allow in ``dt`` s from ``previous``, clamped to the ranges."""
    def slew(last: float, goal: float, step: float) -> float:
        return last + min(step, max(-step, goal - last))

    esc = slew(previous.esc_us, target.esc_us, config.esc.slew_us_per_s * dt)
    servo = slew(previous.servo_us, target.servo_us, config.servo.slew_us_per_s * dt)
    return Pulses(config.esc.pulses.clamp(esc), config.servo.pulses.clamp(servo))


def esc_effort(us: float, esc: EscMap) -> float:
    """The effort in [-1, 1] that a pulse width stands for (inverse of ``EscMap.to_us``)."""
    return esc.sign * esc.pulses.to_unit(us)


def servo_angle(us: float, servo: ServoMap) -> float:
    """The steering angle that a pulse width stands for (inverse of ``ServoMap.to_us``)."""
    return servo.sign * servo.steer_max * servo.pulses.to_unit(us)


def plant_command(pulses: Pulses, config: ActuationConfig) -> tuple[float, float]:
    """``[d_w, steer]`` for a plant driven by these pulses (what the mock vehicle applies)."""
    effort = esc_effort(pulses.esc_us, config.esc)
    d_w = effort * (config.esc.v_full if effort >= 0.0 else config.esc.v_reverse)
    return d_w, servo_angle(pulses.servo_us, config.servo)
