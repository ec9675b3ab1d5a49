r"""``optcar collect``: drive the terrain plant like a person collecting system-identification data.

The terrain plant (``dynamics.plant``) stands in for the real car. A scripted driver drives it for
``minutes`` and the run is written as a rosbag2 MCAP bag with the stack's topics, so that
``optcar bag to-dataset`` (``data.from_bag``) turns it into fine-tuning data exactly like a real
recording. The paper's recipe uses about 5 minutes per terrain (30 for the road specialist).

The bag. Control step ``k`` (``dt = 0.02`` s) has the stamp ``t_k = t0 + k dt`` with
``t0 = start_time`` (default 1e9 s, 2001-09-09 01:46:40 UTC: a nonzero ROS time, an integer number
of seconds, so every ``t_k`` is an exact number of nanoseconds on the ingest's 50 Hz grid).

- ``/odom`` (``nav_msgs/Odometry``, frames ``odom`` / ``base_link``, twist in the body frame): the
  plant's state at ``t_k`` as odometry reports it (``TerrainPlant.observe(tilted=True)``: tilted onto
  a slope, white noise of ``odometry_noise``);
- ``/optcar/cmd`` (``sensor_msgs/JointState``, ``drive`` velocity and ``steering`` position): the
  command ``u_k = [v_cmd, steer]`` the driver chose from that odometry, stamped ``t_k`` as the stack
  stamps a command with the state it was planned from. The plant applies it over ``[t_k, t_k + dt]``
  (after its own transport delay), so the zero-order hold of ``bag to-dataset`` pairs state ``k``
  with ``u_k``, and the whole bag is one segment of ``n = round(60 minutes / dt)`` grid states.

Each message's log time equals its header stamp (integer ns). ``custom_data`` in ``metadata.yaml``
holds ``optcar.terrain`` (the terrain as given: a preset name, or a YAML path, which
``load_terrain`` reads back), ``optcar.terrain_name`` (the terrain record's name: the preset's
name again for a preset), ``optcar.source = "optcar collect"``, ``optcar.seed``,
``optcar.top_speed`` (m/s) and ``optcar.collect_config`` (the ``CollectConfig`` as JSON).

Safe speed. With ``g`` the gravity, ``mu_min`` the smallest friction anywhere on the terrain (the
driver does not look where it drives), ``beta`` the slope grade and ``lambda = (m + tau m_c) / (m + m_c)``
the share of the weight of car plus towed cart (mass ``m_c``, tongue-load fraction ``tau``) that
rests on the car's tires (1 without a cart), the lateral acceleration the driver allows is

    a_max = lateral_fraction * g * (mu_min * lambda * cos(beta) - sin(beta)),

(the slope's downhill pull counts against the grip), and ``safe_speed = min(speed_cap,
wheel_speed_max, sqrt(a_max * turn_radius))``: the speed at which a turn of ``turn_radius`` keeps
the lateral acceleration at ``a_max``. ``--max-speed`` replaces it as the top speed ``v_top``. At
any speed ``v`` the steering is limited to ``steer_limit(v) = min(steer_max, atan(L a_max / v^2))``
(``L = l_f + l_r``; a bicycle at ``v`` on steering ``delta`` turns with ``v^2 tan(delta) / L``).

The driver. A sequence of maneuvers, in a random order that holds every enabled maneuver once per
round (so a run of one round's length sees them all); each starts from the car's current pose:

- ``speed_ramp``: pure pursuit on a straight line from the car: along its heading (± 0.3 rad) or, once
  it is more than a quarter of ``arena_radius`` from the arena centre, towards the centre (± 0.5 rad)
  but at most ``pi / 3`` off its heading; with a trapezoidal speed profile: up at ``ramp_accel`` to
  ``ramp_peak * v_top``, a hold of ``ramp_hold``, down to ``ramp_end * v_top``;
- ``steering_sweep``: ``sweep_levels`` constant speeds in ``sweep_speeds * v_top``, each for
  ``sweep_level_seconds`` with a linear chirp ``steer_limit(v) sin(2 pi (f0 t + (f1 - f0) t^2 / 2T))``
  between ``sweep_frequency`` (up or down), plus a homing bias of up to ``homing_steer`` towards the
  arena centre while outside ``arena_radius``;
- ``figure8``: pure pursuit on the paper's figure-8 (amplitude in ``figure8_amplitude``);
- ``random_path``: pure pursuit on ``data.drivers.random_closed_path`` (radius in ``path_radius``).

A closed path is placed rigidly with its ``s = 0`` vertex on the car, tangent to its heading, and
mirrored about that tangent if that brings the path's centroid nearer the arena centre (the start
pose): that, the homing of ramps and sweeps, keeps the car from running away. A path is driven at a
C1 Bézier speed profile (``data.drivers.bezier_profile``, a knot every ``speed_knot_seconds``) with
speeds in ``pursuit_speeds * v_path``, ``v_path = min(v_top, sqrt(path_margin a_max / kappa_max))``
for the path's largest curvature ``kappa_max``; it lasts ``pursuit_seconds``.

Like a person, the commands are smooth: the targets are rate limited (``speed_rate`` m/s per s,
``steer_rate`` rad/s), the steering is held within ``steer_limit`` of the larger of the measured and
the commanded speed, and white noise (``speed_noise``, ``steer_noise``) is added on top; the result
is clipped to ``[wheel_speed_min, v_top]`` and ``±steer_max`` (the DBM limits, [-2, 8] m/s and
±0.41 rad by default). All randomness comes from the seed: the same seed gives the same bag.
"""

