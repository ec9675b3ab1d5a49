"""Engaged or not: the output stage's arming state machine, and the mux between teleop and autonomy.

The car starts **disengaged**: the output stage writes neutral pulses whatever it is commanded. It
becomes engaged only by an explicit request (pwm_output's ``~/engage`` service), and only while

- the **deadman** is held: a button on ``/joy`` (``deadman: joy``) or a heartbeat topic (``deadman:
  heartbeat``), each fed through ``deadman(held)``; a deadman that is released, or whose messages stop
  for ``deadman_timeout`` seconds of the steady clock, counts as lost (``deadman: none`` needs none);
- the **odometry is fresh** (the output stage's watchdog on ``/optcar/state``);
- the **controller reports no error** (its diagnostics level is not ERROR).

When any of them fails while engaged, ``update`` disengages at once, with the reason, and it **stays
disengaged** until a new request engages it again: a deadman held again, or odometry that comes
back, never re-engages by itself. A restart is a new ``EngageGate``, which starts disengaged: nothing
persists across processes, so a process restarted by its supervisor comes up disengaged too.

``auto: true`` is for the simulation only (the output stage refuses it on a hardware backend): the
gate engages by itself whenever every condition holds, so a lockstep closed loop drives with no
operator. It still disengages on each loss, and engages again once the conditions hold again.

``CommandMux`` chooses whose command drives: teleop wins while its commands are fresh (the teleop
node publishes only while its own deadman is held), autonomy otherwise. A source that does not win
is refused, so its commands never reach the pulse maps.

All times are seconds of a steady clock (``time.monotonic`` by default), never ROS time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..config import bounded, check_bounds
from .watchdog import Watchdog

__all__ = ["DEADMAN_SOURCES", "MUX_SOURCES", "EngageConfig", "EngageConditions", "EngageState", "EngageResult",
           "EngageGate", "CommandMux"]

DEADMAN_SOURCES = ("joy", "heartbeat", "none")
MUX_SOURCES = ("teleop", "autonomy")  # in priority order


def _seconds(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0


@dataclass(frozen=True)
class EngageConfig:
    """How the gate engages: the deadman's source and timeout, and the simulation's ``auto``."""

    deadman: str = "joy"            # joy | heartbeat | none
    deadman_timeout: float = bounded(0.2, 0.005, 10.0)  # s of the steady clock without a deadman message: lost
    auto: bool = False              # simulation only: engaged whenever every condition holds

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.deadman not in DEADMAN_SOURCES:
            raise ValueError(f"EngageConfig.deadman must be one of {', '.join(DEADMAN_SOURCES)}, "
                             f"got {self.deadman!r}")
        if not isinstance(self.auto, bool):
            raise ValueError(f"EngageConfig.auto must be true or false, got {self.auto!r}")


@dataclass(frozen=True)
class EngageConditions:
    """What the output stage sees at one instant, besides the deadman."""

    state_fresh: bool         # /optcar/state within the watchdog timeout
    controller_error: bool    # the controller's last diagnostics level is ERROR


@dataclass(frozen=True)
class EngageState:
    """The gate's state: published latched and on /diagnostics."""

    engaged: bool
    reason: str               # why it is in this state ("not engaged yet", "deadman lost", ...)
    since: float              # steady-clock time of the last change
    engagements: int
    disengagements: int


@dataclass(frozen=True)
class EngageResult:
    """The answer to a request (the ``SetBool`` service's ``success`` and ``message``)."""

    success: bool
    message: str


