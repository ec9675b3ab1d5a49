"""Node parameters from the core's dataclass records: typed, described, ranged and validated.

Every node keeps its settings in an ``optcar_core`` dataclass (``ControllerConfig``,
``MockVehicleConfig``, ...). ``declare_record`` declares one ROS parameter per field, nested records
flattened to dotted names (``mppi.samples``, ``actuation.esc.pulses.neutral_us``), with the type
taken from the annotation, a description, and the ranges given. ``read_record`` builds the record
back from the parameters, so the dataclass's own checks apply. A bad value therefore fails at start-up
with a message that names the parameter (``ParameterError``); at run time the node's on-set callback
(``RecordParameters.validate``) refuses a change the record would refuse.

ROS parameters have no null, so an optional field is declared with a sentinel: ``-1`` for an optional
integer and ``0.0`` for an optional positive float both mean "None" (the description says so). A field
whose record declares an ``off`` value (``bounded(..., off=inf)``: the check turned off) says so too. A
ROS range is one interval, so where the sentinel or the ``off`` value lies outside the field's bounds the
ROS range is widened to hold it, or left out for an infinite one; the record's own check on read (at
start-up and in the on-set callback) then refuses what lies between.
A parameter in the parameters file that no node declares is an error too: a typo must not pass
silently; the error names the closest declared parameter ("did you mean").

A float parameter also takes an integer (``v_ref: 4``, ``origin: [0, 2]``): YAML and the command line
type ``4`` as an integer, and ROS would refuse it for a double. The integer override is converted to a
double before the parameter is declared, and a run-time set (``ros2 param set ... cost.v_ref 4``) is
converted by a pre-set callback; only exactly representable integers (``|n| <= 2**53``) are converted,
and never a bool. Integer parameters stay integers: ``4.0`` for ``mppi.samples`` is refused.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from typing import TYPE_CHECKING, Generic, Iterable, Mapping, Sequence, TypeVar, cast

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from optcar_core.config import Bounds, Dataclass, field_bounds
from optcar_core.defaults import SIZE_LIMITS

if TYPE_CHECKING:
    # A ROS parameter's value as rclpy holds it: None (not set), a bool, int, float or str, or an array.
    from rclpy.parameter import AllowableParameterValue as RosValue

    # A record's fields by name, a nested record's as a mapping of its own (what ``record_from_mapping`` takes).
    RecordValues = dict[str, "RosValue | RecordValues"]

__all__ = ["ParameterError", "SIZE_LIMITS", "SHARED", "RecordParameters", "declare_record", "read_record",
           "declare_values", "check_unknown", "did_you_mean", "as_double"]

_NONE_INT = -1
_NONE_FLOAT = 0.0

# Parameters that a parameters file may give every node (``/**``): checked only by the nodes that declare
# parameters under the prefix. The actuation maps, and the frames (odom_ingest, mppi_controller and
# mock_vehicle declare frame_id; odom_ingest and mock_vehicle child_frame_id).
SHARED = ("actuation.", "frame_id", "child_frame_id")
_EXACT_INT = 2**53  # integers a double holds exactly

R = TypeVar("R", bound=Dataclass)  # the record class of a node's parameters
# A field's value as a record or ``declare_values`` gives it: of the ``_Field.kind`` (a number sequence for
# "floats"), or None for an optional field.
FieldValue = bool | int | float | str | tuple[float, ...] | list[float] | None


class ParameterError(ValueError):
    """A parameter that is missing, of the wrong type, out of range or refused by its record."""


class _Field(typing.NamedTuple):
    name: str       # dotted parameter name
    kind: str       # "bool", "int", "float", "str", "floats"
    optional: bool
    default: FieldValue


def _kind(hint: object) -> tuple[str, bool, type[Dataclass] | None]:
    """(kind, optional, nested record type or None) of a field annotation."""
    optional = False
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional = len(args) < len(typing.get_args(hint))
        hint = args[0] if len(args) == 1 else hint
        origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return "record", optional, cast("type[Dataclass]", hint)  # an annotation: the record's class
    if hint is bool:
        return "bool", optional, None
    if hint is int:
        return "int", optional, None
    if hint is float:
        return "float", optional, None
    if hint is str or hint is typing.Any:
        return "str", optional, None
    if origin in (tuple, list):
        return "floats", optional, None
    raise TypeError(f"no ROS parameter type for annotation {hint!r}")


def _fields(cls: type[Dataclass], prefix: str, default: Dataclass) -> list[_Field]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        kind, optional, nested = _kind(hints[f.name])
        name = f"{prefix}{f.name}"
        value = getattr(default, f.name)
        if nested is not None:  # kind "record"
            out.extend(_fields(nested, f"{name}.", value))
        else:
            out.append(_Field(name, kind, optional, value))
    return out


_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "int": ParameterType.PARAMETER_INTEGER,
          "float": ParameterType.PARAMETER_DOUBLE, "str": ParameterType.PARAMETER_STRING,
          "floats": ParameterType.PARAMETER_DOUBLE_ARRAY}


def _ros_value(field: _Field) -> RosValue:
    value = field.default
    if value is None:
        return _NONE_INT if field.kind == "int" else _NONE_FLOAT if field.kind == "float" else ""
    # The casts: the field's kind says which member of ``FieldValue`` its value is.
    if field.kind == "floats":
        return [float(v) for v in cast("Sequence[float]", value)]
    if field.kind == "float":
        return float(cast(float, value))
    if field.kind == "str":
        return str(value)
    return value


def _record_value(field: _Field, value: RosValue) -> RosValue:
    if field.optional and ((field.kind == "int" and value == _NONE_INT)
                           or (field.kind == "float" and value == _NONE_FLOAT)
                           or (field.kind == "str" and value == "")):
        return None
    if field.kind == "floats":
        return tuple(float(v) for v in cast("Sequence[float]", value))  # the parameter's type: a double array
    return value


def _ros_range(field: _Field, bounds: Bounds) -> tuple[float, float] | None:
    """The ROS range of a field that its record bounds: ``[low, high]`` widened to the values the record
    takes beside it (its ``off`` value, an optional field's "none" sentinel), since a ROS range is one
    interval; ``None`` (no ROS range) where one of them is infinite, which no ROS range can hold. Either
    way the record checks the exact rule when the node reads the parameters (start-up, on-set)."""
    special = [v for v in (bounds.off, _ros_value(field._replace(default=None)) if field.optional else None)
               if isinstance(v, (int, float))]
    if not all(math.isfinite(v) for v in special):
        return None
    return min((bounds.low, *special)), max((bounds.high, *special))


def _descriptor(field: _Field, description: str, narrowed: tuple[float, float] | None, bounds: Bounds | None,
                read_only: bool) -> ParameterDescriptor:
    """``narrowed``: the node's own range (it replaces the record's ``bounds``)."""
    text = description
    if field.optional:
        text += {"int": " (-1: none / the default)", "float": " (0.0: none / the default)"}.get(field.kind, "")
    if narrowed is None and bounds is not None and bounds.off is not None:
        text += f" ({bounds.off:g}: off)"
    d = ParameterDescriptor(name=field.name, type=_TYPES[field.kind], description=text, read_only=read_only)
    if narrowed is not None:
        span: tuple[float, float] | None = narrowed
        constraints = f"range [{narrowed[0]}, {narrowed[1]}]"
    elif bounds is not None:
        span = _ros_range(field, bounds)
        constraints = f"range [{bounds.low}, {bounds.high}]"
        if bounds.off is not None:
            inside = bounds.low <= bounds.off <= bounds.high
            constraints += f" ({bounds.off}: off)" if inside else f" or {bounds.off} (off)"
    else:
        return d
    if span is not None:
        lo, hi = span
        if field.kind == "int":
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif field.kind == "float":
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    d.additional_constraints = constraints + (" or the 'none' sentinel" if field.optional else "")
    return d


def _nest(flat: Mapping[str, RosValue]) -> RecordValues:
    out: RecordValues = {}
    for key, value in flat.items():
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = cast("RecordValues", node.setdefault(part, {}))  # an inner part names a nested record
        node[parts[-1]] = value
    return out


def as_double(parameter: Parameter) -> Parameter:
    """``parameter`` as a double (array) when it is an integer (array) that a double holds exactly;
    otherwise unchanged (the type check then refuses what is wrong)."""
    t = parameter.type_
    if t == Parameter.Type.INTEGER and abs(parameter.value) <= _EXACT_INT:
        return Parameter(parameter.name, Parameter.Type.DOUBLE, float(parameter.value))
    if t == Parameter.Type.INTEGER_ARRAY and all(abs(v) <= _EXACT_INT for v in parameter.value):
        return Parameter(parameter.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in parameter.value])
    return parameter


def _accept_integers(node: Node, name: str, descriptor: ParameterDescriptor) -> None:
    """Let the float parameter ``name`` take an integer: convert its override now, and install (once per
    node) the pre-set callback that converts run-time sets."""
    if descriptor.type not in (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_DOUBLE_ARRAY):
        return
    overrides = getattr(node, "_parameter_overrides", None)
    if overrides is not None and name in overrides:
        overrides[name] = as_double(overrides[name])
    floats = getattr(node, "_optcar_float_parameters", None)
    if floats is None:
        floats = set()
        setattr(node, "_optcar_float_parameters", floats)  # the node's own record, read back by getattr above
        node.add_pre_set_parameters_callback(
            lambda params: [as_double(p) if p.name in floats else p for p in params])
    floats.add(name)


def _declare(node: Node, name: str, value: RosValue, descriptor: ParameterDescriptor) -> None:
    _accept_integers(node, name, descriptor)
    try:
        node.declare_parameter(name, value, descriptor)
    except (InvalidParameterValueException, InvalidParameterTypeException, ParameterException) as exc:
        override = getattr(node, "_parameter_overrides", {}).get(name)
        given = "" if override is None else f" (given {override.value!r})"
        raise ParameterError(f"node '{node.get_name()}': parameter '{name}'{given} is invalid: "
                             f"{descriptor.description}; {descriptor.additional_constraints or 'see the type'}"
                             f" [{type(exc).__name__}: {exc}]") from exc


class RecordParameters(Generic[R]):
    """One record's parameters on a node: ``declare_record`` returns this."""

    def __init__(self, node: Node, cls: type[R], prefix: str, fields: list[_Field], live: frozenset[str]):
        self.node, self.cls, self.prefix, self.fields, self.live = node, cls, prefix, fields, live
        self._by_name = {f.name: f for f in fields}

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def values(self, overrides: Mapping[str, RosValue] | None = None) -> RecordValues:
        """The record's fields as a nested mapping (``overrides``: parameter name -> new ROS value)."""
        flat: dict[str, RosValue] = {}
        for f in self.fields:
            value = (overrides or {}).get(f.name, None)
            if value is None:
                value = self.node.get_parameter(f.name).value
            flat[f.name[len(self.prefix):]] = _record_value(f, value)
        return _nest(flat)

    def read(self, overrides: Mapping[str, RosValue] | None = None) -> R:
        from optcar_core.config import record_from_mapping

        try:
            return record_from_mapping(self.cls, self.values(overrides),
                                       source=f"node '{self.node.get_name()}' parameters")
        except (ValueError, TypeError) as exc:
            raise ParameterError(f"node '{self.node.get_name()}': {exc}") from exc

    def validate(self, params: Iterable[Parameter]) -> SetParametersResult:
        """On-set check: refuse changes to non-live fields and values the record refuses."""
        changes = {p.name: p.value for p in params if p.name in self._by_name}
        if not changes:
            return SetParametersResult(successful=True)
        frozen = sorted(set(changes) - self.live)
        if frozen:
            return SetParametersResult(successful=False,
                                       reason=f"{', '.join(frozen)}: read-only at run time, restart the node")
        try:
            self.read(changes)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)


