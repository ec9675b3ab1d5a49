r"""Bag -> trajectory corpus: recorded driving as training data (``optcar bag to-dataset``).

Names: ``M`` (``history``), ``N`` (``horizon``), ``dt`` (the grid period), ``T`` (``steps``: the
states of one corpus trajectory); a *segment* is a run of consecutive grid states ``g_k = k dt``;
its length ``L`` counts states.

1. Odometry (``odom_topic``, ``nav_msgs/Odometry``, header stamps) goes through the odometry ingest
   of the stack (``stack.odometry``, module docstring there): invalid samples are dropped, a gap
   ``> max_gap``, a clock jump or a localisation jump splits, and each piece is resampled onto the
   grid (position and twist linear, orientation slerp). ``engine="vectorized"`` (default) is a
   numpy transcription of ``OdometryIngest.push`` applied to every sample in bag order (equal to it
   to rounding, which a test checks); ``engine="ingest"`` pushes the samples through
   ``OdometryIngest`` itself, about 40x slower. Offline, the ingest resets at the first
   discontinuous sample (``IngestConfig.confirm = 1``, the only value the vectorized engine
   transcribes): nothing here feeds a controller, and a lone outlier is split off as a segment too
   short to keep, so it never reaches the corpus.
2. Actions by zero-order hold: ``a_k`` is the latest command whose header stamp (the stamp
   of the state it was planned from) is at or before ``g_k``. The commands (``commands``):
   ``auto`` (the default) takes ``cmd_topic`` (autonomy) and ``teleop_topic`` (hand driving), merged as
   pwm_output's mux does (``bags.merge_commands``: teleop wins for ``teleop_timeout`` after each of its
   commands), and, in a bag with neither, the pulse widths on ``pwm_topic`` through the inverted
   calibrated maps of ``actuation`` (``control.pwm.plant_command``: ``v_cmd = e v_full`` (``e v_reverse``
   below neutral), ``steer = servo_angle``, reversal included; exact for the feedforward, ``kp = kd =
   0``, between slew limits); ``cmd`` only the command topics; ``pwm`` only the pulses. A step whose
   latest command is older than ``cmd_timeout`` (the car's watchdog has set neutral by then) or that
   has none has no known action: the segment is split there (``no_command``).
3. A segment with ``L < M + N + 1`` is dropped (``short``): ``M + N + 1`` states hold one window.
   A kept segment is cut into pieces starting at ``0, P, 2P, ...`` with ``P = T - (M + N)``: each
   holds ``min(T, L - start)`` states and the pieces go on until one reaches the segment's end. A
   piece shorter than ``T`` (a segment with ``L < T``, or the remainder of a longer one) is written
   padded to ``T`` with its length (``CorpusWriter.add(lengths=...)``), and windows never reach the
   padding. So every one of the segment's ``L - (M + N)`` windows is in the corpus exactly once.

Everything dropped is reported with its reason and span (``ConversionReport``); a bag that cannot
give anything (missing or mistyped topic, empty bag, ...) reports why and yields no segment. A
damaged bag gives what its intact chunks hold (``bags.Bag``: a chunk that fails its CRC is skipped,
a truncated MCAP file is read up to the damage); what was lost is in ``ConversionReport.lost``,
and the corpus manifest then says ``"complete": false`` and lists it under ``"lost"``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, NamedTuple

import numpy as np

from .. import __version__
from ..bags import BagError, CommandArrays, merge_commands, open_bag, read_commands, read_odometry, read_pulses
from ..config import record_to_mapping
from ..control.pwm import ActuationConfig, Pulses, plant_command
from ..defaults import DT, HISTORY, HORIZON
from ..geometry import quat_from_rotvec, quat_mul, quat_rotate, quat_slerp, yaw_from_quat
from ..stack.odometry import (
    GRID_TOLERANCE,
    DropReason,
    IngestConfig,
    IngestCounts,
    OdometryIngest,
    OdomSample,
    Reset,
    ResetReason,
)
from ..state import ANG_VEL, LIN_VEL, POS, QUAT, STATE_DIM
from .store import CorpusWriter, open_corpus

__all__ = [
    "ENGINES",
    "COMMAND_SOURCES",
    "read_bag_commands",
    "ToDatasetConfig",
    "Segment",
    "Dropped",
    "GridRun",
    "ConversionReport",
    "resample_odometry",
    "hold_actions",
    "bag_to_segments",
    "cut_trajectories",
    "bags_to_dataset",
]

ENGINES = ("vectorized", "ingest")
COMMAND_SOURCES = ("auto", "cmd", "pwm")


@dataclass(frozen=True)
class ToDatasetConfig:
    dt: float = DT                    # s: grid period (overrides ingest.dt)
    history: int = HISTORY            # M
    horizon: int = HORIZON            # N
    steps: int = 500                  # T: states per corpus trajectory (>= M + N + 1); shorter pieces are padded
    max_gap: float = 0.1              # s: a longer odometry gap splits (overrides ingest.max_gap)
    cmd_timeout: float = 0.1          # s: a step whose latest command is older has no known action
    odom_topic: str = "/odom"
    cmd_topic: str = "/optcar/cmd"
    teleop_topic: str = "/optcar/teleop/cmd"   # hand driving ("" for none); wins over cmd_topic as in the mux
    teleop_timeout: float = 0.1       # s: pwm_output's mux.teleop_timeout
    pwm_topic: str = "/optcar/pwm"    # pulse widths, read when the bag has no command topic (or commands: pwm)
    commands: str = "auto"            # see COMMAND_SOURCES and the module docstring
    actuation: ActuationConfig = ActuationConfig()   # the calibrated maps the pulses are inverted with
    engine: str = "vectorized"        # see ENGINES and the module docstring
    ingest: IngestConfig = IngestConfig(max_age=0.0, confirm=1)  # validation and jump thresholds

    def __post_init__(self) -> None:
        for name in ("history", "horizon", "steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ToDatasetConfig.{name} must be a positive integer, got {value!r}")
        if self.steps < self.history + self.horizon + 1:
            raise ValueError(f"ToDatasetConfig.steps must be at least history + horizon + 1 = "
                             f"{self.history + self.horizon + 1}, got {self.steps}")
        if not (isinstance(self.cmd_timeout, (int, float)) and self.cmd_timeout > 0):
            raise ValueError("ToDatasetConfig.cmd_timeout must be a positive number of seconds, "
                             f"got {self.cmd_timeout!r}")
        if self.commands not in COMMAND_SOURCES:
            raise ValueError(f"ToDatasetConfig.commands must be one of {', '.join(COMMAND_SOURCES)}, "
                             f"got {self.commands!r}")
        if not (isinstance(self.teleop_timeout, (int, float)) and self.teleop_timeout > 0):
            raise ValueError(f"ToDatasetConfig.teleop_timeout must be a positive number of seconds, "
                             f"got {self.teleop_timeout!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"ToDatasetConfig.engine must be one of {ENGINES}, got {self.engine!r}")
        if self.engine == "vectorized" and self.ingest.confirm != 1:
            raise ValueError(f"ToDatasetConfig.ingest.confirm must be 1 with engine 'vectorized' (its "
                             f"transcription of the ingest resets at once), got {self.ingest.confirm}; "
                             f"use engine 'ingest' to confirm discontinuities")
        # Validates dt and max_gap through IngestConfig's own checks.
        object.__setattr__(self, "ingest", dataclasses.replace(self.ingest, dt=self.dt, max_gap=self.max_gap))

    @property
    def min_steps(self) -> int:
        """Shortest kept segment, in states: ``M + N + 1`` (one window)."""
        return self.history + self.horizon + 1


class Segment(NamedTuple):
    """Consecutive grid states: ``stamps`` (L,) ``= k dt``; ``states`` (L, 13); ``actions`` (L, 2) by ZOH."""

    stamps: np.ndarray
    states: np.ndarray
    actions: np.ndarray


class Dropped(NamedTuple):
    """A span of the grid (or of raw samples) that is not in the output: ``steps`` grid states (or samples)."""

    reason: str
    start: float
    end: float
    steps: int


class GridRun(NamedTuple):
    """Consecutive grid states of the odometry between two resets: indices ``k`` (L,), states (L, 13)."""

    k: np.ndarray
    states: np.ndarray


@dataclass
class ConversionReport:
    """What ``bag_to_segments`` kept and dropped for one bag, and why.

    ``kept``: ``(start, end, steps)`` per kept segment (stamps in s, ``steps`` states); ``dropped``:
    grid spans left out (``short``, ``no_command``); ``splits``: ``(stamp, reason)`` where the
    odometry ingest split (``gap``, ``localisation_jump``, ``clock_jump``); ``counts``: the ingest
    counts (``IngestCounts.as_dict``) plus ``odom_messages``, ``cmd_messages`` / ``teleop_messages`` /
    ``pwm_messages``, ``windows``; ``commands``: where the actions came from (``read_bag_commands``);
    ``problems``: survivable and fatal problems of the bag, each naming the bag and the topic;
    ``lost``: what of the bag could not be read (``mcap_files.Damage.as_dict``: file, kind, chunk,
    byte offset, log-time span in ns, lost messages per topic, why).
    """

    bag: str
    kept: list[tuple[float, float, int]] = field(default_factory=list)
    dropped: list[Dropped] = field(default_factory=list)
    splits: list[tuple[float, str]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    lost: list[dict[str, Any]] = field(default_factory=list)
    commands: str = ""

    @property
    def usable(self) -> bool:
        return bool(self.kept)

    def as_dict(self) -> dict[str, Any]:
        return {
            "bag": self.bag,
            "kept": [{"start": s, "end": e, "steps": n} for s, e, n in self.kept],
            "dropped": [d._asdict() for d in self.dropped],
            "splits": [{"stamp": s, "reason": r} for s, r in self.splits],
            "counts": dict(self.counts),
            "problems": list(self.problems),
            "lost": [dict(entry) for entry in self.lost],
            "commands": self.commands,
        }


# --- odometry onto the grid ----------------------------------------------------------------------


def _runs_by_ingest(stamps, states, frames, children, cfg: IngestConfig):
    ingest = OdometryIngest(cfg)
    runs, resets = [], []
    ks: list[int] = []
    xs: list[np.ndarray] = []

    def flush():
        if ks:
            runs.append(GridRun(np.array(ks, dtype=np.int64), np.array(xs)))
        ks.clear()
        xs.clear()

    for t, x, f, c in zip(stamps.tolist(), states, frames.tolist(), children.tolist()):
        for out in ingest.push(OdomSample(t, x, f, c)):
            if isinstance(out, Reset):
                flush()
                resets.append(out)
            else:
                ks.append(int(round(out.stamp / cfg.dt)))
                xs.append(out.state)
    flush()
    return runs, resets, ingest.counts


def _first_fail(*masks: np.ndarray) -> list[np.ndarray]:
    """Disjoint masks: each keeps only rows that no earlier mask has."""
    seen = np.zeros_like(masks[0])
    out = []
    for m in masks:
        out.append(m & ~seen)
        seen |= m
    return out


def _time_order(tv: np.ndarray, clock_jump: float) -> tuple[np.ndarray, np.ndarray]:
    """``(accepted, clock_reset)`` masks over valid stamps, as the ingest's step 5 decides them.

    Accepted stamps increase within a run, so the last accepted stamp is the running maximum of
    the run's stamps; a stamp ``clock_jump`` behind it starts a new run (rare: a loop per jump)."""
    n = tv.size
    accepted = np.zeros(n, dtype=bool)
    clock = np.zeros(n, dtype=bool)
    s = 0
    while s < n:
        seg = tv[s:]
        prior = np.empty_like(seg)
        prior[0] = -np.inf
        np.maximum.accumulate(seg[:-1], out=prior[1:])
        jumps = np.flatnonzero(seg <= prior - clock_jump)
        end = int(jumps[0]) if jumps.size else seg.size
        acc = seg[:end] > prior[:end]
        acc[0] = True
        accepted[s:s + end] = acc
        if not jumps.size:
            break
        s += end
        clock[s] = True
    return accepted, clock


