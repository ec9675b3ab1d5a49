"""Odometry rate and latency: the checks that diagnostic_updater's frequency and time-stamp tasks make.

The controller's staleness check makes the car safe when odometry stops; these checks tell the
team *why* it drives badly before that: a localiser that slows down (the ingest then interpolates
over longer gaps) or one that delivers late (the history lags the car). ``record`` is called with
every accepted sample, ``status`` whenever diagnostics go out. Both take the node clock (simulated
time in lockstep simulation, where the wall clock would see a slow simulation as a slow localiser).

- **Rate**: accepted samples whose arrival lies in the last ``window`` seconds, divided by
  ``window``. It is judged once ``window`` seconds have passed since the first sample (before, the
  count is partial); below ``min_rate`` it is a WARN. No sample at all in the last ``window`` is an
  ERROR (the localiser stopped).
- **Latency**: ``now - stamp`` at arrival, its largest value over the samples in the window; above
  ``max_latency`` it is a WARN.

``min_rate = 0`` or ``max_latency = 0`` turns that check off.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

from ..config import bounded, check_bounds

__all__ = ["OdomHealthConfig", "OdomHealthStatus", "OdomHealth"]


@dataclass(frozen=True)
class OdomHealthConfig:
    # Hz; the ingest resamples onto the 50 Hz grid, and below 20 Hz interpolates over > 50 ms
    min_rate: float = bounded(20.0, 0.0, 1000.0, off=0.0)
    max_latency: float = bounded(0.1, 0.0, 10.0, off=0.0)  # s from the header stamp to arrival
    window: float = bounded(1.0, 0.05, 60.0)  # s of node clock over which both are measured

    def __post_init__(self) -> None:
        check_bounds(self)


class OdomHealthStatus(NamedTuple):
    level: str                 # "OK", "WARN" or "ERROR" (diagnostics levels)
    problems: tuple[str, ...]  # what is wrong, one phrase each; empty when OK
    rate_hz: float             # NaN until a whole window has passed
    latency_max_s: float       # NaN with no sample in the window


class OdomHealth:
    """The accepted samples of the last window: (arrival, latency)."""

    def __init__(self, config: OdomHealthConfig | None = None) -> None:
        self.config = config or OdomHealthConfig()
        self._samples: deque[tuple[float, float]] = deque()
        self._first: float | None = None

    def record(self, stamp: float, now: float) -> None:
        """One accepted sample stamped ``stamp`` that arrived at ``now`` (both node clock, s)."""
        if self._first is None or now < self._first:  # a clock that went back (a new simulation) starts over
            self._samples.clear()
            self._first = now
        self._samples.append((now, now - stamp))
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self._samples and self._samples[0][0] <= now - self.config.window:
            self._samples.popleft()

    def status(self, now: float) -> OdomHealthStatus:
        """The checks at ``now``; before the first sample there is nothing to judge (OK)."""
        c = self.config
        if self._first is None:
            return OdomHealthStatus("OK", (), math.nan, math.nan)
        self._trim(now)
        latency = max((lat for _, lat in self._samples), default=math.nan)
        full = now - self._first >= c.window
        rate = len(self._samples) / c.window if full else math.nan
        if not self._samples:  # the last one arrived at least a window ago
            return OdomHealthStatus("ERROR", (f"no odometry for over {c.window:g} s",), 0.0, math.nan)
        problems = []
        if c.min_rate and full and rate < c.min_rate:
            problems.append(f"odometry at {rate:.1f} Hz (min_rate {c.min_rate:g})")
        if c.max_latency and latency > c.max_latency:
            problems.append(f"odometry {latency * 1e3:.0f} ms late (max_latency {c.max_latency * 1e3:.0f} ms)")
        return OdomHealthStatus("WARN" if problems else "OK", tuple(problems), rate, latency)
