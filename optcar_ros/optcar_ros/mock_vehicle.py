"""mock_vehicle: the terrain plant (or the DBM) on the ROS graph, driven by pulse widths.

Subscribes ``/optcar/pwm`` (sensor_msgs/JointState, microseconds) and inverts the ESC and servo maps
(``optcar_core.stack.mock_vehicle.MockVehicle``); publishes ``/odom`` (nav_msgs/Odometry at
``odom_rate_hz``, optional noise and latency).

Lockstep (``lockstep: true``, for closed-loop tests): the node owns time. It publishes ``/clock``
and advances the plant by ``dt`` only once the pulses for the current step have arrived (a
``/optcar/pwm`` message stamped at or after the current step), so a run is deterministic and does
not depend on CPU speed. Every other node runs with ``use_sim_time``. Pulses stamped earlier (the
watchdog's neutral) are held but do not advance time; if nothing arrives for ``lockstep_timeout``
seconds of wall time the step advances with the held pulses and is counted. Pulses stamped after the
current step cannot answer any state yet published: they are refused and counted (``foreign_pulses``),
so a stray stack on the same domain cannot drive a run. It starts once
``/odom`` has ``odom_subscribers`` subscribers and ``/optcar/pwm`` a publisher (plus
``start_delay`` for the rest of the graph to connect), and with ``seconds > 0`` it ends after that
much simulated time.

Without lockstep it steps on a wall-clock timer and stamps odometry with the wall clock at each step,
so a stall of this process (SIGSTOP, a hung localiser) shows downstream as a gap in wall-clock stamps.
"""

from __future__ import annotations

import time

from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from optcar_core.stack.mock_vehicle import MockVehicle, MockVehicleConfig

from .common import STACK_QOS, Diagnostics, run_nodes
from .convert import ConversionError, message_to_pulses, seconds_to_time, state_to_odometry, time_to_seconds
from .params import check_unknown, declare_record, declare_values

__all__ = ["MockVehicleNode", "main"]


