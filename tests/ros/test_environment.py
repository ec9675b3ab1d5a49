"""DDS stays on this machine unless someone chose otherwise: `make` and the tests run with LOCALHOST
discovery and a domain ID of their own; the launchers (launch_scripts/common.sh) default to LOCALHOST and
a domain of their own, honour an exported ROS_DOMAIN_ID and discovery range (the car, talking to a base
station), and print both so that a second shell can join."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_test_run_has_localhost_discovery_and_a_domain_id():
    assert os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") == "LOCALHOST", "run the tests with `make test`"
    assert 0 <= int(os.environ["ROS_DOMAIN_ID"]) <= 101


def test_each_test_worker_has_a_domain_of_its_own():
    """tests/conftest.py: worker gwK of a run on domain D takes (D + K) mod 102, so the two workers of
    `make test` never share a domain, and the last domain wraps to 0 (101 + 1 -> 0), never 102."""
    spec = importlib.util.spec_from_file_location("tests_conftest", ROOT / "tests" / "conftest.py")
    assert spec is not None and spec.loader is not None
    conftest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conftest)
    assert [conftest.worker_domain(5, w) for w in ("gw0", "gw1", "gw2")] == [5, 6, 7]
    assert conftest.worker_domain(101, "gw1") == 0
    for base in range(102):
        domains = {conftest.worker_domain(base, f"gw{k}") for k in range(8)}
        assert len(domains) == 8 and domains <= set(range(102))


def launcher_env(**env):
    """Run launch_scripts/env.sh (the prelude, then the variables it exports) in an environment without
    ROS_* variables plus ``env``: (status, the printed variables, stderr)."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "OPTCAR_DISCOVERY"))}
    clean["OPTCAR_PYTHON"] = sys.executable  # a worktree without its own .venv
    out = subprocess.run(["bash", str(ROOT / "launch_scripts" / "env.sh")], env=clean | env,
                         capture_output=True, text=True)
    return out.returncode, dict(line.split("=", 1) for line in out.stdout.split()), out.stderr


def test_launch_prelude_defaults_to_localhost_and_picks_a_domain_and_says_so():
    rc, env, err = launcher_env()
    assert rc == 0
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    domain = int(env["ROS_DOMAIN_ID"])
    assert 1 <= domain <= 100  # ($$ % 100) + 1
    assert f"ROS_DOMAIN_ID={domain} (picked for this run)" in err
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (default)" in err
    assert f"export ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in err  # for a second shell


def test_launch_prelude_honours_an_exported_range_and_domain_and_prints_them():
    """On the car: `export ROS_DOMAIN_ID=42 ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`, then a launcher; a second
    shell with the same two variables sees its topics (`ros2 topic echo`)."""
    rc, env, err = launcher_env(ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_DOMAIN_ID="42")
    assert rc == 0 and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET" and env["ROS_DOMAIN_ID"] == "42"
    assert "ROS_DOMAIN_ID=42 (exported), ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (exported)" in err
    assert "export ROS_DOMAIN_ID=42 ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET" in err
    # the project's own switch wins over an inherited range
    rc, env, err = launcher_env(ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", OPTCAR_DISCOVERY_RANGE="LOCALHOST")
    assert rc == 0 and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert "(OPTCAR_DISCOVERY_RANGE)" in err


def test_launch_prelude_rejects_a_bad_domain_or_range():
    assert launcher_env(ROS_DOMAIN_ID="0")[1]["ROS_DOMAIN_ID"] == "0"
    rc, _, err = launcher_env(ROS_DOMAIN_ID="200")
    assert rc == 2 and "0-101" in err
    rc, _, err = launcher_env(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCAL")
    assert rc == 2 and "must be LOCALHOST, SUBNET, SYSTEM_DEFAULT or OFF, got 'LOCAL'" in err


def test_make_exports_localhost_discovery_whatever_the_caller_exported():
    """`make` (and so `make test` and `make demo`) keeps the loopback default: an exported SUBNET does not
    reach the tests."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROS_")}
    for caller in ({}, {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}):
        out = subprocess.run(["make", "-s", "-C", str(ROOT), "--no-print-directory", "-f", "Makefile", "-f", "-",
                              "print-ros-env"],
                             input="print-ros-env:\n\t@echo $$ROS_AUTOMATIC_DISCOVERY_RANGE $$ROS_DOMAIN_ID\n",
                             env=env | caller, capture_output=True, text=True, check=True)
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
