"""pwm_failsafe: the output stage's second path to neutral, as a process of its own.

``pwm_output`` starts it (``optcar_core.stack.failsafe.FailsafeLink``) once its backend is open, as
``python -m optcar_ros.failsafe --heartbeat-fd N --config JSON``; it is not started by hand. It is
``optcar_core.stack.failsafe.main`` with one more neutral writer: for the ``topic`` backend, a node
``pwm_failsafe`` with its own publisher on ``/optcar/pwm``; ``sysfs`` and ``pca9685`` get the core's
hardware writers, and rclpy is not loaded for them. A neutral message on the topic carries the stamp
of the last command, as the watchdog's neutral does, so a lockstep simulator holds it without taking
it for the next step's command. Its log lines go to stderr (the output process's log).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from optcar_core.stack import failsafe as core

__all__ = ["TopicNeutral", "neutral_message", "open_writer", "main", "PWM_JOINTS"]

PWM_JOINTS = ("esc", "servo")  # convert.PWM_JOINTS


def neutral_message(joint_state: type, esc_us: float, servo_us: float):
    """The ``/optcar/pwm`` message of these pulses (stamp zero), in ``convert.pulses_to_message``'s layout."""
    return joint_state(name=list(PWM_JOINTS), position=[float(esc_us), float(servo_us)])


class TopicNeutral:
    """Neutral on the ``topic`` backend: ``/optcar/pwm`` from a node of this process's own.

    The one message it sends is built here, in the layout of ``convert.pulses_to_message`` (joints
    ``esc`` and ``servo``, ``position`` in microseconds; a test checks that both agree), rather than
    through ``convert``: that module loads the core's torch backend, which would cost this small
    process seconds of start-up and hundreds of MB."""

    def __init__(self, topic: str, esc_us: float, servo_us: float):
        import rclpy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState

        from .common import STACK_QOS

        rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)  # SIGINT stays ignored
        self._rclpy = rclpy
        self.node = rclpy.create_node("pwm_failsafe")
        self.pub = self.node.create_publisher(JointState, topic, STACK_QOS)
        self.message = neutral_message(JointState, esc_us, servo_us)

    def write_neutral(self, stamp_ns: int) -> None:
        self.message.header.stamp.sec, self.message.header.stamp.nanosec = divmod(max(0, int(stamp_ns)), 10**9)
        self.pub.publish(self.message)

    def close(self) -> None:
        self.node.destroy_node()
        if self._rclpy.ok():
            self._rclpy.shutdown()


def open_writer(config: Mapping[str, Any]):
    """The neutral writer that the JSON ``config`` names: ``topic`` here, the hardware in the core."""
    if config.get("backend") == "topic":
        esc, servo = config["neutral"]
        return TopicNeutral(config["topic"], esc, servo)
    return core.open_hardware_writer(config)


def main(argv: list[str] | None = None) -> int:
    return core.main(argv, open_writer)


if __name__ == "__main__":
    raise SystemExit(main())
