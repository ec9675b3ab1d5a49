r"""Terrain records for the plant: friction, slope, rolling resistance and an optional towed cart.

A terrain is YAML data (``dynamics/terrains/<name>.yaml`` for the shipped presets), never code.
Names used below:

- ``mu``: the tire-road friction coefficient (peak of the magic formula, per unit normal load);
- ``c_rr``: a rolling-resistance coefficient (force per unit normal load), added to the vehicle's own;
- ``beta``: the grade of the uniform slope plane (rad) and ``phi`` the world heading of its uphill
  direction (rad). Positions ``(px, py)`` are coordinates in that plane;
- a patch is a circle ``[cx, cy, radius]`` or an axis-aligned rectangle ``[x_min, y_min, x_max, y_max]``
  with its own ``mu`` (and optionally ``c_rr``) over the base surface. Where patches overlap, the one
  listed last wins. ``surface_at`` evaluates this at any batch of points.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from ..backend import Array, like, namespace
from ..config import load_preset, preset_names, record_to_mapping, save_record

__all__ = [
    "Slope",
    "FrictionPatch",
    "Cart",
    "Terrain",
    "Surface",
    "terrain_presets",
    "load_terrain",
    "save_terrain",
    "surface_at",
]

_TERRAIN_DIR = Path(__file__).with_name("terrains")


def _finite(value: float) -> bool:
    return value == value and abs(value) != float("inf")


@dataclass(frozen=True)
class Slope:
    """A uniform slope plane: ``grade`` beta (rad, 0 = flat) rising towards world heading ``uphill_heading``."""

    grade: float = 0.0
    uphill_heading: float = 0.0

    def __post_init__(self) -> None:
        if not _finite(self.grade) or not 0.0 <= self.grade < 1.0:
            raise ValueError(f"Slope.grade must be in [0, 1) rad, got {self.grade!r}")
        if not _finite(self.uphill_heading):
            raise ValueError(f"Slope.uphill_heading must be finite, got {self.uphill_heading!r}")


@dataclass(frozen=True)
class FrictionPatch:
    """A region with its own friction: exactly one of ``circle`` or ``rect``.

    ``circle = [cx, cy, radius]``, ``rect = [x_min, y_min, x_max, y_max]`` (m, plane coordinates).
    ``rolling_resistance`` replaces the terrain's extra coefficient inside the patch (``None`` keeps it).
    """

    mu: float
    circle: tuple[float, float, float] | None = None
    rect: tuple[float, float, float, float] | None = None
    rolling_resistance: float | None = None

    def __post_init__(self) -> None:
        if not _finite(self.mu) or self.mu <= 0.0:
            raise ValueError(f"FrictionPatch.mu must be positive, got {self.mu!r}")
        if (self.circle is None) == (self.rect is None):
            raise ValueError("FrictionPatch needs exactly one of 'circle' or 'rect'")
        if self.circle is not None and not self.circle[2] > 0.0:
            raise ValueError(f"FrictionPatch.circle radius must be positive, got {self.circle!r}")
        if self.rect is not None and not (self.rect[0] < self.rect[2] and self.rect[1] < self.rect[3]):
            raise ValueError(f"FrictionPatch.rect must be [x_min, y_min, x_max, y_max], got {self.rect!r}")
        if self.rolling_resistance is not None and not self.rolling_resistance >= 0.0:
            raise ValueError(f"FrictionPatch.rolling_resistance must be non-negative, "
                             f"got {self.rolling_resistance!r}")


@dataclass(frozen=True)
class Cart:
    """A towed cart, in the plant's reduced (rigid-hitch) model; see docs/physics.md.

    ``mass`` (kg); ``hitch_distance`` from the vehicle's CoM back to the hitch (m);
    ``tongue_load_fraction`` of the cart's weight carried by the hitch (on the vehicle's tires);
    ``rolling_resistance`` coefficient of the cart's own wheels (on the rest of its weight).
    """

    mass: float
    hitch_distance: float
    tongue_load_fraction: float = 0.1
    rolling_resistance: float = 0.05

    def __post_init__(self) -> None:
        if not _finite(self.mass) or self.mass <= 0.0:
            raise ValueError(f"Cart.mass must be positive, got {self.mass!r}")
        if not _finite(self.hitch_distance) or self.hitch_distance < 0.0:
            raise ValueError(f"Cart.hitch_distance must be non-negative, got {self.hitch_distance!r}")
        if not 0.0 <= self.tongue_load_fraction <= 1.0:
            raise ValueError(f"Cart.tongue_load_fraction must be in [0, 1], got {self.tongue_load_fraction!r}")
        if not _finite(self.rolling_resistance) or self.rolling_resistance < 0.0:
            raise ValueError(f"Cart.rolling_resistance must be non-negative, got {self.rolling_resistance!r}")


@dataclass(frozen=True)
class Terrain:
    """A driving surface for the plant.

    ``mu``: base friction coefficient; ``rolling_resistance``: extra rolling-resistance coefficient over
    the vehicle's own; ``stiffness_scale``: multiplies the tires' slip stiffnesses (soft ground < 1);
    ``slope``, ``patches`` and ``cart`` as in their records.
    """

    name: str
    mu: float
    description: str = ""
    rolling_resistance: float = 0.0
    stiffness_scale: float = 1.0
    slope: Slope = Slope()
    patches: tuple[FrictionPatch, ...] = ()
    cart: Cart | None = None

    def __post_init__(self) -> None:
        if not _finite(self.mu) or self.mu <= 0.0:
            raise ValueError(f"Terrain.mu must be positive, got {self.mu!r}")
        if not _finite(self.rolling_resistance) or self.rolling_resistance < 0.0:
            raise ValueError(f"Terrain.rolling_resistance must be non-negative, got {self.rolling_resistance!r}")
        if not _finite(self.stiffness_scale) or self.stiffness_scale <= 0.0:
            raise ValueError(f"Terrain.stiffness_scale must be positive, got {self.stiffness_scale!r}")
        object.__setattr__(self, "patches", tuple(self.patches))

    @property
    def mu_range(self) -> tuple[float, float]:
        """Smallest and largest friction coefficient anywhere on this terrain."""
        mus = [self.mu, *(p.mu for p in self.patches)]
        return min(mus), max(mus)

    def replace(self, **changes: Any) -> "Terrain":
        return dataclasses.replace(self, **changes)

    def to_mapping(self) -> dict[str, Any]:
        return record_to_mapping(self)


def terrain_presets() -> list[str]:
    """Names of the terrain YAML files shipped with the package."""
    return preset_names(_TERRAIN_DIR)


def load_terrain(name_or_path: str | Path = "road") -> Terrain:
    """A terrain from a shipped preset name (``"road"``...) or a YAML file path.

    Unknown names raise ``ValueError`` listing the presets; bad fields raise ``ValueError`` naming the
    file and the field.
    """
    return load_preset(Terrain, _TERRAIN_DIR, name_or_path, kind="terrain")


def save_terrain(terrain: Terrain, path: str | Path, *, header: str = "") -> None:
    """Write a terrain as YAML with the keys that ``load_terrain`` reads."""
    save_record(terrain, path, header=header)


class Surface(NamedTuple):
    """Friction coefficient and extra rolling-resistance coefficient at a batch of points."""

    mu: Array
    rolling_resistance: Array


def surface_at(terrain: Terrain, px: Array, py: Array) -> Surface:
    """``mu`` and the terrain's extra ``c_rr`` at plane points ``(px, py)`` (arrays of one shape).

    Vectorised over the points; the Python loop runs over the (few) patches only.
    """
    xp = namespace(px, py)
    mu = xp.zeros_like(px) + terrain.mu
    crr = xp.zeros_like(px) + terrain.rolling_resistance
    for patch in terrain.patches:
        if patch.circle is not None:
            cx, cy, radius = patch.circle
            inside = (px - cx) ** 2 + (py - cy) ** 2 <= radius * radius
        else:
            assert patch.rect is not None  # a patch is a circle or a rect
            x0, y0, x1, y1 = patch.rect
            inside = (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
        mu = xp.where(inside, like(patch.mu, mu), mu)
        if patch.rolling_resistance is not None:
            crr = xp.where(inside, like(patch.rolling_resistance, crr), crr)
    return Surface(mu, crr)