from __future__ import annotations

import enum
import json
import math
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, NamedTuple

import numpy as np

from .bags import BagWriter, command_msg, odometry_msg, typestore
from .config import load_record, record_to_mapping
from .control.pure_pursuit import PurePursuitConfig, pure_pursuit
from .data.drivers import bezier_profile, random_closed_path
from .defaults import DT
from .dynamics.plant import GRAVITY, OdometryNoise, PlantParams, TerrainPlant
from .dynamics.terrain import Terrain, load_terrain
from .reference import Pose2D, ReferencePath, wrap_angle
from .summary import progress

__all__ = [
    "DT",
    "SOURCE",
    "Maneuver",
    "MANEUVERS",
    "CollectConfig",
    "CollectError",
    "load_collect_config",
    "lateral_accel_limit",
    "safe_speed",
    "steer_limit",
    "placed_path",
    "CollectRun",
    "simulate",
    "write_bag",
    "collect",
    "plot_drive",
]

SOURCE = "optcar collect"
_NS = 1_000_000_000
_DT_NS = round(DT * _NS)  # 20 ms
_ODOM, _CMD = "nav_msgs/msg/Odometry", "sensor_msgs/msg/JointState"
_RAMP_TURN = math.pi / 3.0  # rad: the most a ramp's line turns away from the car's heading


class Maneuver(enum.Enum):
    SPEED_RAMP = "speed_ramp"
    STEERING_SWEEP = "steering_sweep"
    FIGURE8 = "figure8"
    RANDOM_PATH = "random_path"


MANEUVERS: tuple[Maneuver, ...] = tuple(Maneuver)


class CollectError(ValueError):
    """Bad input to ``optcar collect``; the message names the field (or the flag) and the file."""


