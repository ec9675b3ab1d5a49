"""Checks of ROS parameters files before any node reads them: what rcl would drop without a word.

rcl applies a parameters file quietly in two cases that lose a setting:

- a section whose node name matches no node (``mppi_controler:``) is never applied;
- with layered files (``--params-file A --params-file B``), a later value of another type than the
  earlier one (a list for a scalar, a float for an integer, a scalar for a mapping) does not replace
  it: the node gets the earlier file's value.

``check_files`` reads the files as YAML and reports both, each problem naming the file, the section
and the parameter, with a "did you mean" for a misspelled section. A section may be a node's name
(with or without a namespace, ``/ns/name``) or a wildcard (``/**``, ``/**/name``); ``ros__parameters``
must be its only key. The node names are ``NODE_NAMES``, every node of this package. Unknown
*parameters* within a known section are refused by the node itself at start-up (``params.check_unknown``).

Every OptCar process runs the check on its own ``--params-file`` arguments before ``rclpy.init``
(``common.run_nodes``), so a bad file stops it with status 2 whichever launcher started it; the shell
launchers also run ``python -m optcar_ros.params_files FILE...`` before they start anything.
No rclpy import here. The values are what YAML reads (any kind): ``object``, only inspected.
"""

from __future__ import annotations

import difflib
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import yaml

__all__ = ["NODE_NAMES", "ParamsFileError", "Problem", "check_files", "params_files_in", "main"]

NODE_NAMES = ("odom_ingest", "history_buffer", "mppi_controller", "pwm_output", "mock_vehicle", "bag_recorder",
              "bag_player", "optcar_healthcheck", "pwm_failsafe", "teleop")
SECTION_KEY = "ros__parameters"


class ParamsFileError(ValueError):
    """One or more problems in parameters files; the message lists them, one a line."""

    def __init__(self, problems: Sequence[Problem]):
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


@dataclass(frozen=True)
class Problem:
    file: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.message}"


def _suggest(name: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.6)
    return f"; did you mean '{close[0]}'?" if close else ""


def _kind(value: object) -> str:
    """The ROS parameter type a YAML value becomes (``bool``, ``integer``, ``double``, ``string``,
    ``<type> list``; ``mapping`` for a nested block)."""
    if isinstance(value, Mapping):
        return "mapping"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "double"
    if isinstance(value, (list, tuple)):
        kinds = sorted({_kind(v) for v in value})
        return "empty list" if not kinds else f"{kinds[0]} list" if len(kinds) == 1 else "mixed list"
    return "string"


def _as_written(first: object, value: object) -> str:
    """`` (4.0, not 4)`` where an integer overrides a double: a node takes an integer for a float parameter,
    but rcl drops a layered override that changes the type before any node sees it."""
    if _kind(first) == "double" and _kind(value) == "integer":
        return f" ({float(cast(int, value))!r}, not {value!r})"  # the cast: _kind says an integer
    return ""


