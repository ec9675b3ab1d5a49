"""teleop: a joystick (``/joy``, sensor_msgs/Joy) to ``/optcar/teleop/cmd``, rate-limited, behind its own deadman.

Every ``1 / rate_hz`` s of the steady clock the latest joystick message goes through
``optcar_core.stack.teleop.TeleopMapper``: while the deadman button (``deadman_button``) is held and
the joystick is fresh (a message within ``joy_timeout``), the speed and steering axes become a command
(``[v_cmd, steer]``, slewed by ``speed_slew`` and ``steer_slew``), published on ``/optcar/teleop/cmd``
in the layout of ``/optcar/cmd`` (JointState ``drive`` velocity, ``steering`` position), stamped with
the node clock. With the deadman released or the joystick silent it publishes nothing: pwm_output's
mux (``stack.engage.CommandMux``) lets teleop win while its commands are fresh and gives the car back
to autonomy (or neutral) ``mux.teleop_timeout`` after the last one.

Teleop does not engage the car: pwm_output's ``~/engage`` and its deadman gate teleop as they gate
autonomy. For hand driving with one button, give ``engage.deadman_button`` (pwm_output) and this
node's ``deadman_button`` the same index; with two, autonomy drives while only the engage deadman is
held, and teleop takes over while its own is held too.
"""

from __future__ import annotations

import time

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState, Joy

from optcar_core.stack.teleop import TeleopConfig, TeleopMapper

from .common import SENSOR_QOS, STACK_QOS, Diagnostics, run_nodes
from .convert import command_to_message, message_to_joy
from .params import check_unknown, declare_record, declare_values
from .pwm_output import TELEOP_TOPIC

__all__ = ["TeleopNode", "main"]

TELEOP_DESCRIPTIONS = {
    "deadman_button": "index in Joy.buttons held to drive by hand (RB on a common gamepad)",
    "speed_axis": "index in Joy.axes of the speed: +1 forward",
    "steer_axis": "index in Joy.axes of the steering: +1 left",
    "invert_speed": "flip the speed axis", "invert_steer": "flip the steering axis",
    "speed_max": "[m/s] at full forward axis", "reverse_max": "[m/s] at full backward axis",
    "steer_max": "[rad] at full steering axis", "speed_slew": "[m/s per s] speed rate limit",
    "steer_slew": "[rad per s] steering rate limit", "deadzone": "|axis| below this is zero",
}


class TeleopNode(Node):
    def __init__(self, *, clock=time.monotonic, **kwargs):
        super().__init__("teleop", **kwargs)
        declare_values(self, {
            "joy_topic": ("/joy", "sensor_msgs/Joy to drive from"),
            "rate_hz": (50.0, "[Hz, steady clock] commands this often while the deadman is held"),
            "joy_timeout": (0.25, "[s, steady clock] no joystick message for this long: stop publishing"),
        }, ranges={"rate_hz": (1.0, 500.0), "joy_timeout": (0.01, 10.0)})
        self.params = declare_record(self, TeleopConfig, descriptions=TELEOP_DESCRIPTIONS)  # ranges: the record's
        check_unknown(self)
        self.mapper = TeleopMapper(self.params.read())
        self.period = 1.0 / self.get_parameter("rate_hz").value
        self.joy_timeout = self.get_parameter("joy_timeout").value
        self._steady = clock
        self._joy: tuple[list[float], list[int]] | None = None
        self._joy_at = -float("inf")
        self._last_tick: float | None = None
        self._last_diag = -float("inf")
        self.published = 0
        self.pub = self.create_publisher(JointState, TELEOP_TOPIC, STACK_QOS)
        self.diagnostics = Diagnostics(self)
        # best effort: matches joy_node (reliable) and best-effort joystick drivers alike
        self.create_subscription(Joy, self.get_parameter("joy_topic").value, self.on_joy, SENSOR_QOS)
        self.create_timer(self.period, self.tick, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def on_joy(self, msg: Joy) -> None:
        self._joy = message_to_joy(msg)
        self._joy_at = self._steady()

    def tick(self) -> None:
        now = self._steady()
        dt = self.period if self._last_tick is None else min(max(now - self._last_tick, 0.0), 5 * self.period)
        self._last_tick = now
        fresh = self._joy is not None and now - self._joy_at <= self.joy_timeout
        joy = self._joy if fresh else None
        axes, buttons = joy if joy is not None else (None, None)
        command = self.mapper.update(axes, buttons, dt)
        if command is not None:
            self.pub.publish(command_to_message(self.get_clock().now().to_msg(), command))
            self.published += 1
        if now - self._last_diag >= 1.0:
            self._last_diag = now
            what = (f"driving: {command.v_cmd:+.2f} m/s, {command.steer:+.3f} rad" if command is not None else
                    "deadman released" if fresh else "no joystick")
            self.diagnostics.publish("OK" if fresh else "WARN", what,
                                     {"published": self.published, "held": command is not None,
                                      "joy_age": now - self._joy_at})


def main(args: list[str] | None = None) -> int:
    return run_nodes([TeleopNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
