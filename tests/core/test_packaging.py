"""Both package.xml files declare every dependency that their Python code imports, with rosdep keys, so
that ``rosdep install --from-paths ros_ws/src`` followed by ``colcon build`` works on a stock Jazzy
install (docs/deployment.md, "rosdep").

Every import of both packages is read with ``ast`` (module level and inside functions: an import that
only runs on the car, such as smbus2, is still a dependency). Each import that is neither the standard
library nor the package itself must be in ``IMPORT_KEYS`` (the one place that says which rosdep key
provides which import), and that key must be declared in the importing package's package.xml. So a new
import fails here until both are written down.
"""

from __future__ import annotations

import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("optcar_core", "optcar_ros")

# import name -> the rosdep key that provides it (a ROS package of the distribution, or a key of
# ros/rosdistro's rosdep/python.yaml). None: optional, no key; the reason is in OPTIONAL.
IMPORT_KEYS: dict[str, str | None] = {
    # Python libraries (rosdep/python.yaml)
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "tqdm": "python3-tqdm",
    "matplotlib": "python3-matplotlib",
    "torch": "python3-torch",            # Ubuntu's build; skipped on the Jetson (NVIDIA's wheel)
    "rosbags": "python3-rosbags-pip",    # pip key: no apt package
    "mcap": "mcap-ros2-support",         # pip key; there is no key for mcap itself, this one depends on it
    "zstandard": "mcap-ros2-support",    # comes with mcap (its zstd chunks)
    "lz4": "mcap-ros2-support",          # comes with mcap (its lz4 chunks)
    "smbus2": "python3-smbus2",
    "sklearn": "python3-sklearn",
    "setuptools": "python3-setuptools",  # setup.py
    "triton": None,
    # ROS packages (the key is the package name)
    "optcar_core": "optcar_core",
    "rclpy": "rclpy",
    "rcl_interfaces": "rcl_interfaces",
    "builtin_interfaces": "builtin_interfaces",
    "std_msgs": "std_msgs",
    "std_srvs": "std_srvs",
    "nav_msgs": "nav_msgs",
    "sensor_msgs": "sensor_msgs",
    "geometry_msgs": "geometry_msgs",
    "visualization_msgs": "visualization_msgs",
    "diagnostic_msgs": "diagnostic_msgs",
    "rosgraph_msgs": "rosgraph_msgs",
    "ament_index_python": "ament_index_python",
    "launch": "launch",
    "launch_ros": "launch_ros",
}
OPTIONAL = {
    "triton": "imported only when present: CUDA builds of torch ship it (the fused DBM kernel, torch.compile)",
}
# Declared but not imported: command-line tools and nodes the docs use on the car.
TOOLS = {"optcar_ros": {"ros2bag", "rosbag2_storage_mcap", "diagnostic_aggregator"}}
# Declared for an import that lands with work merged separately: pwm_output's ~/engage service
# (std_srvs/SetBool). Remove the entry once the import is in the package.
AHEAD = {"optcar_ros": {"std_srvs"}}
# What only a test or a build needs (not an import of the package's modules).
NOT_IMPORTED = {"python3-pytest", "python3-hypothesis"}


class Import(NamedTuple):
    name: str   # top-level module
    file: str   # relative to the repository
    line: int


def imports_of(package: str) -> list[Import]:
    """Every absolute import in the package's Python files (its modules, launch files and setup.py)."""
    out = []
    for file in sorted((ROOT / package).rglob("*.py")):
        if any(part in ("build", "install") or part.endswith(".egg-info") for part in file.parts):
            continue
        tree = ast.parse(file.read_text(), filename=str(file))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            out += [Import(n.split(".")[0], str(file.relative_to(ROOT)), node.lineno) for n in names]
    return out


def declared(package: str) -> dict[str, str]:
    """The package.xml's dependencies: key -> the tag that declares it."""
    root = ET.parse(ROOT / package / "package.xml").getroot()
    tags = ("depend", "build_depend", "buildtool_depend", "exec_depend", "test_depend", "build_export_depend")
    return {el.text.strip(): el.tag for tag in tags for el in root.iter(tag)}


def third_party(package: str) -> list[Import]:
    return [i for i in imports_of(package) if i.name not in sys.stdlib_module_names and i.name != package]


@pytest.mark.parametrize("package", PACKAGES)
def test_every_import_has_a_rosdep_key(package):
    unknown = sorted({f"{i.name} ({i.file}:{i.line})" for i in third_party(package) if i.name not in IMPORT_KEYS})
    assert not unknown, (f"{package}: imports without a rosdep key in tests/core/test_packaging.py IMPORT_KEYS "
                         f"(add the key there and to {package}/package.xml): {unknown}")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_import_is_declared_in_package_xml(package):
    deps = declared(package)
    missing = {}
    for i in third_party(package):
        key = IMPORT_KEYS.get(i.name)
        if key is None:
            continue
        if key not in deps or (deps[key] == "test_depend"):
            missing.setdefault(key, f"{i.name} ({i.file}:{i.line})")
    assert not missing, f"{package}/package.xml does not declare (as a run or build dependency): {missing}"


@pytest.mark.parametrize("package", PACKAGES)
def test_nothing_declared_that_nothing_needs(package):
    used = {IMPORT_KEYS[i.name] for i in third_party(package) if i.name in IMPORT_KEYS}
    extra = set(declared(package)) - used - TOOLS.get(package, set()) - AHEAD.get(package, set()) - NOT_IMPORTED
    assert not extra, (f"{package}/package.xml declares keys that no import needs (or list them in TOOLS): "
                       f"{sorted(extra)}")


def test_optional_imports_are_guarded_and_explained():
    for name in (n for n, key in IMPORT_KEYS.items() if key is None):
        assert name in OPTIONAL, name
        for i in (i for p in PACKAGES for i in third_party(p) if i.name == name):
            source = (ROOT / i.file).read_text().splitlines()
            # a guarded import sits inside a try block or a function, never at module level unguarded
            assert source[i.line - 1].startswith((" ", "\t")), \
                f"{i.file}:{i.line}: optional {name} imported at module level"


def test_the_core_declares_no_ros_package():
    ros = {key for key in IMPORT_KEYS.values() if key and not key.startswith("python3-") and "-" not in key}
    assert not (set(declared("optcar_core")) & (ros - {"optcar_core"}))


def test_package_xml_files_parse_as_format_3():
    catkin_pkg = pytest.importorskip("catkin_pkg.package")  # what colcon and rosdep read them with
    for package in PACKAGES:
        parsed = catkin_pkg.parse_package(str(ROOT / package / "package.xml"))
        parsed.validate()
        assert parsed.name == package and parsed.package_format == 3
        assert parsed.get_build_type() == "ament_python"


def test_the_docs_name_every_pip_key_and_the_jetson_skip():
    text = (ROOT / "docs" / "deployment.md").read_text()
    pip_keys = {key for p in PACKAGES for key in declared(p) if key.endswith("-pip") or key == "mcap-ros2-support"}
    assert pip_keys and all(f"`{key}`" in text for key in pip_keys), pip_keys
    assert "--skip-keys python3-torch" in text and "rosdep install --from-paths ros_ws/src" in text
