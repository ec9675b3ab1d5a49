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

Its own death is covered by a second path: once the backend is open it starts ``pwm_failsafe``
(``optcar_ros.failsafe``; ``failsafe: true``, the default), a process that holds the backend's neutral
and writes it when this process dies (however: SIGKILL included) or its heartbeat (a record through a
pipe on every 10 ms tick) stops for ``watchdog_timeout``. A tick that comes later than
``watchdog_timeout`` after the one before (a stalled process) trips the watchdog too, so the failsafe's
neutral and this node's agree. If the failsafe process itself ends, the node holds neutral with an
ERROR diagnostic until it is restarted. On ``/optcar/output`` (sensor_msgs/JointState, the pulses it
outputs) it publishes its own heartbeat every ``heartbeat_period`` of the steady clock: the
controller reports ERROR when that stops.

**Engaged or not** (``optcar_core.stack.engage``). The node starts disengaged, and so after every
restart: it writes neutral pulses (one per command, stamped with it, so a lockstep simulator still
advances) until ``~/engage`` (std_srvs/SetBool, ``data: true``) engages it, which it refuses, with the
reason, unless the deadman is held, ``/optcar/state`` is fresh and the controller's diagnostics
(``engage.controller_status``) are not ERROR. The deadman is a held button on ``engage.joy_topic``
(sensor_msgs/Joy, button ``engage.deadman_button``; ``engage.deadman: joy``) or a heartbeat on
``engage.heartbeat_topic`` (std_msgs/Bool, ``true`` = held; ``engage.deadman: heartbeat``), each lost
when released or silent for ``engage.deadman_timeout`` of the steady clock. Any loss (deadman,
odometry stale for ``watchdog_timeout``, a controller ERROR) disengages within a 10 ms tick, writes
neutral at once, and it stays disengaged until engaged again. The state is latched (transient-local)
on ``~/engaged`` (std_msgs/Bool) and is in the diagnostics (``engaged``, ``engage_reason``, ...).
``engage.auto: true`` (simulation only: refused on a hardware backend, like ``engage.deadman: none``)
engages whenever nothing blocks it.

**Teleop over autonomy** (``stack.engage.CommandMux``): commands come on ``/optcar/cmd`` (autonomy)
and ``/optcar/teleop/cmd`` (the teleop node, which publishes only while its own deadman is held).
Teleop wins while its last command is at most ``mux.teleop_timeout`` old; the other source's commands
are refused (counted). The engaged gate applies to both. What the stage acts on goes out on
``/optcar/cmd_applied`` (the ``/optcar/cmd`` layout, stamped with the command): the chosen source's
command while driving, ``(0, 0)`` while it writes neutral. history_buffer records that on the car and
in the simulation, so that the history holds the commands the car got, teleop's included.

