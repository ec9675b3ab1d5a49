"""Pure pursuit: steer towards the point one look-ahead distance ahead on the path.

The look-ahead point lies ``max(L_min, t_la * v)`` of arc length beyond the vehicle's projection
on the path. With wheelbase ``L``, ``l`` the distance to that point and ``alpha`` its bearing in the
body frame, the bicycle-model steering angle whose circle passes through it is
``delta = atan(2 L sin(alpha) / l)`` (Coulter 1992). It is batched
(numpy or torch) and used as a baseline driver in the hardware-free world and for data collection.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from ..backend import Array, namespace
from ..reference import ReferencePath

__all__ = ["PurePursuitConfig", "PurePursuitCommand", "pure_pursuit"]


@dataclass(frozen=True)
class PurePursuitConfig:
    wheelbase: float = 0.54
    lookahead_min: float = 1.5
    lookahead_time: float = 0.35
    steer_max: float = 0.41
    search_window: float = 4.0

    def __post_init__(self) -> None:
        for name in ("wheelbase", "lookahead_min", "steer_max", "search_window"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"PurePursuitConfig.{name} must be positive, got {getattr(self, name)!r}")
        if self.lookahead_time < 0.0:
            raise ValueError(f"PurePursuitConfig.lookahead_time must be >= 0, got {self.lookahead_time!r}")


class PurePursuitCommand(NamedTuple):
    steer: Array
    s: Array  # arc length of the vehicle's projection on the path (the next call's hint)
    cross_track: Array  # distance from the vehicle to the path


def pure_pursuit(xy: Array, yaw: Array, speed: Array, path: ReferencePath, *, s_hint: Array,
                 config: PurePursuitConfig = PurePursuitConfig()) -> PurePursuitCommand:
    """Steering for vehicles at ``xy (..., 2)`` with ``yaw`` and ``speed (...)`` following ``path``.

    ``s_hint`` is the previous projection's arc length; the search stays within
    ``config.search_window`` of it, which keeps the vehicle on its branch where a figure-8 crosses.
    """
    xp = namespace(xy)
    near = path.closest(xy, hint_s=s_hint, window=config.search_window)
    lookahead = xp.clip(config.lookahead_time * xp.abs(speed), config.lookahead_min, None) + xp.zeros_like(near.s)
    target = path.at_arclength(near.s + lookahead).point
    dx, dy = target[..., 0] - xy[..., 0], target[..., 1] - xy[..., 1]
    alpha = xp.atan2(dy, dx) - yaw
    steer = xp.atan2(2.0 * config.wheelbase * xp.sin(alpha), xp.sqrt(dx * dx + dy * dy))
    return PurePursuitCommand(xp.clip(steer, -config.steer_max, config.steer_max), near.s, near.distance)
