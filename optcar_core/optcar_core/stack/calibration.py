r"""Calibration of the ESC and servo pulse-width maps: a sweep plan, a recorder and the fits.

The pwm_output node's ``mode: calibrate`` plays a plan, records odometry and fits the maps of
``control.pwm`` (``EscMap.v_full`` / ``v_reverse`` and ``ServoMap.steer_max`` / ``pulses.neutral_us``).
Everything but the ROS wiring is here.

**Plan.** ``calibration_plan`` lays ``Hold``\ s on a time axis ``t`` (s) that starts at 0 with the
first odometry sample::

    neutral | esc e_1 | neutral | ... | esc e_n | neutral | [reverse r_1 | neutral | ...] |
    servo u_1 | neutral | ... | servo u_m | neutral

Each level is held ``hold_s``; ``settle_s`` at neutral (both pulses) precedes every level and ends
the plan, so the car rolls to rest between levels and can be stopped there. An ESC hold drives the
effort ``e`` with the servo at neutral; a servo hold drives the servo at the unit level ``u`` in
[-1, 1] (``PulseRange.from_unit`` of the servo's range) with the ESC at ``servo_effort``. The pulses
come from the *assumed* actuation, the one being calibrated. ``pulses_at(plan, t)`` is neutral before
the start and after the end (the plan starts and ends with a neutral hold).

**Steady state.** Only the last ``steady_fraction`` (default half) of each hold counts: the window
``[end - f (end - start), end)``. Per hold: ``v`` the mean body ``v_long``, ``r`` the mean yaw rate,
the curvature ``kappa = r / v`` (ratio of the means: robust to noise) and the steering angle of a
kinematic bicycle, ``delta = atan(L kappa)`` with ``L`` the wheelbase (the rear axle does not slip
sideways, so ``tan(delta) = L r / v_long`` exactly, whatever the CoM position; tire slip makes it read
low, e.g. by ~6 % at 0.35 rad on the terrain plant, whose spool fights the turn). ``drift`` is the change
over the window of a straight line fitted to ``v_long`` (ESC holds) or to the per-sample angle
(servo holds); more than ``steady_tolerance`` of the value means the hold was too short.

**ESC fit.** Forward: ``v = v_full (e - e0)``, least squares over the levels where the car moved
(``|v| >= min_speed``; a level inside the deadband is left out, with a warning). ``e0`` is the
deadband (rolling resistance, ESC dead zone) and ``neutral_offset_us = EscMap.to_us(e0) - neutral_us``
the pulse at which the car starts to move. Reverse (levels ``e < 0``): ``v = v_reverse (e - e0)`` alike.
``suggested_actuation`` applies ``v_full`` and ``v_reverse`` but not the offset: a shifted ESC neutral
would also be what the watchdog sends as "stop". Trim the ESC itself or raise ``gains.kp`` instead.

**Servo fit.** The servo map itself: ``delta = S unit(us; n)``, where ``unit`` is ``PulseRange.to_unit``
of the servo's ``min_us``/``max_us`` with the neutral ``n``. The neutral (straight ahead) is searched on
a 1 us grid over (min_us, max_us), then on a 0.01 us grid around the best, for the least-squares fit with
one slope per side (closed-form for each ``n``: ``S = sum x delta / sum x^2`` with ``x = unit(us; n)``
over that side), so that a servo whose sides differ still gets its zero crossing right; with only two
distinct pulses both sides share one slope (one slope each would fit any ``n``). At that ``n``:
``steer_max = S`` fitted over both sides (the map has one), ``steer_max_left`` (at ``min_us``) and
``steer_max_right`` (at ``max_us``) over each side alone, the trim ``trim_us = n - neutral_us`` and
``u0 = unit(n)`` of the assumed map. A left/right difference over ``asymmetry_tolerance`` is a warning.

Each fit reports R^2 and the residual RMS (m/s, rad). Warnings name the hold: too few steady samples,
not settled, no motion, non-monotonic response, poor fit.

**Files** (``write_outputs``): ``calibration.yaml``, the ``actuation:`` block of the suggested maps
nested as in ``optcar_ros/config/vehicle.yaml`` (``/**: ros__parameters: actuation:``, so that it can be
given as a second ``--params-file``), with the fit summary as comments; ``samples.csv`` with columns
``t, v_long, yaw_rate, hold, kind, level, esc_us, servo_us, steady``; ``calibration.png``
(``plot_calibration``). An aborted run writes the samples and the plot only.
"""

from __future__ import annotations

import bisect
import csv
import dataclasses
import math
import os
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import numpy as np
import yaml

from ..config import bounded, check_bounds
from ..control.pwm import ActuationConfig, Pulses, esc_effort, slew_toward
from ..defaults import DT

__all__ = ["CalibrationConfig", "Hold", "HOLD_KINDS", "calibration_plan", "plan_duration", "pulses_at",
           "hold_index", "steady_window", "straight_distance", "CalibrationSample", "CalibrationRecorder",
           "HoldStats", "EscFit", "ServoFit", "CalibrationResult", "fit_calibration", "suggested_actuation",
           "actuation_yaml", "format_result", "write_samples_csv", "plot_calibration", "write_outputs",
           "CalibrationStep", "CalibrationRun", "RUN_STATES", "SAMPLES_CSV", "CALIBRATION_YAML", "CALIBRATION_PNG"]

