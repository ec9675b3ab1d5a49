"""Diagnostics conventions: every node's status carries its name (``common.status_name``) and a
hardware_id, and config/diagnostic_aggregator.yaml files every status the stack publishes under
exactly one analyzer (the nodes that publish one are read from their source: ``stack_graph``)."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from ros_graph import collect
from stack_graph import diagnostic_nodes

from optcar_ros.common import HARDWARE_ID_ENV, STACK_QOS, Diagnostics, default_hardware_id, status_name

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosidl's parser

AGGREGATOR = Path(__file__).resolve().parents[2] / "optcar_ros" / "config" / "diagnostic_aggregator.yaml"
GENERIC = "diagnostic_aggregator/GenericAnalyzer"
ON_THE_CAR = {"odom_ingest", "history_buffer", "mppi_controller", "pwm_output"}  # the rest only in simulation
# status -> the work, merged separately, whose node publishes it (remove once stack_graph finds it)
AWAITED = {"teleop: joystick": "the teleop node (/joy -> /optcar/teleop/cmd)"}


def _publish_one(ros, **kwargs):
    node, helper = ros.node("odom_ingest"), ros.node("helper")
    got = collect(helper, DiagnosticArray, "/diagnostics", STACK_QOS)
    diagnostics = Diagnostics(node, **kwargs)
    ros.spin_until(lambda: got.sub.get_publisher_count() > 0)
    diagnostics.publish("WARN", "slow", {"loop_p99_ms": 21.5})
    ros.spin_until(lambda: got, what="the status")
    (status,) = got[-1][1].status
    return status


def test_a_status_has_its_name_and_the_cars_hardware_id(ros, monkeypatch):
    monkeypatch.setenv(HARDWARE_ID_ENV, "car-7")
    status = _publish_one(ros)
    assert status.name == status_name("odom_ingest") == "odom_ingest: odometry"
    assert status.hardware_id == "car-7" and status.message == "slow"
    assert {kv.key: kv.value for kv in status.values} == {"loop_p99_ms": "21.5"}


def test_the_hardware_id_defaults_to_the_host_and_a_node_may_name_its_device(ros, monkeypatch):
    monkeypatch.delenv(HARDWARE_ID_ENV, raising=False)
    assert default_hardware_id() == socket.gethostname()
    assert _publish_one(ros, hardware_id="pca9685@i2c-1:0x40").hardware_id == "pca9685@i2c-1:0x40"


def _analyzers(tree, prefix=""):
    """(path, config) of every GenericAnalyzer, AnalyzerGroups walked."""
    out = []
    for key, config in tree.items():
        if not isinstance(config, dict):
            continue
        assert "type" in config and "path" in config, f"{AGGREGATOR.name}: analyzer {key} needs a type and a path"
        path = f"{prefix}/{config['path']}"
        if config["type"] == "diagnostic_aggregator/AnalyzerGroup":
            out += _analyzers(config["analyzers"], path)
        else:
            assert config["type"] == GENERIC, config["type"]
            out.append((path, config))
    return out


def test_the_aggregator_files_every_status_under_one_analyzer():
    params = yaml.safe_load(AGGREGATOR.read_text())["analyzers"]["ros__parameters"]
    analyzers = _analyzers({k: v for k, v in params.items() if k not in ("path", "pub_rate")})
    published = {status_name(n) for n in diagnostic_nodes()}
    assert published >= {status_name(n) for n in ON_THE_CAR}
    for path, config in analyzers:
        for key in ("startswith", "expected", "remove_prefix"):
            assert isinstance(config.get(key, []), list), f"{path}: {key} must be a list (a string array)"
        # expected names must be statuses the stack publishes, and the analyzer must match them
        # (the aggregator adds expected items but matches by startswith/contains/name/regex)
        for name in config.get("expected", []):
            assert name in published, f"{path}: expects {name!r}, which no node publishes"
            assert any(name.startswith(s) for s in config["startswith"]), f"{path}: does not match its {name!r}"
        for prefix in config.get("startswith", []):
            assert any(n.startswith(prefix) for n in published | set(AWAITED)), \
                f"{path}: startswith {prefix!r} matches nothing"
    for name in published:
        matching = [p for p, c in analyzers if any(name.startswith(s) for s in c.get("startswith", []))]
        assert len(matching) == 1, f"{name} is matched by {matching or 'no analyzer'}"
    expected = {n for _, c in analyzers for n in c.get("expected", [])}
    assert expected == {status_name(n) for n in ON_THE_CAR}  # the car's tree goes stale without any of them
