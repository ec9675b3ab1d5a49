"""The state-action history on the grid: a ring buffer, the pairing of states with commands, and the
``/optcar/history`` array layout.

The algorithm behind the ``history_buffer`` node. Names: ``s_t`` is the 13-D grid state at time ``t``
(``state.FIELDS``), ``a_t = (v_cmd, steer)`` the action applied while the car was in ``s_t``, i.e. over
``[t, t + dt)``; ``n`` is the number of history rows (at most ``steps``, ``M = 250`` by default).

Layout of ``/optcar/history`` (``std_msgs/Float32MultiArray``, row-major ``(n + 1) x 15``)::

    layout.dim[0]: label "step;stamp=<sec>.<nanosec, 9 digits>", size n + 1, stride (n + 1) * 15
    layout.dim[1]: label "field",                               size 15,    stride 15
    row k < n:  s_{t-n+k} (13 values), a_{t-n+k} (2 values)      oldest first
    row n:      s_t, then 0, 0                                  the current state, no action yet

with the 15 fields ``FIELDS = px py pz qx qy qz qw vx vy vz wx wy wz v_cmd steer``. The stamp in the
label is the current state's stamp ``t`` (float32 cannot hold absolute time, and the message has no
header); ``step_label`` and ``parse_step_label`` write and read it. ``pack`` and ``unpack`` convert
between a ``HistorySnapshot`` and that array.
"""

from __future__ import annotations

import bisect
import math
import numbers
import re
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..config import bounded, check_bounds
from ..defaults import DT, HISTORY, SIZE_LIMITS
from ..state import FIELDS as STATE_FIELDS, STATE_DIM

__all__ = [
    "FIELDS",
    "ACTION_DIM",
    "HISTORY_STEPS",
    "HistoryConfig",
    "HistoryRing",
    "HistorySnapshot",
    "HistoryAssembler",
    "Unpacked",
    "pack",
    "unpack",
    "step_label",
    "parse_step_label",
]

FIELDS: tuple[str, ...] = STATE_FIELDS + ("v_cmd", "steer")
ACTION_DIM = 2
HISTORY_STEPS = HISTORY  # M: 5 s at dt = 0.02 s (defaults.HISTORY, kept under this name for importers)

# Commands kept for the zero-order hold; older ones (by stamp) are forgotten first.
_MAX_PENDING_COMMANDS = 256


@dataclass(frozen=True)
class HistoryConfig:
    """The grid of a ``HistoryAssembler`` (the ``history_buffer`` node's parameters and their ranges)."""

    steps: int = bounded(HISTORY, 1, SIZE_LIMITS["history"])  # M: history length in grid steps
    dt: float = bounded(DT, 0.001, 1.0)                         # grid period [s]

    def __post_init__(self) -> None:
        check_bounds(self)


def _vector(value: object, size: int, name: str) -> np.ndarray:
    """``value`` as a finite float64 vector of ``size``, else ValueError naming ``name``."""
    x = np.asarray(value, dtype=np.float64)
    if x.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} must be finite, got {x.tolist()}")
    return x


def _stamp(value: float, name: str) -> float:
    stamp = float(value)
    if not math.isfinite(stamp):
        raise ValueError(f"{name} must be finite, got {stamp!r}")
    return stamp


