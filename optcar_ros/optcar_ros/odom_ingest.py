"""odom_ingest: validates raw odometry, resamples it onto the 50 Hz grid, and signals resets.

Subscribes ``/odom`` (nav_msgs/Odometry, sensor-data QoS; topic parameter ``odom_topic``), publishes
``/optcar/state`` (nav_msgs/Odometry on the grid, body-frame twist) and ``/optcar/reset``
(std_msgs/String: the reason), and its counts on ``/diagnostics``. The algorithm is
``optcar_core.stack.odometry.OdometryIngest``; this node only converts messages. The node's clock
is the ingest's ``now`` (stale and future stamps), except while it reads 0 (``use_sim_time`` before
the first ``/clock``), when no stamp can be judged against it. A jump, gap or clock jump resets only
once ``confirm`` consistent samples agree; until then the sample is held and nothing is published
for it.
"""

from __future__ import annotations

from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import String

from optcar_core.stack.odometry import GridState, IngestConfig, OdometryIngest, Reset

from .common import SENSOR_QOS, STACK_QOS, Diagnostics, run_nodes
from .convert import ConversionError, odometry_to_sample, reset_to_message, seconds_to_time, state_to_odometry
from .params import check_unknown, declare_record, declare_values

__all__ = ["OdomIngestNode", "main"]

RANGES = {"dt": (0.001, 1.0), "max_age": (0.0, 60.0), "quaternion_tolerance": (0.0, 0.5),
          "jump_distance": (0.0, 1000.0), "jump_yaw": (0.0, 10.0), "clock_jump": (0.0, 1e9), "max_gap": (0.001, 10.0),
          "max_future": (0.0, 60.0), "confirm": (1, 100)}
DESCRIPTIONS = {
    "dt": "output grid period [s]",
    "max_age": "drop samples older than this against the node clock [s]; 0 disables",
    "quaternion_tolerance": "largest | |q| - 1 | accepted (then normalised)",
    "frame_id": "expected header.frame_id ('' accepts any)",
    "child_frame_id": "expected child_frame_id ('' accepts any)",
    "jump_distance": "a pose step this far [m] beyond the twist's prediction is a localisation jump (reset)",
    "jump_yaw": "a yaw step this far [rad] beyond the yaw rate's prediction is a localisation jump (reset)",
    "clock_jump": "a stamp this far [s] behind the last one is a clock jump (reset)",
    "max_gap": "a forward gap longer than this [s] is not interpolated across (reset)",
    "max_future": "drop samples stamped more than this [s] ahead of the node clock; 0 disables",
    "confirm": "consecutive consistent samples that confirm a jump, gap or clock jump before the reset "
               "(1: reset at once); until then the sample is held, unpublished",
}


class OdomIngestNode(Node):
    def __init__(self, **kwargs):
        super().__init__("odom_ingest", **kwargs)
        declare_values(self, {"odom_topic": ("/odom", "raw odometry topic (nav_msgs/Odometry)"),
                              "diagnostics_period": (1.0, "seconds of node clock between diagnostics")},
                       ranges={"diagnostics_period": (0.01, 60.0)})
        self.params = declare_record(self, IngestConfig, descriptions=DESCRIPTIONS, ranges=RANGES)
        check_unknown(self)
        self.ingest = OdometryIngest(self.params.read())
        self.state_pub = self.create_publisher(Odometry, "/optcar/state", STACK_QOS)
        self.reset_pub = self.create_publisher(String, "/optcar/reset", STACK_QOS)
        self.diagnostics = Diagnostics(self)
        self.add_on_set_parameters_callback(self.params.validate)
        topic = self.get_parameter("odom_topic").value
        self.create_subscription(Odometry, topic, self.on_odometry, SENSOR_QOS)
        self._diag_period = self.get_parameter("diagnostics_period").value
        self._last_diag = None
        self.conversion_errors = 0

    def on_odometry(self, msg: Odometry) -> None:
        now_ns = self.get_clock().now().nanoseconds
        now = now_ns * 1e-9
        dropped = sum(self.ingest.counts.dropped.values())
        try:
            sample = odometry_to_sample(msg)
            outputs = self.ingest.push(sample, now=now if now_ns else None)
        except (ConversionError, ValueError) as exc:
            self.conversion_errors += 1
            self.get_logger().warn(f"/odom message refused: {exc}", throttle_duration_sec=1.0)
            return
        frame, child = self.ingest.config.frame_id or "odom", self.ingest.config.child_frame_id or "base_link"
        for out in outputs:
            if isinstance(out, Reset):
                self.get_logger().warn(f"odometry reset: {out.reason.value} at t = {out.stamp:.3f} s")
                self.reset_pub.publish(reset_to_message(out.reason.value))
            elif isinstance(out, GridState):
                stamp = seconds_to_time(round(out.stamp / self.ingest.config.dt) * self.ingest.config.dt)
                self.state_pub.publish(state_to_odometry(stamp, out.state, frame_id=frame, child_frame_id=child))
        if sum(self.ingest.counts.dropped.values()) > dropped and self.ingest.last_drop is not None:
            self.get_logger().warn(f"odometry dropped: {self.ingest.last_drop.value}", throttle_duration_sec=1.0)
        if self.ingest.pending:
            self.get_logger().warn(f"odometry: a discontinuity held until confirmed "
                                   f"({self.ingest.pending} of {self.ingest.config.confirm} samples)",
                                   throttle_duration_sec=1.0)
        if self._last_diag is None or now - self._last_diag >= self._diag_period or now < self._last_diag:
            self._last_diag = now
            counts = self.ingest.counts.as_dict() | {"conversion_errors": self.conversion_errors,
                                                     "pending": self.ingest.pending}
            dropped = counts.get("dropped", 0) + self.conversion_errors
            self.diagnostics.publish("WARN" if dropped else "OK", f"{dropped} samples dropped", counts)


def main(args: list[str] | None = None) -> int:
    return run_nodes([OdomIngestNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
