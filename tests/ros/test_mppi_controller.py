"""mppi_controller's frames, references and live tuning, in process over loopback DDS: the latched
``~/reference``, a transient-local ``/optcar/reference`` published before the controller started, a path
in another frame refused with both frames named, ``~/plan`` in the frame parameter, ``cost.v_ref`` /
``mppi.lambda_`` changed at run time without rebuilding the controller, ``~/v_ref`` following it, and the
``~/car`` box while subscribed."""

from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path as PathMsg
from rclpy.parameter import Parameter
from rclpy.qos import QoSCompatibility, qos_check_compatible
from ros_graph import collect, diagnostics_of, ns_time, subscription
from std_msgs.msg import Float32MultiArray

from optcar_core.geometry import quat_from_yaw
from optcar_core.reference import ReferencePath
from optcar_core.stack.history import HistorySnapshot, pack, unpack
from optcar_ros import convert as cv
from optcar_ros.common import REFERENCE_QOS, STACK_QOS, status_name
from optcar_ros.mppi_controller import MppiControllerNode

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]

SMALL = [Parameter("trigger", value="history"), Parameter("model", value="dbm"), Parameter("sysid", value="target"),
         Parameter("mppi.samples", value=32), Parameter("mppi.horizon", value=20), Parameter("history", value=10),
         Parameter("min_history", value=3), Parameter("diagnostics_every", value=1),
         Parameter("output_timeout", value=0.0)]


def history_at(path: ReferencePath, n: int = 10, v: float = 0.0) -> np.ndarray:
    """A packed history of ``n`` rows at rest (or at ``v``) on the path's start pose."""
    start = path.start_pose()
    s = np.zeros(13)
    s[0], s[1] = start.x, start.y
    s[3:7] = quat_from_yaw(np.array(start.yaw))
    s[7] = v
    return pack(HistorySnapshot(np.arange(n) * 0.02, np.tile(s, (n, 1)), np.zeros((n, 2)), n * 0.02, s, False))


def test_the_reference_qos_matches_latched_and_volatile_readers_but_a_volatile_writer_does_not():
    """A transient-local writer serves both kinds of reader (the controller's, the recorder's or a plain
    echo); a transient-local reader refuses a volatile writer: why the player plays the topic latched."""
    # (rclpy WARNs that system-default liveliness cannot be checked: not an incompatibility)
    assert qos_check_compatible(REFERENCE_QOS, REFERENCE_QOS)[0] != QoSCompatibility.ERROR
    assert qos_check_compatible(REFERENCE_QOS, STACK_QOS)[0] != QoSCompatibility.ERROR
    compatibility, reason = qos_check_compatible(STACK_QOS, REFERENCE_QOS)
    assert compatibility == QoSCompatibility.ERROR and "Volatile publisher and transient local subscription" in reason


def test_a_reference_published_once_before_start_arrives_and_the_active_one_is_latched(ros):
    """/optcar/reference is published once, before the controller exists; the controller (kind topic) still
    gets it, and a subscriber that joins later still gets ~/reference. A path in another frame is refused
    with an ERROR naming both frames, and the reference in use stays."""
    helper = ros.node("helper")
    ref_pub = helper.create_publisher(PathMsg, "/optcar/reference", REFERENCE_QOS)
    line = np.stack([np.zeros(21), np.linspace(0.0, 20.0, 21)], -1)  # 20 m up the y axis, 1 m apart
    ref_pub.publish(cv.path_to_message(ns_time(0), line, frame_id="odom"))
    ros.spin_for(0.2)
    controller = ros.node(MppiControllerNode, parameter_overrides=SMALL + [Parameter("reference.kind", value="topic")])
    ros.spin_until(lambda: controller.runtime.path is not None, what="the reference published before start")
    assert controller.runtime.path.length == pytest.approx(20.0)
    late = collect(helper, PathMsg, "/mppi_controller/reference", REFERENCE_QOS)
    ros.spin_until(lambda: len(late) >= 1, what="the latched ~/reference")
    msg = late[-1][1]
    assert msg.header.frame_id == "odom" and len(msg.poses) == 21 and msg.poses[-1].pose.position.y == 20.0

    diags = collect(helper, DiagnosticArray, "/diagnostics")
    ros.wait_matched(diags.sub)
    ref_pub.publish(cv.path_to_message(ns_time(0), line + [5.0, 0.0], frame_id="map"))
    ros.spin_until(lambda: any(d.level == "ERROR" for d in diagnostics_of(diags, status_name("mppi_controller"))),
                   what="the ERROR for a path in another frame")
    (error,) = [d for d in diagnostics_of(diags, status_name("mppi_controller")) if d.level == "ERROR"]
    assert "frame 'map'" in error.message and "odom frame is 'odom'" in error.message, error.message
    assert np.allclose(controller.runtime.path.xy[:, 0], 0.0)  # still the first line


