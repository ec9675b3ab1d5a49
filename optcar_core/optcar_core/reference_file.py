"""A reference path from a file: CSV or YAML of ``x``, ``y`` and an optional ``speed`` (``reference.kind: file``).

Formats (the suffix decides: ``.csv``, or ``.yaml`` / ``.yml``)::

    # a CSV: a header row naming the columns, then one point a row; '#' starts a comment line
    x,y,speed
    0.0,0.0,2.0
    5.0,0.0,3.5

    # a YAML: the points, and optionally the frame they are in and whether the path is closed
    frame_id: odom
    closed: true
    points:
      - {x: 0.0, y: 0.0, speed: 2.0}
      - {x: 5.0, y: 0.0, speed: 3.5}

Coordinates are metres in the odom frame, speeds m/s in ``[0, V_REF_MAX]``. ``speed`` is on every point
or on none (then the cost's ``v_ref`` holds everywhere; with speeds the cost follows them, see
``control.cost``). A YAML ``frame_id`` other than the stack's odom frame is refused (no tf2 here,
``frames.check_frame``). The path is closed when the YAML says so, else when its ends are within
``closed_tolerance`` of each other (the rule of a path topic). Every error is a ``ReferenceFileError``
that names the file, the row (CSV: the line number; YAML: the index in ``points``) and the field.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path as FilePath
from typing import Any, Mapping

import numpy as np
import yaml

from .control.cost import V_REF_MAX
from .frames import FrameError, check_frame
from .reference import ReferencePath

__all__ = ["ReferenceFileError", "FIELDS", "load_reference_file"]

FIELDS = ("x", "y", "speed")  # speed optional
_YAML_KEYS = ("points", "frame_id", "closed")


class ReferenceFileError(ValueError):
    """A reference file that cannot be read or holds a bad row; the message names the file, row and field."""


def _number(text: Any, where: str, field: str) -> float:
    if isinstance(text, bool):
        raise ReferenceFileError(f"{where}: field '{field}' must be a number, got {text!r}")
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ReferenceFileError(f"{where}: field '{field}' must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ReferenceFileError(f"{where}: field '{field}' must be finite, got {text!r}")
    if field == "speed" and not 0.0 <= value <= V_REF_MAX:
        raise ReferenceFileError(f"{where}: field 'speed' must be in [0, {V_REF_MAX}] m/s, got {value!r}")
    return value


def _rows_csv(path: FilePath, text: str) -> list[tuple[str, Mapping[str, Any]]]:
    lines = [(i + 1, line) for i, line in enumerate(text.splitlines())
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise ReferenceFileError(f"{path}: no header row (expected columns x,y[,speed])")
    header_line, header = lines[0]
    columns = [c.strip() for c in next(csv.reader([header]))]
    unknown = [c for c in columns if c not in FIELDS]
    if unknown or "x" not in columns or "y" not in columns or len(set(columns)) != len(columns):
        raise ReferenceFileError(f"{path}: line {header_line}: the header must name the columns x, y and "
                                 f"optionally speed, each once; got {','.join(columns)}")
    rows: list[tuple[str, Mapping[str, Any]]] = []
    for number, line in lines[1:]:
        cells = [c.strip() for c in next(csv.reader([line]))]
        where = f"{path}: line {number}"
        if len(cells) != len(columns):
            raise ReferenceFileError(f"{where}: {len(cells)} fields, the header names {len(columns)} "
                                     f"({','.join(columns)})")
        rows.append((where, dict(zip(columns, cells))))
    return rows


def _rows_yaml(path: FilePath, text: str, frame_id: str) -> tuple[list[tuple[str, Mapping[str, Any]]], bool | None]:
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" (line {mark.line + 1})" if mark is not None else ""
        raise ReferenceFileError(f"{path}: not valid YAML{at}: {getattr(exc, 'problem', None) or exc}") from None
    if not isinstance(doc, Mapping) or "points" not in doc:
        raise ReferenceFileError(f"{path}: expected a mapping with 'points' (a list of {{x, y[, speed]}})")
    unknown = sorted(str(k) for k in doc if k not in _YAML_KEYS)
    if unknown:
        raise ReferenceFileError(f"{path}: unknown key(s) {', '.join(unknown)} (expected {', '.join(_YAML_KEYS)})")
    if "frame_id" in doc:
        try:
            check_frame(str(doc["frame_id"]), frame_id, f"reference file {path}")
        except FrameError as exc:
            raise ReferenceFileError(str(exc)) from None
    closed = doc.get("closed")
    if closed is not None and not isinstance(closed, bool):
        raise ReferenceFileError(f"{path}: 'closed' must be true or false, got {closed!r}")
    points = doc["points"]
    if not isinstance(points, list):
        raise ReferenceFileError(f"{path}: 'points' must be a list, got {type(points).__name__}")
    rows = []
    for i, point in enumerate(points):
        where = f"{path}: points[{i}]"
        if not isinstance(point, Mapping):
            raise ReferenceFileError(f"{where}: expected a mapping {{x, y[, speed]}}, got {point!r}")
        unknown = sorted(str(k) for k in point if k not in FIELDS)
        if unknown:
            raise ReferenceFileError(f"{where}: unknown field(s) {', '.join(unknown)} (fields: {', '.join(FIELDS)})")
        rows.append((where, point))
    return rows, closed


def load_reference_file(path: str | FilePath, *, closed_tolerance: float = 0.5, frame_id: str = "") -> ReferencePath:
    """The ``reference.ReferencePath`` in the CSV or YAML file ``path`` (module docstring); ``frame_id`` is the
    stack's odom frame that a YAML ``frame_id`` must equal ("" accepts any). Raises ``ReferenceFileError``."""
    path = FilePath(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".yaml", ".yml"):
        raise ReferenceFileError(f"{path}: a reference file must be .csv, .yaml or .yml")
    try:
        text = path.read_text()
    except OSError as exc:
        raise ReferenceFileError(f"{path}: cannot read the reference file ({exc.strerror or exc})") from None
    closed = None
    if suffix == ".csv":
        rows = _rows_csv(path, text)
    else:
        rows, closed = _rows_yaml(path, text, frame_id)
    xy, speeds = [], []
    with_speed = None
    for where, row in rows:
        for field in ("x", "y"):
            if field not in row or row[field] in (None, ""):
                raise ReferenceFileError(f"{where}: field '{field}' is missing")
        has = "speed" in row and row["speed"] not in (None, "")
        if with_speed is None:
            with_speed = has
        elif has != with_speed:
            raise ReferenceFileError(f"{where}: field 'speed' is {'given' if has else 'missing'}, but the first "
                                     f"point {'has none' if has else 'has one'}: give it on every point or on none")
        xy.append((_number(row["x"], where, "x"), _number(row["y"], where, "y")))
        if has:
            speeds.append(_number(row["speed"], where, "speed"))
    if len(xy) < 2:
        raise ReferenceFileError(f"{path}: a reference needs at least 2 points, got {len(xy)}")
    pts = np.asarray(xy, dtype=np.float64)
    if closed is None:
        closed = pts.shape[0] >= 3 and float(np.hypot(*(pts[-1] - pts[0]))) <= closed_tolerance
    try:
        return ReferencePath.from_points(pts, closed=closed, speed=np.asarray(speeds) if with_speed else None)
    except ValueError as exc:
        raise ReferenceFileError(f"{path}: {exc}") from None
