"""optcar_ros.params and the nodes' parameters: records as ROS parameters, parameters files that fail
fast with the parameter named, and run-time changes (read-only, live, invalid)."""

from __future__ import annotations

import contextlib
import dataclasses
import math

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter

from optcar_core.config import bounded, check_bounds
from optcar_core.control.pwm import ActuationConfig, EscMap, PDVelocityGains, PulseRange
from optcar_core.stack.mock_vehicle import MockVehicleConfig
from optcar_core.stack.odometry import IngestConfig
from optcar_ros import params as params_module
from optcar_ros.history_buffer import HistoryBufferNode
from optcar_ros.mock_vehicle import MockVehicleNode
from optcar_ros.mppi_controller import MppiControllerNode
from optcar_ros.odom_ingest import OdomIngestNode
from optcar_ros.params import ParameterError, check_unknown, declare_record, read_record
from optcar_ros.pwm_output import PwmOutputNode
from optcar_ros.teleop import TeleopNode

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosidl's parser


@contextlib.contextmanager
def ros_context(args: list[str] | None = None):
    """A context of its own (its global arguments, e.g. a parameters file); every node made with
    ``make(cls, ...)`` is destroyed on the way out."""
    context = rclpy.Context()
    rclpy.init(context=context, args=args)
    nodes = []

    def make(cls, *a, **kw):
        node = cls(*a, context=context, **kw)
        nodes.append(node)
        return node

    try:
        yield make
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=context)


@pytest.fixture
def params_file(tmp_path):
    """``params_file(text)``: ``--ros-args --params-file FILE`` for that YAML."""
    count = iter(range(1000))

    def write(text: str) -> list[str]:
        path = tmp_path / f"params_{next(count)}.yaml"
        path.write_text(text)
        return ["--ros-args", "--params-file", str(path)]

    return write


# --------------------------------------------------------------------------- records as parameters


def test_module_exports_exist():
    assert all(hasattr(params_module, name) for name in params_module.__all__)


def test_ingest_config_round_trip_with_overrides():
    with ros_context() as make:
        node = make(rclpy.node.Node, "probe",
                    parameter_overrides=[Parameter("max_gap", value=0.25), Parameter("frame_id", value="map")])
        record = declare_record(node, IngestConfig, ranges={"max_gap": (0.001, 10.0)},
                                descriptions={"max_gap": "the gap [s]"})
        check_unknown(node)
        assert read_record(record) == dataclasses.replace(IngestConfig(), max_gap=0.25, frame_id="map")
        descriptor = node.describe_parameter("max_gap")
        assert descriptor.read_only and descriptor.description == "the gap [s]"
        assert (descriptor.floating_point_range[0].from_value, descriptor.floating_point_range[0].to_value) \
            == (0.001, 10.0)
        assert node.get_parameter("jump_yaw").type_ == Parameter.Type.DOUBLE
        # an on-set override goes through the record's own checks without changing the parameter
        assert read_record(record, {"max_gap": 0.5}).max_gap == 0.5
        with pytest.raises(ParameterError, match="max_gap"):
            read_record(record, {"max_gap": 0.01})  # below dt = 0.02
        assert node.get_parameter("max_gap").value == 0.25


def test_actuation_config_round_trip_with_prefix_and_a_non_default_record():
    default = ActuationConfig(esc=EscMap(pulses=PulseRange(1490.0, 1010.0, 1990.0), v_full=7.5),
                              gains=PDVelocityGains(kp=0.2, kd=0.01))
    with ros_context() as make:
        node = make(rclpy.node.Node, "probe")
        record = declare_record(node, ActuationConfig, prefix="actuation.", default=default,
                                live=("actuation.gains.kp",))
        assert "actuation.esc.pulses.neutral_us" in record.names and "actuation.gains.kd" in record.names
        assert node.get_parameter("actuation.esc.pulses.min_us").value == 1010.0
        assert read_record(record) == default
        assert not node.describe_parameter("actuation.gains.kp").read_only
        assert node.describe_parameter("actuation.gains.kd").read_only


def test_optional_and_tuple_fields_round_trip_through_their_sentinels():
    with ros_context() as make:
        node = make(rclpy.node.Node, "probe")
        record = declare_record(node, MockVehicleConfig)
        # amplitude None is declared as the 0.0 sentinel; noise_std as a double array
        assert node.get_parameter("amplitude").value == 0.0
        np.testing.assert_array_equal(node.get_parameter("noise_std").value, [0.01, 0.005, 0.05, 0.02])
        assert read_record(record) == MockVehicleConfig()
        assert read_record(record, {"amplitude": 15.0}).amplitude == 15.0