@dataclass(frozen=True)
class CollectConfig:
    """The data-collection driver (module docstring); every field is a YAML key. Ranges ``(lo, hi)``
    are drawn uniformly per maneuver; ``*_speeds``, ``ramp_peak`` and ``ramp_end`` are fractions of the
    top speed."""

    maneuvers: tuple[str, ...] = tuple(m.value for m in Maneuver)  # which maneuvers (Maneuver values)
    lateral_fraction: float = 0.7        # a_max = lateral_fraction x grip x g (module docstring)
    turn_radius: float = 10.0            # m: the turn that keeps a_max at the safe speed
    speed_cap: float = 8.0               # m/s: the safe speed never exceeds this
    speed_rate: float = 2.5              # m/s per s: rate limit of the speed command
    steer_rate: float = 1.5              # rad/s: rate limit of the steering command
    speed_noise: float = 0.05            # m/s: white noise on the speed command
    steer_noise: float = 0.005           # rad: white noise on the steering command
    arena_radius: float = 20.0           # m around the start: ramps and sweeps head back from beyond it
    homing_steer: float = 0.1            # rad: largest homing bias of a sweep outside the arena
    ramp_peak: tuple[float, float] = (0.85, 1.0)
    ramp_accel: tuple[float, float] = (0.7, 2.0)        # m/s^2, up and down (drawn separately)
    ramp_hold: tuple[float, float] = (0.5, 3.0)         # s at the peak
    ramp_end: tuple[float, float] = (0.0, 0.3)
    sweep_levels: tuple[int, int] = (2, 3)              # constant speeds per sweep (inclusive)
    sweep_speeds: tuple[float, float] = (0.25, 0.65)
    sweep_level_seconds: tuple[float, float] = (6.0, 10.0)
    sweep_frequency: tuple[float, float] = (0.1, 0.7)   # Hz, chirp start and end (either way)
    pursuit_seconds: tuple[float, float] = (15.0, 30.0)  # figure-8 and random-path duration
    pursuit_speeds: tuple[float, float] = (0.4, 1.0)    # fractions of v_path
    path_margin: float = 0.8             # paths are driven at v^2 <= path_margin a_max / kappa_max
    speed_knot_seconds: tuple[float, float] = (3.0, 8.0)
    figure8_amplitude: tuple[float, float] = (5.0, 12.0)  # m
    path_radius: tuple[float, float] = (5.0, 15.0)        # m, random closed paths
    odometry_noise: tuple[float, float, float, float] = (0.01, 0.005, 0.05, 0.02)  # m, rad, m/s, rad/s
    start_time: int = 1_000_000_000      # s: t0, the stamp of the first message (integer seconds)
    pure_pursuit: PurePursuitConfig = field(default_factory=PurePursuitConfig)

    def __post_init__(self) -> None:
        def fail(name: str, why: str) -> None:
            raise CollectError(f"CollectConfig.{name} {why}, got {getattr(self, name)!r}")

        def number(value: Any) -> bool:
            return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

        names = [m.value for m in Maneuver]
        if not self.maneuvers or any(m not in names for m in self.maneuvers) \
                or len(set(self.maneuvers)) != len(self.maneuvers):
            fail("maneuvers", f"must be distinct names out of {', '.join(names)}")
        for name in ("lateral_fraction", "turn_radius", "speed_cap", "speed_rate", "steer_rate",
                     "arena_radius", "path_margin"):
            if not (number(getattr(self, name)) and getattr(self, name) > 0.0):
                fail(name, "must be a positive number")
        for name in ("speed_noise", "steer_noise", "homing_steer"):
            if not (number(getattr(self, name)) and getattr(self, name) >= 0.0):
                fail(name, "must be a number >= 0")
        if self.lateral_fraction > 1.0:
            fail("lateral_fraction", "must be at most 1 (a fraction of the grip)")
        if self.path_margin > 1.0:
            fail("path_margin", "must be at most 1")
        ranges = {"ramp_peak": (0.0, 1.0), "ramp_accel": (0.0, None), "ramp_hold": (0.0, None),
                  "ramp_end": (0.0, 1.0), "sweep_speeds": (0.0, 1.0), "sweep_level_seconds": (0.0, None),
                  "sweep_frequency": (0.0, None), "pursuit_seconds": (0.0, None), "pursuit_speeds": (0.0, 1.0),
                  "speed_knot_seconds": (0.0, None), "figure8_amplitude": (0.0, None), "path_radius": (0.0, None)}
        for name, (lo, hi) in ranges.items():
            r = getattr(self, name)
            if len(r) != 2 or not all(number(v) for v in r) or not r[0] <= r[1] or r[0] < lo \
                    or (hi is not None and r[1] > hi):
                bound = f"[{lo:g}, {hi:g}]" if hi is not None else f">= {lo:g}"
                fail(name, f"must be a range (lo, hi) with lo <= hi, both {bound}")
        for name in ("ramp_accel", "sweep_level_seconds", "sweep_frequency", "pursuit_seconds",
                     "speed_knot_seconds", "figure8_amplitude", "path_radius"):
            if not getattr(self, name)[0] > 0.0:
                fail(name, "must be a range of positive numbers")
        if self.ramp_end[1] > self.ramp_peak[0]:
            fail("ramp_end", f"must end below ramp_peak's low end {self.ramp_peak[0]!r}")
        lv = self.sweep_levels
        if (len(lv) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in lv)
                or not 1 <= lv[0] <= lv[1]):
            fail("sweep_levels", "must be integers (lo, hi) with 1 <= lo <= hi")
        if len(self.odometry_noise) != 4 or not all(number(v) and v >= 0.0 for v in self.odometry_noise):
            fail("odometry_noise", "must hold 4 numbers >= 0 (position m, orientation rad, linear m/s, angular rad/s)")
        if isinstance(self.start_time, bool) or not isinstance(self.start_time, int) or self.start_time < 0:
            fail("start_time", "must be a whole number of seconds >= 0 (so stamps lie on the 50 Hz grid)")

    @property
    def enabled(self) -> tuple[Maneuver, ...]:
        return tuple(Maneuver(m) for m in self.maneuvers)


def load_collect_config(path: str | FilePath) -> CollectConfig:
    """A ``CollectConfig`` from a YAML file of its fields (missing ones keep their defaults)."""
    return load_record(CollectConfig, path)


# --- limits -------------------------------------------------------------------------------------------