HOLD_KINDS = ("neutral", "esc", "servo")
RUN_STATES = ("waiting", "running", "done", "aborted")
SAMPLES_CSV, CALIBRATION_YAML, CALIBRATION_PNG = "samples.csv", "calibration.yaml", "calibration.png"
_SERVO_DRIFT_FLOOR = 0.1  # rad: the angle drift of a near-straight servo hold is judged against this much
_MIN_R2 = 0.95


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class CalibrationConfig:
    """The sweep and the fit settings; every field is a YAML key and a ``calibration.`` node parameter."""

    esc_levels: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5)   # forward efforts in (0, max_effort]
    reverse: bool = False              # also sweep reverse_levels (a brake-then-reverse ESC brakes on the first)
    reverse_levels: tuple[float, ...] = (-0.2, -0.3)             # efforts in [-max_effort, 0)
    servo_levels: tuple[float, ...] = (-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0)  # unit levels
    servo_effort: float = bounded(0.15, 0.01, 1.0)  # ESC effort during the servo holds (at most max_effort)
    hold_s: float = bounded(4.0, 0.05, 600.0)  # s per level; 2 s into a level the terrain plant's speed is ~4 % short
    # of steady state (ESC lag 0.25 s, drive time constant m / C_a ~ 0.5 s): the last half of 4 s passes
    # the 5 % drift check, 3 s holds do not
    settle_s: float = bounded(2.0, 0.01, 600.0)  # s at neutral before each level and at the end
    steady_fraction: float = bounded(0.5, 0.05, 1.0)  # the last this much of each hold is the steady state
    max_effort: float = bounded(0.6, 0.01, 1.0)  # safety cap: a level beyond it is refused
    wheelbase: float = bounded(0.54, 0.05, 5.0)  # m, l_f + l_r of the DBM vehicle (vehicles/target.yaml)
    min_samples: int = bounded(10, 2, 1_000_000)  # steady samples a hold needs to count
    # m/s: slower is "did not move" (inside the deadband; no curvature)
    min_speed: float = bounded(0.2, 0.001, 10.0)
    steady_tolerance: float = bounded(0.05, 0.001, 1.0)  # drift over the steady window, as a fraction of the value
    # left/right steer_max difference, as a fraction of their mean
    asymmetry_tolerance: float = bounded(0.03, 0.001, 1.0)

    def __post_init__(self) -> None:
        def fail(name: str, why: str) -> None:
            raise ValueError(f"CalibrationConfig.{name} {why}, got {getattr(self, name)!r}")

        check_bounds(self)
        if not isinstance(self.reverse, bool):
            fail("reverse", "must be true or false")
        cap = self.max_effort
        checks = {"esc_levels": (lambda v: 0.0 < v <= cap, f"in (0, max_effort = {cap:g}]"),
                  "reverse_levels": (lambda v: -cap <= v < 0.0, f"in [-max_effort = {-cap:g}, 0)"),
                  "servo_levels": (lambda v: -1.0 <= v <= 1.0, "in [-1, 1]")}
        for name, (ok, where) in checks.items():
            levels = getattr(self, name)
            if not isinstance(levels, (tuple, list)) or not levels:
                fail(name, "must be a non-empty list of levels")
            if not all(_number(v) and ok(v) for v in levels):
                fail(name, f"must hold numbers {where}")
            if len(set(levels)) != len(levels):
                fail(name, "must not repeat a level")
        if self.servo_effort > cap:
            fail("servo_effort", f"must not exceed max_effort = {cap:g}")


class Hold(NamedTuple):
    """One constant-pulse interval of the plan: ``start <= t < end`` (s from the plan's start)."""

    start: float
    end: float
    kind: str           # "neutral", "esc" (forward or reverse: the sign of level) or "servo"
    level: float        # effort (esc), servo unit level (servo), 0 (neutral)
    esc_us: float
    servo_us: float

    @property
    def pulses(self) -> Pulses:
        return Pulses(self.esc_us, self.servo_us)


def calibration_plan(config: CalibrationConfig, actuation: ActuationConfig) -> list[Hold]:
    """The holds, in time order, with the pulses of the assumed ``actuation`` (module docstring)."""
    esc, servo = actuation.esc, actuation.servo
    neutral = Pulses(esc.pulses.neutral_us, servo.pulses.neutral_us)
    levels = [("esc", e, Pulses(esc.to_us(e), neutral.servo_us)) for e in config.esc_levels]
    if config.reverse:
        levels += [("esc", e, Pulses(esc.to_us(e), neutral.servo_us)) for e in config.reverse_levels]
    drive = esc.to_us(config.servo_effort)
    levels += [("servo", u, Pulses(drive, servo.pulses.from_unit(u))) for u in config.servo_levels]
    plan, t = [], 0.0
    for kind, level, pulses in levels:
        plan.append(Hold(t, t + config.settle_s, "neutral", 0.0, *neutral))
        t += config.settle_s
        plan.append(Hold(t, t + config.hold_s, kind, float(level), *pulses))
        t += config.hold_s
    plan.append(Hold(t, t + config.settle_s, "neutral", 0.0, *neutral))
    return plan


def plan_duration(plan: Sequence[Hold]) -> float:
    return plan[-1].end if plan else 0.0