def test_plan_and_reference_are_in_the_frame_parameter(ros):
    controller = ros.node(MppiControllerNode, parameter_overrides=SMALL + [Parameter("frame_id", value="world")])
    helper = ros.node("helper")
    reference = collect(helper, PathMsg, "/mppi_controller/reference", REFERENCE_QOS)
    plans = collect(helper, PathMsg, "/mppi_controller/plan")
    history_pub = helper.create_publisher(Float32MultiArray, "/optcar/history", STACK_QOS)
    ros.wait_matched(history_pub, subscription(controller, "/optcar/history"), plans.sub)
    ros.spin_until(lambda: len(reference) == 1, what="the latched figure-8")
    assert reference[0][1].header.frame_id == "world"
    assert len(reference[0][1].poses) == controller.runtime.path.xy.shape[0]  # the 2000-vertex figure-8, closed
    history_pub.publish(cv.history_to_message(ns_time(10**11), history_at(controller.runtime.path)))
    ros.spin_until(lambda: len(plans) == 1, what="a plan")
    assert plans[0][1].header.frame_id == "world" and len(plans[0][1].poses) == 20


def test_rollouts_come_best_first_coloured_by_cost_and_every_step_publishes_its_loop_time(ros):
    from std_msgs.msg import Float32
    from visualization_msgs.msg import MarkerArray

    controller = ros.node(MppiControllerNode, parameter_overrides=SMALL)
    helper = ros.node("helper")
    rollouts = collect(helper, MarkerArray, "/mppi_controller/rollouts")
    loops = collect(helper, Float32, "/mppi_controller/loop_ms")
    history_pub = helper.create_publisher(Float32MultiArray, "/optcar/history", STACK_QOS)
    ros.wait_matched(history_pub, subscription(controller, "/optcar/history"), rollouts.sub, loops.sub)
    history_pub.publish(cv.history_to_message(ns_time(10**11), history_at(controller.runtime.path)))
    ros.spin_until(lambda: rollouts and loops, what="the rollouts and the loop time")
    lines = rollouts[-1][1].markers[1:]
    assert len(lines) == 16  # ControllerConfig.rollout_markers
    # best first: the first line is the greenest, the last the reddest (rank colouring, convert.py)
    assert lines[0].color.g > lines[0].color.r and lines[-1].color.r > lines[-1].color.g
    assert 0.0 < loops[-1][1].data < 60_000.0
    assert controller.runtime.stats.p50 == pytest.approx(loops[-1][1].data, rel=1e-6)  # one step so far


def test_v_ref_and_lambda_change_at_run_time_without_rebuilding_the_controller(ros):
    """``ros2 param set`` of cost.v_ref (2 -> 6) and mppi.lambda_ reaches the running controller: the same
    runtime and MPPI objects, their device tensors changed, and the plan from the same history is faster.
    Out-of-range values and non-live parameters are refused with the reason; nothing changes then."""
    controller = ros.node(MppiControllerNode, parameter_overrides=SMALL)
    runtime, mppi, cost = controller.runtime, controller.runtime.mppi, controller.runtime.mppi.cost
    h = unpack(history_at(runtime.path))

    def plan():
        runtime.reset()
        return runtime.step(states=h.states, actions=h.actions, current_state=h.current_state).plan

    before = plan()
    results = controller.set_parameters([Parameter("cost.v_ref", value=6.0), Parameter("mppi.lambda_", value=0.05)])
    assert all(r.successful for r in results), [r.reason for r in results]
    assert controller.runtime is runtime and runtime.mppi is mppi and mppi.cost is cost
    assert cost._v_ref.item() == 6.0 and mppi._lambda.item() == pytest.approx(0.05)
    assert runtime.config.cost.v_ref == 6.0 and controller.config.mppi.lambda_ == 0.05
    after = plan()
    # from rest on the start pose: the plan's final speed rises towards the new 6 m/s target
    assert np.hypot(*after[-1, 7:9]) > np.hypot(*before[-1, 7:9]) + 0.5

    for name, value, why in (("cost.v_ref", 25.0, "out of range"), ("cost.gamma", 1.5, "out of range"),
                             ("mppi.samples", 64, "read-only"), ("reference.amplitude", 15.0, "read-only")):
        (result,) = controller.set_parameters([Parameter(name, value=value)])
        assert not result.successful and why in result.reason and name in result.reason, (name, result.reason)
    assert runtime.config.cost.v_ref == 6.0 and runtime.config.mppi.samples == 32


