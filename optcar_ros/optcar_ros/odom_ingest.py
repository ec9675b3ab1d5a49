"""odom_ingest: validates raw odometry, resamples it onto the 50 Hz grid, and signals resets.

Subscribes ``/odom`` (nav_msgs/Odometry, best effort like sensor data, ``odom_depth`` = 100 deep; topic
parameter ``odom_topic``), publishes
``/optcar/state`` (nav_msgs/Odometry on the grid, body-frame twist) and ``/optcar/reset``
(std_msgs/String: the reason), and its counts on ``/diagnostics``. The algorithm is
``optcar_core.stack.odometry.OdometryIngest``; this node only converts messages. The node's clock
is the ingest's ``now`` (stale and future stamps), except while it reads 0 (``use_sim_time`` before
the first ``/clock``), when no stamp can be judged against it. A jump, gap or clock jump resets only
once ``confirm`` consistent samples agree; until then the sample is held and nothing is published
for it.

A flood on ``/odom`` (a second publisher at 1 kHz of bad messages) must not cost a real sample nor
slow the loop. So ``/odom`` is read off the executor (``common.ThreadedReader``: a thread waits on this
subscription alone and takes each message as it comes), as raw bytes of which only the stamp, the
frames, the pose and the twist are read (``convert.odometry_from_cdr``), and the whole ingest runs in
that thread: a refused message costs about 0.1 ms of one thread and never wakes the executor that
runs the controller. The thread publishes ``/optcar/state``, ``/optcar/reset`` and the diagnostics.
rclpy gives no publisher per message (no publisher GID in its message info), so the accounting is by
graph: when more than ``odom_publishers`` nodes publish ``/odom`` and messages are refused, a warning
names the publishers (those that came after the first accepted sample first), and the diagnostics
hold ``publishers`` and the refusals of the last period.

The diagnostics also judge the localiser (``optcar_core.stack.odom_health``): the rate of accepted
samples over ``health.window`` seconds of node clock (below ``health.min_rate`` is a WARN) and their
latency, node clock minus header stamp (above ``health.max_latency`` is a WARN). With no sample for a
whole window the status is an ERROR: a timer on the node clock publishes it, since no sample comes
to trigger it.
"""

from __future__ import annotations

import math
import threading
import time

from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_msgs.msg import String

from optcar_core.stack.odom_health import OdomHealth, OdomHealthConfig
from optcar_core.stack.odometry import GridState, IngestConfig, OdometryIngest, OdomSample, Reset

from .common import ODOM_QOS, STACK_QOS, Diagnostics, ThreadedReader, run_nodes
from .convert import (
    ConversionError,
    odometry_from_cdr,
    odometry_to_sample,
    reset_to_message,
    seconds_to_time,
    state_to_odometry,
)
from .params import check_unknown, declare_record, declare_values

__all__ = ["OdomIngestNode", "main"]

DESCRIPTIONS = {
    "dt": "output grid period [s]",
    "max_age": "drop samples older than this against the node clock [s]",
    "quaternion_tolerance": "largest | |q| - 1 | accepted (then normalised)",
    "frame_id": "expected header.frame_id ('' accepts any)",
    "child_frame_id": "expected child_frame_id ('' accepts any)",
    "jump_distance": "a pose step this far [m] beyond the twist's prediction is a localisation jump (reset)",
    "jump_yaw": "a yaw step this far [rad] beyond the yaw rate's prediction is a localisation jump (reset)",
    "clock_jump": "a stamp this far [s] behind the last one is a clock jump (reset)",
    "max_gap": "a forward gap longer than this [s] is not interpolated across (reset)",
    "max_future": "drop samples stamped more than this [s] ahead of the node clock",
    "confirm": "consecutive consistent samples that confirm a jump, gap or clock jump before the reset "
               "(1: reset at once); until then the sample is held, unpublished",
}


HEALTH_DESCRIPTIONS = {
    "health.min_rate": "accepted odometry below this rate [Hz] over health.window is a WARN",
    "health.max_latency": "odometry arriving this long [s] after its stamp is a WARN",
    "health.window": "seconds of node clock over which rate and latency are measured",
}