def hold_index(plan: Sequence[Hold], t: float) -> int:
    """The index of the hold active at ``t``, or -1 before the start and from the end on."""
    if not plan or not (plan[0].start <= t < plan[-1].end):
        return -1
    return bisect.bisect_right([h.start for h in plan], t) - 1


def pulses_at(plan: Sequence[Hold], t: float) -> Pulses:
    """The pulses to hold at ``t``: the active hold's, neutral (the first and last hold's) outside."""
    if not plan:
        raise ValueError("pulses_at: the plan is empty")
    i = hold_index(plan, t)
    if i >= 0:
        return plan[i].pulses
    return plan[0].pulses if t < plan[0].start else plan[-1].pulses


def steady_window(hold: Hold, fraction: float) -> tuple[float, float]:
    """``[t0, t1)``: the last ``fraction`` of the hold."""
    return hold.end - fraction * (hold.end - hold.start), hold.end


def straight_distance(plan: Sequence[Hold], actuation: ActuationConfig) -> float:
    """About how far (m) the ESC holds drive, at the assumed ``v_full`` / ``v_reverse``: the free straight
    the car needs (the servo holds drive circles at ``servo_effort``)."""
    esc = actuation.esc
    return sum(abs(h.level) * (esc.v_full if h.level > 0 else esc.v_reverse) * (h.end - h.start)
               for h in plan if h.kind == "esc")


# --------------------------------------------------------------------------- recording


class CalibrationSample(NamedTuple):
    t: float            # s from the plan's start
    v_long: float       # m/s, body frame
    yaw_rate: float     # rad/s
    hold: int           # the plan index active at t, -1 outside the plan


class CalibrationRecorder:
    """Collects odometry samples and labels each with the hold active at its time."""

    def __init__(self, plan: Sequence[Hold]):
        self.plan = list(plan)
        self._starts = [h.start for h in self.plan]
        self.samples: list[CalibrationSample] = []
        self.refused = 0

    def add(self, t: float, v_long: float, yaw_rate: float) -> CalibrationSample | None:
        """Record one sample (``None``, counted in ``refused``, for a non-finite one)."""
        if not all(_number(v) for v in (t, v_long, yaw_rate)):
            self.refused += 1
            return None
        inside = self.plan and self.plan[0].start <= t < self.plan[-1].end
        index = bisect.bisect_right(self._starts, t) - 1 if inside else -1
        sample = CalibrationSample(float(t), float(v_long), float(yaw_rate), index)
        self.samples.append(sample)
        return sample

    def __len__(self) -> int:
        return len(self.samples)


# --------------------------------------------------------------------------- fitting


class HoldStats(NamedTuple):
    """The steady state of one level hold (NaN where undefined)."""

    index: int          # type: ignore[assignment]  # into the plan (a field named like tuple.index)
    kind: str           # "esc" or "servo"
    level: float
    esc_us: float
    servo_us: float
    samples: int        # in the steady window
    v_long: float       # mean, m/s
    yaw_rate: float     # mean, rad/s
    curvature: float    # yaw_rate / v_long, 1/m (NaN below min_speed)
    angle: float        # atan(wheelbase * curvature), rad
    drift: float        # change over the window of v_long (esc, m/s) or of the angle (servo, rad)


class EscFit(NamedTuple):
    """``v = scale (e - e0)``: ``scale`` is v_full (forward) or v_reverse."""

    scale: float            # m/s per unit effort
    e0: float               # deadband, effort
    neutral_offset_us: float  # EscMap.to_us(e0) - neutral_us: where the car starts to move
    r2: float
    rms: float              # residual RMS, m/s
    levels: int             # levels in the fit


class ServoFit(NamedTuple):
    """``angle = steer_max * unit(us; neutral_us)`` with the servo's own min_us/max_us."""

    steer_max: float        # rad at max_us (joint fit of both sides)
    neutral_us: float       # the trimmed neutral: straight ahead
    u0: float               # the trim as a unit level of the assumed map
    trim_us: float          # neutral_us - assumed neutral_us
    steer_max_left: float   # rad at min_us, fitted on the left side alone (NaN without a left level)
    steer_max_right: float  # rad at max_us, right side alone
    r2: float
    rms: float              # residual RMS, rad
    levels: int
    reversed: bool = False  # the angle falls with the pulse width: a reversed servo (suggests servo.reversed)


class CalibrationResult(NamedTuple):
    holds: tuple[HoldStats, ...]
    esc: EscFit | None          # None: no fit (a warning says why)
    reverse: EscFit | None
    servo: ServoFit | None
    warnings: tuple[str, ...]


def _line(t: np.ndarray, y: np.ndarray) -> float:
    """The change of a least-squares line over ``t``'s span (0 with fewer than 3 points)."""
    if len(t) < 3 or np.ptp(t) <= 0.0:
        return 0.0
    slope = np.polyfit(t, y, 1)[0]
    return float(slope * np.ptp(t))


def _label(h: Hold | HoldStats) -> str:
    return f"{h.kind} {h.level:+.2f}"


