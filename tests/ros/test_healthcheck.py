"""optcar_healthcheck against a real publisher on the ROS graph (the container's HEALTHCHECK)."""

import threading

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray

from optcar_ros.common import STACK_QOS, status_name
from optcar_ros.convert import diagnostics_to_message
from optcar_ros.healthcheck import check_health

pytestmark = pytest.mark.ros


def _publish_while(ros, level, done):
    node = ros.node("fake_controller")
    pub = node.create_publisher(DiagnosticArray, "/diagnostics", STACK_QOS)
    stamp = node.get_clock().now().to_msg()
    other = diagnostics_to_message(stamp, status_name("pwm_output"), "ERROR", "not ours", {})
    ours = diagnostics_to_message(stamp, status_name("mppi_controller"), level, "loop p99 12 ms", {})
    while not done.is_set():
        pub.publish(other)
        pub.publish(ours)
        ros.spin_for(0.05)


@pytest.mark.parametrize("level, healthy", [("OK", True), ("WARN", False), ("ERROR", False)])
def test_health_follows_the_controller_status(ros, level, healthy):
    result, done = {}, threading.Event()

    def check():  # a context of its own, as the separate health-check process has
        context = rclpy.Context()
        rclpy.init(context=context)
        try:
            result["value"] = check_health("mppi_controller", 10.0, context=context)
        finally:
            rclpy.shutdown(context=context)
            done.set()

    thread = threading.Thread(target=check)
    thread.start()
    _publish_while(ros, level, done)
    thread.join()
    ok, reason = result["value"]
    assert ok is healthy and f"'{status_name('mppi_controller')}' is {level}: loop p99 12 ms" == reason


def test_no_status_within_the_timeout_is_unhealthy():
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        ok, reason = check_health("mppi_controller", 0.3, context=context)
    finally:
        rclpy.shutdown(context=context)
    assert not ok and reason == ("no diagnostics status of node mppi_controller (named 'mppi_controller: <task>') "
                                 "within 0.3 s")