def _terrain(terrain: Terrain | str | FilePath) -> Terrain:
    if isinstance(terrain, Terrain):
        return terrain
    try:
        return load_terrain(terrain)
    except ValueError as exc:
        raise CollectError(f"collect: terrain: {exc}") from None


def lateral_accel_limit(terrain: Terrain | str, *, vehicle: PlantParams | None = None,
                        config: CollectConfig | None = None) -> float:
    """``a_max`` (m/s^2) of the module docstring: the lateral acceleration the driver allows on ``terrain``."""
    terrain = _terrain(terrain)
    vehicle = vehicle if vehicle is not None else PlantParams()
    config = config if config is not None else CollectConfig()
    mass = float(vehicle.mass)
    cart = terrain.cart
    share = 1.0 if cart is None else (mass + cart.tongue_load_fraction * cart.mass) / (mass + cart.mass)
    beta = terrain.slope.grade
    grip = terrain.mu_range[0] * share * math.cos(beta) - math.sin(beta)
    if not grip > 0.0:
        raise CollectError(f"collect: terrain {terrain.name!r}: slope grade {beta!r} rad is too steep for its "
                           f"friction (mu_min {terrain.mu_range[0]!r}): no lateral grip is left")
    return config.lateral_fraction * GRAVITY * grip


def safe_speed(terrain: Terrain | str, *, vehicle: PlantParams | None = None,
               config: CollectConfig | None = None) -> float:
    """``min(speed_cap, wheel_speed_max, sqrt(a_max turn_radius))`` in m/s (module docstring)."""
    vehicle = vehicle if vehicle is not None else PlantParams()
    config = config if config is not None else CollectConfig()
    a_max = lateral_accel_limit(terrain, vehicle=vehicle, config=config)
    return min(config.speed_cap, float(vehicle.wheel_speed_max), math.sqrt(a_max * config.turn_radius))


def steer_limit(speed: float, *, a_max: float, wheelbase: float, steer_max: float) -> float:
    """The largest steering angle at ``speed`` that keeps ``v^2 tan(delta) / L <= a_max``."""
    v2 = speed * speed
    return steer_max if v2 <= 1e-9 else min(steer_max, math.atan(wheelbase * a_max / v2))


def placed_path(path: ReferencePath, pose: Pose2D, *, mirror: bool = False) -> ReferencePath:
    """``path`` moved rigidly so that its ``s = 0`` vertex is at ``pose`` with the path's heading there
    equal to ``pose.yaw``; ``mirror`` first reflects it about that start tangent (it turns the other way)."""
    h0 = float(path.heading[0])
    c0, s0 = math.cos(h0), math.sin(h0)
    d = path.xy - path.xy[0]
    lx, ly = c0 * d[:, 0] + s0 * d[:, 1], -s0 * d[:, 0] + c0 * d[:, 1]
    heading = wrap_angle(path.heading - h0)
    curvature = path.curvature
    if mirror:
        ly, heading, curvature = -ly, -heading, -curvature
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    xy = np.stack([pose.x + c * lx - s * ly, pose.y + s * lx + c * ly], -1)
    return ReferencePath(xy, path.s, wrap_angle(heading + pose.yaw), curvature, path.closed)


# --- maneuvers ----------------------------------------------------------------------------------------


class _Context(NamedTuple):
    rng: np.random.Generator
    config: CollectConfig
    v_top: float
    a_max: float
    wheelbase: float
    steer_max: float


class _Plan:
    """One maneuver: ``steps`` control steps of targets ``(v, steer)`` from the odometry."""

    maneuver: Maneuver
    steps: int
    speed: np.ndarray  # (steps,) target speed

    def steer(self, i: int, xy: np.ndarray, yaw: float, speed: float) -> float:  # pragma: no cover
        raise NotImplementedError


class _Pursuit(_Plan):
    def __init__(self, maneuver: Maneuver, path: ReferencePath, speed: np.ndarray, pp: PurePursuitConfig):
        self.maneuver, self.path, self.speed, self.steps, self._pp = maneuver, path, speed, speed.size, pp
        self._s = np.asarray(0.0)

    def steer(self, i: int, xy: np.ndarray, yaw: float, speed: float) -> float:
        cmd = pure_pursuit(xy, yaw, speed, self.path, s_hint=self._s, config=self._pp)
        self._s = cmd.s
        return float(cmd.steer)


