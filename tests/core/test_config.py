"""optcar_core.config: field bounds declared once (bounded, field_bounds, check_bounds)."""

import dataclasses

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
class Outer:
    inner: Inner = dataclasses.field(default_factory=Inner)
    limit: float | None = bounded(None, 0.0, 10.0)   # optional: None passes
    plain: float = 7.0

    def __post_init__(self) -> None:
        check_bounds(self)


def test_field_bounds_name_nested_fields_by_their_dotted_path():
    assert field_bounds(Outer) == {"inner.gain": Bounds(0.0, 2.0), "inner.count": Bounds(1, 5),
                                   "limit": Bounds(0.0, 10.0)}
    assert field_bounds(Inner, "a.") == {"a.gain": (0.0, 2.0), "a.count": (1, 5)}


@pytest.mark.parametrize("kwargs, message", [
    ({"gain": 2.5}, "Inner.gain must be a number in [0, 2], got 2.5"),
    ({"gain": -0.0001}, "Inner.gain must be a number in [0, 2], got -0.0001"),
    ({"gain": float("inf")}, "Inner.gain must be a number in [0, 2], got inf"),
    ({"count": 0}, "Inner.count must be a number in [1, 5], got 0"),
    ({"count": True}, "Inner.count must be a number in [1, 5], got True"),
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
