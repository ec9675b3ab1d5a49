"""Odometry ingest: validate raw odometry, detect jumps, resample onto the 50 Hz grid.

The algorithm behind the ``odom_ingest`` node. Each raw sample (a ``nav_msgs/Odometry`` converted to
an ``OdomSample``) goes through these checks, in this order; the first that fails decides:

1. finite: the stamp and all 13 state values are finite, else dropped (``NON_FINITE``);
2. quaternion: ``| |q| - 1 | <= quaternion_tolerance``, else dropped (``NOT_UNIT_QUATERNION``);
   within the tolerance the quaternion is normalised;
3. frames: ``frame_id`` and ``child_frame_id`` equal the configured ones (an empty configured id
   accepts any), else dropped (``WRONG_FRAME``);
4. stale: with ``now`` given and ``max_age > 0``, a stamp older than ``now - max_age`` is dropped
   (``STALE``);
5. time order, against the last accepted stamp ``t_a``: a stamp ``t_b <= t_a - clock_jump`` is a clock
   jump (``Reset(CLOCK_JUMP)``, the sample starts a new segment); any other ``t_b <= t_a`` is dropped
   (``OUT_OF_ORDER``, duplicates included);
6. gap: ``t_b - t_a > max_gap`` is a ``Reset(GAP)``; the sample starts a new segment;
7. localisation jump: with ``h = t_b - t_a``, a position step off the constant-velocity prediction
   ``|p_b - p_a - R(q_a) v_a h| > jump_distance``, or a yaw step off the constant-rate prediction
   ``|wrap(yaw(q_b) - yaw(q_a ⊗ exp(w_a h)))| > jump_yaw`` (``v_a``, ``w_a`` the body twist of ``a``,
   ``exp`` the rotation-vector map), is a ``Reset(LOCALISATION_JUMP)``; the sample starts a new segment.

Resampling. The grid is ``g_k = k dt``. Between consecutive accepted samples ``a`` and ``b`` of one
segment every ``g_k`` with ``t_a < g_k <= t_b`` is emitted, interpolated at ``s = (g_k - t_a) / h``:
position and body twist linearly, orientation by slerp. A sample within ``GRID_TOLERANCE`` of a grid
time is emitted as it is, with the grid time as its stamp; so odometry at exactly 50 Hz on the grid
passes through unchanged. The first sample of a segment is emitted only when it lies on the grid
(otherwise the segment's first output is interpolated from its first two samples). Samples that
cause a reset emit no interpolated states across the discontinuity.

The twist stays in the body (child) frame, as nav_msgs has it. No ROS import here.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..geometry import quat_from_rotvec, quat_mul, quat_rotate, quat_slerp, yaw_from_quat
from ..state import ANG_VEL, LIN_VEL, POS, QUAT, STATE_DIM

__all__ = [
    "GRID_TOLERANCE",
    "IngestConfig",
    "OdomSample",
    "DropReason",
    "ResetReason",
    "GridState",
    "Reset",
    "IngestCounts",
    "OdometryIngest",
    "grid_index",
]

GRID_TOLERANCE = 1e-6  # s: a stamp this close to k dt counts as on the grid


def grid_index(stamp: float, dt: float = 0.02) -> int:
    """The grid index ``k`` nearest to ``stamp`` (for a grid stamp: exactly its ``k``, so ``k * dt`` in
    integer nanoseconds gives an exact ROS time)."""
    return int(round(stamp / dt))


@dataclass(frozen=True)
class IngestConfig:
    dt: float = 0.02                     # s: output grid period; grid times are integer multiples of dt
    max_age: float = 0.5                 # s: older than now - max_age is STALE; <= 0 disables
    quaternion_tolerance: float = 0.01   # | |q| - 1 | above this: dropped; within: normalised
    frame_id: str = "odom"               # expected header.frame_id; "" accepts any
    child_frame_id: str = "base_link"    # expected child_frame_id; "" accepts any
    jump_distance: float = 0.5           # m: position step off the constant-velocity prediction
    jump_yaw: float = 0.5                # rad: yaw step off the constant-rate prediction
    clock_jump: float = 1.0              # s: at least this far behind the last accepted stamp: clock jump
    max_gap: float = 0.1                 # s: a longer forward gap is not interpolated across (GAP)

    def __post_init__(self) -> None:
        def number(name: str) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
                raise ValueError(f"IngestConfig.{name} must be a number, got {value!r}")
            return float(value)

        if not (math.isfinite(number("dt")) and self.dt > 0.0):
            raise ValueError(f"IngestConfig.dt must be positive and finite, got {self.dt!r}")
        if not math.isfinite(number("max_age")):
            raise ValueError(f"IngestConfig.max_age must be finite (<= 0 disables it), got {self.max_age!r}")
        if not 0.0 <= number("quaternion_tolerance") < 1.0:
            raise ValueError(f"IngestConfig.quaternion_tolerance must be in [0, 1), got {self.quaternion_tolerance!r}")
        for name in ("jump_distance", "jump_yaw", "clock_jump"):
            if not number(name) > 0.0:  # inf is allowed: it disables the check
                raise ValueError(f"IngestConfig.{name} must be positive (inf disables it), got {getattr(self, name)!r}")
        # Finite, so that one push emits a bounded number of grid states; at least dt, or odometry at the
        # grid rate would be a gap at every sample.
        if not (math.isfinite(number("max_gap")) and self.max_gap >= self.dt):
            raise ValueError(f"IngestConfig.max_gap must be finite and at least dt = {self.dt!r}, got {self.max_gap!r}")
        for name in ("frame_id", "child_frame_id"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"IngestConfig.{name} must be a string, got {getattr(self, name)!r}")


class OdomSample(NamedTuple):
    """One raw odometry sample: ``stamp`` in s, ``state`` (13,) with the twist in the child (body) frame."""

    stamp: float
    state: np.ndarray
    frame_id: str = ""
    child_frame_id: str = ""


class DropReason(enum.Enum):
    NON_FINITE = "non_finite"
    NOT_UNIT_QUATERNION = "not_unit_quaternion"
    OUT_OF_ORDER = "out_of_order"
    STALE = "stale"
    WRONG_FRAME = "wrong_frame"


class ResetReason(enum.Enum):
    """The value is the ``data`` of the ``/optcar/reset`` message."""

    LOCALISATION_JUMP = "localisation_jump"
    CLOCK_JUMP = "clock_jump"
    GAP = "gap"


class GridState(NamedTuple):
    """A 13-D state on the grid: ``stamp == k * dt``."""

    stamp: float
    state: np.ndarray


class Reset(NamedTuple):
    """The history must clear; ``stamp`` is the stamp of the sample that caused it."""

    stamp: float
    reason: ResetReason


def _zero_counts(reasons: type[enum.Enum]) -> dict:
    return {reason: 0 for reason in reasons}


@dataclass
class IngestCounts:
    """Cumulative counts since construction (``OdometryIngest.reset`` keeps them)."""

    received: int = 0    # samples pushed
    accepted: int = 0    # samples that passed every check (those causing a reset included)
    published: int = 0   # grid states emitted
    dropped: dict[DropReason, int] = field(default_factory=lambda: _zero_counts(DropReason))
    resets: dict[ResetReason, int] = field(default_factory=lambda: _zero_counts(ResetReason))

    def as_dict(self) -> dict[str, int]:
        """Flat ``{name: count}``, ready for diagnostics key/values or JSON: ``received``, ``accepted``,
        ``published``, ``dropped`` (total), ``dropped_<reason>``, ``resets`` (total), ``reset_<reason>``."""
        out = {"received": self.received, "accepted": self.accepted, "published": self.published,
               "dropped": sum(self.dropped.values())}
        out.update({f"dropped_{reason.value}": n for reason, n in self.dropped.items()})
        out["resets"] = sum(self.resets.values())
        out.update({f"reset_{reason.value}": n for reason, n in self.resets.items()})
        return out


def _wrap(angle: float) -> float:
    return math.remainder(angle, 2.0 * math.pi)


class OdometryIngest:
    """Validates odometry samples and turns them into grid states and reset events (module docstring)."""

    def __init__(self, config: IngestConfig = IngestConfig()) -> None:
        self.config = config
        self.counts = IngestCounts()
        self.last_drop: DropReason | None = None  # the reason the latest push was dropped; None if accepted
        self._last: tuple[float, np.ndarray] | None = None  # last accepted (stamp, normalised state)
        self._next_k = 0  # the next grid index to emit in the current segment

    def reset(self) -> None:
        """Forget the current segment: the next sample starts a new one (counts are kept)."""
        self._last = None

    def push(self, sample: OdomSample, *, now: float | None = None) -> list[GridState | Reset]:
        """Ingest one sample; returns the grid states and reset events it produces, in time order.

        ``now`` (same clock as the stamps) enables the ``max_age`` check.
        """
        state = np.array(sample.state, dtype=np.float64)  # a copy: the caller may reuse its buffer
        if state.shape != (STATE_DIM,):
            raise ValueError(f"OdomSample.state must have shape ({STATE_DIM},), got {state.shape}")
        self.counts.received += 1
        stamp = float(sample.stamp)
        reason = self._check(stamp, state, sample, now)
        if isinstance(reason, DropReason):
            self.counts.dropped[reason] += 1
            self.last_drop = reason
            return []
        self.last_drop = None
        self.counts.accepted += 1
        out: list[GridState | Reset] = []
        if reason is not None:
            self.counts.resets[reason] += 1
            out.append(Reset(stamp, reason))
            self._last = None
        if self._last is None:
            out += self._start(stamp, state)
        else:
            out += self._interpolate(stamp, state)
        self._last = (stamp, state)
        self.counts.published += sum(isinstance(o, GridState) for o in out)
        return out

    # --- checks -------------------------------------------------------------------------------------

    def _check(self, stamp: float, state: np.ndarray, sample: OdomSample,
               now: float | None) -> DropReason | ResetReason | None:
        """Normalises ``state``'s quaternion in place; returns a drop reason, a reset reason or None."""
        cfg = self.config
        if not (math.isfinite(stamp) and np.isfinite(state).all()):
            return DropReason.NON_FINITE
        norm = math.sqrt(float(state[QUAT] @ state[QUAT]))
        if abs(norm - 1.0) > cfg.quaternion_tolerance:
            return DropReason.NOT_UNIT_QUATERNION
        state[QUAT] /= norm
        if (cfg.frame_id and sample.frame_id != cfg.frame_id) or \
                (cfg.child_frame_id and sample.child_frame_id != cfg.child_frame_id):
            return DropReason.WRONG_FRAME
        if now is not None and cfg.max_age > 0.0 and stamp < now - cfg.max_age:
            return DropReason.STALE
        if self._last is None:
            return None
        t_a, s_a = self._last
        if stamp <= t_a - cfg.clock_jump:
            return ResetReason.CLOCK_JUMP
        if stamp <= t_a:
            return DropReason.OUT_OF_ORDER
        h = stamp - t_a
        if h > cfg.max_gap:
            return ResetReason.GAP
        q_a = s_a[QUAT]
        predicted = s_a[POS] + quat_rotate(q_a, s_a[LIN_VEL]) * h
        if float(np.linalg.norm(state[POS] - predicted)) > cfg.jump_distance:
            return ResetReason.LOCALISATION_JUMP
        q_pred = quat_mul(q_a, quat_from_rotvec(s_a[ANG_VEL] * h))
        if abs(_wrap(float(yaw_from_quat(state[QUAT]) - yaw_from_quat(q_pred)))) > cfg.jump_yaw:
            return ResetReason.LOCALISATION_JUMP
        return None

    # --- resampling ---------------------------------------------------------------------------------

    def _on_grid(self, stamp: float) -> int | None:
        k = grid_index(stamp, self.config.dt)
        return k if abs(stamp - k * self.config.dt) <= GRID_TOLERANCE else None

    def _start(self, stamp: float, state: np.ndarray) -> list[GridState]:
        k = self._on_grid(stamp)
        if k is None:
            # Off the grid by more than the tolerance, so floor() is not at the mercy of rounding.
            self._next_k = math.floor(stamp / self.config.dt) + 1
            return []
        self._next_k = k + 1
        return [GridState(k * self.config.dt, state.copy())]

    def _interpolate(self, t_b: float, s_b: np.ndarray) -> list[GridState]:
        dt = self.config.dt
        t_a, s_a = self._last
        k_b = self._on_grid(t_b)
        out = []
        k = self._next_k
        while k * dt <= t_b + GRID_TOLERANCE:
            g = k * dt
            if k == k_b:
                out.append(GridState(g, s_b.copy()))
            else:
                s = (g - t_a) / (t_b - t_a)
                state = s_a + s * (s_b - s_a)  # position and body twist, linear in time
                state[QUAT] = quat_slerp(s_a[QUAT], s_b[QUAT], s)
                out.append(GridState(g, state))
            k += 1
        self._next_k = k
        return out