class MockVehicleNode(Node):
    def __init__(self, **kwargs):
        super().__init__("mock_vehicle", **kwargs)
        declare_values(self, {
            "lockstep": (True, "advance only when the step's pulses arrived, and publish /clock"),
            "seconds": (0.0, "simulated seconds to run, then exit (0: run until stopped)"),
            "lockstep_timeout": (2.0, "[s, wall] advance with the held pulses after this long without them"),
            "start_delay": (1.0, "[s, wall] after the graph is connected, before the first step"),
            "odom_topic": ("/odom", "odometry topic"),
            "odom_subscribers": (1, "start once the odometry topic has this many subscribers (2 with a recorder)"),
            "frame_id": ("odom", "odometry frame"), "child_frame_id": ("base_link", "body frame"),
        }, ranges={"seconds": (0.0, 1e7), "lockstep_timeout": (0.01, 600.0), "start_delay": (0.0, 60.0),
                   "odom_subscribers": (1, 100)})
        self.params = declare_record(self, MockVehicleConfig)  # the ranges: the records' own (bounded)
        check_unknown(self)
        self.config = self.params.read()
        self.vehicle = MockVehicle(self.config)
        self.lockstep = self.get_parameter("lockstep").value
        self.seconds = self.get_parameter("seconds").value
        self.timeout = self.get_parameter("lockstep_timeout").value
        self.start_delay = self.get_parameter("start_delay").value
        self.frames = (self.get_parameter("frame_id").value, self.get_parameter("child_frame_id").value)
        self.add_on_set_parameters_callback(self.params.validate)
        self.odom_pub = self.create_publisher(Odometry, self.get_parameter("odom_topic").value, STACK_QOS)
        self.clock_pub = self.create_publisher(ClockMsg, "/clock", STACK_QOS) if self.lockstep else None
        self.diagnostics = Diagnostics(self)
        self.create_subscription(JointState, "/optcar/pwm", self.on_pwm, STACK_QOS)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.lockstep:
            self.create_timer(0.01, self.supervise, clock=steady)
        else:
            self.create_timer(self.config.dt, self.step_realtime, clock=steady)
        self.t0 = 0.0 if self.lockstep else time.time()
        self.started = False
        self.connected_at = None
        self.waiting_since = None
        self.steps = 0
        self.timeouts = 0
        self.foreign = 0  # pulses refused for a stamp after the current step (lockstep)
        self.finished = False
        self.exit_status = 0

    # --- lockstep --------------------------------------------------------------------------------------

    def supervise(self) -> None:
        now = time.monotonic()
        if not self.started:
            ready = (self.odom_pub.get_subscription_count() >= self.get_parameter("odom_subscribers").value
                     and self.count_publishers("/optcar/pwm") > 0)
            if not ready:
                self.connected_at = None
                return
            if self.connected_at is None:
                self.connected_at = now
                self.get_logger().info("stack connected; starting after the start delay")
            if now - self.connected_at < self.start_delay:
                return
            self.started = True
            self._publish(self.vehicle.initial_odometry())
            self.waiting_since = now
            return
        if not self.finished and now - self.waiting_since > self.timeout:
            self.timeouts += 1
            self.get_logger().warn(f"no pulses for t = {self.vehicle.time:.2f} s within {self.timeout} s: "
                                   "advancing with the held pulses")
            self._advance()

    def on_pwm(self, msg: JointState) -> None:
        try:
            _, esc_us, servo_us = message_to_pulses(msg)
        except ConversionError as exc:
            self.get_logger().warn(f"/optcar/pwm refused: {exc}", throttle_duration_sec=1.0)
            return
        stamp = time_to_seconds(msg.header.stamp)
        if self.lockstep and self.started and stamp > self.vehicle.time + 0.5 * self.config.dt:
            # No stack of this run can answer a state that was never published: these pulses come from
            # another process on this domain (a run that has not stopped), and would drive this one.
            self.foreign += 1
            self.get_logger().warn(f"/optcar/pwm stamped {stamp:.3f} s, after the current step "
                                   f"({self.vehicle.time:.3f} s): refused (another stack on this ROS domain?)",
                                   throttle_duration_sec=1.0)
            return
        self.vehicle.apply_pulses(esc_us, servo_us)
        if self.lockstep and self.started and not self.finished:
            # The stack plans from the newest odometry it has: latency seconds behind the plant.
            if stamp >= self.vehicle.time - self.config.latency - 0.25 * self.config.dt:
                self._advance()

    def _advance(self) -> None:
        samples = self.vehicle.advance()
        self.steps += 1
        while not samples and not self._done():  # nothing delivered yet (latency): no command to wait for
            samples = self.vehicle.advance()
            self.steps += 1
        self._publish(samples)
        self.waiting_since = time.monotonic()
        if self._done():
            self.finished = True
            self.diagnostics.publish("OK", "run complete", self._values())
            self.get_logger().info(f"run complete: {self.steps} steps, {self.timeouts} lockstep timeouts")

    def _done(self) -> bool:
        return self.seconds > 0.0 and self.vehicle.time >= self.seconds - 1e-9

    # --- real time -----------------------------------------------------------------------------------------

    def step_realtime(self) -> None:
        if self.finished:
            return
        self._advance()

    def _publish(self, samples) -> None:
        if not self.lockstep:
            # Real time: odometry carries the wall clock, as a localiser's does. After a stall of this process
            # (the plant waits meanwhile) the stamps jump ahead with the wall clock: a gap, not old stamps.
            self.t0 = time.time() - self.vehicle.time
        if self.clock_pub is not None:
            self.clock_pub.publish(ClockMsg(clock=seconds_to_time(self.t0 + self.vehicle.time)))
        for sample in samples:
            self.odom_pub.publish(state_to_odometry(self.t0 + sample.stamp, sample.state, frame_id=self.frames[0],
                                                    child_frame_id=self.frames[1]))
        if self.steps % 50 == 0:
            self.diagnostics.publish("OK", f"t = {self.vehicle.time:.2f} s", self._values())
        if self.seconds > 0.0 and self.steps % PROGRESS_STEPS == 0:  # launch_scripts show these as progress
            self.get_logger().info(f"progress: {self.vehicle.time:.1f} / {self.seconds:.1f} s simulated, "
                                   f"{self.steps} steps, {self.timeouts} lockstep timeouts")

    def _values(self) -> dict:
        return {"time": round(self.vehicle.time, 6), "steps": self.steps, "lockstep_timeouts": self.timeouts,
                "foreign_pulses": self.foreign, "esc_us": self.vehicle.pulses.esc_us,
                "servo_us": self.vehicle.pulses.servo_us}


PROGRESS_STEPS = 125  # a progress log line every 125 steps (2.5 s simulated at dt = 0.02)


def main(args: list[str] | None = None) -> int:
    return run_nodes([MockVehicleNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
