"""The layers of optcar_core: importable without ROS (no rclpy or ROS message import anywhere in it), and
the commands above the library (no library module imports ``optcar_core.commands``)."""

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


# --- commands and library: the library imports no command ------------------------------------------------

COMMANDS_PACKAGE = "optcar_core.commands"
DISPATCHER = "optcar_core.cli"  # the `optcar` entry point: names the command modules in COMMANDS


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(CORE.parent).with_suffix("").parts).removesuffix(".__init__")


def absolute_imports(source: str, module: str, *, is_package: bool = False) -> list[str]:
    """Every module that ``source`` (the module ``module``) imports, relative imports made absolute:
    ``import a.b``, ``from a import b`` (``a`` and ``a.b``: ``b`` may be a submodule), ``from ..a import b``,
    ``importlib.import_module("a.b")``, ``__import__("a.b")``, and any string constant naming a module of
    ``optcar_core`` (a table of modules imported later)."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    names = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            prefix = ".".join(base + ([node.module] if node.module else []))
            names += [prefix] + [f"{prefix}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            if called in ("import_module", "__import__"):
                names.append(str(node.args[0].value))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith("optcar_core."):
            names.append(node.value)
    return names


def imports_commands(names: list[str]) -> list[str]:
    return [n for n in names if n == COMMANDS_PACKAGE or n.startswith(COMMANDS_PACKAGE + ".")]


def test_the_checker_resolves_relative_and_dynamic_imports():
    source = ("from ..commands import bench\nfrom .. import commands\nfrom . import open_loop\nimport importlib\n"
              "importlib.import_module('optcar_core.commands.sysid')\nTABLE = {'x': 'optcar_core.commands.adapt'}\n")
    names = absolute_imports(source, "optcar_core.eval.replay")
    assert set(imports_commands(names)) == {"optcar_core.commands", "optcar_core.commands.bench",
                                            "optcar_core.commands.sysid", "optcar_core.commands.adapt"}
    assert "optcar_core.eval.open_loop" in names
    assert "optcar_core.commands.x" in absolute_imports("from .commands import x\n", "optcar_core", is_package=True)
    assert imports_commands(absolute_imports("from ..data import store\nimport optcar_core.commandsx\n",
                                             "optcar_core.eval.replay")) == []


def test_no_library_module_imports_a_command():
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        name = module_name(path)
        if name == DISPATCHER or name == COMMANDS_PACKAGE or name.startswith(COMMANDS_PACKAGE + "."):
            continue
        found = imports_commands(absolute_imports(path.read_text(), name, is_package=path.name == "__init__.py"))
        offenders += [f"{name}: {m}" for m in found]
    assert offenders == []


def test_every_command_is_a_module_of_the_commands_package():
    from optcar_core import cli
    from optcar_core.commands import eval as eval_command

    tables = {"optcar": cli.COMMANDS, "optcar eval": eval_command.SUBCOMMANDS}
    for table_name, table in tables.items():
        for command, (module, _) in table.items():
            assert module.startswith(COMMANDS_PACKAGE + "."), f"{table_name} {command}: {module}"
            assert (CORE.parent / (module.replace(".", "/") + ".py")).is_file(), f"{table_name} {command}: {module}"
    for path in sorted((CORE / "commands").glob("*.py")):
        if path.name != "__init__.py":  # every command module has the command's two functions
            tree = ast.parse(path.read_text())
            defined = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
            assert {"add_arguments", "run"} <= defined, path.name