``mode: calibrate`` (``optcar_core.stack.calibration``; docs/deployment.md) ignores ``/optcar/cmd`` and,
once engaged, plays the calibration plan instead (disengaging aborts it): ESC effort levels with the
servo at neutral, then servo levels at a low effort, each held ``calibration.hold_s`` with
``calibration.settle_s`` at neutral between them. The plan runs on the odometry clock: the first
``/optcar/state`` is ``t = 0`` and each state (at most one per ``period``) gets the pulses of the
hold active at its stamp (reached within the actuation's slew limits, as in drive mode), stamped
with it, so the lockstep mock vehicle under ``use_sim_time`` gets one set of pulses per step, as in
drive mode. At the end it sends neutral, fits the maps and writes ``calibration.yaml`` (the
suggested ``actuation:`` block), ``calibration.png`` and ``samples.csv`` into
``calibration.output``, then keeps sending neutral. If the state goes stale for ``watchdog_timeout``
(steady clock) mid-plan, it goes neutral and aborts with an ERROR, writing the samples so far (no
calibration.yaml); it does not resume.
"""

from __future__ import annotations

import dataclasses
import os
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, Joy
from std_msgs.msg import Bool
from std_srvs.srv import SetBool

from optcar_core.config import field_bounds
from optcar_core.control.pwm import ActuationConfig, Pulses, PwmController
from optcar_core.defaults import DT
from optcar_core.stack.calibration import CalibrationConfig, CalibrationRun, format_result, straight_distance
from optcar_core.stack.engage import CommandMux, EngageConditions, EngageConfig, EngageGate
from optcar_core.stack.failsafe import FailsafeConfig, FailsafeLink, failsafe_command
from optcar_core.stack.watchdog import Watchdog

from .common import SENSOR_QOS, STACK_QOS, Diagnostics, run_nodes, status_name
from .convert import (
    ConversionError,
    command_to_message,
    message_to_command,
    message_to_diagnostics,
    message_to_joy,
    odometry_to_sample,
    pulses_to_message,
    time_to_ns,
    time_to_seconds,
)
from .params import ParameterError, check_unknown, declare_record, declare_values

__all__ = ["PwmOutputNode", "main", "APPLIED_TOPIC", "LATCHED_QOS", "TELEOP_TOPIC"]

BACKENDS = ("topic", "sysfs", "pca9685")
MODES = ("drive", "calibrate")
# The plain parameters that become the failsafe's FailsafeConfig (_start_failsafe), ranged by its bounds.
_FAILSAFE_FIELDS = {"watchdog_timeout": "timeout", "neutral_resend": "resend_s", "failsafe_hold": "hold_s"}
_FAILSAFE_BOUNDS = field_bounds(FailsafeConfig)
_FAILSAFE_RANGES = {name: (_FAILSAFE_BOUNDS[f].low, _FAILSAFE_BOUNDS[f].high) for name, f in _FAILSAFE_FIELDS.items()}
ENGAGE_DESCRIPTIONS = {
    "engage.deadman": "'joy' (a held button on engage.joy_topic), 'heartbeat' (std_msgs/Bool true on "
                      "engage.heartbeat_topic) or 'none' (the service alone; simulation only, backend 'topic')",
    "engage.deadman_timeout": "[s, steady clock] the deadman lost when its messages stop this long",
    "engage.auto": "simulation only (backend 'topic'): engaged whenever nothing blocks it, with no service call",
}
# the engaged state: the last value for a late subscriber (a dashboard, ros2 topic echo)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
TELEOP_TOPIC = "/optcar/teleop/cmd"
APPLIED_TOPIC = "/optcar/cmd_applied"  # what this stage acted on: the history's commands on the car
CALIBRATION_DESCRIPTIONS = {
    "calibration.esc_levels": "forward ESC efforts in (0, max_effort], each held hold_s with the servo at neutral",
    "calibration.reverse": "also sweep reverse_levels",
    "calibration.reverse_levels": "reverse ESC efforts in [-max_effort, 0)",
    "calibration.servo_levels": "servo unit levels in [-1, 1], each held hold_s at servo_effort",
    "calibration.servo_effort": "ESC effort during the servo holds",
    "calibration.hold_s": "[s] per level; the last steady_fraction of it is the steady state",
    "calibration.settle_s": "[s] at neutral before each level and at the end",
    "calibration.steady_fraction": "the last this much of each hold is the steady state",
    "calibration.max_effort": "safety cap: a level beyond it is refused at start-up",
    "calibration.wheelbase": "[m] l_f + l_r: steering angle = atan(wheelbase * yaw_rate / v_long)",
    "calibration.min_samples": "steady samples a hold needs to count",
    "calibration.min_speed": "[m/s] slower is 'did not move' (deadband; no curvature)",
    "calibration.steady_tolerance": "drift over the steady window, as a fraction of the value, before a warning",
    "calibration.asymmetry_tolerance": "left/right steer_max difference, as a fraction, before a warning",
}


class PwmOutputNode(Node):
    def __init__(self, *, clock=time.monotonic, **kwargs):
        super().__init__("pwm_output", **kwargs)
        declare_values(self, {
            "backend": ("topic", "'topic' (/optcar/pwm), 'sysfs' or 'pca9685'"),
            "watchdog_timeout": (0.1, "[s, steady clock] no fresh command or state for this long: neutral"),
            "neutral_resend": (0.1, "[s, steady clock] while the watchdog holds neutral, re-send it this often"),
            "period": (DT, "[s] control period, the PD loop's dt"),
            "sysfs.root": ("/sys/class/pwm", "sysfs PWM root"), "sysfs.chip": (0, "pwmchip number"),
            "sysfs.esc_channel": (0, "ESC channel"), "sysfs.servo_channel": (1, "servo channel"),
            "sysfs.period_ns": (20_000_000, "PWM period [ns]"),
            "pca9685.bus": (1, "I2C bus number (/dev/i2c-N)"), "pca9685.address": (0x40, "I2C address"),
            "pca9685.frequency_hz": (50.0, "PWM frequency [Hz]"), "pca9685.esc_channel": (0, "ESC channel"),
            "pca9685.servo_channel": (1, "servo channel"),
            "mode": ("drive", "'drive' (follow /optcar/cmd) or 'calibrate' (play the ESC/servo calibration plan)"),
            "calibration.output": ("calibration", "mode calibrate: directory for calibration.yaml, calibration.png "
                                                  "and samples.csv (created)"),
            "failsafe": (True, "start the failsafe process: neutral when this process dies or its heartbeat "
                               "stops for watchdog_timeout"),
            "failsafe_hold": (1.0, "[s] the failsafe re-sends neutral this long after this process died, then exits"),
            "heartbeat_period": (0.05, "[s, steady clock] /optcar/output (the pulses output) this often"),
            "engage.joy_topic": ("/joy", "sensor_msgs/Joy of the deadman (engage.deadman: joy)"),
            "engage.deadman_button": (4, "index in Joy.buttons held as the deadman (LB on a common gamepad)"),
            "engage.heartbeat_topic": ("/optcar/heartbeat", "std_msgs/Bool of the deadman (engage.deadman: "
                                                            "heartbeat): true = held"),
            "engage.controller_status": (status_name("mppi_controller"), "the /diagnostics status whose ERROR "
                                                                          "disengages ('' for none)"),
            "mux.teleop_timeout": (0.1, f"[s, steady clock] teleop ({TELEOP_TOPIC}) wins over /optcar/cmd while "
                                        "its last command is this recent"),
        }, ranges={**_FAILSAFE_RANGES, "period": (0.001, 1.0),
                   "pca9685.address": (0x03, 0x77), "pca9685.frequency_hz": (24.0, 1526.0),
                   "heartbeat_period": (0.01, 1.0),
                   "engage.deadman_button": (0, 255), "mux.teleop_timeout": (0.005, 10.0)},
            live=("watchdog_timeout",))
        # the records' ranges are their own (bounded): EngageConfig, ActuationConfig, CalibrationConfig
        self.engage_params = declare_record(self, EngageConfig, prefix="engage.", descriptions=ENGAGE_DESCRIPTIONS)
        self.params = declare_record(self, ActuationConfig, prefix="actuation.")
        self.calibration_params = declare_record(self, CalibrationConfig, prefix="calibration.",
                                                 descriptions=CALIBRATION_DESCRIPTIONS)
        check_unknown(self)
        self.actuation = self.params.read()
        self.backend_name = self.get_parameter("backend").value
        if self.backend_name not in BACKENDS:
            raise ParameterError(f"node 'pwm_output': parameter 'backend' must be one of {', '.join(BACKENDS)}, "
                                 f"got {self.backend_name!r}")
        self.mode = self.get_parameter("mode").value
        if self.mode not in MODES:
            raise ParameterError(f"node 'pwm_output': parameter 'mode' must be one of {', '.join(MODES)}, "
                                 f"got {self.mode!r}")
        self.engage_config = self.engage_params.read()
        if self.backend_name != "topic":  # the car: a person engages, with a deadman
            if self.engage_config.auto:
                raise ParameterError(f"node 'pwm_output': parameter 'engage.auto' true is for the simulation only "
                                     f"(backend 'topic'), got backend {self.backend_name!r}")
            if self.engage_config.deadman == "none":
                raise ParameterError(f"node 'pwm_output': parameter 'engage.deadman' 'none' is for the simulation "
                                     f"only (backend 'topic'), got backend {self.backend_name!r}; use 'joy' or "
                                     f"'heartbeat'")
        self.controller_status = status = self.get_parameter("engage.controller_status").value
        if status and ": " not in status:
            # A name in no status's form would never match, and a controller ERROR would then not disengage.
            raise ParameterError(f"node 'pwm_output': parameter 'engage.controller_status' {status!r} is not a "
                                 f"status name: statuses are named '<node>: <task>', e.g. "
                                 f"{status_name('mppi_controller')!r} ('' for none)")
        self.period = self.get_parameter("period").value
        self.resend = self.get_parameter("neutral_resend").value
        self._steady = clock
        self.calibration = None
        if self.mode == "calibrate":
            self.calibration = CalibrationRun(self.calibration_params.read(), self.actuation, period=self.period)
            self.calibration_output = self.get_parameter("calibration.output").value
            if not self.calibration_output:
                raise ParameterError("node 'pwm_output': parameter 'calibration.output' must name a directory "
                                     "in mode calibrate")
            self.calibration_files = {}
        # calibrate mode watches the state only: there are no commands to wait for
        channels = ("state",) if self.calibration is not None else ("command", "state")
        self.watchdog = Watchdog(self.get_parameter("watchdog_timeout").value, channels=channels, clock=clock)
        self.add_on_set_parameters_callback(self._on_set)
        self.pwm = PwmController(self.actuation)
        self.pulses = self.pwm.neutral()
        self.hardware = None
        self.pwm_pub = None
        if self.backend_name != "topic":
            self.hardware = self._open_hardware()
        # armed before this node has a single endpoint: a lockstep simulator starts once /optcar/pwm has a
        # publisher, and must not wait on a node that is still arming (seconds on a busy CPU). Every check
        # that can refuse a parameter comes before: a constructor that raised after this would leave the
        # failsafe process holding neutral on the topic, for every later node on the domain to see.
        self.failsafe = self._start_failsafe() if self.get_parameter("failsafe").value else None
        self.failsafe_lost = False
        if self.backend_name == "topic":
            self.pwm_pub = self.create_publisher(JointState, "/optcar/pwm", STACK_QOS)
        self.diagnostics = Diagnostics(self)
        self.heartbeat_pub = self.create_publisher(JointState, "/optcar/output", STACK_QOS)
        self.applied_pub = self.create_publisher(JointState, APPLIED_TOPIC, STACK_QOS)
        # The state subscription first: when a state and a command wait together (a busy CPU), the
        # executor takes them in this order, so the command's PD step sees the newest measurement. (The
        # other order fed the PD loop a state one step old now and then, and lockstep runs lost their
        # determinism on a loaded machine.)
        self.create_subscription(Odometry, "/optcar/state", self.on_state, STACK_QOS)
        self.create_subscription(JointState, "/optcar/cmd", self.on_command, STACK_QOS)
        self.create_subscription(JointState, TELEOP_TOPIC, self.on_teleop, STACK_QOS)
        self.gate = EngageGate(self.engage_config, clock=clock)
        self.mux = CommandMux(self.get_parameter("mux.teleop_timeout").value, clock=clock)
        self.refused = {"autonomy": 0, "teleop": 0}
        self.deadman_button = self.get_parameter("engage.deadman_button").value
        self.controller_level = ""
        # best effort: matches a reliable publisher (joy_node) and a best-effort one (a radio link) alike; a
        # message lost is a deadman that goes silent, which disengages after deadman_timeout
        if self.engage_config.deadman == "joy":
            self.create_subscription(Joy, self.get_parameter("engage.joy_topic").value, self.on_joy, SENSOR_QOS)
        elif self.engage_config.deadman == "heartbeat":
            self.create_subscription(Bool, self.get_parameter("engage.heartbeat_topic").value, self.on_heartbeat,
                                     SENSOR_QOS)
        if self.controller_status:
            self.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, STACK_QOS)
        self.engaged_pub = self.create_publisher(Bool, "~/engaged", LATCHED_QOS)
        self.engaged_pub.publish(Bool(data=False))
        self.create_service(SetBool, "~/engage", self.on_engage)
        self._last_engage_diag = -float("inf")
        self.v_measured = float("nan")
        self.last_stamp = None
        self.holding_neutral = True
        self.watchdog_trips = 0
        self._last_neutral = -float("inf")
        self.commands = 0
        self.heartbeat_period = self.get_parameter("heartbeat_period").value
        self._last_tick = None
        self._last_heartbeat = -float("inf")
        self.create_timer(0.01, self.tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.calibration is not None:
            run = self.calibration
            self.get_logger().info(
                f"calibrate mode: {len(run.plan)} holds, {run.duration:.1f} s, about "
                f"{straight_distance(run.plan, self.actuation):.0f} m of straight driving; starts with the first "
                f"/optcar/state, writes to {self.calibration_output}; /optcar/cmd is ignored")

    def _start_failsafe(self) -> FailsafeLink:
        """The second path to neutral, armed before the first pulse that is not neutral."""
        a = self.actuation
        if self.hardware is not None:
            prefix = f"{self.backend_name}."
            options = {name[len(prefix):]: self.get_parameter(name).value
                       for name in self._parameters if name.startswith(prefix)}
            options |= {"esc_pulses": dataclasses.asdict(a.esc.pulses),
                        "servo_pulses": dataclasses.asdict(a.servo.pulses)}
        else:
            options = {}
        config = {"backend": self.backend_name, "options": options, "topic": self.resolve_topic_name("/optcar/pwm"),
                  "neutral": [a.esc.pulses.neutral_us, a.servo.pulses.neutral_us]}
        failsafe = FailsafeConfig(timeout=self.watchdog.timeout, resend_s=self.resend,
                                  hold_s=self.get_parameter("failsafe_hold").value)
        link = FailsafeLink(failsafe_command("optcar_ros.failsafe"), config, failsafe)
        self.get_logger().info(f"failsafe armed (pid {link.pid}): neutral if this process (pid {os.getpid()}) "
                               f"dies or stops for {failsafe.timeout} s")
        return link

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
                self.watchdog = Watchdog(p.value, channels=self.watchdog.channels, clock=self._steady)
        return result

    def on_state(self, msg: Odometry) -> None:
        try:
            state = odometry_to_sample(msg).state
        except (ConversionError, ValueError):
            return
        self.v_measured = float(state[7])  # body-frame vx
        self.watchdog.feed("state")
        self._update_gate()
        if self.calibration is not None and (self.gate.engaged or self.calibration.running):
            self._calibration_step(msg.header.stamp, float(state[7]), float(state[12]))

    def _calibration_step(self, stamp, v_long: float, yaw_rate: float) -> None:
        run = self.calibration
        step = run.update(time_to_seconds(stamp), v_long, yaw_rate)
        if step.pulses is not None:
            self.last_stamp = stamp
            self.pulses = step.pulses
            self._write(stamp, step.pulses)
        if step.event == "started":
            self.holding_neutral = False
            self.get_logger().info("calibration started")
        if step.event in ("started", "hold") and step.hold >= 0:
            h = run.plan[step.hold]
            self.diagnostics.publish("OK", f"calibrating: hold {step.hold + 1}/{len(run.plan)} {h.kind} "
                                     f"{h.level:+.2f}", self._values())
        if step.event == "finished":
            self.holding_neutral = True
            result = run.finish()
            self._save("calibration done")
            level = "WARN" if result.warnings else "OK"
            self.diagnostics.publish(level, f"calibration done, {len(result.warnings)} warning(s)", self._values())

    def _save(self, what: str) -> None:
        run = self.calibration
        log = self.get_logger()
        try:
            self.calibration_files = run.save(self.calibration_output)
        except (OSError, ValueError) as exc:
            log.error(f"{what}, but writing to {self.calibration_output} failed: {exc}")
            return
        report = format_result(run.result, self.actuation)
        (log.info if run.state == "done" else log.error)(
            f"{what}: {', '.join(str(p) for p in self.calibration_files.values())}\n{report}")
        for warning in run.result.warnings:
            log.warn(f"calibration: {warning}")

    # ------------------------------------------------------------------ engaged or not

    def _conditions(self) -> EngageConditions:
        return EngageConditions(state_fresh="state" not in self.watchdog.stale(),
                                controller_error=self.controller_level == "ERROR")

    def on_joy(self, msg: Joy) -> None:
        _, buttons = message_to_joy(msg)
        self.gate.deadman(self.deadman_button < len(buttons) and buttons[self.deadman_button] == 1)
        self._update_gate()

    def on_heartbeat(self, msg: Bool) -> None:
        self.gate.deadman(bool(msg.data))
        self._update_gate()

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        try:
            entries = message_to_diagnostics(msg)
        except ConversionError:
            return
        for e in entries:
            if e.name == self.controller_status:
                self.controller_level = e.level
        self._update_gate()

    def on_engage(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        was = self.gate.engaged
        result = self.gate.request(bool(request.data), self._conditions())
        response.success, response.message = result.success, result.message
        if result.success:  # one call site per severity: rclpy's logger refuses a change at one site
            self.get_logger().info(f"~/engage {request.data}: {result.message}")
        else:
            self.get_logger().warn(f"~/engage {request.data}: {result.message}")
        self._engage_changed(was)
        return response

    def _update_gate(self) -> None:
        was = self.gate.engaged
        self.gate.update(self._conditions())
        self._engage_changed(was)

    def _engage_changed(self, was: bool) -> None:
        """On a change: the latched topic, the log, the diagnostics; disengaged: neutral at once."""
        state = self.gate.state
        if state.engaged == was:
            return
        self.engaged_pub.publish(Bool(data=state.engaged))
        if state.engaged:
            self.get_logger().info(f"ENGAGED: {state.reason}")
        else:
            self.get_logger().warn(f"DISENGAGED: {state.reason}: neutral")
            if self.calibration is not None and self.calibration.running:
                self.calibration.abort(state.reason)
                self.exit_status = 1
                self.get_logger().error(f"calibration aborted: {state.reason}: neutral")
                self._save("calibration aborted, samples so far written")
            self.holding_neutral = True
            self.pulses = self.pwm.neutral()
            stamp = self.last_stamp if self.last_stamp is not None else self.get_clock().now().to_msg()
            self._write(stamp, self.pulses)
            self._last_neutral = self._steady()
        self._publish_engage()

    def _publish_engage(self) -> None:
        self._last_engage_diag = self._steady()
        state = self.gate.state
        if self.calibration is not None and self.calibration.state == "aborted":
            self.diagnostics.publish("ERROR", f"calibration aborted: {self.calibration.reason}", self._values())
        elif state.engaged:
            self.diagnostics.publish("OK", f"engaged ({self.mux.active} drives)", self._values())
        else:  # disengaged is no fault at start-up or on request (a health check stays green); a loss is a WARN
            lost = state.reason.startswith("disengaged: ")
            self.diagnostics.publish("WARN" if lost else "OK", state.reason if lost else f"disengaged: {state.reason}",
                                     self._values())

    # ------------------------------------------------------------------ commands

    def on_command(self, msg: JointState) -> None:
        self._command(msg, "autonomy")

    def on_teleop(self, msg: JointState) -> None:
        self._command(msg, "teleop")

    def _command(self, msg: JointState, source: str) -> None:
        topic = TELEOP_TOPIC if source == "teleop" else "/optcar/cmd"
        if self.calibration is not None:
            self.get_logger().warn(f"calibrate mode: {topic} ignored", throttle_duration_sec=5.0)
            return
        try:
            stamp, (v_cmd, steer) = message_to_command(msg, topic=topic)
        except ConversionError as exc:
            self.get_logger().warn(f"{topic} refused: {exc}", throttle_duration_sec=1.0)
            return
        if not self.mux.offer(source):  # teleop holds the car
            self.refused[source] += 1
            return
        self.watchdog.feed("command")
        self.last_stamp = msg.header.stamp
        self.commands += 1
        self._update_gate()
        if not self.watchdog.ok:  # a command without a fresh state: stay neutral
            self._applied(msg.header.stamp, None)
            return
        if self.failsafe_lost:  # no second path: never drive
            self._applied(msg.header.stamp, None)
            return
        if not self.gate.engaged:  # neutral, stamped with this command: a lockstep simulator advances on it
            self._applied(msg.header.stamp, None)
            self.pulses = self.pwm.neutral()
            self._write(msg.header.stamp, self.pulses)
            return
        if self.holding_neutral:
            self.get_logger().info("commands and states are fresh: driving")
            self.holding_neutral = False
        self._applied(msg.header.stamp, (float(v_cmd), float(steer)))
        self.pulses = self.pwm.update(float(v_cmd), float(steer), self.v_measured, self.period)
        self._write(msg.header.stamp, self.pulses)

    def _applied(self, stamp, action: tuple[float, float] | None) -> None:
        """The command this stage acts on, for the history: the chosen source's, or (0, 0) for neutral
        (the zero effort that ``bag to-dataset --actuation`` reads from a neutral pulse). Published
        before the pulses, so that it is on its way before the state that those pulses lead to."""
        self.applied_pub.publish(command_to_message(stamp, action if action is not None else (0.0, 0.0)))

    def tick(self) -> None:
        """Every 10 ms of the steady clock: the failsafe's heartbeat, ours on /optcar/output, the watchdog."""
        now = self._steady()
        stalled = self._last_tick is not None and now - self._last_tick > self.watchdog.timeout
        self._last_tick = now
        if self.failsafe is not None:
            self.failsafe.beat(time_to_ns(self.last_stamp) if self.last_stamp is not None else 0)
            if not self.failsafe_lost and not self.failsafe.alive():
                self.failsafe_lost = True
                self.get_logger().error(f"the failsafe process (pid {self.failsafe.pid}) ended with status "
                                        f"{self.failsafe.status}: neutral until this node is restarted")
        if now - self._last_heartbeat >= self.heartbeat_period:
            self._last_heartbeat = now
            self.heartbeat_pub.publish(pulses_to_message(self.get_clock().now().to_msg(), *self.pulses))
        reason = "the failsafe process ended" if self.failsafe_lost else \
            f"this process stalled for more than {self.watchdog.timeout} s" if stalled else ""
        self.check_watchdog(reason)
        self._update_gate()  # after the watchdog: a stale state aborts a calibration with the watchdog's reason
        if now - self._last_engage_diag >= 1.0:
            self._publish_engage()

    def check_watchdog(self, reason: str = "") -> None:
        """Neutral when a watched input is stale, or for ``reason`` (the failsafe is gone, this loop stalled)."""
        stale = self.watchdog.stale()
        if not stale and not reason:
            return
        why = "; ".join(filter(None, [f"no fresh {' or '.join(stale)}" if stale else "", reason]))
        now = self._steady()
        aborting = self.calibration is not None and self.calibration.running
        if not self.holding_neutral or aborting:
            self.watchdog_trips += 1
            if aborting:
                self.calibration.abort(f"no fresh state for {self.watchdog.timeout} s")
                self.exit_status = 1
                self.get_logger().error(f"calibration aborted: {self.calibration.reason}: neutral")
            else:
                self.get_logger().warn(f"watchdog: {why} (timeout {self.watchdog.timeout} s): neutral")
            self.holding_neutral = True
            self.pulses = self.pwm.neutral()
            self._last_neutral = -float("inf")  # written at once, below
        if now - self._last_neutral >= self.resend:
            self._last_neutral = now
            stamp = self.last_stamp if self.last_stamp is not None else self.get_clock().now().to_msg()
            self._write(stamp, self.pulses)
            if self.calibration is not None and self.calibration.state == "aborted":
                self.diagnostics.publish("ERROR", f"calibration aborted: {self.calibration.reason}", self._values())
            elif self.failsafe_lost:
                self.diagnostics.publish("ERROR", f"neutral: the failsafe process ended (status "
                                         f"{self.failsafe.status}); restart pwm_output", self._values())
            else:
                self.diagnostics.publish("WARN", f"neutral: {why}", self._values())
        if aborting:  # after the neutral pulse: the files are slow
            self._save("calibration aborted, samples so far written")

    def _write(self, stamp, pulses: Pulses) -> None:
        if self.pwm_pub is not None:
            self.pwm_pub.publish(pulses_to_message(stamp, pulses.esc_us, pulses.servo_us))
        else:
            self.hardware.write(pulses)

    def _values(self) -> dict:
        values = {"esc_us": self.pulses.esc_us, "servo_us": self.pulses.servo_us, "commands": self.commands,
                  "watchdog_trips": self.watchdog_trips, "backend": self.backend_name, "mode": self.mode,
                  "pid": os.getpid(), "failsafe_pid": self.failsafe.pid if self.failsafe is not None else 0}
        gate = getattr(self, "gate", None)
        if gate is not None:
            state = gate.state
            values.update(engaged=state.engaged, engage_reason=state.reason, engagements=state.engagements,
                          disengagements=state.disengagements, deadman=gate.config.deadman,
                          deadman_held=gate.deadman_ok(), source=self.mux.active,
                          refused_autonomy=self.refused["autonomy"], refused_teleop=self.refused["teleop"],
                          controller=self.controller_level or "unknown")
        if self.calibration is not None:
            values.update(calibration=self.calibration.state, samples=len(self.calibration.samples))
        return values

    def destroy_node(self) -> None:
        """Destroying the node closes it first if nobody did (an in-process user): neutral, then the
        failsafe's goodbye, so that no failsafe process outlives the node."""
        if getattr(self, "failsafe", None) is not None and not self.failsafe.closed:
            try:
                self.close()
            except Exception:
                self.failsafe.close(bye=False)
        super().destroy_node()

    def close(self) -> None:
        """Neutral on the way out, release the hardware, then tell the failsafe that neutral is written."""
        neutral = self.pwm.neutral()
        try:
            if self.hardware is not None:
                self.hardware.close()
            elif self.pwm_pub is not None and self.last_stamp is not None:
                self._write(self.last_stamp, neutral)
        except BaseException:
            if self.failsafe is not None:
                self.failsafe.close(bye=False)  # the failsafe writes neutral: ours may not have got through
            raise
        if self.failsafe is not None:
            self.failsafe.close()


def main(args: list[str] | None = None) -> int:
    return run_nodes([PwmOutputNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
