"""pwm_output: the PD velocity loop and the calibrated ESC/servo pulse maps, behind a steady-clock watchdog.

Subscribes ``/optcar/cmd`` (sensor_msgs/JointState) and ``/optcar/state`` (nav_msgs/Odometry: the
measured speed for the PD loop). Each command becomes two pulse widths (``optcar_core.control.pwm``:
feedforward + PD on the speed error, calibrated maps, slew limits, hard clamps to the calibrated
range), written to the backend:

- ``topic``: ``/optcar/pwm`` (sensor_msgs/JointState, joints ``esc`` and ``servo``, position in
  microseconds), for a microcontroller bridge and the mock vehicle;
- ``sysfs``: Linux sysfs PWM (``/sys/class/pwm/pwmchipN``, as on a Jetson header);
- ``pca9685``: a PCA9685 over I2C (smbus2).

The watchdog runs on the steady clock, whatever ``use_sim_time`` says: with no fresh command or no
fresh state for ``watchdog_timeout`` seconds both outputs go to neutral, and stay there (re-sent every
``neutral_resend`` s) until commands and states flow again. A neutral pulse is stamped with the last
command's stamp, so a lockstep simulator does not take it for the next step's command.
"""

from __future__ import annotations

import time

from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState

from optcar_core.control.pwm import ActuationConfig, Pulses, PwmController
from optcar_core.stack.watchdog import Watchdog

from .common import STACK_QOS, Diagnostics, run_nodes
from .convert import ConversionError, message_to_command, odometry_to_sample, pulses_to_message
from .params import ParameterError, check_unknown, declare_record, declare_values

__all__ = ["PwmOutputNode", "main", "ACTUATION_RANGES"]

BACKENDS = ("topic", "sysfs", "pca9685")
ACTUATION_RANGES = {
    **{f"actuation.{m}.pulses.{f}": (500.0, 2500.0) for m in ("esc", "servo") for f in ("neutral_us", "min_us", "max_us")},
    "actuation.esc.v_full": (0.1, 100.0), "actuation.esc.v_reverse": (0.1, 100.0),
    "actuation.esc.slew_us_per_s": (1.0, 1e6), "actuation.servo.steer_max": (0.01, 1.5),
    "actuation.servo.slew_us_per_s": (1.0, 1e6), "actuation.gains.kp": (0.0, 100.0), "actuation.gains.kd": (0.0, 100.0),
}