class _Sweep(_Plan):
    maneuver = Maneuver.STEERING_SWEEP

    def __init__(self, speed: np.ndarray, steer: np.ndarray, ctx: _Context):
        self.speed, self._steer, self.steps = speed, steer, speed.size
        self._radius, self._bias = ctx.config.arena_radius, ctx.config.homing_steer

    def steer(self, i: int, xy: np.ndarray, yaw: float, speed: float) -> float:
        x, y = float(xy[0]), float(xy[1])
        bias = 0.0
        if self._bias > 0.0 and x * x + y * y > self._radius * self._radius:
            off = math.remainder(math.atan2(-y, -x) - yaw, 2.0 * math.pi)
            bias = max(-self._bias, min(self._bias, off))
        return float(self._steer[i]) + bias


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _steps(seconds: float) -> int:
    return max(1, int(round(seconds / DT)))


def _speed_ramp(ctx: _Context, pose: Pose2D, speed: float) -> _Plan:
    c, rng = ctx.config, ctx.rng
    peak = _uniform(rng, c.ramp_peak) * ctx.v_top
    end = _uniform(rng, c.ramp_end) * ctx.v_top
    a_up, a_down = _uniform(rng, c.ramp_accel), _uniform(rng, c.ramp_accel)
    v0 = min(max(speed, 0.0), ctx.v_top)
    t_up = max(peak - v0, 0.0) / a_up
    t_hold = _uniform(rng, c.ramp_hold)
    t_down = (max(peak, v0) - end) / a_down
    knots_t = np.cumsum([0.0, t_up, t_hold, t_down])
    n = _steps(knots_t[-1])
    profile = np.interp(np.arange(n) * DT, knots_t, [v0, max(peak, v0), max(peak, v0), end])
    heading = pose.yaw + _uniform(rng, (-0.3, 0.3))
    if math.hypot(pose.x, pose.y) > 0.25 * c.arena_radius:
        home = math.atan2(-pose.y, -pose.x) + _uniform(rng, (-0.5, 0.5))
        turn = math.remainder(home - pose.yaw, 2.0 * math.pi)
        heading = pose.yaw + max(-_RAMP_TURN, min(_RAMP_TURN, turn))
    length = float(np.sum(profile)) * DT + 20.0
    line = ReferencePath.straight(length, start=(pose.x, pose.y), heading=heading)
    return _Pursuit(Maneuver.SPEED_RAMP, line, profile, c.pure_pursuit)


def _steering_sweep(ctx: _Context, pose: Pose2D, speed: float) -> _Plan:
    c, rng = ctx.config, ctx.rng
    levels = int(rng.integers(c.sweep_levels[0], c.sweep_levels[1] + 1))
    speeds, steers = [], []
    for _ in range(levels):
        v = _uniform(rng, c.sweep_speeds) * ctx.v_top
        n = _steps(_uniform(rng, c.sweep_level_seconds))
        f0, f1 = _uniform(rng, c.sweep_frequency), _uniform(rng, c.sweep_frequency)
        t = np.arange(n) * DT
        duration = n * DT
        phase = 2.0 * math.pi * (f0 * t + 0.5 * (f1 - f0) * t * t / duration)
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        amp = steer_limit(v, a_max=ctx.a_max, wheelbase=ctx.wheelbase, steer_max=ctx.steer_max)
        speeds.append(np.full(n, v))
        steers.append(sign * amp * np.sin(phase))
    return _Sweep(np.concatenate(speeds), np.concatenate(steers), ctx)


def _path_speed(ctx: _Context, path: ReferencePath, speed: float, n: int) -> np.ndarray:
    c, rng = ctx.config, ctx.rng
    kappa = float(np.max(np.abs(path.curvature)))
    v_path = min(ctx.v_top, math.sqrt(c.path_margin * ctx.a_max / kappa)) if kappa > 0.0 else ctx.v_top
    lo, hi = c.pursuit_speeds[0] * v_path, c.pursuit_speeds[1] * v_path
    knots = [0]
    while knots[-1] < n - 1:
        knots.append(knots[-1] + _steps(_uniform(rng, c.speed_knot_seconds)))
    values = rng.uniform(lo, hi, len(knots)) if hi > lo else np.full(len(knots), lo)
    values[0] = min(max(speed, lo), hi)
    if len(knots) < 2:
        return np.full(n, values[0])
    return bezier_profile(np.asarray([knots], dtype=np.int64), values[None, :], n, v_min=lo, v_max=hi)[0]


def _closed_path(ctx: _Context, maneuver: Maneuver, base: ReferencePath, pose: Pose2D, speed: float) -> _Plan:
    # Of the path and its mirror image, the one whose centroid lies nearer the arena centre.
    options = [placed_path(base, pose, mirror=m) for m in (False, True)]
    path = min(options, key=lambda p: float(np.hypot(*p.xy[:-1].mean(0))))
    n = _steps(_uniform(ctx.rng, ctx.config.pursuit_seconds))
    return _Pursuit(maneuver, path, _path_speed(ctx, path, speed, n), ctx.config.pure_pursuit)


