"""optcar_ros/config/optcar.rviz and optcar_foxglove.json show only what the stack publishes.

Every topic that either file names must be published by a node of the stack (``stack_graph``: read
from the nodes' source, not listed here), with the message type that the display expects; every
Foxglove message path (``/topic.field[0]``) must name fields that the message has. A topic that the
stack does not publish yet, but that work merged separately adds, is in ``AWAITED``, with who adds
it; docs/visualisation.md lists it among what is missing.
"""

from __future__ import annotations

import importlib
import json
import re
from pathlib import Path

import pytest
import yaml
from stack_graph import publications

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:lark.*")]  # rosidl's parser

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "optcar_ros" / "config"
RVIZ, FOXGLOVE = CONFIG / "optcar.rviz", CONFIG / "optcar_foxglove.json"

# topic -> (type, who publishes it): the reference in use, latched, from the references work on
# mppi_controller. Remove an entry once stack_graph finds the publisher.
AWAITED: dict[str, tuple[str, str]] = {}  # everything the views name is published now
# RViz display class -> the message type it shows (RViz's own fact)
RVIZ_TYPES = {
    "rviz_default_plugins/Path": "nav_msgs/msg/Path",
    "rviz_default_plugins/MarkerArray": "visualization_msgs/msg/MarkerArray",
    "rviz_default_plugins/Marker": "visualization_msgs/msg/Marker",
    "rviz_default_plugins/Odometry": "nav_msgs/msg/Odometry",
}


def _known() -> dict[str, str]:
    stack = publications()
    return {**{t: v[0] for t, v in AWAITED.items() if t not in stack}, **stack}


def rviz_topics() -> list[tuple[str, str, str]]:
    """(display name, display class, topic) of every display with a topic, nested groups included."""
    out = []

    def walk(displays):
        for d in displays or []:
            if "Topic" in d:
                out.append((d["Name"], d["Class"], d["Topic"]["Value"]))
            walk(d.get("Displays"))

    walk(yaml.safe_load(RVIZ.read_text())["Visualization Manager"]["Displays"])
    return out


def foxglove_paths() -> list[tuple[str, str]]:
    """(panel id, topic or message path) of every topic the layout names."""
    layout = json.loads(FOXGLOVE.read_text())
    out = []
    for panel, config in layout["configById"].items():
        out += [(panel, topic) for topic in config.get("topics", {})]
        out += [(panel, p["value"]) for p in config.get("paths", [])]
        if "xAxisPath" in config:
            out.append((panel, config["xAxisPath"]["value"]))
        if "topicToRender" in config:
            out.append((panel, config["topicToRender"]))
    return out


_SEGMENT = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<index>\[(?:\d+|:)\])?(?P<filter>\{[^}]*\})?$")