def _hold_stats(i: int, hold: Hold, t: np.ndarray, v: np.ndarray, r: np.ndarray,
                config: CalibrationConfig) -> HoldStats:
    t0, t1 = steady_window(hold, config.steady_fraction)
    m = (t >= t0) & (t < t1)
    n = int(m.sum())
    nan = math.nan
    if n == 0:
        return HoldStats(i, hold.kind, hold.level, hold.esc_us, hold.servo_us, 0, nan, nan, nan, nan, nan)
    tw, vw, rw = t[m], v[m], r[m]
    v_mean, r_mean = float(vw.mean()), float(rw.mean())
    curvature = angle = nan
    if abs(v_mean) >= config.min_speed:
        curvature = r_mean / v_mean
        angle = math.atan(config.wheelbase * curvature)
    if hold.kind == "esc":
        drift = _line(tw, vw)
    else:
        moving = np.abs(vw) >= config.min_speed
        drift = _line(tw[moving], np.arctan(config.wheelbase * rw[moving] / vw[moving])) if moving.any() else nan
    return HoldStats(i, hold.kind, hold.level, hold.esc_us, hold.servo_us, n, v_mean, r_mean, curvature, angle, drift)


def _r2_rms(y: np.ndarray, residual: np.ndarray) -> tuple[float, float]:
    ss_tot = float(((y - y.mean()) ** 2).sum())
    ss_res = float((residual ** 2).sum())
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0.0 else math.nan
    return r2, math.sqrt(ss_res / len(y))


def _fit_esc(stats: list[HoldStats], actuation: ActuationConfig, config: CalibrationConfig, *,
             forward: bool, warnings: list[str]) -> EscFit | None:
    name, scale_name = ("forward", "v_full") if forward else ("reverse", "v_reverse")
    sign = 1.0 if forward else -1.0
    holds = sorted((s for s in stats if s.kind == "esc" and (s.level > 0) == forward), key=lambda s: s.level)
    if not holds:
        return None
    moving = []
    for s in holds:
        if sign * s.v_long < config.min_speed:
            warnings.append(f"{_label(s)}: steady speed {s.v_long:.3f} m/s is below min_speed "
                            f"{config.min_speed:g} m/s (inside the deadband): left out of the {name} fit")
        else:
            moving.append(s)
    if all(sign * s.v_long <= -config.min_speed for s in holds):
        warnings.append(f"esc {name}: the car moved the other way at every {name} level: a reversed ESC? "
                        f"(actuation.esc.reversed: {str(not actuation.esc.reversed).lower()})")
    # inside the deadband equal (zero) speeds are expected; above it each level must be faster
    speeds, moved = [s.v_long for s in holds], [s.v_long for s in moving]
    if any(b < a for a, b in zip(speeds, speeds[1:])) or any(b <= a for a, b in zip(moved, moved[1:])):
        warnings.append(f"esc {name}: the steady speed does not grow with the effort ("
                        + ", ".join(f"{s.level:+.2f}: {s.v_long:.3f} m/s" for s in holds)
                        + "): non-monotonic response")
    if len(moving) < 2:
        warnings.append(f"esc {name}: {len(moving)} level(s) with motion, 2 needed: no fit, {scale_name} "
                        "keeps its assumed value")
        return None
    e = np.array([esc_effort(s.esc_us, actuation.esc) for s in moving])
    v = np.array([s.v_long for s in moving])
    slope, intercept = np.polyfit(e, v, 1)
    if not slope > 0.0:
        warnings.append(f"esc {name}: the fitted {scale_name} is {slope:.3f} m/s (not positive): no fit")
        return None
    e0 = -intercept / slope
    r2, rms = _r2_rms(v, v - (slope * e + intercept))
    if r2 < _MIN_R2:
        warnings.append(f"esc {name}: poor linear fit (R^2 = {r2:.3f}): the ESC may not be linear in effort")
    offset = actuation.esc.to_us(e0) - actuation.esc.pulses.neutral_us
    return EscFit(float(slope), float(e0), float(offset), r2, rms, len(moving))


def _servo_sse(us: np.ndarray, angle: np.ndarray, neutral: np.ndarray, lo: float, hi: float, *, sides: bool):
    """For each candidate neutral (rows): the SSE of the best map, with one slope per side (``sides``)
    or one slope for both, and ``x = unit(us; neutral)``."""
    n = neutral[:, None]
    x = np.where(us[None, :] >= n, (us[None, :] - n) / (hi - n), (us[None, :] - n) / (n - lo))
    masks = (x < 0.0, x >= 0.0) if sides else (np.ones_like(x, dtype=bool),)
    sse = np.full(len(neutral), float((angle ** 2).sum()))
    for m in masks:
        sxx = np.where(m, x * x, 0.0).sum(axis=1)
        sxa = np.where(m, x * angle[None, :], 0.0).sum(axis=1)
        sse -= np.divide(sxa * sxa, sxx, out=np.zeros_like(sxx), where=sxx > 0.0)
    return sse, x


