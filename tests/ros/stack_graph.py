"""What the stack's nodes publish, read from their source with ``ast`` (nothing is started): the one
list that the visualisation configs and the diagnostics aggregator configuration are checked against.

For every class of ``optcar_ros/optcar_ros/*.py`` that calls ``super().__init__("<node>", ...)``:
- each ``create_publisher(Type, topic, ...)``: the topic resolved as rclpy resolves it for that node
  (``~/x`` -> ``/<node>/x``, ``x`` -> ``/x``); a module-level string constant is followed, and for
  ``self.get_parameter("p").value`` the default that the class declares for ``p`` is taken; the type
  as ``pkg/msg/Name`` from the module's imports. Topics that cannot be read this way (the player's,
  which are a bag's) are left out.
- whether it publishes diagnostics (``Diagnostics(self, ...)``): its status name is then
  ``optcar_ros.common.status_name(<node>)``.
"""

from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[2]
NODES_DIR = ROOT / "optcar_ros" / "optcar_ros"

__all__ = ["Publication", "publications", "diagnostic_nodes"]


class Publication(NamedTuple):
    topic: str
    msgtype: str  # pkg/msg/Name
    node: str
    file: str


def _imports(tree: ast.Module) -> dict[str, str]:
    """Local name -> ``pkg/msg/Name`` for ``from pkg.msg import Name [as alias]``."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.endswith(".msg"):
            pkg = node.module.split(".")[0]
            for a in node.names:
                out[a.asname or a.name] = f"{pkg}/msg/{a.name}"
    return out


def _node_name(cls: ast.ClassDef) -> str | None:
    for call in (n for n in ast.walk(cls) if isinstance(n, ast.Call)):
        f = call.func
        if (isinstance(f, ast.Attribute) and f.attr == "__init__" and isinstance(f.value, ast.Call)
                and isinstance(f.value.func, ast.Name) and f.value.func.id == "super"
                and call.args and isinstance(call.args[0], ast.Constant) and isinstance(call.args[0].value, str)):
            return call.args[0].value
    return None


def _parameter_default(cls: ast.ClassDef, name: str) -> str | None:
    """The string default the class declares for parameter ``name``: ``{"name": ("default", ...)}`` (the
    ``declare_values`` form) or ``declare_parameter("name", "default")``."""
    for node in ast.walk(cls):
        if isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if (isinstance(k, ast.Constant) and k.value == name and isinstance(v, ast.Tuple) and v.elts
                        and isinstance(v.elts[0], ast.Constant) and isinstance(v.elts[0].value, str)):
                    return v.elts[0].value
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr == "declare_parameter"
                and len(node.args) >= 2 and isinstance(node.args[0], ast.Constant) and node.args[0].value == name
                and isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str)):
            return node.args[1].value
    return None


def _constants(tree: ast.Module) -> dict[str, str]:
    """Module-level ``NAME = "string"`` assignments (a topic kept in a constant)."""
    return {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign)
            and isinstance(n.value, ast.Constant) and isinstance(n.value.value, str)
            for t in n.targets if isinstance(t, ast.Name)}


def _topic(cls: ast.ClassDef, expr: ast.expr, constants: dict[str, str]) -> str | None:
    if isinstance(expr, ast.Constant) and isinstance(expr.value, str):
        return expr.value
    if isinstance(expr, ast.Name) and expr.id in constants:
        return constants[expr.id]
    # self.get_parameter("p").value
    if (isinstance(expr, ast.Attribute) and expr.attr == "value" and isinstance(expr.value, ast.Call)
            and isinstance(expr.value.func, ast.Attribute) and expr.value.func.attr == "get_parameter"
            and expr.value.args and isinstance(expr.value.args[0], ast.Constant)):
        return _parameter_default(cls, expr.value.args[0].value)
    return None


def _resolve(topic: str, node: str) -> str:
    if topic.startswith("~/"):
        return f"/{node}/{topic[2:]}"
    return topic if topic.startswith("/") else f"/{topic}"


@lru_cache(maxsize=1)
def _scan() -> tuple[tuple[Publication, ...], tuple[str, ...]]:
    pubs, diag = [], []
    for file in sorted(NODES_DIR.glob("*.py")):
        tree = ast.parse(file.read_text(), filename=str(file))
        types, constants = _imports(tree), _constants(tree)
        for cls in (n for n in tree.body if isinstance(n, ast.ClassDef)):
            node = _node_name(cls)
            if node is None:
                continue
            for call in (n for n in ast.walk(cls) if isinstance(n, ast.Call)):
                f = call.func
                if isinstance(f, ast.Attribute) and f.attr == "create_publisher" and len(call.args) >= 2:
                    topic = _topic(cls, call.args[1], constants)
                    t = call.args[0]
                    msgtype = types.get(t.id) if isinstance(t, ast.Name) else None
                    if topic is not None and msgtype is not None:
                        pubs.append(Publication(_resolve(topic, node), msgtype, node, file.name))
                elif isinstance(f, ast.Name) and f.id == "Diagnostics" and node not in diag:
                    diag.append(node)
    return tuple(pubs), tuple(diag)


def publications() -> dict[str, str]:
    """Topic -> message type of everything the stack's nodes publish (diagnostics included, which the
    ``Diagnostics`` helper of ``common.py`` publishes on ``/diagnostics``)."""
    out = {p.topic: p.msgtype for p in _scan()[0]}
    if _scan()[1]:
        out["/diagnostics"] = "diagnostic_msgs/msg/DiagnosticArray"
    return out


def diagnostic_nodes() -> list[str]:
    """The nodes that publish a diagnostics status."""
    return list(_scan()[1])
