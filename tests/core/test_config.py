"""optcar_core.config: field bounds declared once (bounded, field_bounds, check_bounds)."""

import dataclasses
import math

import pytest

from optcar_core.config import Bounds, ConfigError, bounded, check_bounds, field_bounds, record_from_mapping


@dataclasses.dataclass(frozen=True)
class Inner:
    gain: float = bounded(1.0, 0.0, 2.0)
    count: int = bounded(3, 1, 5)
    label: str = "x"

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclasses.dataclass(frozen=True)
class Switch:
    jump: float = bounded(0.5, 0.001, 1000.0, off=math.inf)  # inf, outside the range, turns the check off
    rate: float = bounded(20.0, 0.0, 100.0, off=0.0)         # 0, an end of the range, turns it off

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = dataclasses.field(default_factory=Inner)
    limit: float | None = bounded(None, 0.0, 10.0)   # optional: None passes
    plain: float = 7.0

    def __post_init__(self) -> None:
        check_bounds(self)


def test_field_bounds_name_nested_fields_by_their_dotted_path():
    assert field_bounds(Outer) == {"inner.gain": Bounds(0.0, 2.0), "inner.count": Bounds(1, 5),
                                   "limit": Bounds(0.0, 10.0)}
    assert field_bounds(Inner, "a.") == {"a.gain": Bounds(0.0, 2.0), "a.count": Bounds(1, 5)}
    assert field_bounds(Switch) == {"jump": Bounds(0.001, 1000.0, math.inf), "rate": Bounds(0.0, 100.0, 0.0)}


@pytest.mark.parametrize("kwargs, message", [
    ({"gain": 2.5}, "Inner.gain must be a number in [0, 2], got 2.5"),
    ({"gain": -0.0001}, "Inner.gain must be a number in [0, 2], got -0.0001"),
    ({"gain": float("inf")}, "Inner.gain must be a number in [0, 2], got inf"),
    ({"count": 0}, "Inner.count must be an integer in [1, 5], got 0"),
    ({"count": True}, "Inner.count must be an integer in [1, 5], got True"),
    ({"count": 2.0}, "Inner.count must be an integer in [1, 5], got 2.0"),  # an int field takes no float
    ({"gain": "1"}, "Inner.gain must be a number in [0, 2], got '1'"),
])
def test_a_value_outside_its_bounds_is_refused_naming_the_field(kwargs, message):
    with pytest.raises(ValueError) as info:
        Inner(**kwargs)
    assert str(info.value) == message


def test_the_ends_are_allowed_and_none_is_unset():
    assert Inner(gain=0.0, count=5).gain == 0.0 and Inner(gain=2.0, count=1).count == 1
    assert Outer().limit is None and Outer(limit=10.0).limit == 10.0
    with pytest.raises(ValueError, match=r"Outer.limit must be a number in \[0, 10\], got 11.0"):
        Outer(limit=11.0)


def test_a_file_out_of_bounds_names_the_source_and_the_field():
    want = r"^car.yaml: field 'inner': Inner.gain must be a number in \[0, 2\], got 9.0$"
    with pytest.raises(ConfigError, match=want):
        record_from_mapping(Outer, {"inner": {"gain": 9.0}}, source="car.yaml")


def test_bounds_must_be_ordered():
    with pytest.raises(ValueError, match="low 2.0 must not exceed high 1.0"):
        bounded(1.5, 2.0, 1.0)


def test_the_off_value_is_taken_besides_the_range_and_nothing_else_outside_it():
    assert Switch(jump=math.inf).jump == math.inf and Switch(jump=0.001).jump == 0.001
    assert Switch(rate=0.0).rate == 0.0
    for value, shown in [(-math.inf, "-inf"), (0.0, "0.0"), (1000.5, "1000.5"), (math.nan, "nan")]:
        with pytest.raises(ValueError) as info:
            Switch(jump=value)
        assert str(info.value) == f"Switch.jump must be a number in [0.001, 1000] or inf (off), got {shown}"
    with pytest.raises(ValueError, match=r"^Switch.rate must be a number in \[0, 100\] \(0: off\), got -1.0$"):
        Switch(rate=-1.0)


def test_an_off_value_inside_the_range_is_refused():
    with pytest.raises(ValueError, match="off 0.5 must be an end of"):
        bounded(1.0, 0.0, 2.0, off=0.5)
    with pytest.raises(ValueError, match="off nan"):
        bounded(1.0, 0.0, 2.0, off=math.nan)