def _fit_servo(stats: list[HoldStats], actuation: ActuationConfig, config: CalibrationConfig,
               warnings: list[str]) -> ServoFit | None:
    holds = sorted((s for s in stats if s.kind == "servo"), key=lambda s: s.level)
    if not holds:
        return None
    valid = []
    for s in holds:
        if math.isnan(s.angle):
            warnings.append(f"{_label(s)}: steady speed {s.v_long:.3f} m/s is below min_speed "
                            f"{config.min_speed:g} m/s: no curvature (raise servo_effort)")
        else:
            valid.append(s)
    # A reversed servo (the angle falls with the pulse width) is common and no fault: the fit runs on the
    # mirrored angles, and the result suggests servo.reversed. The levels are pulses of the servo's range
    # (from_unit), whatever the assumed map's reversal.
    us_all = np.array([s.servo_us for s in valid], dtype=float)
    a_all = np.array([s.angle for s in valid], dtype=float)
    reversed_ = len(valid) >= 2 and float(((us_all - us_all.mean()) * a_all).sum()) < 0.0
    flip = -1.0 if reversed_ else 1.0
    angles = [flip * s.angle for s in valid]
    if any(b - a <= 0.0 for a, b in zip(angles, angles[1:])):
        warnings.append("servo: the steering angle does not grow with the level ("
                        + ", ".join(f"{s.level:+.2f}: {s.angle:.4f} rad" for s in valid)
                        + "): non-monotonic response (slip, or a loose linkage)")
    if len(valid) < 2 or len({s.servo_us for s in valid}) < 2:
        warnings.append(f"servo: {len(valid)} level(s) with a curvature, 2 needed: no fit, the servo map "
                        "keeps its assumed values")
        return None
    pulses = actuation.servo.pulses
    lo, hi = pulses.min_us, pulses.max_us
    us = np.array([s.servo_us for s in valid])
    a = flip * np.array([s.angle for s in valid])
    if not ((us > lo) & (us < hi)).any():
        # unit(min_us) = -1 and unit(max_us) = +1 whatever the neutral: the end levels alone cannot see a trim
        warnings.append("servo: only the end levels (min_us, max_us) were measured: the trim is not observable, "
                        "neutral_us keeps its assumed value (add a level near 0)")
        neutral = pulses.neutral_us
        x = _servo_sse(us, a, np.array([neutral]), lo, hi, sides=False)[1][0]
    else:
        # one slope per side keeps the zero crossing (straight ahead) where it is on a servo whose sides
        # differ; with two pulses only that is undetermined, so both sides share the slope
        sides = len(set(us.tolist())) >= 3
        coarse = np.arange(math.floor(lo) + 1.0, math.ceil(hi), 1.0)
        coarse = coarse[(coarse > lo) & (coarse < hi)]
        best = coarse[int(np.argmin(_servo_sse(us, a, coarse, lo, hi, sides=sides)[0]))]
        fine = np.arange(best - 1.0, best + 1.0 + 1e-9, 0.01)
        fine = fine[(fine > lo + 1.0) & (fine < hi - 1.0)]
        sse, x_all = _servo_sse(us, a, fine, lo, hi, sides=sides)
        k = int(np.argmin(sse))
        neutral, x = float(fine[k]), x_all[k]
        if not lo + 0.1 * (hi - lo) < neutral < hi - 0.1 * (hi - lo):
            warnings.append(f"servo: the straight-ahead pulse fits at {neutral:.1f} us, at the edge of "
                            f"[{lo:g}, {hi:g}] us: implausible, neutral_us keeps its assumed value")
            neutral = pulses.neutral_us
            x = _servo_sse(us, a, np.array([neutral]), lo, hi, sides=False)[1][0]
    steer_max = float((x * a).sum() / (x * x).sum())
    if not steer_max > 0.0:
        warnings.append(f"servo: the fitted steer_max is {steer_max:.4f} rad: no fit")
        return None

    def side(mask: np.ndarray) -> float:
        return float((x[mask] * a[mask]).sum() / (x[mask] ** 2).sum()) if (mask & (x != 0.0)).any() else math.nan

    left, right = side(x < 0.0), side(x > 0.0)
    if math.isfinite(left) and math.isfinite(right):
        gap = abs(right - left) / (0.5 * (left + right))
        if gap > config.asymmetry_tolerance:
            warnings.append(f"servo: left and right differ by {100 * gap:.1f} % (steer_max {left:.4f} rad at "
                            f"min_us, {right:.4f} rad at max_us): the map has one steer_max, the joint fit "
                            f"{steer_max:.4f} rad; check the linkage and the end points")
    r2, rms = _r2_rms(a, a - steer_max * x)
    if r2 < _MIN_R2:
        warnings.append(f"servo: poor fit of the servo map (R^2 = {r2:.3f})")
    return ServoFit(steer_max, neutral, float(pulses.to_unit(neutral)), neutral - pulses.neutral_us, left, right,
                    r2, rms, len(valid), bool(reversed_))