class OdomIngestNode(Node):
    def __init__(self, **kwargs):
        super().__init__("odom_ingest", **kwargs)
        declare_values(self, {"odom_topic": ("/odom", "raw odometry topic (nav_msgs/Odometry)"),
                              "odom_depth": (ODOM_QOS.depth, "/odom queue depth (best effort)"),
                              "odom_publishers": (1, "nodes expected to publish /odom; more, with refused "
                                                     "messages, is a warning naming them"),
                              "diagnostics_period": (1.0, "seconds of node clock between diagnostics")},
                       ranges={"diagnostics_period": (0.01, 60.0), "odom_depth": (1, 10000),
                               "odom_publishers": (1, 100)})
        # the ranges, and the off values ("(0: off)" in the descriptions): the records' own (bounded)
        self.params = declare_record(self, IngestConfig, descriptions=DESCRIPTIONS)
        health = declare_record(self, OdomHealthConfig, prefix="health.", descriptions=HEALTH_DESCRIPTIONS)
        check_unknown(self)
        self.ingest = OdometryIngest(self.params.read())
        self.health = OdomHealth(health.read())
        self._health_lock = threading.Lock()  # the reader thread records, the executor's timer reports
        self.state_pub = self.create_publisher(Odometry, "/optcar/state", STACK_QOS)
        self.reset_pub = self.create_publisher(String, "/optcar/reset", STACK_QOS)
        self.diagnostics = Diagnostics(self)
        self.add_on_set_parameters_callback(self.params.validate)
        self._diag_period = self.get_parameter("diagnostics_period").value
        self._expected_publishers = self.get_parameter("odom_publishers").value
        self._last_diag = None
        self._last_sample: float | None = None  # node clock of the last /odom sample
        self._window = (time.monotonic(), 0, 0)  # (start, received, refused) of the accounting second
        self.window_counts = (0, 0)                # (received, refused) in the last whole second
        self.odom_publisher_names: list[str] = []
        self._first_publishers: set[str] | None = None
        self.conversion_errors = 0
        self._warned: dict[str, float] = {}
        qos = QoSProfile(history=ODOM_QOS.history, depth=self.get_parameter("odom_depth").value,
                         reliability=ODOM_QOS.reliability)
        self.reader = ThreadedReader(self, Odometry, self.get_parameter("odom_topic").value, qos, self.on_raw)
        self.create_timer(self._diag_period, self.on_diagnostics_timer)

    def on_diagnostics_timer(self) -> None:
        """The diagnostics while no sample has come for a whole ``health.window`` (the localiser
        stopped), once a period; while samples come, they bring the diagnostics themselves."""
        now = self.get_clock().now().nanoseconds * 1e-9
        last_sample, last_diag = self._last_sample, self._last_diag
        if last_sample is None or last_diag is None or now < last_sample:
            return
        if now - last_sample >= self.health.config.window and now - last_diag >= self._diag_period:
            self._last_diag = now
            self.publish_diagnostics()

    def _warn(self, key: str, text, every: float = 1.0) -> None:
        """A warning at most once per ``every`` seconds per ``key``, decided before anything is
        formatted: rclpy's own throttling inspects the caller's frames on every call (about 1 ms), which
        under a flood cost more than the whole ingest (30 us a refused message)."""
        now = time.monotonic()
        if now - self._warned.get(key, -math.inf) >= every:
            self._warned[key] = now
            self.get_logger().warn(text())

    def on_raw(self, raw: bytes) -> None:
        """The reader thread: one serialized /odom message."""
        try:
            sample = odometry_from_cdr(raw)
        except ConversionError as exc:
            self.conversion_errors += 1
            # the exception is bound as a default: ``exc`` itself is unbound once the except block ends
            self._warn("refused", lambda e=exc: f"/odom message refused: {e}")
            return
        self.on_sample(sample)

    def on_odometry(self, msg: Odometry) -> None:
        """One /odom message as a message object (what the reader does with bytes)."""
        self.on_sample(odometry_to_sample(msg))

    def on_sample(self, sample: OdomSample) -> None:
        now_ns = self.get_clock().now().nanoseconds
        now = now_ns * 1e-9
        self._last_sample = now
        dropped, accepted = sum(self.ingest.counts.dropped.values()), self.ingest.counts.accepted
        try:
            outputs = self.ingest.push(sample, now=now if now_ns else None)
        except (ConversionError, ValueError) as exc:
            self.conversion_errors += 1
            self._warn("refused", lambda e=exc: f"/odom message refused: {e}")
            return
        if now_ns and self.ingest.counts.accepted > accepted:
            with self._health_lock:
                self.health.record(sample.stamp, now)
        frame, child = self.ingest.config.frame_id or "odom", self.ingest.config.child_frame_id or "base_link"
        for out in outputs:
            if isinstance(out, Reset):
                self.get_logger().warn(f"odometry reset: {out.reason.value} at t = {out.stamp:.3f} s")
                self.reset_pub.publish(reset_to_message(out.reason.value))
            elif isinstance(out, GridState):
                stamp = seconds_to_time(round(out.stamp / self.ingest.config.dt) * self.ingest.config.dt)
                self.state_pub.publish(state_to_odometry(stamp, out.state, frame_id=frame, child_frame_id=child))
        if sum(self.ingest.counts.dropped.values()) > dropped and self.ingest.last_drop is not None:
            self._warn("dropped", lambda: f"odometry dropped: {self.ingest.last_drop.value}")
        if self.ingest.pending:
            self._warn("pending", lambda: f"odometry: a discontinuity held until confirmed "
                                          f"({self.ingest.pending} of {self.ingest.config.confirm} samples)")
        if self._first_publishers is None and self.ingest.counts.accepted:
            self._first_publishers = set(self.reader.publisher_names())
        self._account()
        if self._last_diag is None or now - self._last_diag >= self._diag_period or now < self._last_diag:
            self._last_diag = now
            self.publish_diagnostics()

    def _account(self) -> None:
        """Once a second of the steady clock (a flood can stall simulated time): the messages received
        and refused in that second, who publishes the topic, and, when there are more than
        ``odom_publishers`` and messages were refused, a warning naming the publishers and the
        diagnostics at once."""
        now = time.monotonic()
        if now - self._window[0] < 1.0:
            return
        received = self.ingest.counts.received + self.conversion_errors
        refused = sum(self.ingest.counts.dropped.values()) + self.conversion_errors
        self.window_counts = (received - self._window[1], refused - self._window[2])
        self._window = (now, received, refused)
        self.odom_publisher_names = self.reader.publisher_names()
        if self.window_counts[1] and len(self.odom_publisher_names) > self._expected_publishers:
            known = self._first_publishers or set()
            newer = [p for p in self.odom_publisher_names if p not in known]
            order = newer + [p for p in self.odom_publisher_names if p in known]
            self._warn("publishers", lambda: (
                f"{self.reader.topic}: {self.window_counts[1]} of {self.window_counts[0]} messages refused in the "
                f"last second, and {len(self.odom_publisher_names)} nodes publish it (odom_publishers = "
                f"{self._expected_publishers}): {', '.join(order)}"
                + (f"; new since the first accepted sample: {', '.join(newer)}" if newer else "")), every=5.0)
            self.publish_diagnostics()  # every second of a flood, whatever simulated time does

    def publish_diagnostics(self) -> None:
        """The counts, who publishes the topic, and the last second's received and refused messages."""
        counts = self.ingest.counts.as_dict() | {"conversion_errors": self.conversion_errors,
                                                 "pending": self.ingest.pending}
        dropped = counts.get("dropped", 0) + self.conversion_errors
        counts |= {"publishers": ",".join(self.odom_publisher_names), "last_second_received": self.window_counts[0],
                   "last_second_refused": self.window_counts[1]}
        now_ns = self.get_clock().now().nanoseconds
        with self._health_lock:
            health = self.health.status(now_ns * 1e-9)
        counts |= {"rate_hz": f"{health.rate_hz:.1f}", "latency_max_ms": f"{health.latency_max_s * 1e3:.1f}"}
        level = health.level if health.level != "OK" else "WARN" if dropped else "OK"
        self.diagnostics.publish(level, "; ".join((*health.problems, f"{dropped} samples dropped")), counts)

    def close(self) -> None:
        """Stop the reader thread; the last counts go out on the way."""
        self.reader.stop()
        if self._last_diag is not None:
            self.publish_diagnostics()
        self.reader.close()

    def destroy_node(self) -> None:
        self.reader.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_nodes([OdomIngestNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
