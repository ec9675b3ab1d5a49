"""Hand driving: a joystick's axes to ``[v_cmd, steer]`` commands, rate-limited, behind a deadman.

``TeleopMapper.update(axes, buttons, dt)`` is called once per control period with the latest
``sensor_msgs/Joy`` (or ``None`` when none is fresh). While the deadman button is held:

- the speed axis ``a`` (after the deadzone ``d``: ``0`` for ``|a| < d``, else ``sign(a) (|a| - d) / (1 - d)``)
  gives ``v = a speed_max`` forward and ``v = a reverse_max`` backward;
- the steering axis gives ``steer = a steer_max``;
- each is slewed toward its target by at most ``speed_slew dt`` (m/s) and ``steer_slew dt`` (rad);
- the command is returned.

With the deadman released, or no fresh joystick message, it returns ``None`` (the node then
publishes nothing, and the output stage's mux gives the car back to autonomy or neutral) and both
slewed values start again from zero on the next press: a press never jumps to a stale speed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from ..config import bounded, check_bounds

__all__ = ["TeleopConfig", "TeleopCommand", "TeleopMapper", "deadzone"]


@dataclass(frozen=True)
class TeleopConfig:
    """The joystick layout and the limits of hand driving."""

    deadman_button: int = bounded(5, 0, 255)  # index in Joy.buttons held to drive (RB on a common gamepad)
    speed_axis: int = bounded(1, 0, 255)      # index in Joy.axes: +1 forward (left stick up)
    steer_axis: int = bounded(3, 0, 255)      # index in Joy.axes: +1 left (right stick left, ROS convention)
    invert_speed: bool = False
    invert_steer: bool = False
    speed_max: float = bounded(2.0, 0.01, 20.0)     # m/s at full forward axis
    reverse_max: float = bounded(1.0, 0.01, 10.0)   # m/s at full backward axis
    steer_max: float = bounded(0.41, 0.01, 1.5)     # rad at full axis
    speed_slew: float = bounded(2.0, 0.01, 100.0)   # m/s per s
    steer_slew: float = bounded(2.0, 0.01, 100.0)   # rad per s
    deadzone: float = bounded(0.05, 0.0, 0.9)       # |axis| below this is zero

    def __post_init__(self) -> None:
        check_bounds(self)


class TeleopCommand(NamedTuple):
    v_cmd: float   # m/s
    steer: float   # rad


def deadzone(a: float, d: float) -> float:
    """``0`` inside the deadzone, the rest rescaled to reach +-1 at the ends; non-finite gives 0."""
    if not math.isfinite(a):
        return 0.0
    a = max(-1.0, min(1.0, a))
    return 0.0 if abs(a) < d else math.copysign((abs(a) - d) / (1.0 - d), a)


def _axis(values: Sequence[float], i: int) -> float:
    return float(values[i]) if i < len(values) else 0.0


class TeleopMapper:
    """The stateful mapping (module docstring)."""

    def __init__(self, config: TeleopConfig = TeleopConfig()):
        self.config = config
        self.v = 0.0
        self.steer = 0.0

    def held(self, buttons: Sequence[int]) -> bool:
        i = self.config.deadman_button
        return i < len(buttons) and bool(buttons[i])

    def target(self, axes: Sequence[float]) -> TeleopCommand:
        c = self.config
        a = deadzone(_axis(axes, c.speed_axis), c.deadzone) * (-1.0 if c.invert_speed else 1.0)
        s = deadzone(_axis(axes, c.steer_axis), c.deadzone) * (-1.0 if c.invert_steer else 1.0)
        return TeleopCommand(a * (c.speed_max if a >= 0.0 else c.reverse_max), s * c.steer_max)

    def update(self, axes: Sequence[float] | None, buttons: Sequence[int] | None, dt: float) -> TeleopCommand | None:
        """The command for this period, or ``None`` while the deadman is not held (or no joystick)."""
        if axes is None or buttons is None or not self.held(buttons):
            self.v = self.steer = 0.0
            return None
        c = self.config
        goal = self.target(axes)
        dv, ds = c.speed_slew * dt, c.steer_slew * dt
        self.v += max(-dv, min(dv, goal.v_cmd - self.v))
        self.steer += max(-ds, min(ds, goal.steer - self.steer))
        return TeleopCommand(self.v, self.steer)