def _figure8(ctx: _Context, pose: Pose2D, speed: float) -> _Plan:
    base = ReferencePath.figure8(amplitude=_uniform(ctx.rng, ctx.config.figure8_amplitude))
    return _closed_path(ctx, Maneuver.FIGURE8, base, pose, speed)


def _random_path(ctx: _Context, pose: Pose2D, speed: float) -> _Plan:
    radius = typing.cast("tuple[float, float]", tuple(ctx.config.path_radius))  # (lo, hi), checked by the config
    base = random_closed_path(ctx.rng, radius=radius)
    return _closed_path(ctx, Maneuver.RANDOM_PATH, base, pose, speed)


_BUILDERS = {Maneuver.SPEED_RAMP: _speed_ramp, Maneuver.STEERING_SWEEP: _steering_sweep,
             Maneuver.FIGURE8: _figure8, Maneuver.RANDOM_PATH: _random_path}


# --- simulation -------------------------------------------------------------------------------------


class CollectRun(NamedTuple):
    """A simulated drive: ``n`` control steps.

    ``stamps_ns`` (n,) int64 header stamps ``t0 + k dt``; ``odometry`` (n, 13) what ``/odom`` carries;
    ``commands`` (n, 2) ``[v_cmd, steer]`` as ``/optcar/cmd`` carries them; ``planar`` (n, 6) the true
    ``[px, py, yaw, v_long, v_lat, yaw_rate]`` (plane coordinates); ``maneuver`` (n,) int8 index into
    ``MANEUVERS``; ``segments`` ``(maneuver, first step, steps)`` in order; ``safe_speed`` and
    ``top_speed`` (m/s, ``top_speed`` the one driven: ``max_speed`` or ``safe_speed``); ``a_max`` (m/s^2).
    """

    terrain: Terrain
    seed: int
    stamps_ns: np.ndarray
    odometry: np.ndarray
    commands: np.ndarray
    planar: np.ndarray
    maneuver: np.ndarray
    segments: list[tuple[Maneuver, int, int]]
    safe_speed: float
    top_speed: float
    a_max: float


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CollectError(f"collect: seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def simulate(terrain: Terrain | str, *, seconds: float, seed: int = 0, config: CollectConfig | None = None,
             max_speed: float | None = None, vehicle: PlantParams | None = None,
             show_progress: bool = False) -> CollectRun:
    """Drive the terrain plant with the collection driver for ``seconds`` (module docstring)."""
    config = config if config is not None else CollectConfig()
    vehicle = vehicle if vehicle is not None else PlantParams()
    terrain = _terrain(terrain)
    seed = _check_seed(seed)
    if (isinstance(seconds, bool) or not isinstance(seconds, (int, float))
            or not (math.isfinite(seconds) and seconds > 0)):
        raise CollectError(f"collect: seconds (minutes x 60) must be positive, got {seconds!r}")
    n = int(round(seconds / DT))
    if n < 1:
        raise CollectError(f"collect: seconds {seconds!r} is shorter than one control step dt = {DT} s")
    safe = safe_speed(terrain, vehicle=vehicle, config=config)
    v_hi = float(vehicle.wheel_speed_max)
    if max_speed is not None and not (isinstance(max_speed, (int, float)) and 0.0 < max_speed <= v_hi):
        raise CollectError(f"collect: max_speed must be in (0, {v_hi:g}] m/s (the command limit), got {max_speed!r}")
    v_top = float(max_speed) if max_speed is not None else safe
    a_max = lateral_accel_limit(terrain, vehicle=vehicle, config=config)
    steer_max = float(vehicle.steer_max)
    v_lo = float(vehicle.wheel_speed_min)
    wheelbase = float(vehicle.l_f + vehicle.l_r)

    policy_seed, noise_seed = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(policy_seed)
    noise = None if not any(config.odometry_noise) else OdometryNoise(*config.odometry_noise)
    world = TerrainPlant(vehicle, terrain, dt=DT, odometry_noise=noise, generator=np.random.default_rng(noise_seed))
    ctx = _Context(rng, config, v_top, a_max, wheelbase, steer_max)
    command_noise = rng.standard_normal((n, 2)) * (config.speed_noise, config.steer_noise)

    odometry = np.empty((n, 13))
    commands = np.empty((n, 2))
    planar = np.empty((n, 6))
    maneuver = np.empty(n, dtype=np.int8)
    segments: list[tuple[Maneuver, int, int]] = []
    index = {m: i for i, m in enumerate(MANEUVERS)}
    order: list[Maneuver] = []
    dv_max, ds_max = config.speed_rate * DT, config.steer_rate * DT
    v_prev = st_prev = 0.0
    plan: _Plan | None = None
    i = 0
    x = world.initial_state()
    u = np.zeros(2)
    for k in progress(range(n), desc="collect", unit="step", disable=not show_progress, leave=False):
        obs = world.observe(x, tilted=True)
        odometry[k] = obs
        planar[k] = x[:6]
        px, py, _, qx, qy, qz, qw, vx, vy = obs[:9].tolist()
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        speed = math.hypot(vx, vy)
        if plan is None or i == plan.steps:
            if not order:  # a new round: every enabled maneuver once, in a random order
                order = [config.enabled[j] for j in rng.permutation(len(config.enabled))]
            plan = _BUILDERS[order.pop(0)](ctx, Pose2D(px, py, yaw), speed)
            segments.append((plan.maneuver, k, 0))
            i = 0
        v_target = min(max(float(plan.speed[i]), v_lo), v_top)
        st_target = plan.steer(i, obs[:2], yaw, speed)
        i += 1
        v_prev += min(max(v_target - v_prev, -dv_max), dv_max)
        lim = steer_limit(max(speed, abs(v_prev)), a_max=a_max, wheelbase=wheelbase, steer_max=steer_max)
        st_prev = min(max(st_prev + min(max(st_target - st_prev, -ds_max), ds_max), -lim), lim)
        u[0] = min(max(v_prev + command_noise[k, 0], v_lo), v_top)
        u[1] = min(max(st_prev + command_noise[k, 1], -steer_max), steer_max)
        commands[k] = u
        maneuver[k] = index[plan.maneuver]
        x = world.step(x, u)
        if not math.isfinite(float(x[:7].sum())):
            raise FloatingPointError(f"collect: the plant state became non-finite at t = {(k + 1) * DT:.2f} s "
                                     f"({plan.maneuver.value}, command {u.tolist()})")
    bounds = [s for _, s, _ in segments] + [n]
    segments = [(m, s, bounds[j + 1] - s) for j, (m, s, _) in enumerate(segments)]
    stamps = config.start_time * _NS + _DT_NS * np.arange(n, dtype=np.int64)
    return CollectRun(terrain, seed, stamps, odometry, commands, planar, maneuver, segments, safe, v_top, a_max)


