"""history_buffer: the last M grid states and the commands applied in them, for the controller.

Subscribes ``/optcar/state`` (nav_msgs/Odometry), the commands (sensor_msgs/JointState on
``command_topic``: ``/optcar/cmd_applied`` from pwm_output on the car and in the simulation, so that
teleop's commands and the neutral of a disengaged car are what the history holds; ``/optcar/cmd``
where no pwm_output runs, as in replay) and
``/optcar/reset`` (std_msgs/String); publishes ``/optcar/history`` (std_msgs/Float32MultiArray,
``(n+1) x 15``: the layout is in ``optcar_core.stack.history``) after every state, and
``/optcar/history_valid`` (std_msgs/Bool: full and consecutive). A reset clears it. The pairing is
``optcar_core.stack.history.HistoryAssembler``; this node only converts messages.
"""

from __future__ import annotations

from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float32MultiArray, String

from optcar_core.stack.history import HistoryAssembler, HistoryConfig, pack

from .common import STACK_QOS, Diagnostics, run_nodes
from .convert import ConversionError, history_to_message, message_to_command, odometry_to_sample
from .params import check_unknown, declare_record, declare_values

__all__ = ["HistoryBufferNode", "main"]


class HistoryBufferNode(Node):
    def __init__(self, **kwargs):
        super().__init__("history_buffer", **kwargs)
        declare_values(self, {"command_topic": ("/optcar/cmd", "the commands to record: /optcar/cmd_applied (what "
                                                               "pwm_output acted on) where pwm_output runs, else "
                                                               "/optcar/cmd (the controller's, as in replay)"),
                              "diagnostics_period": (1.0, "seconds of node clock between diagnostics")},
                       ranges={"diagnostics_period": (0.01, 60.0)})
        grid = declare_record(self, HistoryConfig, descriptions={"steps": "M: history length in grid steps",
                                                                 "dt": "grid period [s]"}).read()
        check_unknown(self)
        self.assembler = HistoryAssembler(grid.steps, dt=grid.dt)
        self.history_pub = self.create_publisher(Float32MultiArray, "/optcar/history", STACK_QOS)
        self.valid_pub = self.create_publisher(Bool, "/optcar/history_valid", STACK_QOS)
        self.diagnostics = Diagnostics(self)
        # The executor serves ready subscriptions in creation order. odom_ingest publishes a reset just
        # before the state that caused it: with the reset subscription first, a reset that arrives with
        # its state clears the history before that state is appended (and not after, which would publish
        # one history spanning the jump and then drop the new segment's first state). A command waiting
        # beside a state answers an earlier state: with the command subscription before the state's, the
        # previous state enters the ring with its own command, not the one before (on a busy CPU the
        # other order put a_{k-2} in a_{k-1}'s place now and then, which the DBM's delay buffer and the
        # FKD's context read).
        self.create_subscription(String, "/optcar/reset", self.on_reset, STACK_QOS)
        self.command_topic = self.get_parameter("command_topic").value
        self.create_subscription(JointState, self.command_topic, self.on_command, STACK_QOS)
        self.create_subscription(Odometry, "/optcar/state", self.on_state, STACK_QOS)
        self.refused = 0
        self.resets = 0
        self._diag_period = self.get_parameter("diagnostics_period").value
        self._last_diag = None

    def on_command(self, msg: JointState) -> None:
        try:
            stamp, action = message_to_command(msg, topic=self.command_topic)
            self.assembler.on_command(stamp, action)
        except (ConversionError, ValueError) as exc:
            self.refused += 1
            self.get_logger().warn(f"{self.command_topic} refused: {exc}", throttle_duration_sec=1.0)

    def on_reset(self, msg: String) -> None:
        self.resets += 1
        self.get_logger().info(f"history cleared: {msg.data}")
        self.assembler.clear()

    def on_state(self, msg: Odometry) -> None:
        try:
            sample = odometry_to_sample(msg)
            self.assembler.on_state(sample.stamp, sample.state)
        except (ConversionError, ValueError) as exc:
            self.refused += 1
            self.get_logger().warn(f"/optcar/state refused: {exc}", throttle_duration_sec=1.0)
            return
        snapshot = self.assembler.snapshot()
        if snapshot is None:
            return
        self.history_pub.publish(history_to_message(msg.header.stamp, pack(snapshot)))
        self.valid_pub.publish(Bool(data=bool(snapshot.valid)))
        now = sample.stamp
        if self._last_diag is None or now - self._last_diag >= self._diag_period or now < self._last_diag:
            self._last_diag = now
            values = dict(self.assembler.counts) | {"rows": len(snapshot.stamps), "valid": snapshot.valid,
                                                    "refused": self.refused, "resets": self.resets}
            level = "OK" if snapshot.valid else "WARN"
            self.diagnostics.publish(level, "full" if snapshot.valid else
                                     f"filling: {len(snapshot.stamps)}/{self.assembler.steps} steps", values)


def main(args: list[str] | None = None) -> int:
    return run_nodes([HistoryBufferNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
