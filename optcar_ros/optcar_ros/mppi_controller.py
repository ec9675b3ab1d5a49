"""mppi_controller: MPPI at 50 Hz over the history, publishing the command and what it predicted.

Subscribes ``/optcar/history`` (std_msgs/Float32MultiArray) and, with ``reference.kind: topic``,
``/optcar/reference`` (nav_msgs/Path, transient-local: a path published once, before the controller
started, still arrives). Publishes ``/optcar/cmd`` (sensor_msgs/JointState, stamped
with the state it was planned from), ``~/plan`` (nav_msgs/Path), ``~/rollouts``
(visualization_msgs/MarkerArray, only while subscribed; best first, coloured green to red by cost),
``~/reference`` (nav_msgs/Path, latched: transient-local, the reference in use, again whenever it
changes), ``~/context`` (std_msgs/Float32MultiArray) and its norm ``~/context_norm``
(std_msgs/Float32), ``~/loop_ms`` (std_msgs/Float32: each step's loop time, for plots), ``~/v_ref``
(std_msgs/Float32: the reference speed, below), ``~/car`` (visualization_msgs/Marker, only while
subscribed: below) and ``/diagnostics`` (loop time p50/p99, deadline misses, errors).

``~/v_ref`` is published every step next to ``~/loop_ms``: the speed the cost is tracking in that step
(``ControlOutput.v_ref``, read on the device in the step's one host sync). For a reference without
speeds (the figure-8, a file of x, y, a ``/optcar/reference`` path: nav_msgs/Path carries no speed) it
is the live ``cost.v_ref``, so a ``ros2 param set`` shows at the next step; for a reference file with a
speed column it is the file's speed at the car's closest point (where the reference advances from),
and a step that holds neutral with such a file publishes none (no point is tracked then).

``~/car`` is the car as a CUBE of its footprint, ``car.length`` x ``car.width`` x ``car.height``, at the
pose of the state the controller used (the history's current state), in ``frame_id``: its centre at
base_link's origin, the state's position (the project defines no offset between base_link and the
middle of the car). Like ``~/rollouts`` it is built only while someone subscribes.

Frames: the reference, ``~/plan``, ``~/rollouts`` and ``~/car`` are in the odom frame ``frame_id``. A path on
``/optcar/reference`` in another frame is refused (ERROR diagnostic and log, naming both frames): there
is no tf2 in this project's pip install to transform it (docs/deployment.md).

The reference: ``reference.kind`` ``figure8`` (at ``reference.origin``, turned by ``reference.yaw``),
``file`` (``reference.file``, a CSV or YAML of x, y and optional speed) or ``topic``.

Live tuning: ``cost.v_ref``, the cost weights (``cost.w_p``, ``cost.w_psi``, ``cost.w_v``,
``cost.lateral_factor``, ``cost.gamma``) and ``mppi.lambda_`` change at run time (``ros2 param set``):
the on-set callback checks the range and the record, and the post-set callback applies them to the
running controller (``ControllerRuntime.tune``: device tensors that the compiled or graph-captured step
reads, so nothing is rebuilt). Every other parameter is read-only: it shapes what was built at start-up.

It watches the output stage: ``pwm_output``'s heartbeat on ``/optcar/output``
(``optcar_core.stack.output_monitor``). Until the first one arrives the status is WARN; once heartbeats
have come and then stop for ``output_timeout`` seconds of the steady clock (the output process died or
hangs) the node commands neutral with an ERROR diagnostic, published at once from a steady timer,
until the heartbeat is back. ``output_timeout: 0`` turns the watch off (replay, where there is no
output stage).

``trigger: timer`` (the vehicle) runs a step every ``period`` on the node clock in the controller's
own callback group, from the latest history; a history older than ``max_history_age`` gives
neutral. ``trigger: history`` (lockstep simulation) runs one step per history message, so each
simulated step gets exactly one command. The control itself is
``optcar_core.stack.controller.ControllerRuntime``: neutral until the history is long enough, and
neutral with an error diagnostic (never a crash) when the model throws or returns non-finite values.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from nav_msgs.msg import Path as PathMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float32MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from optcar_core.stack.controller import LIVE_PARAMETERS, REFERENCE_KINDS, ControllerConfig, ControllerRuntime
from optcar_core.stack.history import unpack
from optcar_core.stack.output_monitor import OutputMonitor, OutputState

from .common import REFERENCE_QOS, STACK_QOS, Diagnostics, run_nodes
from .convert import (
    ConversionError,
    car_marker,
    command_to_message,
    message_to_history,
    message_to_points,
    path_to_message,
    rollouts_to_markers,
    scalar_to_message,
    vector_to_message,
)
from .params import SIZE_LIMITS, ParameterError, check_unknown, declare_record, declare_values

__all__ = ["MppiControllerNode", "main"]

# ~/car's box [m]: a 1/5-scale car's footprint and height (the pose arrow of optcar.rviz is 0.9 m long too)
CAR_SIZE = {
    "car.length": (0.9, "[m] ~/car's box along base_link's x (the car's length)"),
    "car.width": (0.5, "[m] ~/car's box along base_link's y (the car's width)"),
    "car.height": (0.3, "[m] ~/car's box up (the car's height)"),
}
CAR_SIZE_RANGE = (0.01, 10.0)
DESCRIPTIONS = {
    "model": "'default' (the shipped OptCar FT-RS, else dbm), 'dbm', a shipped checkpoint name or a .pt path",
    "sysid": "DBM parameters of model 'dbm' and of an IKD checkpoint's planner: vehicle preset, YAML path "
             "(e.g. optcar sysid's output), or 'plant:<terrain>' (the plant's own linearisation, sim only)",
    "device": "torch device: cpu, cuda, cuda:N or auto",
    "history": "M: history steps given to the model",
    "min_history": "history steps needed before driving",
    "period": "control period and deadline [s]; equals mppi.dt",
    "delay_steps": "actuation delay [control steps] that the DBM rollout compensates; -1: the command delay "
                   "that optcar sysid identified in the sysid file (0 if it names none)",
    "compile": "torch.compile the MPPI math and the FKD rollout at start-up",
    "bf16": "run an FKD network under bf16 autocast (CUDA, or a CPU with bf16 matrix units)",
    "mppi.samples": "K: sampled action sequences (K x N at most SIZE_LIMITS' sample_steps: memory)",
    "mppi.horizon": "N: horizon steps",
    "mppi.selection": "the new plan: 'weighted' (cost-weighted mean of the samples) or 'best' (lowest-cost sample)",
    "cost.v_ref": "reference speed [m/s] (live; a reference file's own speeds take its place; ~/v_ref shows it)",
    "cost.w_p": "position error weight (live)",
    "cost.w_psi": "heading error weight [1/rad^2] (live)",
    "cost.w_v": "speed error weight [s^2/m^2] (live)",
    "cost.lateral_factor": "lateral error weight, times w_p (live)",
    "cost.gamma": "per-step discount (live)",
    "mppi.lambda_": "MPPI temperature, in units of the cost (live)",
    "frame_id": "the odom frame: the reference, ~/plan, ~/rollouts and ~/car are in it; a /optcar/reference path in "
                "another frame is refused (no tf2)",
    "reference.kind": f"{', '.join(repr(k) for k in REFERENCE_KINDS)}: the figure-8, reference.file, or "
                      "/optcar/reference (nav_msgs/Path)",
    "reference.amplitude": "figure-8 amplitude A [m] (optcar_core.defaults.figure8_amplitude gives the paper's)",
    "reference.origin": "figure-8 centre [x, y] in the odom frame [m]",
    "reference.yaw": "figure-8 rotation about its centre [rad]",
    "reference.file": "kind 'file': a .csv (header x,y[,speed]) or .yaml (points: [{x, y, speed}]) path",
}


def check_sizes(samples: int, horizon: int) -> None:
    """K x N within ``SIZE_LIMITS['sample_steps']``, each already within its own range: one step's
    rollouts must fit in memory with room for the model's activations."""
    limit = SIZE_LIMITS["sample_steps"]
    if samples * horizon > limit:
        mib = samples * horizon * 15 * 4 / 2**20
        raise ParameterError(
            f"node 'mppi_controller': parameters 'mppi.samples' x 'mppi.horizon' = {samples} x {horizon} = "
            f"{samples * horizon:,} sample-steps, more than {limit:,}: one step's rollouts alone would hold "
            f"{mib:,.0f} MiB (13 state and 2 action float32 per sample-step), and a learned model's activations "
            f"many times that; lower mppi.samples or mppi.horizon")


class MppiControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__("mppi_controller", **kwargs)
        declare_values(self, {
            "trigger": ("timer", "'timer' (period on the node clock) or 'history' (one step per history message)"),
            "max_history_age": (0.1, "[s] older history (node clock) gives neutral in trigger 'timer'"),
            "diagnostics_every": (10, "control steps between diagnostics (and on every level change)"),
            "model_path": ("", "checkpoint to load (.pt); when set it replaces 'model'"),
            "output_timeout": (0.5, "[s, steady clock] no heartbeat from the output stage (/optcar/output) for "
                                    "this long, after one came: ERROR and neutral commands; 0 turns the watch off"),
            **CAR_SIZE,
        }, ranges={"max_history_age": (0.0, 60.0), "diagnostics_every": (1, 100000), "output_timeout": (0.0, 60.0),
                   **{name: CAR_SIZE_RANGE for name in CAR_SIZE}})
        # the ranges: the records' own (bounded; min_history's -1 "none" sentinel widens its ROS range)
        self.params = declare_record(self, ControllerConfig, descriptions=DESCRIPTIONS, live=LIVE_PARAMETERS)
        check_unknown(self)
        self.trigger = self.get_parameter("trigger").value
        if self.trigger not in ("timer", "history"):
            raise ParameterError(f"node 'mppi_controller': parameter 'trigger' must be 'timer' or 'history', "
                                 f"got {self.trigger!r}")
        self.max_age = self.get_parameter("max_history_age").value
        self.every = self.get_parameter("diagnostics_every").value
        self.car_size = {name.split(".")[1]: self.get_parameter(name).value for name in CAR_SIZE}
        self.config = self.params.read()
        check_sizes(self.config.mppi.samples, self.config.mppi.horizon)
        model_path = self.get_parameter("model_path").value
        if model_path:
            self.config = dataclasses.replace(self.config, model=model_path)
        self.runtime = ControllerRuntime(self.config)
        self.runtime.warm_up()
        self.add_on_set_parameters_callback(self.params.validate)
        self.add_post_set_parameters_callback(self.on_parameters_set)

        self.group = MutuallyExclusiveCallbackGroup()
        self.cmd_pub = self.create_publisher(JointState, "/optcar/cmd", STACK_QOS)
        self.plan_pub = self.create_publisher(PathMsg, "~/plan", STACK_QOS)
        self.rollouts_pub = self.create_publisher(MarkerArray, "~/rollouts", STACK_QOS)
        self.context_pub = self.create_publisher(Float32MultiArray, "~/context", STACK_QOS)
        self.context_norm_pub = self.create_publisher(Float32, "~/context_norm", STACK_QOS)
        self.loop_pub = self.create_publisher(Float32, "~/loop_ms", STACK_QOS)
        self.v_ref_pub = self.create_publisher(Float32, "~/v_ref", STACK_QOS)
        self.car_pub = self.create_publisher(Marker, "~/car", STACK_QOS)
        self.reference_pub = self.create_publisher(PathMsg, "~/reference", REFERENCE_QOS)
        self.diagnostics = Diagnostics(self)
        self.create_subscription(Float32MultiArray, "/optcar/history", self.on_history, STACK_QOS,
                                 callback_group=self.group)
        if self.config.reference.kind == "topic":
            self.create_subscription(PathMsg, "/optcar/reference", self.on_reference, REFERENCE_QOS,
                                     callback_group=self.group)
        if self.trigger == "timer":
            self.create_timer(self.config.period, self.control_step, callback_group=self.group)
        output_timeout = self.get_parameter("output_timeout").value
        self.output = OutputMonitor(output_timeout) if output_timeout > 0.0 else None
        if self.output is not None:
            self.create_subscription(JointState, "/optcar/output", lambda _: self.output.beat(), STACK_QOS)
            self.create_timer(0.05, self.check_output, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._output_state = None
        self.latest = None  # (stamp message, packed history)
        self.steps = 0
        self.history_valid = False
        self._level = None
        self.publish_reference()
        self.get_logger().info(f"controller ready: {self.runtime.model_name}, K = {self.config.mppi.samples}, "
                               f"N = {self.config.mppi.horizon}, trigger {self.trigger}")

    def on_history(self, msg: Float32MultiArray) -> None:
        try:
            stamp, packed = message_to_history(msg)
        except ConversionError as exc:
            self.get_logger().error(f"/optcar/history refused: {exc}", throttle_duration_sec=1.0)
            return
        self.latest = (stamp, packed)
        if self.trigger == "history":
            self.control_step()

    def on_reference(self, msg: PathMsg) -> None:
        try:
            self.runtime.set_reference_points(message_to_points(msg), frame_id=msg.header.frame_id)
        except (ConversionError, ValueError) as exc:  # frames.FrameError included
            self.get_logger().error(f"/optcar/reference refused: {exc}", throttle_duration_sec=1.0)
            self.diagnostics.publish("ERROR", f"reference refused: {exc}", self._values())
            return
        self.publish_reference()

    def publish_reference(self) -> None:
        """The reference in use on ``~/reference`` (latched), in the odom frame; nothing before the first
        path of kind "topic"."""
        path = self.runtime.path
        if path is not None:
            self.reference_pub.publish(path_to_message(self.get_clock().now().to_msg(), path.xy,
                                                       frame_id=self.config.frame_id))

    def on_parameters_set(self, params) -> None:
        """Post-set: apply the live parameters that the on-set callback accepted to the running controller."""
        changes = {p.name: p.value for p in params if p.name in LIVE_PARAMETERS}
        if changes:
            self.config = self.runtime.tune(changes)
            self.get_logger().info("live: " + ", ".join(f"{k} = {v}" for k, v in sorted(changes.items())))

    def check_output(self) -> None:
        """Steady timer: report a change of the output stage's state at once, not at the next step
        (in lockstep there is no next step once the output is gone)."""
        status = self.output.status()
        if status.state is self._output_state:
            return
        previous, self._output_state = self._output_state, status.state
        if status.state is OutputState.GONE:
            self.get_logger().error(f"controller ERROR: {status.message}")
        elif previous is OutputState.GONE:
            self.get_logger().info("output stage back: heartbeat on /optcar/output")
        if status.state is OutputState.GONE or previous is OutputState.GONE:
            self._level = status.level
            self.diagnostics.publish(status.level, status.message, self._values())

    def control_step(self) -> None:
        output = self.output.status() if self.output is not None else None
        if output is not None and output.state is OutputState.GONE:
            return self._publish_neutral(self.latest[0] if self.latest is not None else None, "ERROR",
                                         output.message)
        if self.latest is None:
            return self._publish_neutral(None, "WARN", "no history yet")
        stamp, packed = self.latest
        if self.trigger == "timer":
            age = self.get_clock().now().nanoseconds * 1e-9 - stamp
            if age > self.max_age:
                return self._publish_neutral(stamp, "WARN", f"history stale ({age:.3f} s old)")
        history = unpack(packed)
        self.history_valid = history.states.shape[0] >= self.runtime.history
        want_rollouts = self.rollouts_pub.get_subscription_count() > 0
        out = self.runtime.step(states=history.states, actions=history.actions, current_state=history.current_state,
                                want_rollouts=want_rollouts)
        self.cmd_pub.publish(command_to_message(stamp, out.action))
        if out.plan is not None:
            self.plan_pub.publish(path_to_message(stamp, out.plan, frame_id=self.config.frame_id))
        if out.rollouts is not None:
            self.rollouts_pub.publish(rollouts_to_markers(stamp, out.rollouts, frame_id=self.config.frame_id,
                                                          costs=out.rollout_costs))
        if out.context is not None:
            self.context_pub.publish(vector_to_message(out.context))
            self.context_norm_pub.publish(scalar_to_message(np.linalg.norm(out.context), what="context norm"))
        self.loop_pub.publish(scalar_to_message(out.loop_ms, what="loop_ms"))
        if out.v_ref is not None:
            self.v_ref_pub.publish(scalar_to_message(out.v_ref, what="v_ref"))
        if self.car_pub.get_subscription_count() > 0:
            self._publish_car(stamp, history.current_state)
        level, message = out.level.name, out.message
        if output is not None and output.state is OutputState.WAITING and level == "OK":
            level, message = output.level, output.message
        self._count_and_report(level, message)

    def _publish_car(self, stamp, state) -> None:
        try:
            self.car_pub.publish(car_marker(stamp, state, frame_id=self.config.frame_id, **self.car_size))
        except ConversionError as exc:  # a state the runtime refused as well (its ERROR says so)
            self.get_logger().error(f"~/car not published: {exc}", throttle_duration_sec=1.0)

    def _publish_neutral(self, stamp, level: str, message: str) -> None:
        now = self.get_clock().now().to_msg() if stamp is None else stamp
        self.cmd_pub.publish(command_to_message(now, (0.0, 0.0)))
        self._count_and_report(level, message)

    def _count_and_report(self, level: str, message: str) -> None:
        self.steps += 1
        if level != self._level or self.steps % self.every == 0:
            if level != self._level and level != "OK":
                # one call site per severity: rclpy refuses a call site whose severity changes
                if level == "ERROR":
                    self.get_logger().error(f"controller {level}: {message}")
                else:
                    self.get_logger().warn(f"controller {level}: {message}")
            self._level = level
            self.diagnostics.publish(level, message, self._values())

    def _values(self) -> dict:
        values = self.runtime.stats.as_dict() | {"steps": self.steps, "errors": self.runtime.errors,
                                                 "history_valid": self.history_valid,
                                                 "model": self.runtime.model_name}
        if self.output is not None:
            values |= {"output": self.output.status().state.value, "output_losses": self.output.losses}
        return values


def main(args: list[str] | None = None) -> int:
    return run_nodes([MppiControllerNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