def _flatten(block: Mapping[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in block.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def _node_of(section: str) -> str | None:
    """The node name a section applies to, or None for a wildcard section."""
    last = section.strip("/").split("/")[-1]
    return None if "*" in last else last


def _read(path: Path) -> tuple[dict[str, dict[str, object]], list[Problem]]:
    """``{section: {dotted parameter: value}}`` of one file, and its own problems."""
    where = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        return {}, [Problem(where, f"cannot read it: {exc.strerror or exc}")]
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        return {}, [Problem(where, f"not valid YAML{at}: {getattr(exc, 'problem', None) or exc}")]
    if doc is None:
        return {}, []
    if not isinstance(doc, Mapping):
        return {}, [Problem(where, f"must be a mapping of node sections, got {_kind(doc)}")]
    sections: dict[str, dict[str, object]] = {}
    problems: list[Problem] = []
    for section, body in doc.items():
        section = str(section)
        node = _node_of(section)
        if node is not None and node not in NODE_NAMES:
            problems.append(Problem(where, f"section '{section}' names no OptCar node, so rcl would never apply "
                                           f"it{_suggest(node, NODE_NAMES)} (nodes: {', '.join(NODE_NAMES)})"))
            continue
        if not isinstance(body, Mapping) or SECTION_KEY not in body:
            keys = list(body) if isinstance(body, Mapping) else []
            hint = next((_suggest(str(k), [SECTION_KEY]) for k in keys if _suggest(str(k), [SECTION_KEY])), "")
            problems.append(Problem(where, f"section '{section}' must hold '{SECTION_KEY}:'{hint}"))
            continue
        extra = sorted(str(k) for k in body if k != SECTION_KEY)
        if extra:
            problems.append(Problem(where, f"section '{section}': only '{SECTION_KEY}:' belongs here, "
                                           f"not {', '.join(extra)}"))
        params = body[SECTION_KEY]
        if params is None:
            params = {}
        if not isinstance(params, Mapping):
            problems.append(Problem(where, f"section '{section}': '{SECTION_KEY}' must be a mapping of "
                                           f"parameters, got {_kind(params)}"))
            continue
        sections.setdefault(section.strip("/") or "/", {}).update(_flatten(params))
    return sections, problems


def check_files(paths: Sequence[str | Path]) -> None:
    """Raise ``ParamsFileError`` listing every problem of these files, in the order given (a later file
    overrides an earlier one)."""
    problems: list[Problem] = []
    seen: dict[tuple[str, str], tuple[str, object]] = {}   # (section, parameter) -> (file, value)
    for path in paths:
        sections, own = _read(Path(path))
        problems += own
        for section, params in sections.items():
            for name, value in params.items():
                key = (section, name)
                if key in seen:
                    first_file, first = seen[key]
                    if _kind(first) != _kind(value) and not (_kind(first).endswith("list") and value == []):
                        problems.append(Problem(
                            str(path), f"section '{section}', parameter '{name}': {_kind(value)} {value!r} here but "
                                       f"{_kind(first)} {first!r} in {first_file}; ROS keeps the earlier file's "
                                       f"value when a later one changes the type, so this override would be lost: "
                                       f"give it as {_kind(first)}{_as_written(first, value)}"))
                        continue
                else:
                    # a scalar in one file and a block of the same name in another: one of them is lost
                    clash = [(s, n) for (s, n) in seen if s == section and (n.startswith(f"{name}.")
                                                                            or name.startswith(f"{n}."))]
                    if clash:
                        other = clash[0][1]
                        problems.append(Problem(
                            str(path), f"section '{section}': parameter '{name}' here, but '{other}' in "
                                       f"{seen[(section, other)][0]}: a value and a block of the same name; "
                                       f"give '{min(name, other, key=len)}' the same shape in both"))
                        continue
                seen[key] = (str(path), value)
    if problems:
        raise ParamsFileError(problems)


def params_files_in(args: Sequence[str]) -> list[str]:
    """The ``--params-file`` arguments of a command line, after ``--ros-args``, in order."""
    out, ros = [], False
    it = iter(args)
    for arg in it:
        if arg == "--ros-args":
            ros = True
        elif arg == "--":
            ros = False
        elif ros and arg == "--params-file":
            value = next(it, None)
            if value is not None:
                out.append(value)
        elif ros and arg.startswith("--params-file="):
            out.append(arg.split("=", 1)[1])
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m optcar_ros.params_files FILE...``: exit 2 with the problems on stderr, else 0."""
    files = list(sys.argv[1:] if argv is None else argv)
    if not files or any(f in ("-h", "--help") for f in files):
        print("usage: python -m optcar_ros.params_files FILE... (in --params-file order)", file=sys.stderr)
        return 2 if not files else 0
    try:
        check_files(files)
    except ParamsFileError as exc:
        for problem in exc.problems:
            print(f"optcar: parameters: {problem}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