def fit_calibration(samples: Iterable[CalibrationSample], plan: Sequence[Hold], actuation: ActuationConfig,
                    config: CalibrationConfig) -> CalibrationResult:
    """Steady state per hold and the ESC (forward, reverse) and servo fits (module docstring)."""
    rows = [(s.t, s.v_long, s.yaw_rate) for s in samples]
    data = np.array(rows, dtype=float).reshape(-1, 3)
    t, v, r = data.T
    warnings: list[str] = []
    stats = [_hold_stats(i, h, t, v, r, config) for i, h in enumerate(plan) if h.kind != "neutral"]
    usable = []
    for s in stats:
        if s.samples < config.min_samples:
            warnings.append(f"{_label(s)} (hold {s.index}): {s.samples} steady sample(s), fewer than min_samples "
                            f"{config.min_samples}: left out (lengthen hold_s, or the run was cut short)")
            continue
        usable.append(s)
        if s.kind == "esc":
            scale = max(abs(s.v_long), config.min_speed)
            if abs(s.drift) > config.steady_tolerance * scale:
                warnings.append(f"{_label(s)}: v_long changed by {s.drift:+.3f} m/s over the steady window "
                                f"({100 * abs(s.drift) / scale:.1f} %): speed not settled, lengthen hold_s")
        elif math.isfinite(s.drift):
            if abs(s.drift) > config.steady_tolerance * max(abs(s.angle), _SERVO_DRIFT_FLOOR):
                warnings.append(f"{_label(s)}: the steering angle changed by {s.drift:+.4f} rad over the steady "
                                "window: not settled, lengthen hold_s")
    esc = _fit_esc(usable, actuation, config, forward=True, warnings=warnings)
    reverse = _fit_esc(usable, actuation, config, forward=False, warnings=warnings)
    servo = _fit_servo(usable, actuation, config, warnings)
    return CalibrationResult(tuple(stats), esc, reverse, servo, tuple(warnings))


def suggested_actuation(result: CalibrationResult, actuation: ActuationConfig) -> ActuationConfig:
    """``actuation`` with the fitted ``esc.v_full``, ``esc.v_reverse``, ``servo.steer_max`` and
    ``servo.pulses.neutral_us`` (each only where its fit exists); the ESC neutral is left alone."""
    esc, servo = actuation.esc, actuation.servo
    if result.esc is not None:
        esc = dataclasses.replace(esc, v_full=round(result.esc.scale, 3))
    if result.reverse is not None:
        esc = dataclasses.replace(esc, v_reverse=round(result.reverse.scale, 3))
    if result.servo is not None:
        pulses = dataclasses.replace(servo.pulses, neutral_us=round(result.servo.neutral_us, 1))
        servo = dataclasses.replace(servo, pulses=pulses, steer_max=round(result.servo.steer_max, 4),
                                    reversed=result.servo.reversed)
    return dataclasses.replace(actuation, esc=esc, servo=servo)


def _typed_mapping(record) -> dict:
    """``record_to_mapping`` with every ``float`` field written as a float: a ROS parameter declared as a
    double refuses ``1100`` (an integer) from a parameters file."""
    hints = typing.get_type_hints(type(record))
    out: dict[str, typing.Any] = {}
    for f in dataclasses.fields(record):
        value = getattr(record, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = _typed_mapping(value)
        elif hints[f.name] is float:
            out[f.name] = float(value)
        else:
            out[f.name] = value
    return out


def actuation_yaml(actuation: ActuationConfig, *, comments: Iterable[str] = ()) -> str:
    """The ``actuation:`` block nested as in vehicle.yaml (``/**: ros__parameters:``), ``comments`` first."""
    body = yaml.safe_dump({"/**": {"ros__parameters": {"actuation": _typed_mapping(actuation)}}},
                          sort_keys=False, default_flow_style=False)
    head = "".join(f"# {line}\n" if line else "#\n" for c in comments for line in c.splitlines() or [""])
    return head + body


def format_result(result: CalibrationResult, actuation: ActuationConfig) -> str:
    """A few lines for people: the fits against the assumed values, then the warnings."""
    esc, servo = actuation.esc, actuation.servo
    lines = []
    for name, fit, assumed in (("v_full", result.esc, esc.v_full), ("v_reverse", result.reverse, esc.v_reverse)):
        if fit is not None:
            lines.append(f"esc {name} = {fit.scale:.3f} m/s (assumed {assumed:g}), deadband e0 = {fit.e0:+.4f} "
                         f"(neutral offset {fit.neutral_offset_us:+.1f} us, not applied), R^2 = {fit.r2:.4f}, "
                         f"RMS {fit.rms:.3f} m/s over {fit.levels} levels")
    if result.servo is not None:
        f = result.servo
        lines.append(f"servo steer_max = {f.steer_max:.4f} rad (assumed {servo.steer_max:g}; "
                     f"left {f.steer_max_left:.4f}, right {f.steer_max_right:.4f}), "
                     f"neutral_us = {f.neutral_us:.1f} (trim {f.trim_us:+.1f} us, "
                     f"u0 = {f.u0:+.4f}), R^2 = {f.r2:.4f}, RMS {f.rms:.4f} rad over {f.levels} levels"
                     + ("; reversed (the angle falls with the pulse width): servo.reversed: true"
                        if f.reversed else ""))
    if not lines:
        lines.append("no fit")
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(lines)


# --------------------------------------------------------------------------- files


def write_samples_csv(samples: Iterable[CalibrationSample], plan: Sequence[Hold], path: str | os.PathLike,
                      *, config: CalibrationConfig) -> Path:
    """One row per sample, with its hold's kind, level and pulses and whether it is a steady sample."""
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "v_long", "yaw_rate", "hold", "kind", "level", "esc_us", "servo_us", "steady"])
        for s in samples:
            if s.hold >= 0:
                h = plan[s.hold]
                t0, _ = steady_window(h, config.steady_fraction)
                steady = int(h.kind != "neutral" and s.t >= t0)
                w.writerow([f"{s.t:.6f}", f"{s.v_long:.6g}", f"{s.yaw_rate:.6g}", s.hold, h.kind, f"{h.level:g}",
                            f"{h.esc_us:g}", f"{h.servo_us:g}", steady])
            else:
                w.writerow([f"{s.t:.6f}", f"{s.v_long:.6g}", f"{s.yaw_rate:.6g}", -1, "", "", "", "", 0])
    return path