@dataclasses.dataclass(frozen=True)
class Switches:
    jump: float = bounded(0.5, 0.001, 1000.0, off=math.inf)  # inf turns it off: no ROS range can hold it
    rate: float = bounded(20.0, 0.0, 100.0, off=0.0)         # 0, the range's low end, turns it off
    limit: float | None = bounded(None, 0.1, 10.0)           # the 0.0 "none" sentinel lies below the range

    def __post_init__(self) -> None:
        check_bounds(self)


def _range(descriptor):
    r = descriptor.floating_point_range
    return (r[0].from_value, r[0].to_value) if r else None


def test_off_values_and_sentinels_outside_the_bounds_widen_the_ros_range_or_drop_it():
    with ros_context() as make:
        node = make(rclpy.node.Node, "probe")
        record = declare_record(node, Switches, descriptions={"jump": "the jump [m]"})
        jump, rate, limit = (node.describe_parameter(n) for n in ("jump", "rate", "limit"))
        assert _range(jump) is None and jump.description == "the jump [m] (inf: off)"
        assert jump.additional_constraints == "range [0.001, 1000.0] or inf (off)"
        assert _range(rate) == (0.0, 100.0) and rate.additional_constraints == "range [0.0, 100.0] (0.0: off)"
        assert _range(limit) == (0.0, 10.0)  # holds the sentinel; the record refuses (0, 0.1) on read
        assert limit.additional_constraints == "range [0.1, 10.0] or the 'none' sentinel"
        assert read_record(record) == Switches()
        assert read_record(record, {"jump": math.inf, "rate": 0.0, "limit": 0.0}) == Switches(math.inf, 0.0, None)
        for name, value, why in [("jump", 0.0, "Switches.jump must be a number in [0.001, 1000] or inf (off), got 0.0"),
                                 ("jump", -math.inf, "got -inf"),
                                 ("limit", 0.05, "Switches.limit must be a number in [0.1, 10], got 0.05")]:
            with pytest.raises(ParameterError) as info:
                read_record(record, {name: value})
            assert why in str(info.value)
        # a node's own range replaces the record's, off value included
        other = make(rclpy.node.Node, "probe2")
        declare_record(other, Switches, ranges={"jump": (0.01, 10.0)})
        narrowed = other.describe_parameter("jump")
        assert _range(narrowed) == (0.01, 10.0) and narrowed.additional_constraints == "range [0.01, 10.0]"


def _declared_ranges(node, names):
    """``name -> (from, to)`` of each parameter's ROS range (``None`` for none)."""
    out = {}
    for name in names:
        d = node.describe_parameter(name)
        r = d.floating_point_range or d.integer_range
        out[name] = (r[0].from_value, r[0].to_value) if r else None
    return out


# The nodes' former tables, each range now declared on its record's field (optcar_core.config.bounded).
# A field whose "off" value lies outside its bounds has no ROS range (inf: the ingest's jump thresholds;
# the record checks them on read); the rest are the tables as they were.
NODE_RANGES = {
    OdomIngestNode: {  # odom_ingest's former RANGES and HEALTH_RANGES
        "dt": (0.001, 1.0), "max_age": (0.0, 60.0), "quaternion_tolerance": (0.0, 0.5),
        "jump_distance": None, "jump_yaw": None, "clock_jump": None,  # were (0, 1000), (0, 10), (0, 1e9): no inf
        "max_gap": (0.001, 10.0), "max_future": (0.0, 60.0), "confirm": (1, 100),
        "health.min_rate": (0.0, 1000.0), "health.max_latency": (0.0, 10.0), "health.window": (0.05, 60.0)},
    MockVehicleNode: {  # mock_vehicle's former RANGES (amplitude: bounds [0.1, 1000], widened to its 0.0 sentinel)
        "dt": (0.001, 1.0), "odom_rate_hz": (1.0, 1000.0), "latency": (0.0, 1.0), "seed": (0, 2**31 - 1),
        "amplitude": (0.0, 1000.0), "yaw": (-2.0 * math.pi, 2.0 * math.pi)},
    PwmOutputNode: {  # pwm_output's former ENGAGE_RANGES and CALIBRATION_RANGES; the failsafe's three
        "engage.deadman_timeout": (0.005, 10.0),
        "watchdog_timeout": (0.001, 10.0), "neutral_resend": (0.001, 10.0), "failsafe_hold": (0.0, 60.0),
        "calibration.servo_effort": (0.01, 1.0), "calibration.hold_s": (0.05, 600.0),
        "calibration.settle_s": (0.01, 600.0), "calibration.steady_fraction": (0.05, 1.0),
        "calibration.max_effort": (0.01, 1.0), "calibration.wheelbase": (0.05, 5.0),
        "calibration.min_samples": (2, 1_000_000), "calibration.min_speed": (0.001, 10.0),
        "calibration.steady_tolerance": (0.001, 1.0), "calibration.asymmetry_tolerance": (0.001, 1.0)},
    MppiControllerNode: {"min_history": (-1, 5000)},  # mppi_controller's former RANGES: the -1 "none" sentinel
    HistoryBufferNode: {"steps": (1, 5000), "dt": (0.001, 1.0)},  # history_buffer's former ranges
    TeleopNode: {  # teleop's former TELEOP_RANGES
        "deadman_button": (0, 255), "speed_axis": (0, 255), "steer_axis": (0, 255),
        "speed_max": (0.01, 20.0), "reverse_max": (0.01, 10.0), "steer_max": (0.01, 1.5),
        "speed_slew": (0.01, 100.0), "steer_slew": (0.01, 100.0), "deadzone": (0.0, 0.9)},
}


