"""Is the output stage there? The controller's view of pwm_output's heartbeat.

``pwm_output`` publishes ``/optcar/output`` every ``heartbeat_period`` of its steady clock. The
controller feeds ``OutputMonitor.beat`` on each message and reads ``status``:

- ``waiting`` (no heartbeat yet, e.g. during start-up): WARN, and the controller still plans;
- ``alive`` (a heartbeat within ``timeout``): OK;
- ``gone`` (heartbeats came and then stopped for ``timeout``: the output process died or hangs): ERROR,
  and the controller commands neutral until the heartbeat is back.

The neutral pulses themselves are the failsafe's job (``stack.failsafe``); this is what makes the
loss visible on ``/diagnostics`` and to the health check. DDS itself would notice a killed process only
after its participant lease (20 s by default in Fast DDS), so graph introspection is no substitute.
The clock is a steady one, never ROS time.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from typing import NamedTuple

from .watchdog import Watchdog

__all__ = ["OutputState", "OutputStatus", "OutputMonitor"]


class OutputState(enum.Enum):
    WAITING = "waiting"
    ALIVE = "alive"
    GONE = "gone"


class OutputStatus(NamedTuple):
    state: OutputState
    level: str       # a diagnostics level: "OK", "WARN" or "ERROR"
    message: str
    age: float       # seconds since the last heartbeat (inf if none)


class OutputMonitor:
    def __init__(self, timeout: float, *, topic: str = "/optcar/output", clock: Callable[[], float] = time.monotonic):
        self._dog = Watchdog(timeout, channels=("output",), clock=clock)
        self.topic = topic
        self.seen = False
        self.losses = 0
        self._state = OutputState.WAITING

    @property
    def timeout(self) -> float:
        return self._dog.timeout

    def beat(self) -> None:
        """One heartbeat of the output stage, as of now."""
        self._dog.feed("output")
        self.seen = True

    def status(self) -> OutputStatus:
        """The state now; a change from alive to gone counts in ``losses``."""
        age = self._dog.age("output")
        if not self.seen:
            state = OutputState.WAITING
        else:
            state = OutputState.ALIVE if age <= self._dog.timeout else OutputState.GONE
        if state is OutputState.GONE and self._state is not OutputState.GONE:
            self.losses += 1
        self._state = state
        if state is OutputState.ALIVE:
            return OutputStatus(state, "OK", "output stage alive", age)
        if state is OutputState.WAITING:
            return OutputStatus(state, "WARN", f"no output stage yet (no heartbeat on {self.topic})", math.inf)
        return OutputStatus(state, "ERROR", f"output stage gone: no heartbeat on {self.topic} for {age:.2f} s "
                                            f"(timeout {self._dog.timeout} s): neutral", age)
