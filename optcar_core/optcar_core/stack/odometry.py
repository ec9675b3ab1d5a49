"""Odometry ingest: validate raw odometry, detect jumps, resample onto the 50 Hz grid.

The algorithm behind the ``odom_ingest`` node. Each raw sample (a ``nav_msgs/Odometry`` converted to
an ``OdomSample``) goes through these checks, in this order; the first that fails decides:

1. finite: the stamp and all 13 state values are finite, else dropped (``NON_FINITE``);
2. quaternion: ``| |q| - 1 | <= quaternion_tolerance``, else dropped (``NOT_UNIT_QUATERNION``);
   within the tolerance the quaternion is normalised;
3. frames: ``frame_id`` and ``child_frame_id`` equal the configured ones (an empty configured id
   accepts any), else dropped (``WRONG_FRAME``);
4. with ``now`` given (the receiver's clock): stale, with ``max_age > 0`` (0: off), a stamp older than
   ``now - max_age`` is dropped (``STALE``); from the future, with ``max_future > 0`` (0: off), a stamp
   later than ``now + max_future`` is dropped (``FUTURE``): no clock can have stamped it yet;
5. time order, against the last accepted stamp ``t_a``: a stamp ``t_b <= t_a - clock_jump`` is a clock
   jump (``CLOCK_JUMP``); any other ``t_b <= t_a`` is dropped (``OUT_OF_ORDER``, duplicates included);
6. gap: ``t_b - t_a > max_gap`` is a ``GAP``;
7. localisation jump: with ``h = t_b - t_a``, a position step off the constant-velocity prediction
   ``|p_b - p_a - R(q_a) v_a h| > jump_distance``, or a yaw step off the constant-rate prediction
   ``|wrap(yaw(q_b) - yaw(q_a ⊗ exp(w_a h)))| > jump_yaw`` (``v_a``, ``w_a`` the body twist of ``a``,
   ``exp`` the rotation-vector map), is a ``LOCALISATION_JUMP``.

Confirmation. A sample that steps 5–7 call a discontinuity (a clock jump, a gap or a localisation
jump) does not reset anything by itself: one bad sample (a stamp 0.2 s ahead, a pose 16 m away) must
not become the truth. It is held as the first of a *candidate* run. A held sample emits nothing, so
nothing downstream sees it. The next samples decide:

- a sample that continues the current segment (steps 5–7 pass against ``t_a``) is accepted as usual,
  and the candidate run is dropped (``UNCONFIRMED``): the segment goes on, and no real sample is
  lost to the outlier;
- a sample that continues the candidate run (steps 5–7 pass against the run's last sample) joins
  it. Once the run holds ``confirm`` samples, the discontinuity is confirmed: ``Reset(reason)``,
  stamped with the run's first sample, and a new segment is built from the run's samples;
- any other sample drops the candidate run (``UNCONFIRMED``) and starts a new one.

``confirm = 1`` resets at the first discontinuous sample (no confirmation). Every pushed sample ends
accepted, dropped or, for now, held: ``received == accepted + dropped + pending``.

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
from typing import Literal, NamedTuple

import numpy as np

from ..config import bounded, check_bounds
from ..defaults import DT
from ..frames import BASE_FRAME, ODOM_FRAME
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


def grid_index(stamp: float, dt: float = DT) -> int:
    """The grid index ``k`` nearest to ``stamp`` (for a grid stamp: exactly its ``k``, so ``k * dt`` in
    integer nanoseconds gives an exact ROS time)."""
    return int(round(stamp / dt))


@dataclass(frozen=True)
class IngestConfig:
    """The checks' thresholds (module docstring); each number's range is declared on its field
    (``bounded``: the record's check and the node's parameter ranges). ``off`` turns a check off."""

    dt: float = bounded(DT, 0.001, 1.0)  # s: output grid period; grid times are integer multiples of dt
    max_age: float = bounded(0.5, 0.0, 60.0, off=0.0)    # s: older than now - max_age is STALE
    quaternion_tolerance: float = bounded(0.01, 0.0, 0.5)  # | |q| - 1 | above this: dropped; within: normalised
    frame_id: str = ODOM_FRAME           # expected header.frame_id; "" accepts any
    child_frame_id: str = BASE_FRAME     # expected child_frame_id; "" accepts any
    # m: position step off the constant-velocity prediction
    jump_distance: float = bounded(0.5, 0.001, 1000.0, off=math.inf)
    jump_yaw: float = bounded(0.5, 0.001, 10.0, off=math.inf)  # rad: yaw step off the constant-rate prediction
    # s: at least this far behind the last accepted stamp: clock jump
    clock_jump: float = bounded(1.0, 0.001, 1e9, off=math.inf)
    # s: a longer forward gap is not interpolated across (GAP). Finite, so that one push emits a bounded
    # number of grid states; at least dt (below), or odometry at the grid rate would be a gap at every sample.
    max_gap: float = bounded(0.1, 0.001, 10.0)
    max_future: float = bounded(0.05, 0.0, 60.0, off=0.0)  # s: later than now + max_future is FUTURE
    confirm: int = bounded(3, 1, 100)    # consistent samples that confirm a jump, gap or clock jump (1: at once)

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.max_gap < self.dt:
            raise ValueError(f"IngestConfig.max_gap must be at least dt = {self.dt!r}, got {self.max_gap!r}")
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
    FUTURE = "future"              # stamped after now + max_future
    UNCONFIRMED = "unconfirmed"    # a discontinuity that the following samples did not confirm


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
    accepted: int = 0    # samples that passed every check (those of a confirmed reset included)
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
        # The reason of what the latest push dropped (the pushed sample, or the candidate run it
        # disproved); None if it dropped nothing.
        self.last_drop: DropReason | None = None
        self._last: tuple[float, np.ndarray] | None = None  # last accepted (stamp, normalised state)
        self._next_k = 0  # the next grid index to emit in the current segment
        self._candidates: list[tuple[float, np.ndarray]] = []  # the held run of a discontinuity
        self._candidate_reason: ResetReason | None = None

    @property
    def pending(self) -> int:
        """Samples held as a candidate discontinuity, awaiting confirmation (module docstring)."""
        return len(self._candidates)

    def reset(self) -> None:
        """Forget the current segment and any held samples (counted as ``UNCONFIRMED``): the next
        sample starts a new segment (counts are kept)."""
        self._last = None
        self._drop_candidates()

    def push(self, sample: OdomSample, *, now: float | None = None) -> list[GridState | Reset]:
        """Ingest one sample; returns the grid states and reset events it produces, in time order.

        ``now`` (same clock as the stamps) enables the ``max_age`` and ``max_future`` checks.
        """
        state = np.array(sample.state, dtype=np.float64)  # a copy: the caller may reuse its buffer
        if state.shape != (STATE_DIM,):
            raise ValueError(f"OdomSample.state must have shape ({STATE_DIM},), got {state.shape}")
        self.counts.received += 1
        self.last_drop = None
        stamp = float(sample.stamp)
        invalid = self._validate(stamp, state, sample, now)
        if invalid is not None:
            return self._drop(invalid)
        if self._last is None:
            return self._accept(stamp, state)
        step = self._step(stamp, state, self._last)
        if step is None:  # the segment goes on: a held run was an outlier
            self._drop_candidates()
            return self._accept(stamp, state)
        if step is DropReason.OUT_OF_ORDER:
            return self._drop(step)
        if self._candidates and self._step(stamp, state, self._candidates[-1]) is None:
            self._candidates.append((stamp, state))
        else:
            self._drop_candidates()
            self._candidates, self._candidate_reason = [(stamp, state)], step
        if len(self._candidates) < self.config.confirm:
            return []
        return self._confirm()

    # --- decisions ------------------------------------------------------------------------------------

    def _drop(self, reason: DropReason) -> list:
        self.counts.dropped[reason] += 1
        self.last_drop = reason
        return []

    def _drop_candidates(self) -> None:
        if self._candidates:
            self.counts.dropped[DropReason.UNCONFIRMED] += len(self._candidates)
            self.last_drop = DropReason.UNCONFIRMED
        self._candidates, self._candidate_reason = [], None

    def _accept(self, stamp: float, state: np.ndarray) -> list[GridState | Reset]:
        self.counts.accepted += 1
        out = self._start(stamp, state) if self._last is None else self._interpolate(stamp, state)
        self._last = (stamp, state)
        self.counts.published += len(out)
        return out

    def _confirm(self) -> list[GridState | Reset]:
        """The held run is confirmed: reset, and start the new segment from its samples."""
        run, reason = self._candidates, self._candidate_reason
        self._candidates, self._candidate_reason = [], None
        assert reason is not None  # a held run has the reason it was held for
        self.counts.resets[reason] += 1
        out: list[GridState | Reset] = [Reset(run[0][0], reason)]
        self._last = None
        for stamp, state in run:
            out += self._accept(stamp, state)
        return out

    # --- checks -------------------------------------------------------------------------------------

    def _validate(self, stamp: float, state: np.ndarray, sample: OdomSample, now: float | None) -> DropReason | None:
        """Steps 1-4 of the module docstring; normalises ``state``'s quaternion in place."""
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
        if now is not None and cfg.max_future > 0.0 and stamp > now + cfg.max_future:
            return DropReason.FUTURE
        return None

    def _step(self, stamp: float, state: np.ndarray,
              ref: tuple[float, np.ndarray]) -> Literal[DropReason.OUT_OF_ORDER] | ResetReason | None:
        """Steps 5-7 of the module docstring against ``ref`` (a previous sample): None if ``(stamp,
        state)`` continues from it, ``OUT_OF_ORDER``, or the discontinuity."""
        cfg = self.config
        t_a, s_a = ref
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

    def _start(self, stamp: float, state: np.ndarray) -> list[GridState | Reset]:
        k = self._on_grid(stamp)
        if k is None:
            # Off the grid by more than the tolerance, so floor() is not at the mercy of rounding.
            self._next_k = math.floor(stamp / self.config.dt) + 1
            return []
        self._next_k = k + 1
        return [GridState(k * self.config.dt, state.copy())]

    def _interpolate(self, t_b: float, s_b: np.ndarray) -> list[GridState | Reset]:
        dt = self.config.dt
        assert self._last is not None  # _accept interpolates from the last accepted sample
        t_a, s_a = self._last
        k_b = self._on_grid(t_b)
        out: list[GridState | Reset] = []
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