@pytest.mark.parametrize("cls", list(NODE_RANGES), ids=lambda cls: cls.__name__)
def test_the_nodes_declare_the_records_ranges(cls):
    with ros_context() as make:
        node = make(cls)
        expected = NODE_RANGES[cls]
        assert _declared_ranges(node, expected) == expected


def test_odom_ingest_takes_inf_for_a_jump_threshold_and_0_for_an_age_check(params_file):
    text = "odom_ingest:\n  ros__parameters:\n    jump_distance: .inf\n    clock_jump: .inf\n    max_age: 0.0\n"
    with ros_context(params_file(text)) as make:
        node = make(OdomIngestNode)
        config = node.params.read()
        assert (config.jump_distance, config.clock_jump, config.max_age) == (math.inf, math.inf, 0.0)
        assert node.describe_parameter("jump_distance").description.endswith("(inf: off)")
        assert node.describe_parameter("max_age").description.endswith("(0: off)")
        with pytest.raises(ParameterError, match=r"IngestConfig.jump_distance must be a number in \[0.001, 1000\] "
                                                 r"or inf \(off\), got 0.0"):
            read_record(node.params, {"jump_distance": 0.0})  # no ROS range: the record refuses it


# --------------------------------------------------------------------------- parameters files at start-up


@pytest.mark.parametrize("text, cls, name, why", [
    ("odom_ingest:\n  ros__parameters:\n    max_gap: 20.0\n", OdomIngestNode, "'max_gap' (given 20.0)", "range"),
    ("odom_ingest:\n  ros__parameters:\n    max_gapp: 0.2\n", OdomIngestNode, "unknown parameter(s) max_gapp",
     "unknown"),
    ("odom_ingest:\n  ros__parameters:\n    max_gap: fast\n", OdomIngestNode, "'max_gap' (given 'fast')", "STRING"),
    ("odom_ingest:\n  ros__parameters:\n    max_gap: 20\n", OdomIngestNode, "'max_gap' (given 20.0)", "range"),
    ("odom_ingest:\n  ros__parameters:\n    confirm: 2.0\n", OdomIngestNode, "'confirm' (given 2.0)", "DOUBLE"),
    ("odom_ingest:\n  ros__parameters:\n    max_gap: 0.01\n", OdomIngestNode, "max_gap", "at least dt"),
    ("/**:\n  ros__parameters:\n    actuation: {esc: {pulses: {max_us: 3000.0}}}\n", PwmOutputNode,
     "'actuation.esc.pulses.max_us' (given 3000.0)", "range [500.0, 2500.0]"),
    ("/**:\n  ros__parameters:\n    actuation: {esc: {pulse: {max_us: 1900.0}}}\n", PwmOutputNode,
     "unknown parameter(s) actuation.esc.pulse.max_us", "did you mean 'actuation.esc.pulses.max_us'?"),
    ("pwm_output:\n  ros__parameters:\n    backend: can\n", PwmOutputNode, "'backend'", "'can'"),
    # the name of the statuses before they followed diagnostic_updater: it would never match an ERROR
    ("pwm_output:\n  ros__parameters:\n    engage: {controller_status: optcar/mppi_controller}\n", PwmOutputNode,
     "'engage.controller_status' 'optcar/mppi_controller' is not a status name", "'mppi_controller: control loop'"),
    ("mppi_controller:\n  ros__parameters:\n    mppi: {sampels: 32}\n", MppiControllerNode,
     "unknown parameter(s) mppi.sampels", "'mppi.sampels': did you mean 'mppi.samples'?"),
    ("mppi_controller:\n  ros__parameters:\n    mppi: {samples: 1}\n", MppiControllerNode,
     "'mppi.samples' (given 1)", "range [2, 65536]"),
    ("mppi_controller:\n  ros__parameters:\n    mppi: {samples: 1000000}\n", MppiControllerNode,
     "'mppi.samples' (given 1000000)", "range [2, 65536]"),
    ("mppi_controller:\n  ros__parameters:\n    mppi: {horizon: 5000}\n", MppiControllerNode,
     "'mppi.horizon' (given 5000)", "range [1, 500]"),
    ("mppi_controller:\n  ros__parameters:\n    mppi: {samples: 65536, horizon: 50}\n", MppiControllerNode,
     "'mppi.samples' x 'mppi.horizon' = 65536 x 50 = 3,276,800 sample-steps, more than 2,097,152",
     "lower mppi.samples or mppi.horizon"),
    ("mppi_controller:\n  ros__parameters:\n    history: 100000\n", MppiControllerNode,
     "'history' (given 100000)", "range [1, 5000]"),
    ("mppi_controller:\n  ros__parameters:\n    car: {length: 0}\n", MppiControllerNode,
     "'car.length' (given 0.0)", "range [0.01, 10.0]"),
    ("history_buffer:\n  ros__parameters:\n    steps: 100000\n", HistoryBufferNode,
     "'steps' (given 100000)", "range [1, 5000]"),
    ("mppi_controller:\n  ros__parameters:\n    trigger: clock\n", MppiControllerNode, "'trigger'", "'clock'"),
    ("mppi_controller:\n  ros__parameters:\n    mppi: {selection: median}\n", MppiControllerNode,
     "MPPIConfig.selection", "must be one of weighted, best, got 'median'"),
])
def test_a_bad_parameters_file_fails_in_the_constructor_naming_the_parameter(params_file, text, cls, name, why):
    with ros_context(params_file(text)) as make:
        with pytest.raises(ParameterError) as info:
            make(cls)
    message = str(info.value)
    assert name in message and why in message, message


