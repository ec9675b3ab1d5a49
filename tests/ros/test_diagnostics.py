"""Diagnostics conventions: every node's status carries its name, ``<node>: <task>``
(``common.status_name``, the tasks in ``common.STATUS_TASKS``), and a hardware_id;
config/diagnostic_aggregator.yaml files every status the stack publishes under exactly one analyzer
(the nodes that publish one are read from their source: ``stack_graph``), and the other places that
name a status (pwm_output's engage.controller_status, the simulation report, the Foxglove layout)
name one that is published."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from ros_graph import collect
from stack_graph import diagnostic_nodes

from optcar_core.eval.sim_report import CONTROLLER_STATUS
from optcar_ros.common import (
    HARDWARE_ID_ENV,
    STACK_QOS,
    STATUS_TASKS,
    Diagnostics,
    default_hardware_id,
    status_name,
)

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosidl's parser

CONFIG = Path(__file__).resolve().parents[2] / "optcar_ros" / "config"
AGGREGATOR = CONFIG / "diagnostic_aggregator.yaml"
GENERIC = "diagnostic_aggregator/GenericAnalyzer"
ON_THE_CAR = {"odom_ingest", "history_buffer", "mppi_controller", "pwm_output"}  # the rest only in simulation
# diagnostic_updater's "<node>: <task>", as docs/visualisation.md gives them
NAMES = {"odom_ingest": "odom_ingest: odometry", "history_buffer": "history_buffer: history",
         "mppi_controller": "mppi_controller: control loop", "pwm_output": "pwm_output: output",
         "teleop": "teleop: joystick", "mock_vehicle": "mock_vehicle: simulation"}


def _publish_one(ros, node_name="odom_ingest", **kwargs):
    node, helper = ros.node(node_name), ros.node(f"helper_{node_name}")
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


def test_every_node_publishes_its_node_task_name_with_a_hardware_id(ros, monkeypatch):
    monkeypatch.setenv(HARDWARE_ID_ENV, "car-7")
    assert dict(STATUS_TASKS) == {n: name.split(": ", 1)[1] for n, name in NAMES.items()}
    assert sorted(diagnostic_nodes()) == sorted(NAMES)  # every node that publishes a status has a task
    for node_name, name in NAMES.items():
        assert status_name(node_name) == name
        status = _publish_one(ros, node_name)
        assert (status.name, status.hardware_id) == (name, "car-7")
    monkeypatch.delenv(HARDWARE_ID_ENV)
    assert _publish_one(ros, "mock_vehicle").hardware_id == socket.gethostname() != ""


def test_a_node_without_a_task_must_give_one(ros):
    assert status_name("bag_player", "playback") == "bag_player: playback"
    with pytest.raises(ValueError, match="no diagnostics task for node 'bag_player'"):
        status_name("bag_player")
    assert _publish_one(ros, "bag_player", task="playback").name == "bag_player: playback"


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
            assert any(n.startswith(prefix) for n in published), f"{path}: startswith {prefix!r} matches nothing"
    for name in published:
        matching = [p for p, c in analyzers if any(name.startswith(s) for s in c.get("startswith", []))]
        assert len(matching) == 1, f"{name} is matched by {matching or 'no analyzer'}"
    expected = {n for _, c in analyzers for n in c.get("expected", [])}
    assert expected == {status_name(n) for n in ON_THE_CAR}  # the car's tree goes stale without any of them


def _foxglove_status_names(tree):
    """The ``selectedName`` of every diagnostics panel of the Foxglove layout."""
    if isinstance(tree, dict):
        return [v for k, v in tree.items() if k == "selectedName"] + \
            [n for v in tree.values() for n in _foxglove_status_names(v)]
    return [n for v in tree for n in _foxglove_status_names(v)] if isinstance(tree, list) else []


def test_the_other_readers_name_published_statuses():
    controller = status_name("mppi_controller")
    assert CONTROLLER_STATUS == controller  # optcar_core keeps its own string (no ROS import there)
    settings = [yaml.safe_load(f.read_text()) for f in sorted(CONFIG.glob("*.yaml"))]
    engage = [s["pwm_output"]["ros__parameters"].get("engage", {}) for s in settings if "pwm_output" in (s or {})]
    written = [e["controller_status"] for e in engage if "controller_status" in e]
    assert written and all(w == controller for w in written), written  # vehicle.yaml's, as the default
    panels = _foxglove_status_names(json.loads((CONFIG / "optcar_foxglove.json").read_text()))
    assert panels == [controller]