# --- output -----------------------------------------------------------------------------------------


def _time(t_ns: int):
    sec, nsec = divmod(int(t_ns), _NS)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def write_bag(run: CollectRun, out: str | FilePath, *, custom_data: dict[str, str] | None = None,
              show_progress: bool = False) -> dict[str, int]:
    """Write ``run`` as a new rosbag2 MCAP bag at ``out`` (module docstring); returns messages per topic."""
    with BagWriter(out, custom_data=custom_data) as writer:
        for k in progress(range(run.stamps_ns.size), desc="write", unit="step", disable=not show_progress,
                          leave=False):
            t_ns = int(run.stamps_ns[k])
            stamp = _time(t_ns)  # exact ns (a float stamp near 1e9 s cannot hold them)
            odom = odometry_msg(t_ns / _NS, run.odometry[k])
            odom.header.stamp = stamp
            cmd = command_msg(t_ns / _NS, run.commands[k, 0], run.commands[k, 1])
            cmd.header.stamp = stamp
            writer.add("/odom", _ODOM, t_ns, odom)
            writer.add("/optcar/cmd", _CMD, t_ns, cmd)
        return dict(writer.counts)


def _lateral_accel(planar: np.ndarray) -> np.ndarray:
    """Body-frame lateral acceleration ``d(v_lat)/dt + v_long r`` of the true states (central differences)."""
    if planar.shape[0] < 2:
        return planar[:, 3] * planar[:, 5]
    return np.gradient(planar[:, 4], DT) + planar[:, 3] * planar[:, 5]