def test_a_reference_file_is_latched_and_a_bad_one_stops_the_node_naming_file_row_and_field(ros, tmp_path):
    good = tmp_path / "track.yaml"
    good.write_text("frame_id: odom\npoints:\n" + "".join(f"  - {{x: {x}.0, y: 0.0, speed: 3}}\n" for x in range(6)))
    controller = ros.node(MppiControllerNode, parameter_overrides=SMALL + [
        Parameter("reference.kind", value="file"), Parameter("reference.file", value=str(good))])
    assert controller.runtime.path.length == pytest.approx(5.0) and np.all(controller.runtime.path.speed == 3.0)
    late = collect(ros.node("helper"), PathMsg, "/mppi_controller/reference", REFERENCE_QOS)
    ros.spin_until(lambda: len(late) == 1, what="the latched file reference")
    assert [p.pose.position.x for p in late[0][1].poses] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n0,0\n1,north\n")
    with pytest.raises(ValueError, match=r"bad\.csv: line 3: field 'y' must be a number, got 'north'"):
        ros.node(MppiControllerNode, parameter_overrides=SMALL + [
            Parameter("reference.kind", value="file"), Parameter("reference.file", value=str(bad))])


def test_v_ref_carries_the_live_cost_v_ref_and_the_car_box_comes_while_subscribed(ros):
    """~/v_ref: every step the cost.v_ref in use (the figure-8 has no speeds of its own), the new value at
    the step after a set_parameters. ~/car: nothing is built without a subscriber; once one subscribes, a
    CUBE of car.length x car.width x car.height at the history's current state, in frame_id."""
    from std_msgs.msg import Float32
    from visualization_msgs.msg import Marker

    controller = ros.node(MppiControllerNode, parameter_overrides=SMALL + [
        Parameter("frame_id", value="world"), Parameter("car.length", value=1.2)])
    helper = ros.node("helper")
    v_refs = collect(helper, Float32, "/mppi_controller/v_ref")
    history_pub = helper.create_publisher(Float32MultiArray, "/optcar/history", STACK_QOS)
    ros.wait_matched(history_pub, subscription(controller, "/optcar/history"), v_refs.sub)
    history = history_at(controller.runtime.path)

    def step(count):
        history_pub.publish(cv.history_to_message(ns_time(10**11), history))
        ros.spin_until(lambda: len(v_refs) >= count, what=f"~/v_ref of step {count}")

    step(1)
    assert v_refs[-1][1].data == 2.0  # TrackingCostConfig's default
    assert controller.car_pub.get_subscription_count() == 0
    (result,) = controller.set_parameters([Parameter("cost.v_ref", value=3.5)])
    assert result.successful, result.reason
    step(2)
    assert v_refs[-1][1].data == 3.5  # exact in float32

    cars = collect(helper, Marker, "/mppi_controller/car")
    ros.wait_matched(cars.sub, controller.car_pub)
    step(3)
    ros.spin_until(lambda: len(cars) >= 1, what="~/car")
    car = cars[-1][1]
    assert car.type == Marker.CUBE and car.header.frame_id == "world"
    assert (car.scale.x, car.scale.y, car.scale.z) == pytest.approx((1.2, 0.5, 0.3))  # car.width/height defaults
    # the history's current state: the figure-8's start (A, 0) = (8.3, 0) heading +pi/2, so qz = qw = sqrt(2)/2
    assert (car.pose.position.x, car.pose.position.y) == pytest.approx((8.3, 0.0))
    assert (car.pose.orientation.z, car.pose.orientation.w) == pytest.approx((np.sqrt(0.5), np.sqrt(0.5)))
    assert car.header.stamp == ns_time(10**11)  # stamped with the state it shows


def test_delay_steps_minus_one_takes_the_delay_identified_in_the_sysid_file(ros, tmp_path):
    """delay_steps -1 (the record's None): the DBM rollouts shift by the command delay that optcar sysid
    wrote into the sysid file (3 steps here); a number is taken as it is."""
    from optcar_core.dynamics import dbm

    sysid = tmp_path / "road.yaml"
    dbm.save_params(dbm.load_params("target"), sysid, delay_steps=3)
    files = [Parameter("sysid", value=str(sysid))]
    taken = ros.node(MppiControllerNode, parameter_overrides=SMALL + files + [Parameter("delay_steps", value=-1)])
    given = ros.node(MppiControllerNode, parameter_overrides=SMALL + files + [Parameter("delay_steps", value=2)])
    assert taken.config.delay_steps is None and taken.runtime.controller.dynamics.delay_steps == 3
    assert given.runtime.controller.dynamics.delay_steps == 2