class PwmOutputNode(Node):
    def __init__(self, *, clock=time.monotonic, **kwargs):
        super().__init__("pwm_output", **kwargs)
        declare_values(self, {
            "backend": ("topic", "'topic' (/optcar/pwm), 'sysfs' or 'pca9685'"),
            "watchdog_timeout": (0.1, "[s, steady clock] no fresh command or state for this long: neutral"),
            "neutral_resend": (0.1, "[s, steady clock] while the watchdog holds neutral, re-send it this often"),
            "period": (0.02, "[s] control period, the PD loop's dt"),
            "sysfs.root": ("/sys/class/pwm", "sysfs PWM root"), "sysfs.chip": (0, "pwmchip number"),
            "sysfs.esc_channel": (0, "ESC channel"), "sysfs.servo_channel": (1, "servo channel"),
            "sysfs.period_ns": (20_000_000, "PWM period [ns]"),
            "pca9685.bus": (1, "I2C bus number (/dev/i2c-N)"), "pca9685.address": (0x40, "I2C address"),
            "pca9685.frequency_hz": (50.0, "PWM frequency [Hz]"), "pca9685.esc_channel": (0, "ESC channel"),
            "pca9685.servo_channel": (1, "servo channel"),
        }, ranges={"watchdog_timeout": (0.001, 10.0), "neutral_resend": (0.001, 10.0), "period": (0.001, 1.0),
                   "pca9685.address": (0x03, 0x77), "pca9685.frequency_hz": (24.0, 1526.0)},
            live=("watchdog_timeout",))
        self.params = declare_record(self, ActuationConfig, prefix="actuation.", ranges=ACTUATION_RANGES)
        check_unknown(self)
        self.actuation = self.params.read()
        self.backend_name = self.get_parameter("backend").value
        if self.backend_name not in BACKENDS:
            raise ParameterError(f"node 'pwm_output': parameter 'backend' must be one of {', '.join(BACKENDS)}, "
                                 f"got {self.backend_name!r}")
        self.period = self.get_parameter("period").value
        self.resend = self.get_parameter("neutral_resend").value
        self._steady = clock
        self.watchdog = Watchdog(self.get_parameter("watchdog_timeout").value, clock=clock)
        self.add_on_set_parameters_callback(self._on_set)
        self.pwm = PwmController(self.actuation)
        self.pulses = self.pwm.neutral()
        self.hardware = None
        self.pwm_pub = None
        if self.backend_name == "topic":
            self.pwm_pub = self.create_publisher(JointState, "/optcar/pwm", STACK_QOS)
        else:
            self.hardware = self._open_hardware()
        self.diagnostics = Diagnostics(self)
        self.create_subscription(JointState, "/optcar/cmd", self.on_command, STACK_QOS)
        self.create_subscription(Odometry, "/optcar/state", self.on_state, STACK_QOS)
        self.create_timer(0.01, self.check_watchdog, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.v_measured = float("nan")
        self.last_stamp = None
        self.holding_neutral = True
        self.watchdog_trips = 0
        self._last_neutral = -float("inf")
        self.commands = 0

    def _open_hardware(self):
        from optcar_core.hardware import open_backend

        a = self.actuation
        prefix = f"{self.backend_name}."
        options = {name[len(prefix):]: self.get_parameter(name).value
                   for name in self._parameters if name.startswith(prefix)}
        return open_backend(self.backend_name, **options, esc_pulses=a.esc.pulses, servo_pulses=a.servo.pulses)

    def _on_set(self, params):
        result = self.params.validate(params)
        if not result.successful:
            return result
        for p in params:
            if p.name == "watchdog_timeout":
                if not (isinstance(p.value, float) and p.value > 0.0):
                    result.successful, result.reason = False, "watchdog_timeout must be a positive number of seconds"
                    return result
                self.watchdog = Watchdog(p.value, clock=self._steady)
        return result

    def on_state(self, msg: Odometry) -> None:
        try:
            self.v_measured = float(odometry_to_sample(msg).state[7])  # body-frame vx
        except (ConversionError, ValueError):
            return
        self.watchdog.feed("state")

    def on_command(self, msg: JointState) -> None:
        try:
            stamp, (v_cmd, steer) = message_to_command(msg)
        except ConversionError as exc:
            self.get_logger().warn(f"/optcar/cmd refused: {exc}", throttle_duration_sec=1.0)
            return
        self.watchdog.feed("command")
        self.last_stamp = msg.header.stamp
        self.commands += 1
        if not self.watchdog.ok:  # a command without a fresh state: stay neutral
            return
        if self.holding_neutral:
            self.get_logger().info("commands and states are fresh: driving")
            self.holding_neutral = False
        self.pulses = self.pwm.update(float(v_cmd), float(steer), self.v_measured, self.period)
        self._write(msg.header.stamp, self.pulses)

    def check_watchdog(self) -> None:
        stale = self.watchdog.stale()
        if not stale:
            return
        now = self._steady()
        if not self.holding_neutral:
            self.watchdog_trips += 1
            self.get_logger().warn(f"watchdog: no fresh {' or '.join(stale)} for {self.watchdog.timeout} s: neutral")
            self.holding_neutral = True
            self.pulses = self.pwm.neutral()
            self._last_neutral = -float("inf")
        if now - self._last_neutral >= self.resend:
            self._last_neutral = now
            stamp = self.last_stamp if self.last_stamp is not None else self.get_clock().now().to_msg()
            self._write(stamp, self.pulses)
            self.diagnostics.publish("WARN", f"neutral: no fresh {' or '.join(stale)}", self._values())

    def _write(self, stamp, pulses: Pulses) -> None:
        if self.pwm_pub is not None:
            self.pwm_pub.publish(pulses_to_message(stamp, pulses.esc_us, pulses.servo_us))
        else:
            self.hardware.write(pulses)

    def _values(self) -> dict:
        return {"esc_us": self.pulses.esc_us, "servo_us": self.pulses.servo_us, "commands": self.commands,
                "watchdog_trips": self.watchdog_trips, "backend": self.backend_name}

    def close(self) -> None:
        """Neutral on the way out, and release the hardware."""
        neutral = self.pwm.neutral()
        if self.hardware is not None:
            self.hardware.close()
        elif self.pwm_pub is not None and self.last_stamp is not None:
            self._write(self.last_stamp, neutral)


def main(args: list[str] | None = None) -> int:
    return run_nodes([PwmOutputNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
