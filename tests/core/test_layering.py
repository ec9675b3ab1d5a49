"""optcar_core must stay importable without ROS: no rclpy or ROS message import anywhere in it."""

import ast
import subprocess
import sys
from pathlib import Path

import optcar_core

CORE = Path(optcar_core.__file__).parent
ROS_ROOTS = {"rclpy", "rosidl_runtime_py", "rosidl_parser", "rosbag2_py", "launch", "launch_ros",
             "ament_index_python", "rcl_interfaces", "builtin_interfaces", "optcar_ros"}


def is_ros_module(name: str) -> bool:
    root = name.split(".")[0]
    return root in ROS_ROOTS or root.endswith("_msgs") or root.endswith("_srvs")


def imported_modules(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "__import__" and node.args:
            if isinstance(node.args[0], ast.Constant):
                names.append(str(node.args[0].value))
    return names


def test_the_checker_recognises_ros_imports():
    assert is_ros_module("rclpy.node") and is_ros_module("nav_msgs.msg") and is_ros_module("std_srvs.srv")
    assert not is_ros_module("numpy") and not is_ros_module("rosbags.rosbag2")


def test_no_ros_import_in_optcar_core_sources():
    files = sorted(CORE.rglob("*.py"))
    assert files, CORE
    offenders = [f"{f.relative_to(CORE.parent)}: {m}" for f in files for m in imported_modules(f) if is_ros_module(m)]
    assert offenders == []


def test_importing_every_core_module_loads_no_ros_module():
    modules = sorted(".".join(p.relative_to(CORE.parent).with_suffix("").parts).removesuffix(".__init__")
                     for p in CORE.rglob("*.py"))
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "print(' '.join(sorted(m for m in sys.modules)))")
    loaded = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
    assert [m for m in loaded if is_ros_module(m)] == []


def test_test_files_have_unique_basenames():
    """pytest imports test modules by basename (there are no __init__.py files): two test files of
    the same name in different folders stop the whole collection."""
    from collections import Counter
    from pathlib import Path

    tests = Path(__file__).resolve().parents[1]
    names = Counter(p.name for p in tests.rglob("test_*.py"))
    assert [n for n, c in names.items() if c > 1] == []
