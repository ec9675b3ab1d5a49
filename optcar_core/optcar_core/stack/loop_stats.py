"""Control-loop timing: percentiles over a sliding window and a running count of deadline misses.

``record`` is O(1): samples go into a preallocated ring of ``window`` floats. ``p50`` and ``p99`` are
``numpy.percentile`` (linear interpolation) over the last ``min(count, window)`` samples; they are NaN
before the first sample. ``deadline_misses`` counts every sample ever recorded that is strictly above
``deadline_ms``, not only those still in the window.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LoopStats"]


class LoopStats:
    """Loop times in milliseconds (what the controller's diagnostics report)."""

    def __init__(self, window: int = 1000, *, deadline_ms: float = 20.0) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"LoopStats window must be an integer >= 1, got {window!r}")
        if not (isinstance(deadline_ms, (int, float)) and math.isfinite(deadline_ms) and deadline_ms > 0.0):
            raise ValueError(f"LoopStats deadline_ms must be a positive number, got {deadline_ms!r}")
        self.window = window
        self.deadline_ms = float(deadline_ms)
        self._ring = np.zeros(window)
        self._count = 0
        self._misses = 0

    def record(self, ms: float) -> None:
        """Add one loop time (ms). A non-finite time counts as a miss."""
        ms = float(ms)
        self._ring[self._count % self.window] = ms
        self._count += 1
        if not ms <= self.deadline_ms:  # NaN included
            self._misses += 1

    def reset(self) -> None:
        self._count = 0
        self._misses = 0

    @property
    def count(self) -> int:
        """Samples recorded since construction (or ``reset``)."""
        return self._count

    @property
    def deadline_misses(self) -> int:
        return self._misses

    def _window(self) -> np.ndarray:
        return self._ring[: min(self._count, self.window)]

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0..100) of the window, NaN when empty."""
        samples = self._window()
        return float(np.percentile(samples, q)) if samples.size else math.nan

    @property
    def p50(self) -> float:
        return self.percentile(50.0)

    @property
    def p99(self) -> float:
        return self.percentile(99.0)

    def as_dict(self) -> dict[str, float | int]:
        """``loop_p50_ms``, ``loop_p99_ms``, ``deadline_misses`` and ``steps`` (the diagnostics keys)."""
        return {"loop_p50_ms": self.p50, "loop_p99_ms": self.p99, "deadline_misses": self._misses,
                "steps": self._count}