def declare_record(node: Node, cls: type[R], *, prefix: str = "", default: R | None = None,
                   descriptions: Mapping[str, str] | None = None,
                   ranges: Mapping[str, tuple[float, float]] | None = None,
                   live: Iterable[str] = ()) -> RecordParameters[R]:
    """Declare a parameter per field of the dataclass ``cls`` (defaults from ``default`` or ``cls()``).

    ``descriptions`` and ``ranges`` are keyed by the full parameter name; a field's range is the one its
    record declares (``optcar_core.config.bounded``, with its ``off`` value: ``_ros_range``) unless
    ``ranges`` narrows it for the node. ``live``
    names the parameters that may change at run time (the others are read-only). Raises ``ParameterError``.
    """
    default = cls() if default is None else default
    fields = _fields(cls, prefix, default)
    bounds = field_bounds(cls, prefix)
    descriptions, ranges, live = descriptions or {}, ranges or {}, frozenset(live)
    for f in fields:
        text = descriptions.get(f.name, f"{cls.__name__}.{f.name[len(prefix):]}")
        _declare(node, f.name, _ros_value(f),
                 _descriptor(f, text, ranges.get(f.name), bounds.get(f.name), f.name not in live))
    return RecordParameters(node, cls, prefix, fields, live)


def read_record(params: RecordParameters[R], overrides: Mapping[str, RosValue] | None = None) -> R:
    """The record built from the node's current parameters (``overrides``: parameter name -> new ROS
    value, as in an on-set callback). The record's own checks apply; raises ``ParameterError``."""
    return params.read(overrides)


