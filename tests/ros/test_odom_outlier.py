"""One bad odometry sample through the stack over loopback DDS: odom_ingest, history_buffer and
mppi_controller in-process on simulated time, a helper publishing /clock and /odom.

The two outliers of the faults issue: a sample stamped 0.2 s ahead of the clock with a pose 16 m
away, and a sample stamped 5 s in the past. Neither may reset the history, reach /optcar/state, a
history or a plan, or cost a real sample."""

from __future__ import annotations

import numpy as np
import pytest
from nav_msgs.msg import Odometry, Path as PathMsg
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from ros_graph import DT_NS, NS, collect, ns_time, publisher, stamp_ns, subscription
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String

from optcar_core.stack.odometry import DropReason, ResetReason
from optcar_ros import convert as cv
from optcar_ros.history_buffer import HistoryBufferNode
from optcar_ros.mppi_controller import MppiControllerNode
from optcar_ros.odom_ingest import OdomIngestNode

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosidl's parser

T0_NS = 100 * NS  # grid step k is stamped T0 + k dt
V, YAW = 2.0, 0.5  # m/s, rad: a car driving straight


def truth(k: float) -> np.ndarray:
    """The 13-D state at (fractional) grid step ``k``."""
    s = np.zeros(13)
    d = V * k * 0.02
    s[0], s[1] = 3.0 + d * np.cos(YAW), -1.0 + d * np.sin(YAW)
    s[5], s[6] = np.sin(YAW / 2), np.cos(YAW / 2)
    s[7] = V
    return s


def set_sim_time(ros, clock_pub, t_ns, nodes):
    """Publish /clock until every node's clock shows it."""
    for _ in range(20):
        clock_pub.publish(Clock(clock=ns_time(t_ns)))
        try:
            ros.spin_until(lambda: all(n.get_clock().now().nanoseconds == t_ns for n in nodes), timeout=0.5)
            return
        except AssertionError:
            continue
    raise AssertionError(f"no node clock reached /clock {t_ns} ns")


def test_one_odometry_outlier_resets_nothing_commands_nothing_and_costs_no_real_sample(ros):
    sim = Parameter("use_sim_time", value=True)
    # max_age 0 as in sim.yaml: no age check, so only the confirmation stands between the sample 5 s in
    # the past and a clock jump.
    ingest = ros.node(OdomIngestNode, parameter_overrides=[sim, Parameter("max_age", value=0.0)])
    buffer = ros.node(HistoryBufferNode, parameter_overrides=[sim, Parameter("steps", value=10)])
    controller = ros.node(MppiControllerNode, parameter_overrides=[
        sim, Parameter("trigger", value="history"), Parameter("model", value="dbm"), Parameter("sysid", value="target"),
        Parameter("mppi.samples", value=32), Parameter("mppi.horizon", value=10), Parameter("history", value=10),
        Parameter("min_history", value=3)])
    nodes = [ingest, buffer, controller]
    helper = ros.node("helper")
    odom_pub = helper.create_publisher(Odometry, "/odom", qos_profile_sensor_data)
    clock_pub = helper.create_publisher(Clock, "/clock", 10)
    states, resets = collect(helper, Odometry, "/optcar/state"), collect(helper, String, "/optcar/reset")
    histories, cmds = collect(helper, Float32MultiArray, "/optcar/history"), collect(helper, JointState, "/optcar/cmd")
    plans = collect(helper, PathMsg, "/mppi_controller/plan")
    ros.wait_matched(odom_pub, subscription(ingest, "/odom"), clock_pub, states.sub, resets.sub, histories.sub,
                     cmds.sub, plans.sub, publisher(ingest, "/optcar/state"), publisher(ingest, "/optcar/reset"),
                     subscription(buffer, "/optcar/state"), subscription(buffer, "/optcar/reset"),
                     publisher(buffer, "/optcar/history"), subscription(controller, "/optcar/history"))

    def feed(stamp_k, state, *, clock_k, answered=True):
        """/clock at step ``clock_k``, then one /odom sample stamped at ``stamp_k``; with ``answered``,
        wait for the command planned from it."""
        set_sim_time(ros, clock_pub, T0_NS + clock_k * DT_NS, nodes)
        received = ingest.ingest.counts.received
        odom_pub.publish(cv.state_to_odometry(ns_time(T0_NS + stamp_k * DT_NS), state))
        ros.spin_until(lambda: ingest.ingest.counts.received == received + 1, what=f"/odom sample {stamp_k}")
        if answered:
            want = T0_NS + stamp_k * DT_NS
            ros.spin_until(lambda: any(stamp_ns(m.header.stamp) == want for _, m in cmds),
                           what=f"the command planned from state {stamp_k}")
        else:
            ros.spin_for(0.1)  # time for anything it would cause downstream to show

    for k in range(30):
        feed(k, truth(k), clock_k=k)
    fake = truth(29 + 10)
    fake[0] += 16.0
    feed(29 + 10, fake, clock_k=29, answered=False)    # 0.2 s ahead of the clock, 16 m away
    for k in range(30, 45):                             # the next 15 real samples
        feed(k, truth(k), clock_k=k)
    feed(44 - 250, truth(44 - 250), clock_k=44, answered=False)  # 5 s in the past
    for k in range(45, 60):
        feed(k, truth(k), clock_k=k)

    # No reset, and every real sample is on /optcar/state exactly once, as it was sent.
    assert resets == [] and ingest.ingest.counts.resets == {r: 0 for r in ResetReason}
    assert [stamp_ns(m.header.stamp) for _, m in states] == [T0_NS + k * DT_NS for k in range(60)]
    np.testing.assert_allclose([cv.odometry_to_sample(m).state for _, m in states], [truth(k) for k in range(60)],
                               rtol=0, atol=1e-12)
    counts = ingest.ingest.counts
    assert counts.dropped[DropReason.FUTURE] == 1 and counts.dropped[DropReason.UNCONFIRMED] == 1
    assert sum(counts.dropped.values()) == 2 and counts.accepted == 60
    # Nothing downstream saw an outlier: every history row and every plan lies on the true line.
    assert buffer.resets == 0
    for _, msg in histories:
        stamp, packed = cv.message_to_history(msg)
        k_now = round((stamp * NS - T0_NS) / DT_NS)
        rows = np.arange(k_now - len(packed) + 1, k_now + 1)
        np.testing.assert_allclose(packed[:, :2], np.array([truth(k)[:2] for k in rows]), atol=1e-4)
    assert len(plans) >= 50
    for _, msg in plans:
        xy = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses])
        k_now = round((stamp_ns(msg.header.stamp) - T0_NS) / DT_NS)
        assert np.abs(xy - truth(k_now)[:2]).max() < 3.0  # within 10 steps at <= 8 m/s: never 16 m away
    # One command per real state, each planned from it.
    assert sorted(stamp_ns(m.header.stamp) for _, m in cmds) == [T0_NS + k * DT_NS for k in range(60)]