def _children() -> set[int]:
    """The pids of this process's children (/proc)."""
    import os

    kids = set()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == os.getpid():
            kids.add(int(pid))
    return kids


def test_a_refused_pwm_output_leaves_no_failsafe_process_behind(params_file):
    # The failsafe process starts in the constructor; one left over from a refused node would hold
    # neutral on /optcar/pwm, and every later node on the domain would see its pulses.
    text = "pwm_output:\n  ros__parameters:\n    engage: {controller_status: optcar/mppi_controller}\n"
    before = _children()
    with ros_context(params_file(text)) as make:
        with pytest.raises(ParameterError, match="is not a status name"):
            make(PwmOutputNode)
        assert _children() - before == set()


def test_shared_actuation_keys_are_checked_only_by_the_nodes_that_declare_them(params_file):
    # /** gives every node the actuation block: odom_ingest (no actuation.* parameters) ignores it,
    # pwm_output reads it
    text = ("/**:\n  ros__parameters:\n    actuation: {esc: {pulses: {max_us: 1900.0}}}\n"
            "odom_ingest:\n  ros__parameters:\n    max_gap: 0.2\n")
    with ros_context(params_file(text)) as make:
        ingest = make(OdomIngestNode)
        pwm = make(PwmOutputNode)
        assert ingest.ingest.config.max_gap == 0.2 and not ingest.has_parameter("actuation.esc.pulses.max_us")
        assert pwm.actuation.esc.pulses.max_us == 1900.0


# --------------------------------------------------------------------------- changes at run time


