"""Dataclass records to and from YAML, with errors that name the file and the field.

Every configuration in OptCar (vehicles, terrains, controller and trainer settings) is a dataclass
whose fields are the YAML keys. ``record_from_mapping`` checks the keys and the field types that
YAML can carry (numbers, strings, booleans, lists, nested records), so that a typo in a user's file
fails loudly at load time instead of silently using a default.

A number field's allowed range is declared once, on the field (``bounded``): the record's own check
(``check_bounds``, from ``__post_init__``), the ROS parameter ranges (``optcar_ros.params``) and the
command line's checks all read it (``field_bounds``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, Mapping, NamedTuple, Protocol, TypeVar

import yaml

__all__ = ["ConfigError", "Dataclass", "Bounds", "bounded", "field_bounds", "check_bounds", "record_from_mapping",
           "load_record", "read_yaml", "save_record", "record_to_mapping", "preset_names", "load_preset",
           "is_positive_number"]


class Dataclass(Protocol):
    """What ``dataclasses.fields`` takes: a dataclass (for the type checker; nothing checks it at run time).
    A record class is a ``type[Dataclass]``."""

    __dataclass_fields__: ClassVar[dict[str, Any]]


T = TypeVar("T", bound=Dataclass)
V = TypeVar("V")  # a field's value


class ConfigError(ValueError):
    """A configuration file or mapping that does not match its record."""


# --- field bounds, declared once ------------------------------------------------------------------------

_BOUNDS = "optcar.bounds"


class Bounds(NamedTuple):
    """The closed range ``[low, high]`` of a number field, and its ``off`` value (or ``None``).

    ``off`` is the value that turns the field's check off (``0``: no rate check, ``inf``: no jump check).
    The record accepts it besides the range: at an end of the range (``0`` of ``[0, 60]``) it only says
    what that end means; outside (``inf`` beside ``[0.001, 1000]``) it is the one value outside the range
    that the record takes.
    """

    low: float
    high: float
    off: float | None = None

    def __str__(self) -> str:
        text = f"[{self.low:g}, {self.high:g}]"
        if self.off is None:
            return text
        return f"{text} ({self.off:g}: off)" if self.low <= self.off <= self.high else f"{text} or {self.off:g} (off)"

    def accepts(self, value: float) -> bool:
        """Whether the number ``value`` is ``off`` or finite and within ``[low, high]``."""
        return value == self.off or (math.isfinite(value) and self.low <= value <= self.high)


def is_positive_number(value: object) -> bool:
    """A finite number above 0 (an int or float, not a bool): what a scale, a gain or a limit must be."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 < value < math.inf


def bounded(default: V, low: float, high: float, *, off: float | None = None) -> V:
    """A dataclass field of ``default`` whose value must lie in ``[low, high]`` or be ``off`` (the value that
    turns its check off, ``Bounds``): ``check_bounds`` checks it, and ``field_bounds`` gives the range to the
    ROS parameter declarations and the command line."""
    if not low <= high:
        raise ValueError(f"bounded: low {low!r} must not exceed high {high!r}")
    if off is not None and (math.isnan(off) or low < off < high):
        raise ValueError(f"bounded: off {off!r} must be an end of [{low!r}, {high!r}] or outside it")
    return dataclasses.field(default=default, metadata={_BOUNDS: Bounds(low, high, off)})


def field_bounds(cls: type, prefix: str = "") -> dict[str, Bounds]:
    """The bounds of ``cls``'s fields by dotted name (nested records' fields as ``outer.inner``)."""
    hints = typing.get_type_hints(cls)
    out: dict[str, Bounds] = {}
    for f in dataclasses.fields(cls):
        if _BOUNDS in f.metadata:
            out[prefix + f.name] = f.metadata[_BOUNDS]
        elif isinstance(hints.get(f.name), type) and dataclasses.is_dataclass(hints[f.name]):
            out.update(field_bounds(hints[f.name], f"{prefix}{f.name}."))
    return out


_INTEGER_FIELDS: dict[type, frozenset[str]] = {}


