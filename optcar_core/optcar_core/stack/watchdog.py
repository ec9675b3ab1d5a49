"""A steady-clock watchdog over named input channels.

The pwm_output node feeds ``"command"`` on every ``/optcar/cmd`` and ``"state"`` on every
``/optcar/state``; when either is not fed for ``timeout`` seconds, it drives the throttle to neutral.
The clock is a steady one (``time.monotonic`` by default), never ROS time: a paused ``/clock`` or
a bag replay must not keep a stale command alive.

A channel fed at time ``t_fed`` is fresh while ``now - t_fed <= timeout``; a channel never fed (or
not fed since ``reset()``) is stale.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable

__all__ = ["Watchdog"]


class Watchdog:
    def __init__(self, timeout: float = 0.1, *, channels: Iterable[str] = ("command", "state"),
                 clock: Callable[[], float] = time.monotonic):
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not (math.isfinite(timeout)
                                                                                       and timeout > 0.0):
            raise ValueError(f"Watchdog timeout must be a finite number of seconds > 0, got {timeout!r}")
        names = tuple(channels)
        if isinstance(channels, str) or not names or not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"Watchdog channels must be a non-empty sequence of names, got {channels!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"Watchdog channels must be distinct, got {names!r}")
        self._timeout = float(timeout)
        self._channels = names
        self._clock = clock
        self._fed: dict[str, float | None] = dict.fromkeys(names)

    @property
    def timeout(self) -> float:
        return self._timeout

    @property
    def channels(self) -> tuple[str, ...]:
        return self._channels

    def _check(self, channel: str) -> None:
        if channel not in self._fed:
            raise KeyError(f"unknown watchdog channel {channel!r}; channels: {', '.join(self._channels)}")

    def feed(self, channel: str) -> None:
        """Mark ``channel`` fresh as of now."""
        self._check(channel)
        self._fed[channel] = self._clock()

    def age(self, channel: str) -> float:
        """Seconds since ``channel`` was last fed (``inf`` if never)."""
        self._check(channel)
        fed = self._fed[channel]
        return math.inf if fed is None else self._clock() - fed

    def stale(self) -> tuple[str, ...]:
        """The channels not fed within ``timeout``, in construction order."""
        now = self._clock()
        return tuple(name for name, fed in self._fed.items() if fed is None or now - fed > self._timeout)

    @property
    def ok(self) -> bool:
        """Every channel is fresh."""
        return not self.stale()

    def reset(self) -> None:
        """Forget every feed: all channels are stale until fed again."""
        self._fed = dict.fromkeys(self._channels)

    def __repr__(self) -> str:
        return f"Watchdog(timeout={self._timeout}, channels={self._channels!r}, stale={self.stale()!r})"