def declare_values(node: Node, values: Mapping[str, tuple[FieldValue, str]], *,
                   ranges: Mapping[str, tuple[float, float]] | None = None, live: Iterable[str] = ()) -> None:
    """Declare plain parameters ``name -> (default, description)`` (the type from the default)."""
    ranges, live = ranges or {}, frozenset(live)
    for name, (value, text) in values.items():
        kind = ("bool" if isinstance(value, bool) else "int" if isinstance(value, int) else
                "float" if isinstance(value, float) else "floats" if isinstance(value, (list, tuple)) else "str")
        field = _Field(name, kind, False, value)
        _declare(node, name, _ros_value(field), _descriptor(field, text, ranges.get(name), None, name not in live))


def check_unknown(node: Node, *, shared: tuple[str, ...] = SHARED) -> None:
    """Refuse parameters given to the node (parameters file, command line) that it does not declare,
    each with the closest declared name ("did you mean"), not the list of every name.

    Parameters under a ``shared`` prefix (given to every node with ``/**`` in a parameters file) are
    only checked by the nodes that declare parameters under that prefix.
    """
    overrides = getattr(node, "_parameter_overrides", {})
    declared = list(node._parameters)
    unknown = sorted(n for n in overrides if not node.has_parameter(n)
                     and not any(n.startswith(p) and not any(d.startswith(p) for d in declared) for p in shared))
    if unknown:
        raise ParameterError(f"node '{node.get_name()}': unknown parameter(s) {', '.join(unknown)} ("
                             + "; ".join(f"'{n}'{did_you_mean(n, declared)}" for n in unknown) + ")")


def did_you_mean(name: str, names: Iterable[str]) -> str:
    """``": did you mean 'x'?"`` for the closest of ``names``, else a pointer to where the parameters are
    listed. First a right leaf in the wrong record (``mppi.v_ref``: 'cost.v_ref'), then the whole name
    (difflib: ``cost.vref``), then the leaf alone (``lamda``: 'mppi.lambda_')."""
    names = list(names)
    leaf = name.rsplit(".", 1)[-1]
    leaves: dict[str, str] = {}
    for n in names:
        leaves.setdefault(n.rsplit(".", 1)[-1], n)
    close = [leaves[leaf]] if leaf in leaves and leaves[leaf] != name else []
    if not close:
        close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    if not close:
        close = [leaves[m] for m in difflib.get_close_matches(leaf, list(leaves), n=1, cutoff=0.75)]
    if close:
        return f": did you mean '{close[0]}'?"
    return ": no declared parameter is close (the node's parameters and their descriptions: optcar_ros/config/*.yaml)"