def _grid_end(t_last: float, dt: float) -> int:
    """The largest ``k`` with ``k * dt <= t_last + GRID_TOLERANCE`` (the ingest's loop condition)."""
    k = math.floor((t_last + GRID_TOLERANCE) / dt)
    while (k + 1) * dt <= t_last + GRID_TOLERANCE:
        k += 1
    while k * dt > t_last + GRID_TOLERANCE:
        k -= 1
    return k


def _resample_segment(ts: np.ndarray, xs: np.ndarray, dt: float) -> GridRun:
    k_on = np.rint(ts / dt).astype(np.int64)
    on = np.abs(ts - k_on * dt) <= GRID_TOLERANCE
    if on[0]:
        first_k, head = int(k_on[0]), [xs[:1]]
        next_k = first_k + 1
    else:
        next_k = math.floor(ts[0] / dt) + 1
        first_k, head = next_k, []
    k_end = _grid_end(float(ts[-1]), dt) if ts.size > 1 else next_k - 1
    ks = np.arange(next_k, k_end + 1, dtype=np.int64)
    if ks.size:
        g = ks * dt
        b = np.clip(np.searchsorted(ts + GRID_TOLERANCE, g, side="left"), 1, ts.size - 1)
        a = b - 1
        s = (g - ts[a]) / (ts[b] - ts[a])
        x_a, x_b = xs[a], xs[b]
        out = x_a + s[:, None] * (x_b - x_a)
        out[:, QUAT] = quat_slerp(x_a[:, QUAT], x_b[:, QUAT], s)
        exact = on[b] & (k_on[b] == ks)
        out[exact] = x_b[exact]
        head.append(out)
    if not head:
        return GridRun(np.zeros(0, dtype=np.int64), np.zeros((0, STATE_DIM)))
    states = np.concatenate(head)
    return GridRun(np.arange(first_k, first_k + states.shape[0], dtype=np.int64), states)