class HistoryRing:
    """A pre-allocated ring of ``steps`` rows ``(stamp, state (13,), action (2,))``; O(1) push that writes
    into the same arrays (no allocation), the oldest row overwritten when full."""

    def __init__(self, steps: int = HISTORY_STEPS) -> None:
        if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 1:
            raise ValueError(f"HistoryRing steps must be a positive integer, got {steps!r}")
        self._steps: int = int(steps)
        self._stamps: np.ndarray = np.zeros(steps)
        self._states: np.ndarray = np.zeros((steps, STATE_DIM))
        self._actions: np.ndarray = np.zeros((steps, ACTION_DIM))
        self._head: int = 0  # the row the next push writes
        self._len: int = 0

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def full(self) -> bool:
        return self._len == self._steps

    def __len__(self) -> int:
        return self._len

    def push(self, stamp: float, state: np.ndarray, action: np.ndarray) -> None:
        """Append one row; non-finite or mis-shaped input is a ValueError and leaves the ring unchanged."""
        stamp = _stamp(stamp, "HistoryRing.push stamp")
        state = _vector(state, STATE_DIM, "HistoryRing.push state")
        action = _vector(action, ACTION_DIM, "HistoryRing.push action")
        i = self._head
        self._stamps[i] = stamp
        self._states[i] = state
        self._actions[i] = action
        self._head = (i + 1) % self._steps
        self._len = min(self._len + 1, self._steps)

    def clear(self) -> None:
        self._head = 0
        self._len = 0

    def fill(self, stamp: float, state: np.ndarray, action: np.ndarray, *, dt: float) -> None:
        """Every row ``(state, action)``, stamped ``stamp - steps dt .. stamp - dt``: a full history, as if the
        car had held ``state`` and ``action`` for all of it (a simulated run that starts at rest, whose
        models need ``M`` rows from the first step). Bad input is a ValueError and leaves the ring unchanged."""
        stamp = _stamp(stamp, "HistoryRing.fill stamp")
        state = _vector(state, STATE_DIM, "HistoryRing.fill state")
        action = _vector(action, ACTION_DIM, "HistoryRing.fill action")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"HistoryRing.fill dt must be positive and finite, got {dt!r}")
        self._stamps[:] = stamp - dt * np.arange(self._steps, 0, -1)
        self._states[:] = state
        self._actions[:] = action
        self._head = 0
        self._len = self._steps

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies ``(stamps (n,), states (n, 13), actions (n, 2))``, oldest first."""
        if not self.full:
            return self._stamps[:self._len].copy(), self._states[:self._len].copy(), self._actions[:self._len].copy()
        # Full: the oldest row is the one the next push overwrites.
        order = np.r_[self._head:self._steps, 0:self._head]
        return self._stamps[order], self._states[order], self._actions[order]


class HistorySnapshot(NamedTuple):
    stamps: np.ndarray         # (n,) stamps of the history rows
    states: np.ndarray         # (n, 13): s_{t-n .. t-1}
    actions: np.ndarray        # (n, 2): a_{t-n .. t-1}; actions[k] was applied in states[k]
    current_stamp: float       # t
    current_state: np.ndarray  # (13,) s_t, not part of the history
    valid: bool                # n == steps and the rows and s_t are consecutive on the grid


class HistoryAssembler:
    """Pairs grid states with the commands applied in them (zero-order hold).

    A command ``(v_cmd, steer)`` stamped ``c`` (the stamp of the state it was planned from) holds from
    ``c`` until the next command. When grid state ``s_t`` arrives, the previous current state ``s_p`` goes
    into the ring with ``a_p`` = the command with the largest stamp ``<= p + dt/2`` (zeros, i.e. neutral,
    if there is none yet; of equal stamps the later arrival). A stamp ``t`` with ``|t - (p + dt)| > dt/4``
    is a gap: the ring clears and ``s_p`` is discarded, since it is not the step before ``s_t``; a stamp
    ``t <= p`` is ignored (counted).
    """

    def __init__(self, steps: int = HISTORY_STEPS, *, dt: float = DT) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"HistoryAssembler dt must be positive and finite, got {dt!r}")
        self.dt = float(dt)
        self._ring = HistoryRing(steps)
        self._current: tuple[float, np.ndarray] | None = None
        # Sorted by stamp; bisect on the parallel list of stamps.
        self._command_stamps: list[float] = []
        self._commands: list[np.ndarray] = []
        self._counts = {"states": 0, "commands": 0, "clears": 0, "gaps": 0, "ignored": 0}

    @property
    def steps(self) -> int:
        return self._ring.steps

    @property
    def counts(self) -> dict[str, int]:
        """``states``/``commands`` received, ``clears`` (calls to ``clear``), ``gaps`` (ring cleared by a
        non-consecutive stamp), ``ignored`` (states not after the current one)."""
        return dict(self._counts)

    def on_command(self, stamp: float, action: object) -> None:
        """A command ``(v_cmd, steer)`` issued at ``stamp``; non-finite input is a ValueError."""
        stamp = _stamp(stamp, "HistoryAssembler.on_command stamp")
        action = _vector(action, ACTION_DIM, "HistoryAssembler.on_command action")
        self._counts["commands"] += 1
        i = bisect.bisect_right(self._command_stamps, stamp)
        self._command_stamps.insert(i, stamp)
        self._commands.insert(i, action)
        if len(self._commands) > _MAX_PENDING_COMMANDS:
            del self._command_stamps[0], self._commands[0]

    def _held_action(self, stamp: float) -> np.ndarray:
        """The zero-order-hold action in the state at ``stamp``; forgets the commands it supersedes."""
        i = bisect.bisect_right(self._command_stamps, stamp + 0.5 * self.dt) - 1
        if i < 0:
            return np.zeros(ACTION_DIM)
        action = self._commands[i]
        # State stamps only grow, so commands older than this one can never be chosen again.
        del self._command_stamps[:i], self._commands[:i]
        return action

    def on_state(self, stamp: float, state: object) -> None:
        """A new grid state; non-finite input is a ValueError."""
        stamp = _stamp(stamp, "HistoryAssembler.on_state stamp")
        state = _vector(state, STATE_DIM, "HistoryAssembler.on_state state")
        self._counts["states"] += 1
        if self._current is not None:
            previous, previous_state = self._current
            if stamp <= previous:
                self._counts["ignored"] += 1
                return
            if abs(stamp - (previous + self.dt)) > 0.25 * self.dt:
                self._counts["gaps"] += 1
                self._ring.clear()
            else:
                self._ring.push(previous, previous_state, self._held_action(previous))
        self._current = (stamp, state.copy())

    def clear(self) -> None:
        """Forget the history, the current state and the pending commands (on a reset event: after a
        clock jump old command stamps would be matched against the new timeline)."""
        self._counts["clears"] += 1
        self._ring.clear()
        self._current = None
        self._command_stamps.clear()
        self._commands.clear()

    def snapshot(self) -> HistorySnapshot | None:
        """The history and the current state; None before the first state (or after ``clear``)."""
        if self._current is None:
            return None
        stamps, states, actions = self._ring.arrays()
        current_stamp, current_state = self._current
        steps = np.diff(np.append(stamps, current_stamp))
        consecutive = bool(np.all(np.abs(steps - self.dt) <= 0.25 * self.dt))
        return HistorySnapshot(stamps, states, actions, current_stamp, current_state.copy(),
                               len(stamps) == self.steps and consecutive)


class Unpacked(NamedTuple):
    states: np.ndarray         # (n, 13)
    actions: np.ndarray        # (n, 2)
    current_state: np.ndarray  # (13,)


def pack(snapshot: HistorySnapshot) -> np.ndarray:
    """The ``(n + 1, 15)`` float32 array of ``/optcar/history`` (module docstring)."""
    n = len(snapshot.states)
    out = np.zeros((n + 1, len(FIELDS)), dtype=np.float32)
    out[:n, :STATE_DIM] = snapshot.states
    out[:n, STATE_DIM:] = snapshot.actions
    out[n, :STATE_DIM] = snapshot.current_state
    return out


def unpack(array: object) -> Unpacked:
    """The inverse of ``pack``: ``(states, actions, current_state)`` as float64 from an ``(n + 1, 15)``
    array, or from its flat row-major data (``Float32MultiArray.data``)."""
    x = np.asarray(array, dtype=np.float64)
    if x.ndim == 1 and x.size % len(FIELDS) == 0:
        x = x.reshape(-1, len(FIELDS))
    if x.ndim != 2 or x.shape[1] != len(FIELDS) or x.shape[0] < 1:
        raise ValueError(f"history array must have shape (n + 1, {len(FIELDS)}) with n >= 0, got {x.shape}")
    return Unpacked(x[:-1, :STATE_DIM].copy(), x[:-1, STATE_DIM:].copy(), x[-1, :STATE_DIM].copy())


_LABEL = re.compile(r"^step;stamp=(\d+)\.(\d{9})$")


def step_label(stamp: float | tuple[int, int]) -> str:
    """``"step;stamp=<sec>.<nanosec, 9 digits>"`` for a stamp in s or an exact ``(sec, nanosec)`` pair."""
    if isinstance(stamp, tuple):
        sec, nanosec = stamp
    else:
        stamp = _stamp(stamp, "step_label stamp")
        if stamp < 0.0:
            raise ValueError(f"step_label stamp must be >= 0, got {stamp!r}")
        sec = math.floor(stamp)
        nanosec = round((stamp - sec) * 1e9)
        if nanosec >= 1_000_000_000:
            sec, nanosec = sec + 1, nanosec - 1_000_000_000
    if not (int(sec) >= 0 and 0 <= int(nanosec) < 1_000_000_000):
        raise ValueError(f"step_label needs sec >= 0 and 0 <= nanosec < 1e9, got {sec!r}, {nanosec!r}")
    return f"step;stamp={int(sec)}.{int(nanosec):09d}"


def parse_step_label(label: str) -> tuple[int, int]:
    """The ``(sec, nanosec)`` of a ``step_label``; ValueError naming the label if it does not match."""
    match = _LABEL.match(label)
    if match is None:
        raise ValueError(f"history layout.dim[0].label must be 'step;stamp=<sec>.<9-digit nanosec>', got {label!r}")
    return int(match.group(1)), int(match.group(2))