class EngageGate:
    """The state machine (module docstring). Call ``deadman`` on every deadman message and ``update``
    on every tick; ``request`` is the service."""

    def __init__(self, config: EngageConfig = EngageConfig(), *, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self._clock = clock
        self._dog = Watchdog(config.deadman_timeout, channels=("deadman",), clock=clock)
        self._held = False
        self._state = EngageState(False, "not engaged since start-up", clock(), 0, 0)

    @property
    def state(self) -> EngageState:
        return self._state

    @property
    def engaged(self) -> bool:
        return self._state.engaged

    def deadman(self, held: bool) -> None:
        """A deadman message: the button (or heartbeat) is held or not, as of now."""
        self._held = bool(held)
        self._dog.feed("deadman")

    def deadman_ok(self) -> bool:
        """Held, and its last message within ``deadman_timeout`` (always, with ``deadman: none``)."""
        return self.config.deadman == "none" or (self._held and self._dog.ok)

    def blocking(self, conditions: EngageConditions) -> str:
        """Why the gate may not be engaged now ("" when nothing blocks it)."""
        why = []
        if not self.deadman_ok():
            if self.config.deadman != "none" and self._held and not self._dog.ok:
                age = self._dog.age("deadman")
                why.append(f"deadman ({self.config.deadman}) silent for {age:.3g} s "
                           f"(deadman_timeout {self.config.deadman_timeout} s)")
            elif self._dog.age("deadman") == math.inf:
                why.append(f"no deadman ({self.config.deadman}) message yet")
            else:
                why.append(f"deadman ({self.config.deadman}) not held")
        if not conditions.state_fresh:
            why.append("odometry (/optcar/state) stale")
        if conditions.controller_error:
            why.append("the controller reports ERROR")
        return "; ".join(why)

    def _set(self, engaged: bool, reason: str) -> None:
        s = self._state
        self._state = EngageState(engaged, reason, self._clock(), s.engagements + int(engaged and not s.engaged),
                                  s.disengagements + int(s.engaged and not engaged))

    def request(self, engage: bool, conditions: EngageConditions) -> EngageResult:
        """Engage (refused, with the reason, while something blocks it) or disengage (always granted)."""
        if not engage:
            was = self._state.engaged
            self._set(False, "disengaged on request")
            return EngageResult(True, "disengaged" if was else "already disengaged")
        blocked = self.blocking(conditions)
        if blocked:
            return EngageResult(False, f"not engaged: {blocked}")
        if self._state.engaged:
            return EngageResult(True, "already engaged")
        self._set(True, "engaged on request")
        return EngageResult(True, "engaged")

    def update(self, conditions: EngageConditions) -> EngageState:
        """Disengage on any loss (and, with ``auto``, engage when nothing blocks); the state after it."""
        blocked = self.blocking(conditions)
        if self._state.engaged and blocked:
            self._set(False, f"disengaged: {blocked}")
        elif self.config.auto and not self._state.engaged and not blocked:
            self._set(True, "engaged automatically (auto: simulation)")
        return self._state


class CommandMux:
    """Teleop over autonomy: ``offer(source)`` on every command says whether it drives.

    Teleop drives while its last command is at most ``timeout`` s old; autonomy drives otherwise. So
    once the teleop node stops publishing (its deadman released), autonomy takes over after
    ``timeout``.
    """

    def __init__(self, timeout: float = 0.1, *, clock: Callable[[], float] = time.monotonic):
        if not _seconds(timeout):
            raise ValueError(f"CommandMux timeout must be a positive number of seconds, got {timeout!r}")
        self._dog = Watchdog(timeout, channels=("teleop",), clock=clock)
        self.switches = 0
        self._last = "autonomy"

    @property
    def timeout(self) -> float:
        return self._dog.timeout

    @property
    def active(self) -> str:
        """The source that drives now."""
        return "teleop" if self._dog.ok else "autonomy"

    def offer(self, source: str) -> bool:
        """A command from ``source`` has come: True when it is the one to drive."""
        if source not in MUX_SOURCES:
            raise ValueError(f"CommandMux source must be one of {', '.join(MUX_SOURCES)}, got {source!r}")
        if source == "teleop":
            self._dog.feed("teleop")
        active = self.active
        if active != self._last:
            self.switches += 1
            self._last = active
        return source == active