def _runs_vectorized(stamps, states, frames, children, cfg: IngestConfig):
    n = stamps.size
    counts = IngestCounts(received=n)
    x = np.array(states, dtype=np.float64)
    t = np.asarray(stamps, dtype=np.float64)
    finite = np.isfinite(t) & np.isfinite(x).all(axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        q = x[:, QUAT]
        norm = np.sqrt(np.einsum("ij,ij->i", q, q))
        bad_q = ~(np.abs(norm - 1.0) <= cfg.quaternion_tolerance)
    wrong = np.zeros(n, dtype=bool)
    if cfg.frame_id:
        wrong |= frames != cfg.frame_id
    if cfg.child_frame_id:
        wrong |= children != cfg.child_frame_id
    non_finite, bad_q, wrong = _first_fail(~finite, bad_q, wrong)
    ok = ~(non_finite | bad_q | wrong)
    x[ok, QUAT] /= norm[ok, None]
    counts.dropped[DropReason.NON_FINITE] = int(non_finite.sum())
    counts.dropped[DropReason.NOT_UNIT_QUATERNION] = int(bad_q.sum())
    counts.dropped[DropReason.WRONG_FRAME] = int(wrong.sum())

    idx = np.flatnonzero(ok)
    accepted, clock = _time_order(t[idx], cfg.clock_jump)
    counts.dropped[DropReason.OUT_OF_ORDER] = int((~accepted).sum())
    clock = clock[accepted]
    ta, xa = t[idx[accepted]], x[idx[accepted]]
    m = ta.size
    counts.accepted = m
    reason = np.full(m, None, dtype=object)
    if m > 1:
        h = np.diff(ta)
        gap = h > cfg.max_gap
        s_a, s_b = xa[:-1], xa[1:]
        predicted = s_a[:, POS] + quat_rotate(s_a[:, QUAT], s_a[:, LIN_VEL]) * h[:, None]
        far = np.linalg.norm(s_b[:, POS] - predicted, axis=1) > cfg.jump_distance
        q_pred = quat_mul(s_a[:, QUAT], quat_from_rotvec(s_a[:, ANG_VEL] * h[:, None]))
        dyaw = yaw_from_quat(s_b[:, QUAT]) - yaw_from_quat(q_pred)
        dyaw = dyaw - 2.0 * np.pi * np.round(dyaw / (2.0 * np.pi))
        turned = np.abs(dyaw) > cfg.jump_yaw
        body = reason[1:]
        body[far | turned] = ResetReason.LOCALISATION_JUMP
        body[gap] = ResetReason.GAP
    reason[clock] = ResetReason.CLOCK_JUMP
    starts = np.flatnonzero(reason != None)  # noqa: E711 - elementwise on an object array
    resets = [Reset(float(ta[i]), reason[i]) for i in starts]
    for r in resets:
        counts.resets[r.reason] += 1
    bounds = [0, *starts.tolist(), m] if m else []
    runs = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi > lo:
            run = _resample_segment(ta[lo:hi], xa[lo:hi], cfg.dt)
            if run.k.size:
                runs.append(run)
    counts.published = sum(r.k.size for r in runs)
    return runs, resets, counts


def resample_odometry(stamps: np.ndarray, states: np.ndarray, frame_ids: np.ndarray, child_frame_ids: np.ndarray,
                      config: IngestConfig = IngestConfig(max_age=0.0, confirm=1), *, engine: str = "vectorized",
                      ) -> tuple[list[GridRun], list[Reset], IngestCounts]:
    """Raw odometry samples (in arrival order) -> grid runs between resets, the resets, the ingest counts.

    Equivalent to pushing every sample through ``OdometryIngest(config)`` without ``now`` (module
    docstring); ``engine="vectorized"`` needs ``config.confirm == 1``.
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine == "vectorized" and config.confirm != 1:
        raise ValueError(f"resample_odometry: engine 'vectorized' transcribes the ingest with confirm = 1, "
                         f"got IngestConfig.confirm = {config.confirm}; use engine 'ingest'")
    frames = np.asarray(frame_ids, dtype=str).reshape(-1)
    children = np.asarray(child_frame_ids, dtype=str).reshape(-1)
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    states = np.asarray(states, dtype=np.float64).reshape(-1, STATE_DIM)
    if not (stamps.size == states.shape[0] == frames.size == children.size):
        raise ValueError(f"resample_odometry: stamps, states and frame ids must have one entry per sample, got "
                         f"{stamps.size}, {states.shape[0]}, {frames.size}, {children.size}")
    run = _runs_vectorized if engine == "vectorized" else _runs_by_ingest
    return run(stamps, states, frames, children, config)


# --- actions ------------------------------------------------------------------------------------------


def hold_actions(grid_stamps: np.ndarray, cmd_stamps: np.ndarray, cmd_actions: np.ndarray, *,
                 timeout: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold: ``(actions (L, 2), known (L,))``; ``actions[k]`` is the latest command stamped at
    or before ``grid_stamps[k]`` (ties: the one logged last), ``known`` is false where there is none
    or it is older than ``timeout``."""
    order = np.argsort(cmd_stamps, kind="stable")
    ct, ca = cmd_stamps[order], cmd_actions[order]
    j = np.searchsorted(ct, grid_stamps + GRID_TOLERANCE, side="right") - 1
    has = j >= 0
    jj = np.maximum(j, 0)
    known = has & (grid_stamps - ct[jj] <= timeout + GRID_TOLERANCE)
    actions = np.where(known[:, None], ca[jj], 0.0)
    return actions, known


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[lo, hi)`` of the runs of true values."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


# --- one bag -------------------------------------------------------------------------------------------


def read_bag_commands(bag, config: ToDatasetConfig) -> tuple[CommandArrays, str, dict[str, int]]:
    """The bag's applied commands (module docstring, step 2): ``(commands, source, message counts)``,
    ``source`` one of ``cmd``, ``teleop``, ``cmd+teleop`` or ``pwm``. ``BagError`` names every topic tried."""
    def present(topic: str) -> bool:
        return bool(topic) and topic in bag.topics and bag.topics[topic].count > 0

    counts: dict[str, int] = {}
    if config.commands in ("auto", "cmd"):
        auto = read_commands(bag, config.cmd_topic) if present(config.cmd_topic) else None
        teleop = read_commands(bag, config.teleop_topic) if present(config.teleop_topic) else None
        if auto is not None or teleop is not None:
            if auto is not None:
                counts["cmd_messages"] = int(auto.stamps.size)
            if teleop is not None:
                counts["teleop_messages"] = int(teleop.stamps.size)
            source = "+".join(n for n, c in (("cmd", auto), ("teleop", teleop)) if c is not None)
            return merge_commands(auto, teleop, timeout=config.teleop_timeout), source, counts
        if config.commands == "cmd" or not present(config.pwm_topic):
            tried = ", ".join(t for t in (config.cmd_topic, config.teleop_topic) if t)
            more = f", nor pulse widths on {config.pwm_topic}" if config.commands == "auto" else ""
            have = ", ".join(bag.topics) or "none"
            raise BagError(f"bag {bag.path}: commands missing: none on {tried}{more} (topics: {have})")
    stamps, pulses = read_pulses(bag, config.pwm_topic)
    counts["pwm_messages"] = int(stamps.size)
    actions = np.array([plant_command(Pulses(float(e), float(s)), config.actuation) for e, s in pulses],
                       dtype=np.float64).reshape(-1, 2)
    return CommandArrays(stamps, actions), "pwm", counts


def bag_to_segments(bag_path: str | os.PathLike, config: ToDatasetConfig = ToDatasetConfig(),
                    ) -> tuple[list[Segment], ConversionReport]:
    """The kept segments of one bag and the report of what was kept and dropped (module docstring).

    Never raises for bad bag content: a bag that cannot give a segment has its reasons in
    ``report.problems`` and returns no segment.
    """
    report = ConversionReport(bag=str(bag_path))
    try:
        bag = open_bag(bag_path)
    except BagError as exc:
        report.problems.append(str(exc))
        return [], report
    with bag:
        try:
            odom = read_odometry(bag, config.odom_topic)
            report.counts["odom_messages"] = int(odom.stamps.size)
            cmds, source, message_counts = read_bag_commands(bag, config)
            report.counts.update(message_counts)
            report.commands = source
        except BagError as exc:
            report.problems += bag.problems
            report.problems.append(str(exc))
            report.lost = [d.as_dict() for d in bag.damage if d.loses_data]
            return [], report
        report.problems += bag.problems
        report.lost = [d.as_dict() for d in bag.damage if d.loses_data]
    dt = config.dt
    runs, resets, counts = resample_odometry(odom.stamps, odom.states, odom.frame_ids, odom.child_frame_ids,
                                             config.ingest, engine=config.engine)
    report.counts.update(counts.as_dict())
    report.splits = [(r.stamp, r.reason.value) for r in resets]
    for reason, n in counts.dropped.items():
        if n:
            expect = (f" (expected {config.ingest.frame_id!r} / {config.ingest.child_frame_id!r}; "
                      f"ToDatasetConfig.ingest sets them)" if reason is DropReason.WRONG_FRAME else "")
            report.problems.append(f"bag {bag_path}: topic {config.odom_topic}: dropped {n} of {odom.stamps.size} "
                                   f"samples: {reason.value}{expect}")
    segments: list[Segment] = []
    for run in runs:
        g = run.k * dt
        actions, known = hold_actions(g, cmds.stamps, cmds.actions, timeout=config.cmd_timeout)
        for lo, hi in _spans(~known):
            report.dropped.append(Dropped("no_command", float(g[lo]), float(g[hi - 1]), hi - lo))
        for lo, hi in _spans(known):
            if hi - lo < config.min_steps:
                report.dropped.append(Dropped("short", float(g[lo]), float(g[hi - 1]), hi - lo))
                continue
            segments.append(Segment(g[lo:hi].copy(), run.states[lo:hi], actions[lo:hi]))
            report.kept.append((float(g[lo]), float(g[hi - 1]), hi - lo))
    span = config.history + config.horizon
    report.counts["windows"] = sum(s.stamps.size - span for s in segments)
    if not segments:
        report.problems.append(f"bag {bag_path}: nothing usable: no segment of at least {config.min_steps} grid "
                               f"states with odometry on {config.odom_topic} and commands ({report.commands})")
    report.dropped.sort(key=lambda d: d.start)
    return segments, report


def cut_trajectories(length: int, *, steps: int, span: int) -> list[int]:
    """Start indices of the pieces of at most ``steps`` states cut from a segment of ``length`` states so
    that every window of ``span + 1`` states lies in exactly one (module docstring, step 3). The piece at
    ``start`` holds ``min(steps, length - start)`` states, at least ``span + 1``; none if ``length <= span``."""
    if length <= span:
        return []
    stride = steps - span
    # The last piece starts at the first multiple of P from which the segment's end is within T states.
    return list(range(0, length - steps + stride, stride)) if length > steps else [0]


# --- many bags into a corpus ----------------------------------------------------------------------------


def bags_to_dataset(bags: Iterable[str | os.PathLike], out_dir: str | os.PathLike, *, terrain: str | None = None,
                    config: ToDatasetConfig = ToDatasetConfig(), show_progress: bool = True,
                    overwrite: bool = False, shard_trajectories: int = 1024) -> dict[str, Any]:
    """Convert ``bags`` into one corpus at ``out_dir`` (the format of ``optcar generate``); returns the summary.

    Labels per trajectory: ``terrain`` (``terrain`` or ``"unknown"``), ``model`` (``"real"``), ``bag``
    (the bag's name), ``segment`` (its number in the whole conversion) and ``start_s`` (the first
    state's stamp). What the bags lost (``ConversionReport.lost``, each record with its ``bag``) goes
    into the manifest's ``lost`` and makes it ``"complete": false``; the summary has both too.
    ``BagError`` if no bag gives a segment; nothing is written then.
    """
    from ..summary import progress

    bags = [Path(b) for b in bags]
    if not bags:
        raise ValueError("bags_to_dataset: no bag given")
    start = time.perf_counter()
    results = []
    for path in progress(bags, desc="bags", unit="bag", disable=not show_progress):
        results.append((path, *bag_to_segments(path, config)))
    reports = [r for _, _, r in results]
    if not any(segs for _, segs, _ in results):
        raise BagError("nothing usable in " + ", ".join(map(str, bags)) + " (the problems above say why)",
                       problems=[p for r in reports for p in r.problems])
    lost = [{"bag": r.bag, **entry} for r in reports for entry in r.lost]
    span = config.history + config.horizon
    metadata = {"generator": "optcar bag to-dataset", "optcar_version": __version__, "dt": config.dt,
                "terrain": terrain or "unknown", "vehicle": "real", "bags": [str(b) for b in bags],
                "config": record_to_mapping(config)}
    writer = CorpusWriter(out_dir, shard_trajectories=shard_trajectories, metadata=metadata, overwrite=overwrite,
                          lost=lost)
    stored, number = 0, 0
    with writer:
        for path, segments, _ in results:
            for seg in segments:
                length = seg.stamps.size
                starts = np.asarray(cut_trajectories(length, steps=config.steps, span=span), dtype=np.int64)
                lengths = np.minimum(config.steps, length - starts)
                # Past a short piece's end the index repeats its last state; the writer pads it anyway.
                idx = np.minimum(starts[:, None] + np.arange(config.steps), length - 1)
                writer.add(seg.states[idx], seg.actions[idx], lengths=lengths,
                           labels={"terrain": terrain or "unknown", "model": "real", "bag": path.name,
                                   "segment": number, "start_s": seg.stamps[starts]})
                stored += int((lengths - span).sum())
                number += 1
    corpus = open_corpus(out_dir)
    elapsed = time.perf_counter() - start
    recorded = sum(r.kept[-1][1] - r.kept[0][0] for r in reports if r.kept)
    odom_messages = sum(r.counts.get("odom_messages", 0) for r in reports)
    return {
        "command": "bag to-dataset",
        "out": str(out_dir),
        "bags": len(bags),
        "usable_bags": sum(r.usable for r in reports),
        "segments": number,
        "trajectories": corpus.n_trajectories,
        "steps": corpus.steps,
        "dt": config.dt,
        "windows": sum(r.counts.get("windows", 0) for r in reports),
        "stored_windows": stored,
        "kept_seconds": sum((n - 1) * config.dt for r in reports for _, _, n in r.kept),
        "dropped_seconds": sum(d.steps * config.dt for r in reports for d in r.dropped),
        "recorded_span_s": recorded,
        "odom_messages": odom_messages,
        "elapsed_s": elapsed,
        "manifest_hash": corpus.manifest_hash,
        "complete": corpus.complete,
        "lost": lost,
        "terrain": terrain or "unknown",
        "reports": [r.as_dict() for r in reports],
    }