def _summary(run: CollectRun) -> dict[str, Any]:
    n = run.stamps_ns.size
    speed = np.hypot(run.planar[:, 3], run.planar[:, 4])
    seconds = {m.value: 0.0 for m in MANEUVERS}
    count = {m.value: 0 for m in MANEUVERS}
    for m, _, steps in run.segments:
        seconds[m.value] += steps * DT
        count[m.value] += 1
    return {
        "seconds": n * DT,
        "steps": n,
        "maneuver_seconds": seconds,
        "maneuver_segments": count,
        "max_speed": float(speed.max()),
        "mean_speed": float(speed.mean()),
        "max_lateral_accel": float(np.max(np.abs(_lateral_accel(run.planar)))),
        "lateral_accel_limit": run.a_max,
        "max_distance_from_start": float(np.max(np.hypot(run.planar[:, 0], run.planar[:, 1]))),
        "safe_speed": run.safe_speed,
        "top_speed": run.top_speed,
        "max_v_cmd": float(run.commands[:, 0].max()),
        "max_abs_steer": float(np.max(np.abs(run.commands[:, 1]))),
        "seed": run.seed,
    }


def plot_drive(run: CollectRun, out: str | FilePath, *, title: str = "") -> None:
    """A bird's-eye view of the drive coloured by maneuver, and speed against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = (run.stamps_ns - run.stamps_ns[0]) / _NS
    speed = np.hypot(run.planar[:, 3], run.planar[:, 4])
    fig, (ax, av) = plt.subplots(1, 2, figsize=(15, 6), gridspec_kw={"width_ratios": [1, 1.4]})
    colours = plt.get_cmap("tab10").colors  # type: ignore[attr-defined]  # tab10 is a ListedColormap
    for j, m in enumerate(MANEUVERS):
        mask = run.maneuver == j
        if not mask.any():
            continue
        # NaN outside the maneuver breaks the line between its segments.
        ax.plot(np.where(mask, run.planar[:, 0], np.nan), np.where(mask, run.planar[:, 1], np.nan),
                color=colours[j], lw=1.0, label=m.value)
        av.plot(t, np.where(mask, speed, np.nan), color=colours[j], lw=1.0, label=m.value)
    ax.plot(run.planar[0, 0], run.planar[0, 1], "ko", ms=5, label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("drive (plane coordinates)")
    ax.legend(loc="best", fontsize=8)
    av.plot(t, run.commands[:, 0], color="0.6", lw=0.5, label="v_cmd", zorder=0)
    av.axhline(run.top_speed, color="k", ls="--", lw=1, label=f"top speed {run.top_speed:.2f} m/s")
    av.set_xlabel("t [s]")
    av.set_ylabel("speed [m/s]")
    av.set_title("speed")
    av.legend(loc="upper right", fontsize=8)
    fig.suptitle(title or f"optcar collect: {run.terrain.name}, seed {run.seed}")
    fig.tight_layout()
    out = FilePath(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def collect(out: str | FilePath, *, terrain: str | FilePath | Terrain, minutes: float = 5.0, seed: int = 0,
            config: CollectConfig | None = None, max_speed: float | None = None, plot: str | FilePath | None = None,
            show_progress: bool = True) -> dict[str, Any]:
    """Simulate ``minutes`` of collection driving on ``terrain`` and write the bag ``out``; the summary.

    ``CollectError`` (a ``ValueError``) names the field for an unknown terrain, ``minutes <= 0``, an
    existing ``out``, a bad seed or ``max_speed``.
    """
    config = config if config is not None else CollectConfig()
    out = FilePath(out)
    if out.exists():
        raise CollectError(f"collect: out {out} exists already; give a new bag path")
    if (isinstance(minutes, bool) or not isinstance(minutes, (int, float))
            or not (math.isfinite(minutes) and minutes > 0)):
        raise CollectError(f"collect: minutes must be a positive number, got {minutes!r}")
    seed = _check_seed(seed)
    world = _terrain(terrain)
    start = time.perf_counter()
    result = simulate(world, seconds=60.0 * minutes, seed=seed, config=config, max_speed=max_speed,
                      show_progress=show_progress)
    simulated = time.perf_counter() - start
    given = terrain.name if isinstance(terrain, Terrain) else str(terrain)
    custom = {"optcar.terrain": given, "optcar.terrain_name": world.name, "optcar.source": SOURCE,
              "optcar.seed": str(seed), "optcar.top_speed": repr(result.top_speed),
              "optcar.collect_config": json.dumps(record_to_mapping(config), sort_keys=True)}
    counts = write_bag(result, out, custom_data=custom, show_progress=show_progress)
    if plot is not None:
        plot_drive(result, plot)
    summary = {"command": "collect", "out": str(out), "terrain": given, "terrain_name": world.name,
               **_summary(result),
               "odom_messages": counts.get("/odom", 0), "cmd_messages": counts.get("/optcar/cmd", 0),
               "plot": str(plot) if plot is not None else None,
               "simulate_s": simulated, "elapsed_s": time.perf_counter() - start}
    return summary