def _message_class(msgtype: str):
    pkg, _, name = msgtype.replace("/msg/", "/").partition("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def check_message_path(path: str, msgtype: str) -> str | None:
    """None if ``path`` (``/topic.a.b[0]``, Foxglove's message path syntax, without filters on the
    topic) names a field chain of ``msgtype`` ending at a number; else what is wrong."""
    fields = path.split(".")[1:]
    cls, scalar = _message_class(msgtype), None
    for segment in fields:
        m = _SEGMENT.match(segment)
        if m is None or cls is None:
            return f"{path}: cannot read {segment!r}"
        types = cls.get_fields_and_field_types()
        if m["name"] not in types:
            return f"{path}: {cls.__name__} has no field {m['name']!r} (has {sorted(types)})"
        t = types[m["name"]]
        sequence = t.startswith("sequence<") or t.endswith("]")
        if sequence != bool(m["index"]):
            return f"{path}: field {m['name']} is {t}; index it only if it is an array"
        t = t[len("sequence<"):-1] if t.startswith("sequence<") else re.sub(r"\[\d*\]$", "", t)
        if "/" in t:
            cls, scalar = _message_class(t), None
        else:
            cls, scalar = None, t
    if scalar is None or not re.fullmatch(r"u?int\d+|float|double|boolean|octet", scalar):
        return f"{path}: does not end at a number (ends at {scalar or 'a message'})"
    return None


def test_every_rviz_topic_is_published_with_the_displayed_type():
    known, problems = _known(), []
    displays = rviz_topics()
    assert {name for name, _, _ in displays} >= {"Plan", "Rollouts", "Reference", "Odometry trail", "Car",
                                                 "Car footprint"}
    for name, cls, topic in displays:
        if topic not in known:
            problems.append(f"{RVIZ.name}: display {name!r} shows {topic}, which the stack does not publish")
        elif RVIZ_TYPES.get(cls) != known[topic]:
            problems.append(f"{RVIZ.name}: display {name!r} ({cls}) shows {topic}, a {known[topic]}")
    assert not problems, problems
    assert yaml.safe_load(RVIZ.read_text())["Visualization Manager"]["Global Options"]["Fixed Frame"] == "odom"


def test_every_foxglove_topic_and_message_path_is_published():
    known, problems = _known(), []
    paths = foxglove_paths()
    for panel, path in paths:
        topic = re.match(r"^(/[^.{\[]+)", path).group(1)
        if topic not in known:
            problems.append(f"{FOXGLOVE.name}: panel {panel} reads {topic}, which the stack does not publish")
        elif "." in path and (why := check_message_path(path, known[topic])):
            problems.append(f"{FOXGLOVE.name}: panel {panel}: {why}")
    assert not problems, problems
    topics = {re.match(r"^(/[^.{\[]+)", p).group(1) for _, p in paths}
    assert {"/mppi_controller/plan", "/mppi_controller/rollouts", "/optcar/state", "/optcar/cmd",
            "/mppi_controller/context", "/mppi_controller/v_ref", "/mppi_controller/car", "/diagnostics"} <= topics


def test_the_reference_speed_and_the_car_box_are_read_from_the_controllers_source_with_their_types():
    stack = publications()
    assert stack["/mppi_controller/v_ref"] == "std_msgs/msg/Float32"
    assert stack["/mppi_controller/car"] == "visualization_msgs/msg/Marker"
    assert stack["/mppi_controller/loop_ms"] == stack["/mppi_controller/context_norm"] == "std_msgs/msg/Float32"


def test_plots_take_header_stamps_only_from_messages_with_a_header():
    known = _known()
    for panel, config in json.loads(FOXGLOVE.read_text())["configById"].items():
        for p in config.get("paths", []):
            if p.get("timestampMethod") == "headerStamp":
                topic = re.match(r"^(/[^.{\[]+)", p["value"]).group(1)
                fields = _message_class(known[topic]).get_fields_and_field_types()
                assert "header" in fields, f"{panel}: {p['value']}: {known[topic]} has no header stamp"


def test_the_layout_places_every_panel_once():
    layout = json.loads(FOXGLOVE.read_text())

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    placed = leaves(layout["layout"])
    assert sorted(placed) == sorted(layout["configById"]) and len(set(placed)) == len(placed)


def test_the_message_path_check_catches_mistakes():
    assert check_message_path("/optcar/state.twist.twist.linear.x", "nav_msgs/msg/Odometry") is None
    assert check_message_path("/optcar/cmd.velocity[0]", "sensor_msgs/msg/JointState") is None
    assert "no field" in check_message_path("/optcar/state.twist.linear.x", "nav_msgs/msg/Odometry")
    assert "index it" in check_message_path("/optcar/cmd.velocity", "sensor_msgs/msg/JointState")
    assert "number" in check_message_path("/optcar/state.pose.pose", "nav_msgs/msg/Odometry")


def test_awaited_topics_are_documented():
    text = (ROOT / "docs" / "visualisation.md").read_text()
    for topic in AWAITED:
        assert f"`{topic}`" in text, topic
    for path in ("optcar.rviz", "optcar_foxglove.json"):
        assert path in text
    setup = (ROOT / "optcar_ros" / "setup.py").read_text()  # installed to share/optcar_ros/config
    assert 'glob("config/*.rviz")' in setup and 'glob("config/*.json")' in setup