def _integer_fields(cls: type) -> frozenset[str]:
    """The fields of ``cls`` annotated ``int`` or ``int | None`` (cached per class)."""
    if cls in _INTEGER_FIELDS:
        return _INTEGER_FIELDS[cls]
    try:
        hints: dict[str, Any] = typing.get_type_hints(cls)
    except NameError:  # an annotation naming a local type: read the annotations' text
        hints = {f.name: f.type for f in dataclasses.fields(cls)}
    integer = (int, "int", "int | None", "None | int", "Optional[int]", "typing.Optional[int]")
    names = frozenset(name for name, hint in hints.items()
                      if hint in integer or (typing.get_origin(hint) in (typing.Union, types.UnionType)
                                             and set(typing.get_args(hint)) == {int, type(None)}))
    _INTEGER_FIELDS[cls] = names
    return names


def check_bounds(record: Dataclass) -> None:
    """Raise ``ValueError`` naming ``Class.field``, its range and the value, for the first bounded field of
    ``record`` that is not a number within its bounds or its ``off`` value (``None`` passes: an optional
    field left unset). A field annotated ``int`` must hold an integer."""
    integers = _integer_fields(type(record))
    for f in dataclasses.fields(record):
        b = f.metadata.get(_BOUNDS)
        value = getattr(record, f.name)
        if b is None or value is None:
            continue
        integer = f.name in integers
        if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)) \
                or not b.accepts(value):
            raise ValueError(f"{type(record).__name__}.{f.name} must be {'an integer' if integer else 'a number'} "
                             f"in {b}, got {value!r}")


def _convert(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    if annotation is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        return record_from_mapping(typing.cast("type[Dataclass]", annotation), value, source=where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(annotation)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            items = [_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_type = args[0] if args else typing.Any
            items = [_convert(v, item_type, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def record_from_mapping(cls: type[T], data: Mapping[str, Any], *, source: str = "<mapping>") -> T:
    """Build the dataclass ``cls`` from ``data``; unknown or missing keys raise ``ConfigError``."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a mapping of {cls.__name__} fields, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {', '.join(map(str, unknown))} for {cls.__name__}; "
                          f"expected some of: {', '.join(fields)}")
    missing = [name for name, f in fields.items() if name not in data
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{source}: missing field(s) {', '.join(missing)} for {cls.__name__}")
    kwargs = {name: _convert(value, hints[name], f"{source}: field '{name}'") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{source}: {exc}") from exc


def read_yaml(path: str | os.PathLike[str], what: str) -> Any:
    """The YAML document at ``path`` (``{}`` for an empty file); errors name the file and ``what`` it holds."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read {what} file ({exc.strerror})") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    return data if data is not None else {}


def load_record(cls: type[T], path: str | Path) -> T:
    """Read the dataclass ``cls`` from the YAML file at ``path``."""
    return record_from_mapping(cls, read_yaml(path, cls.__name__), source=str(path))


def record_to_mapping(record: Dataclass) -> dict[str, Any]:
    """Plain dict of a dataclass, with tuples as lists and numpy scalars as Python numbers."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if hasattr(value, "tolist"):
            return value.tolist()
        return value

    return plain(record)


def save_record(record: Dataclass, path: str | Path, *, header: str = "") -> None:
    """Write a dataclass to ``path`` as YAML, keys in field order."""
    text = yaml.safe_dump(record_to_mapping(record), sort_keys=False)
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + text
    Path(path).write_text(text)


def preset_names(directory: Path) -> list[str]:
    """Names of the YAML presets shipped in ``directory``."""
    return sorted(p.stem for p in directory.glob("*.yaml"))


def load_preset(cls: type[T], directory: Path, name_or_path: str | Path, *, kind: str) -> T:
    """``cls`` from a preset name in ``directory`` or from a path to a ``.yaml`` file.

    An unknown name raises ``ConfigError`` listing the presets of this ``kind`` (vehicle, terrain...).
    """
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = directory / f"{name_or_path}.yaml"
        if not path.is_file():
            raise ConfigError(f"unknown {kind} preset {str(name_or_path)!r}; presets: "
                              f"{', '.join(preset_names(directory))} (or pass a path to a .yaml file)")
    return load_record(cls, path)
