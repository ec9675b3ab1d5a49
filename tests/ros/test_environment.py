"""DDS must stay on this machine: every ROS process started by the project runs with LOCALHOST
discovery and a domain ID of its own. The Makefile and launch_scripts/common.sh set both."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_test_run_has_localhost_discovery_and_a_domain_id():
    assert os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") == "LOCALHOST", "run the tests with `make test`"
    assert 0 <= int(os.environ["ROS_DOMAIN_ID"]) <= 101


def launcher_env(**env):
    clean = {k: v for k, v in os.environ.items() if not k.startswith("ROS_")}
    out = subprocess.run(["bash", str(ROOT / "launch_scripts" / "env.sh")], env=clean | env,
                         capture_output=True, text=True)
    return out.returncode, dict(line.split("=", 1) for line in out.stdout.split()), out.stderr


def test_launch_prelude_forces_localhost_and_picks_a_domain():
    rc, env, _ = launcher_env(ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET")
    assert rc == 0
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 0 <= int(env["ROS_DOMAIN_ID"]) <= 101


def test_launch_prelude_keeps_a_chosen_domain_and_rejects_a_bad_one():
    assert launcher_env(ROS_DOMAIN_ID="42")[1]["ROS_DOMAIN_ID"] == "42"
    rc, _, err = launcher_env(ROS_DOMAIN_ID="200")
    assert rc == 2 and "0-101" in err


def test_make_exports_localhost_discovery():
    out = subprocess.run(["make", "-s", "-C", str(ROOT), "--no-print-directory", "-f", "Makefile", "-f", "-",
                          "print-ros-env"], input="print-ros-env:\n\t@echo $$ROS_AUTOMATIC_DISCOVERY_RANGE $$ROS_DOMAIN_ID\n",
                         env={k: v for k, v in os.environ.items() if not k.startswith("ROS_")},
                         capture_output=True, text=True, check=True)
    discovery, domain = out.stdout.split()
    assert discovery == "LOCALHOST" and 0 <= int(domain) <= 101


@pytest.mark.ros
def test_rclpy_round_trip_over_loopback_dds():
    """A real publisher and subscriber on the test's domain: the ROS install works end to end."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("optcar_env_probe", context=context)
        received = []
        node.create_subscription(String, "/optcar/probe", lambda m: received.append(m.data), 10)
        pub = node.create_publisher(String, "/optcar/probe", 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        for i in range(200):
            pub.publish(String(data=f"hello {i}"))
            executor.spin_once(timeout_sec=0.05)
            if received:
                break
        assert received and received[0].startswith("hello")
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