def plot_calibration(result: CalibrationResult, samples: Sequence[CalibrationSample], plan: Sequence[Hold],
                     actuation: ActuationConfig, config: CalibrationConfig, path: str | os.PathLike) -> Path:
    """Speed against effort and angle against servo level, with the fits; v_long and yaw rate over time
    with the steady windows shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig = plt.figure(figsize=(13, 9))
    grid = fig.add_gridspec(3, 2)
    ax_esc, ax_servo = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    ax_v, ax_r = fig.add_subplot(grid[1, :]), fig.add_subplot(grid[2, :])

    esc_stats = [s for s in result.holds if s.kind == "esc" and s.samples]
    if esc_stats:
        e = [esc_effort(s.esc_us, actuation.esc) for s in esc_stats]
        ax_esc.plot(e, [s.v_long for s in esc_stats], "o", color="k", label="steady speed")
    for fit, sign, color in ((result.esc, 1.0, "tab:blue"), (result.reverse, -1.0, "tab:orange")):
        if fit is not None:
            levels = config.esc_levels if sign > 0 else config.reverse_levels
            ee = np.linspace(fit.e0, max(levels, key=abs), 50)
            ax_esc.plot(ee, fit.scale * (ee - fit.e0), "-", color=color,
                        label=f"{fit.scale:.3f} (e - {fit.e0:+.3f}), R^2 {fit.r2:.3f}")
    for scale, sign in ((actuation.esc.v_full, 1.0), (actuation.esc.v_reverse, -1.0)):
        levels = config.esc_levels if sign > 0 else (config.reverse_levels if config.reverse else ())
        if levels:
            ee = np.linspace(0.0, max(levels, key=abs), 2)
            ax_esc.plot(ee, scale * ee, "--", color="0.6", label="assumed" if sign > 0 else None)
    ax_esc.set_xlabel("ESC effort (assumed map)")
    ax_esc.set_ylabel("steady v_long [m/s]")
    ax_esc.set_title("ESC: steady speed against effort")
    ax_esc.grid(alpha=0.3)
    ax_esc.legend(fontsize=8)

    servo = actuation.servo
    servo_stats = [s for s in result.holds if s.kind == "servo" and s.samples and math.isfinite(s.angle)]
    if servo_stats:
        ax_servo.plot([s.level for s in servo_stats], [s.angle for s in servo_stats], "o", color="k",
                      label="atan(L yaw_rate / v_long)")
    uu = np.linspace(-1.0, 1.0, 201)
    ax_servo.plot(uu, servo.sign * servo.steer_max * uu, "--", color="0.6", label="assumed")
    if result.servo is not None:
        f = result.servo
        us = np.array([servo.pulses.from_unit(u) for u in uu])
        x = np.where(us >= f.neutral_us, (us - f.neutral_us) / (servo.pulses.max_us - f.neutral_us),
                     (us - f.neutral_us) / (f.neutral_us - servo.pulses.min_us))
        ax_servo.plot(uu, (-1.0 if f.reversed else 1.0) * f.steer_max * x, "-", color="tab:blue",
                      label=f"steer_max {f.steer_max:.4f}, trim {f.trim_us:+.1f} us, R^2 {f.r2:.3f}")
    ax_servo.set_xlabel("servo level u (assumed map)")
    ax_servo.set_ylabel("steering angle [rad]")
    ax_servo.set_title("servo: steady steering angle against level")
    ax_servo.grid(alpha=0.3)
    ax_servo.legend(fontsize=8)

    data = np.array([(s.t, s.v_long, s.yaw_rate) for s in samples], dtype=float).reshape(-1, 3)
    ax_v.plot(data[:, 0], data[:, 1], "-", color="k", lw=1.0, label="v_long")
    ax_r.plot(data[:, 0], data[:, 2], "-", color="k", lw=1.0, label="yaw rate")
    for h in plan:
        if h.kind == "neutral":
            continue
        t0, t1 = steady_window(h, config.steady_fraction)
        color = "tab:blue" if h.kind == "esc" else "tab:green"
        for ax in (ax_v, ax_r):
            ax.axvspan(h.start, h.end, color=color, alpha=0.08, lw=0)
            ax.axvspan(t0, t1, color=color, alpha=0.2, lw=0)
        ax_v.text(0.5 * (h.start + h.end), 1.0, f"{h.level:+.2f}", transform=ax_v.get_xaxis_transform(),
                  ha="center", va="bottom", fontsize=7)
    ax_v.set_ylabel("v_long [m/s]")
    ax_r.set_ylabel("yaw rate [rad/s]")
    ax_r.set_xlabel("t [s] (esc holds blue, servo holds green; the steady windows darker)")
    for ax in (ax_v, ax_r):
        ax.grid(alpha=0.3)
        ax.set_xlim(0.0, max(plan_duration(plan), data[-1, 0] if len(data) else 0.0))
    fig.suptitle(f"optcar ESC/servo calibration: {len(samples)} samples, {len(result.warnings)} warning(s)",
                 fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_outputs(directory: str | os.PathLike, result: CalibrationResult, samples: Sequence[CalibrationSample],
                  plan: Sequence[Hold], actuation: ActuationConfig, config: CalibrationConfig, *,
                  complete: bool = True) -> dict[str, Path]:
    """``samples.csv``, ``calibration.png`` and (only when ``complete``) ``calibration.yaml`` in
    ``directory`` (created); returns their paths by name."""
    directory = Path(directory).expanduser()
    directory.mkdir(parents=True, exist_ok=True)
    out = {SAMPLES_CSV: write_samples_csv(samples, plan, directory / SAMPLES_CSV, config=config)}
    if complete:
        suggested = suggested_actuation(result, actuation)
        comments = ["OptCar ESC/servo calibration (pwm_output mode: calibrate); pass this file as a second",
                    "--params-file after vehicle.yaml, or copy the actuation block into it.",
                    *format_result(result, actuation).splitlines()]
        text = actuation_yaml(suggested, comments=comments)
        (directory / CALIBRATION_YAML).write_text(text)
        out[CALIBRATION_YAML] = directory / CALIBRATION_YAML
    out[CALIBRATION_PNG] = plot_calibration(result, samples, plan, actuation, config, directory / CALIBRATION_PNG)
    return out


# --------------------------------------------------------------------------- one session


class CalibrationStep(NamedTuple):
    """What ``CalibrationRun.update`` asks of the node."""

    pulses: Pulses | None   # to write now; None: this sample came less than 0.75 period after the last write
    hold: int               # the plan index now, -1 outside the plan
    event: str              # "" | "started" | "hold" (a new hold began) | "finished"


class CalibrationRun:
    """One calibration session, played on the odometry clock: the first sample's stamp is ``t = 0``,
    every sample is recorded and the pulses are those of the hold active at its stamp, so a lockstep
    simulator gets pulses stamped for its current step and a car gets them at the odometry rate (at
    most one write per ``period``). While running, the pulses move towards the active hold's within
    the actuation's slew limits, as in drive mode (a new level is reached within ``hold_s``'s first
    tens of ms, well before its steady window); once done or aborted they are neutral at once, like
    the watchdog's. ``state``: waiting -> running -> done, or aborted."""

    def __init__(self, config: CalibrationConfig, actuation: ActuationConfig, *, period: float = DT):
        self.config, self.actuation, self.period = config, actuation, float(period)
        self.plan = calibration_plan(config, actuation)
        self.duration = plan_duration(self.plan)
        self.recorder = CalibrationRecorder(self.plan)
        self.neutral = Pulses(actuation.esc.pulses.neutral_us, actuation.servo.pulses.neutral_us)
        self.state = "waiting"
        self.t0: float | None = None
        self.hold = -1
        self.result: CalibrationResult | None = None
        self.reason = ""
        self._last_write = -math.inf
        self._sent = self.neutral

    @property
    def running(self) -> bool:
        return self.state == "running"

    @property
    def samples(self) -> list[CalibrationSample]:
        return self.recorder.samples

    def update(self, stamp: float, v_long: float, yaw_rate: float) -> CalibrationStep:
        """Take one odometry sample (``stamp`` in s on the odometry clock)."""
        event = ""
        if self.state == "waiting":
            self.t0, self.state, event = float(stamp), "running", "started"
        t = float(stamp) - self.t0 if self.t0 is not None else 0.0
        if self.state == "running":
            sample = self.recorder.add(t, v_long, yaw_rate)
            index = sample.hold if sample is not None else hold_index(self.plan, t)
            if index != self.hold and not event:
                event = "hold"
            self.hold = index
            if t >= self.duration:
                self.state, self.hold, event = "done", -1, "finished"
            elif sample is None and not event:
                return CalibrationStep(None, self.hold, "")
        if not event and stamp - self._last_write < 0.75 * self.period:
            return CalibrationStep(None, self.hold, "")
        if self.state != "running":
            pulses = self.neutral
        else:  # the hold found above; pulses_at only outside the holds
            target = self.plan[self.hold].pulses if self.hold >= 0 else pulses_at(self.plan, t)
            since = float(stamp) - self._last_write if math.isfinite(self._last_write) else self.period
            pulses = slew_toward(self._sent, target, min(max(since, 0.0), 4.0 * self.period), self.actuation)
        self._last_write, self._sent = float(stamp), pulses
        return CalibrationStep(pulses, self.hold, event)

    def finish(self) -> CalibrationResult:
        """The fit of what was recorded (after ``update`` reported "finished")."""
        self.result = fit_calibration(self.samples, self.plan, self.actuation, self.config)
        return self.result

    def abort(self, reason: str) -> CalibrationResult:
        """Stop: neutral from now on; the fit of the samples so far (with the reason as the first warning)."""
        self.state, self.reason, self.hold = "aborted", reason, -1
        partial = fit_calibration(self.samples, self.plan, self.actuation, self.config)
        self.result = partial._replace(warnings=(f"aborted: {reason}", *partial.warnings))
        return self.result

    def save(self, directory: str | os.PathLike) -> dict[str, Path]:
        """The output files of ``write_outputs`` (no calibration.yaml for an aborted run)."""
        if self.result is None:
            raise ValueError("CalibrationRun.save: nothing to save before finish() or abort()")
        return write_outputs(directory, self.result, self.samples, self.plan, self.actuation, self.config,
                             complete=self.state == "done")