def test_read_only_parameters_are_refused_at_run_time_with_the_reason():
    with ros_context() as make:
        ingest = make(OdomIngestNode)
        pwm = make(PwmOutputNode)
        (result,) = ingest.set_parameters([Parameter("max_gap", value=0.2)])
        assert not result.successful and "read-only" in result.reason and "max_gap" in result.reason
        assert ingest.get_parameter("max_gap").value == 0.1 and ingest.ingest.config.max_gap == 0.1
        (result,) = pwm.set_parameters([Parameter("actuation.gains.kp", value=0.3)])
        assert not result.successful and "actuation.gains.kp" in result.reason
        assert pwm.actuation.gains.kp == PDVelocityGains().kp  # unchanged
        (result,) = pwm.set_parameters([Parameter("backend", value="sysfs")])
        assert not result.successful and "read-only" in result.reason


def test_live_watchdog_timeout_is_accepted_and_invalid_values_refused():
    with ros_context() as make:
        pwm = make(PwmOutputNode)
        assert pwm.watchdog.timeout == 0.1
        (result,) = pwm.set_parameters([Parameter("watchdog_timeout", value=0.5)])
        assert result.successful, result.reason
        assert pwm.watchdog.timeout == 0.5 and pwm.get_parameter("watchdog_timeout").value == 0.5
        for bad, why in ((-0.5, "out of range"), (20.0, "out of range"), ("1", "Wrong parameter type")):
            (result,) = pwm.set_parameters([Parameter("watchdog_timeout", value=bad)])
            assert not result.successful and why in result.reason, (bad, result.reason)
        assert pwm.watchdog.timeout == 0.5 and pwm.get_parameter("watchdog_timeout").value == 0.5


def test_the_cars_parameters_file_is_accepted_by_every_node_it_configures():
    """config/vehicle.yaml (what the image launches) parses: every key is declared, in range and of its
    type, for each of the four nodes; the car's choices arrive (timer trigger, lean plan rollout)."""
    from pathlib import Path

    from optcar_ros.history_buffer import HistoryBufferNode

    vehicle = Path(__file__).resolve().parents[2] / "optcar_ros" / "config" / "vehicle.yaml"
    with ros_context(["--ros-args", "--params-file", str(vehicle)]) as make:
        make(OdomIngestNode)
        make(HistoryBufferNode)
        # The car drives the package's default model; here the DBM stands in, so that the test does not
        # load a network whatever the package ships.
        assert "model: default" in vehicle.read_text()
        controller = make(MppiControllerNode, parameter_overrides=[Parameter("model", value="dbm")])
        assert controller.get_parameter("trigger").value == "timer"
        assert controller.get_parameter("mppi.plan_rollout").value is False
        assert controller.runtime.mppi.config.plan_rollout is False
        assert controller.get_parameter("mppi.selection").value == "weighted"
        assert controller.runtime.mppi.config.selection == "weighted"
        pwm = make(PwmOutputNode, parameter_overrides=[Parameter("backend", value="topic")])
        assert pwm.mode == "drive"
        # the car starts disengaged, with the joystick deadman, and never engages by itself
        assert (pwm.engage_config.deadman, pwm.engage_config.auto, pwm.gate.engaged) == ("joy", False, False)
        from optcar_ros.teleop import TeleopNode

        teleop = make(TeleopNode)
        assert teleop.mapper.config.deadman_button == 5 and teleop.mapper.config.speed_max == 2.0


def test_the_controller_takes_a_sysid_params_file_and_the_best_selection(params_file, tmp_path):
    """``sysid: <optcar sysid's params.yaml>`` is the controller's DBM, and ``mppi.selection: best`` reaches
    MPPI; a missing params file stops the node at start-up with the file named."""
    from optcar_core.dynamics import dbm

    identified = dataclasses.replace(dbm.load_params("target"), cornering_stiffness_rear=321.0)
    path = tmp_path / "road.yaml"
    dbm.save_params(identified, path, header="optcar sysid (a test stand-in)")
    small = "mppi: {samples: 16, horizon: 10, selection: best}\n"
    text = f"mppi_controller:\n  ros__parameters:\n    sysid: '{path}'\n    {small}"
    with ros_context(params_file(text)) as make:
        controller = make(MppiControllerNode)
        assert controller.get_parameter("mppi.selection").value == "best"
        assert controller.runtime.mppi.config.selection == "best"
        assert controller.runtime.mppi.dynamics.inner.params == identified
    missing = tmp_path / "nosuch.yaml"
    text = f"mppi_controller:\n  ros__parameters:\n    sysid: '{missing}'\n    {small}"
    with ros_context(params_file(text)) as make:
        with pytest.raises(ValueError, match=r"ControllerConfig.sysid .*nosuch\.yaml: cannot read DBMParams file"):
            make(MppiControllerNode)
