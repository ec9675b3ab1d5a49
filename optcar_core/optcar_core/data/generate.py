r"""``optcar generate``: the simulated pretraining corpus for a generalist FKD prior (paper sections 4.2, 5).

Each of ``vehicles`` randomised vehicles drives one trajectory of ``T = round(seconds / dt)`` states
(``dt = 0.02`` s) on one of two models, half the vehicles each (a random split):

- ``dbm``: the paper's dynamic bicycle model (``dynamics.dbm``), with the parameters that linearise
  the vehicle's plant on its terrain (``plant.linearised_dbm_params``: tire stiffness scaled by the
  terrain's ``stiffness_scale``, its rolling resistance and cart added), and the cornering
  stiffnesses further scaled by ``dbm_cornering_scale`` (an identified DBM fits an effective,
  partly saturated stiffness). The DBM has no friction limit and no slope: ``mu`` and the terrain
  name are labels of the linearisation only;
- ``plant``: the terrain plant (``dynamics.plant``) on the vehicle's terrain, exported tilted onto
  the slope plane as odometry reports it (``plant.to_state13(x, slope=...)``).

Vehicles are sampled around the nominal car of the simulators (``simulator_car.yaml``: the target
car's spec-sheet mass, geometry and limits, with tire-curve, tire-transient and drivetrain physics
of its own, so that the target car meets a sim-to-real gap) with the ranges of
``RandomisationConfig``: a multiplier
``*_scale`` on the target value, or the value itself. Every range ``(lo, hi)`` is sampled
uniformly, independently per vehicle:

- ``mass = 12 kg * mass_scale``; ``yaw_inertia`` scales with ``m L^2`` (``L = l_f + l_r``), times
  ``inertia_scale``; ``L = 0.54 m * wheelbase_scale``, ``l_f = L * front_fraction``;
- ``com_height``, magic-formula ``B`` factors (front and rear lateral and the longitudinal one,
  each its own ``tire_stiffness_scale``), ``drive_constant``, motor force and power limits
  (``drive_limit_scale``), rolling resistance and drag: multipliers;
- ``steer_max`` (rad), the ESC lag (the DBM's ``wheel_time_constant``, s), the servo lag (s) and a
  transport delay of ``delay_steps`` control steps (integers, inclusive): values;
- terrains: ``terrain_variants`` per chunk. By default each is procedurally generated
  (``procedural_terrain``: random base friction, rolling resistance and tire stiffness, half of
  them sloped, up to six friction patches; never a cart), so the pretraining world holds none of
  the shipped presets that the experiments test on. With ``terrains`` (preset names or YAML paths)
  the variants cycle through those from a random offset instead, each with every friction
  coefficient (base and patches) times one ``mu_scale`` draw, clipped to ``mu_limits``. Vehicles
  are spread evenly over the variants; the plant runs all of them in one batch, each vehicle with its own
  terrain's coefficients and friction patches.

The transport delay is applied here, per vehicle, on both models: the command issued at step
``k`` acts from step ``k + delay_steps`` (before that the vehicle keeps its initial command), so the
plant's own delay line is not used (``PlantParams.delay_steps = 0``) and vehicles of different
delays share one batch.

Drivers (``data.drivers``): ``1 - pursuit_fraction`` of the vehicles (a random split) drive open
loop with Bézier speed profiles, velocity noise and random-walk steering; the rest follow one of
``paths_per_chunk`` random closed paths with pure pursuit, at a forward Bézier speed profile with
the same velocity noise, plus white steering noise ``pursuit_steer_noise`` (closed loop: the
steering comes from each step's state). A vehicle starts at rest or, with probability
``moving_start_fraction``, rolling at a speed in ``initial_speed``; open-loop vehicles at a random
pose within ``±start_spread`` m, path followers near a random point of their path.

``actions[:, k]`` is the command issued at state ``k`` (the dynamics apply it after the delay);
the last one is issued but never applied. Arrays are float32, ``chunk_size`` vehicles at a time.
Randomness: per chunk ``c``, a numpy generator seeded from ``(seed, c)`` draws the vehicles,
terrains, paths and starts, and a torch generator on the device (seeded from it) draws the
commands; the same seed, chunk size, device and compile setting give bit-identical arrays.

How a chunk runs (the GPU wants few, large kernel launches and no host round trips):

- everything random is drawn before the loop: the host draws, then the whole chunk's commands
  (Bézier profiles, noise) on the device, stored time-major ``(T, n, 2)``;
- vehicles are laid out DBM first, then plant; one control step (``_control_step``) is a fixed
  set of batched operations whatever the number of vehicles, paths or terrains: pure pursuit of
  every path follower at once (``drivers.pursuit_on_paths`` on padded paths), the delay line
  (a shift register of the last ``D + 1`` commands, ``D`` the largest delay, and a gather), one DBM
  step and one plant step (``plant.step_batch``, each vehicle on its own terrain);
- each step's planar state and issued command go into preallocated device buffers; the 13-D
  export, the divergence check and the copy to the host happen once per chunk, in slabs;
- on a CPU the step runs on zero-copy numpy views of the tensors (faster at CPU batch sizes), on
  CUDA as eager torch ops. ``torch.compile`` is opt-in (``compile=True``, ``--compile``): the first
  compiled run on an H200 (torch 2.11) stopped at a device-side index assert in the generated
  kernel of this step, which the eager path does not hit at the same seed on a CPU; a device-side
  assert leaves the CUDA context unusable, so the eager fallback cannot save that run.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any, Callable, NamedTuple

import numpy as np
import torch

from .. import __version__, defaults
from ..backend import Array, namespace
from ..config import record_to_mapping
from ..control.pure_pursuit import PurePursuitConfig
from ..dynamics import dbm, plant
from ..dynamics.terrain import FrictionPatch, Slope, Terrain, load_terrain
from ..state import from_planar
from ..summary import Summary, progress
from .drivers import (
    PathBatch,
    SpeedProfileConfig,
    SteeringWalkConfig,
    closest_on_paths,
    path_batch,
    pursuit_on_paths,
    random_closed_path,
    random_closed_path_bounds,
    random_commands,
    random_speed_profile,
    velocity_noise,
)
from .store import CorpusWriter, open_corpus

__all__ = [
    "DT",
    "MODELS",
    "DRIVERS",
    "ProceduralTerrainConfig",
    "RandomisationConfig",
    "GenerateConfig",
    "SIMULATOR_CAR",
    "base_vehicle",
    "sample_vehicles",
    "procedural_terrain",
    "randomised_terrains",
    "resolve_device",
    "default_chunk_size",
    "generate_corpus",
]

DT = defaults.DT  # the control step (s), kept under this name for importers
_MAX_CHUNK = 1 << 20
_CHUNK_DEVICE_BYTES = 16 << 30
# Peak device bytes per vehicle-step of a chunk: the command draws (Bezier profiles, noise), the
# time-major commands and planar records; the export works in slabs.
_DEVICE_BYTES_PER_VEHICLE_STEP = 100
MODELS: tuple[str, ...] = ("dbm", "plant")
DRIVERS: tuple[str, ...] = ("random_walk", "pure_pursuit")

Range = tuple[float, float]


def _check_range(owner: str, name: str, value: tuple, *, positive: bool = False) -> None:
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi) or (positive and lo <= 0.0):
        need = "0 < lo <= hi" if positive else "lo <= hi"
        raise ValueError(f"{owner}.{name} must be (lo, hi) with {need}, got {value!r}")


@dataclass(frozen=True)
class ProceduralTerrainConfig:
    """Ranges of the procedurally generated pretraining terrains (see ``procedural_terrain``).

    The pretraining world is kept apart from the test world: by default no terrain of the corpus is
    a shipped preset, none has a cart, and the ranges span more than any one test terrain does.
    """

    mu: Range = (0.3, 1.1)                         # base friction coefficient
    rolling_resistance: Range = (0.0, 0.08)        # extra c_rr of the base surface
    stiffness_scale: Range = (0.6, 1.1)            # tire slip stiffness multiplier
    slope_probability: float = 0.5                 # of a terrain being sloped at all
    grade: Range = (0.0, 0.1)                      # rad, when sloped
    patches: tuple[int, int] = (0, 6)              # count, inclusive
    patch_size: Range = (1.0, 6.0)                 # m: circle radius, or rectangle half-side
    patch_spread: float = 25.0                     # m: patch centres within +-spread of the origin
    patch_mu: Range = (0.25, 1.1)
    patch_rolling_resistance: Range = (0.0, 0.15)

    def __post_init__(self) -> None:
        for name in ("mu", "stiffness_scale", "patch_size", "patch_mu"):
            _check_range("ProceduralTerrainConfig", name, getattr(self, name), positive=True)
        for name in ("rolling_resistance", "grade", "patch_rolling_resistance"):
            _check_range("ProceduralTerrainConfig", name, getattr(self, name))
            if getattr(self, name)[0] < 0.0:
                raise ValueError(f"ProceduralTerrainConfig.{name} must be non-negative, got {getattr(self, name)!r}")
        if not self.grade[1] < 1.0:
            raise ValueError(f"ProceduralTerrainConfig.grade must stay below 1 rad, got {self.grade!r}")
        if not 0.0 <= self.slope_probability <= 1.0:
            raise ValueError(f"ProceduralTerrainConfig.slope_probability must be in [0, 1], "
                             f"got {self.slope_probability!r}")
        lo, hi = self.patches
        if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi):
            raise ValueError(f"ProceduralTerrainConfig.patches must be integers (lo, hi) with 0 <= lo <= hi, "
                             f"got {self.patches!r}")
        if not (math.isfinite(self.patch_spread) and self.patch_spread >= 0.0):
            raise ValueError(f"ProceduralTerrainConfig.patch_spread must be >= 0, got {self.patch_spread!r}")


@dataclass(frozen=True)
class RandomisationConfig:
    """Ranges of the randomised vehicles and terrains (see the module docstring for their use)."""

    mass_scale: Range = (0.7, 1.5)
    inertia_scale: Range = (0.8, 1.25)
    wheelbase_scale: Range = (0.85, 1.15)
    front_fraction: Range = (0.4, 0.6)
    com_height_scale: Range = (0.7, 1.5)
    steer_max: Range = (0.35, 0.45)                # rad
    tire_stiffness_scale: Range = (0.6, 1.4)
    drive_constant_scale: Range = (0.6, 1.6)
    drive_limit_scale: Range = (0.7, 1.3)
    wheel_time_constant: Range = (0.1, 0.45)       # s: the ESC lag (plant) and T_w (DBM)
    steer_time_constant: Range = (0.02, 0.1)       # s
    delay_steps: tuple[int, int] = (0, 4)          # control steps, inclusive
    rolling_resistance_scale: Range = (0.5, 2.0)
    drag_scale: Range = (0.5, 2.0)
    dbm_cornering_scale: Range = (0.6, 1.2)
    terrains: tuple[str, ...] = ()                 # preset names or YAML paths; () = procedural terrains
    mu_scale: Range = (0.7, 1.3)                   # presets only
    mu_limits: Range = (0.15, 1.3)                 # presets only
    procedural: ProceduralTerrainConfig = ProceduralTerrainConfig()
    base_vehicle: str = "simulator"                # the car drawn around: simulator, target or a YAML path

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name in ("terrains", "delay_steps", "procedural", "base_vehicle"):
                continue
            _check_range("RandomisationConfig", f.name, getattr(self, f.name), positive=True)
        if not 0.0 < self.front_fraction[0] <= self.front_fraction[1] < 1.0:
            raise ValueError(f"RandomisationConfig.front_fraction must lie in (0, 1), got {self.front_fraction!r}")
        lo, hi = self.delay_steps
        if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo <= hi):
            raise ValueError(f"RandomisationConfig.delay_steps must be integers (lo, hi) with 0 <= lo <= hi, "
                             f"got {self.delay_steps!r}")
        object.__setattr__(self, "terrains", tuple(self.terrains))


@dataclass(frozen=True)
class GenerateConfig:
    """What ``generate_corpus`` draws besides the vehicles: model split, drivers, starts."""

    randomisation: RandomisationConfig = RandomisationConfig()
    dbm_fraction: float = 0.5
    pursuit_fraction: float = 0.3
    speed: SpeedProfileConfig = SpeedProfileConfig()
    steering: SteeringWalkConfig = SteeringWalkConfig()
    pursuit_speed: SpeedProfileConfig = SpeedProfileConfig(v_min=0.5, v_max=7.0, reverse_prob=0.0)
    pursuit_steer_noise: float = 0.02              # rad
    paths_per_chunk: int = 4
    path_radius: Range = (5.0, 25.0)               # m
    terrain_variants: int = 4                      # per chunk
    moving_start_fraction: float = 0.5
    initial_speed: Range = (0.5, 6.0)              # m/s
    start_spread: float = 10.0                     # m

    def __post_init__(self) -> None:
        for name in ("dbm_fraction", "pursuit_fraction", "moving_start_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"GenerateConfig.{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("paths_per_chunk", "terrain_variants"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"GenerateConfig.{name} must be a positive integer, got {value!r}")
        _check_range("GenerateConfig", "path_radius", self.path_radius, positive=True)
        _check_range("GenerateConfig", "initial_speed", self.initial_speed)
        if not (self.pursuit_steer_noise >= 0.0 and self.start_spread >= 0.0):
            raise ValueError("GenerateConfig.pursuit_steer_noise and start_spread must be >= 0")


# --- vehicles and terrains ---------------------------------------------------------------------------


SIMULATOR_CAR = FilePath(__file__).with_name("simulator_car.yaml")


@functools.lru_cache(maxsize=8)
def base_vehicle(name_or_path: str = "simulator") -> plant.PlantParams:
    """The car that the pretraining vehicles are drawn around.

    ``simulator`` (the default): the nominal car of the pretraining simulators, ``simulator_car.yaml``,
    whose fixed tire and drivetrain physics differ from the target car's (see that file);
    ``target``: the target car itself (``PlantParams()``), which leaks the car into pretraining and
    serves only comparisons; anything else: a YAML file of ``PlantParams`` fields.
    """
    if name_or_path == "target":
        return plant.PlantParams()
    return plant.load_plant_params(SIMULATOR_CAR if name_or_path == "simulator" else name_or_path)


def sample_vehicles(n: int, rng: np.random.Generator, config: RandomisationConfig = RandomisationConfig(),
                    base: plant.PlantParams | None = None) -> dict[str, np.ndarray]:
    """``n`` random vehicles around ``base`` (default ``base_vehicle(config.base_vehicle)``):
    PlantParams fields as ``(n,)`` arrays.

    ``delay_steps`` is an int64 array; the other fields are float64. Fields without a range keep
    ``base``'s value (broadcast).
    """
    base = base if base is not None else base_vehicle(config.base_vehicle)
    c = config

    def u(r: Range) -> np.ndarray:
        return rng.uniform(r[0], r[1], n)

    wheelbase = (base.l_f + base.l_r) * u(c.wheelbase_scale)
    front = u(c.front_fraction)
    mass = base.mass * u(c.mass_scale)
    length_ratio = wheelbase / (base.l_f + base.l_r)
    out = {f.name: np.full(n, float(getattr(base, f.name))) for f in dataclasses.fields(base)
           if f.name not in ("delay_steps", "substeps")}
    out.update(
        mass=mass,
        yaw_inertia=base.yaw_inertia * (mass / base.mass) * length_ratio**2 * u(c.inertia_scale),
        l_f=wheelbase * front,
        l_r=wheelbase * (1.0 - front),
        com_height=base.com_height * u(c.com_height_scale),
        steer_max=u(c.steer_max),
        tire_b_lat_front=base.tire_b_lat_front * u(c.tire_stiffness_scale),
        tire_b_lat_rear=base.tire_b_lat_rear * u(c.tire_stiffness_scale),
        tire_b_long=base.tire_b_long * u(c.tire_stiffness_scale),
        drive_constant=base.drive_constant * u(c.drive_constant_scale),
        drive_force_max=base.drive_force_max * u(c.drive_limit_scale),
        drive_power_max=base.drive_power_max * u(c.drive_limit_scale),
        esc_time_constant=u(c.wheel_time_constant),
        steer_time_constant=u(c.steer_time_constant),
        rolling_resistance=base.rolling_resistance * u(c.rolling_resistance_scale),
        drag_coefficient=base.drag_coefficient * u(c.drag_scale),
    )
    out["delay_steps"] = rng.integers(c.delay_steps[0], c.delay_steps[1] + 1, n, dtype=np.int64)
    return out


def _plant_params(vehicles: dict[str, np.ndarray], rows: np.ndarray) -> plant.PlantParams:
    fields = {k: v[rows] for k, v in vehicles.items() if k != "delay_steps"}
    return plant.PlantParams(**fields, delay_steps=0)


def procedural_terrain(rng: np.random.Generator, config: ProceduralTerrainConfig = ProceduralTerrainConfig(),
                       name: str = "procedural") -> Terrain:
    """One random terrain: base friction, rolling resistance and tire stiffness, with probability
    ``slope_probability`` a uniform slope of random grade and heading, and a random number of circle
    or rectangle friction patches (each its own ``mu`` and rolling resistance). Never a cart."""
    c = config
    grade = float(rng.uniform(*c.grade)) if rng.uniform() < c.slope_probability else 0.0
    heading = float(rng.uniform(-math.pi, math.pi))
    patches = []
    for _ in range(int(rng.integers(c.patches[0], c.patches[1] + 1))):
        cx, cy = rng.uniform(-c.patch_spread, c.patch_spread, 2)
        size = float(rng.uniform(*c.patch_size))
        mu, crr = float(rng.uniform(*c.patch_mu)), float(rng.uniform(*c.patch_rolling_resistance))
        if rng.uniform() < 0.5:
            patches.append(FrictionPatch(mu=mu, circle=(float(cx), float(cy), size), rolling_resistance=crr))
        else:
            aspect = float(rng.uniform(0.3, 1.0))
            patches.append(FrictionPatch(mu=mu, rect=(float(cx - size), float(cy - size * aspect),
                                                      float(cx + size), float(cy + size * aspect)),
                                         rolling_resistance=crr))
    mu = float(rng.uniform(*c.mu))
    return Terrain(name=name, mu=mu, description=f"procedural: mu {mu:.2f}, grade {grade:.3f} rad, "
                   f"{len(patches)} patches", rolling_resistance=float(rng.uniform(*c.rolling_resistance)),
                   stiffness_scale=float(rng.uniform(*c.stiffness_scale)),
                   slope=Slope(grade=grade, uphill_heading=heading), patches=tuple(patches))


def randomised_terrains(count: int, rng: np.random.Generator,
                        config: RandomisationConfig = RandomisationConfig()) -> list[Terrain]:
    """``count`` terrains: procedural ones (``procedural_terrain``) by default; with ``config.terrains``,
    the named presets cycled from a random offset, each with its friction coefficients (base and
    patches) times one ``mu_scale`` draw, clipped to ``mu_limits``."""
    if not config.terrains:
        return [procedural_terrain(rng, config.procedural) for _ in range(count)]
    presets = [load_terrain(name) for name in config.terrains]
    offset = int(rng.integers(len(presets)))
    lo, hi = config.mu_limits
    out = []
    for v in range(count):
        t = presets[(offset + v) % len(presets)]
        f = rng.uniform(*config.mu_scale)
        patches = tuple(dataclasses.replace(p, mu=float(np.clip(p.mu * f, lo, hi))) for p in t.patches)
        out.append(t.replace(mu=float(np.clip(t.mu * f, lo, hi)), patches=patches))
    return out


def _dbm_params(vehicles: dict[str, np.ndarray], variant_of: np.ndarray, terrains: list[Terrain],
                cornering_scale: np.ndarray) -> dict[str, np.ndarray]:
    """Per-vehicle DBM parameters (host arrays): each vehicle's plant linearised on its own terrain."""
    n = variant_of.shape[0]
    out: dict[str, np.ndarray] = {}
    for v, terrain in enumerate(terrains):
        rows = np.flatnonzero(variant_of == v)
        if rows.size == 0:
            continue
        lin = plant.linearised_dbm_params(_plant_params(vehicles, rows), terrain)
        for f in dataclasses.fields(lin):
            column = out.setdefault(f.name, np.zeros(n))
            column[rows] = np.broadcast_to(np.asarray(getattr(lin, f.name), dtype=np.float64), rows.shape)
    out["cornering_stiffness_front"] = out["cornering_stiffness_front"] * cornering_scale
    out["cornering_stiffness_rear"] = out["cornering_stiffness_rear"] * cornering_scale
    return out


# --- the batched simulation of one chunk ----------------------------------------------------------------


def resolve_device(device: str) -> torch.device:
    """``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``: ``defaults.resolve_device``
    (a bad name or an absent CUDA is a ``ValueError``), restricted to the simulation's CPU and CUDA."""
    dev = defaults.resolve_device(device, label="device")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {device!r}")
    return dev


def _split(n: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A random boolean mask with exactly ``round(n * fraction)`` True entries."""
    mask = np.zeros(n, dtype=bool)
    mask[: int(round(n * fraction))] = True
    return rng.permutation(mask)


# Plant coefficients that depend on the base vehicle only (RandomisationConfig has no range for
# them): the same in every chunk, so they stay Python floats (cheaper, and constant for a compiled step).
_BASE_COEFFS = frozenset({"v_min", "v_max", "inv_j", "c_x", "e_x", "c_y", "e_y", "grip", "inv_sig_x",
                          "inv_sig_y", "tau_c", "eps2", "inv_v_roll"})


@functools.lru_cache(maxsize=16)
def _patch_slots(config: GenerateConfig) -> int:
    """The most patch slots any chunk can need: the variants cycle the presets from a random offset,
    or each procedural terrain has at most ``procedural.patches[1]``."""
    v = config.terrain_variants
    names = list(config.randomisation.terrains)
    if not names:
        return v * config.randomisation.procedural.patches[1]
    counts = [len(load_terrain(name).patches) for name in names]
    return max(sum(counts[(o + i) % len(counts)] for i in range(v)) for o in range(len(counts)))


class _Sim(NamedTuple):
    """A chunk's constants for ``_control_step``; vehicles ordered DBM first, then plant."""

    n_dbm: int
    dbm: Any                         # dbm.coefficients: per-vehicle tensors
    plant: plant.PlantBatch | None
    pick: Array                      # (n, 1, 2) int64: D - delay_steps of each vehicle
    pursuit: PathBatch | None        # the path followers' paths
    pursuit_rows: Array              # (m,) int64 their rows
    pursuit_config: PurePursuitConfig
    steer_limit: float


def _push_delayed(line: Array, u: Array, pick: Array) -> tuple[Array, Array]:
    """Push the commands ``u (n, 2)`` issued now into ``line (n, D + 1, 2)`` (oldest first) and return
    it with the command each vehicle applies now: the one issued ``D - pick`` steps ago."""
    line = namespace(line).concatenate([line[:, 1:], u[:, None]], 1)
    return line, _take_rows(line, pick)


def _take_rows(line: Array, pick: Array) -> Array:
    if isinstance(line, torch.Tensor):
        return torch.gather(line, 1, pick)[:, 0]
    return np.take_along_axis(line, pick, 1)[:, 0]


def _with_steering(command: Array, rows: Array, steer: Array) -> Array:
    """``command (n, 2)`` with the steering of ``rows`` replaced by ``steer``."""
    if isinstance(command, torch.Tensor):
        return torch.stack([command[:, 0], command[:, 1].index_copy(0, rows, steer)], -1)
    out = command.copy()
    out[rows, 1] = steer
    return out


def _control_step(sim: _Sim, x_dbm: Array, x_plant: Array, line: Array, s: Array | None, command: Array,
                  noise: Array) -> tuple[Array, ...]:
    """One control step of the whole chunk, a fixed set of batched operations.

    ``command (n, 2)``: this step's open-loop commands; the path followers' steering replaces
    theirs (pure pursuit from the current states plus ``noise (m,)``; ``s (m,)`` their arc-length
    hints). Returns the next ``x_dbm``, ``x_plant``, ``line`` and ``s``, and this step's planar
    states ``(n, 6)`` ``[px, py, yaw, v_long, v_lat, r]`` and issued commands ``(n, 2)``.
    """
    xp = namespace(x_dbm)
    planar = xp.concatenate([x_dbm[:, :6], x_plant[:, :6]], 0)
    u = command
    if sim.pursuit is not None:
        sub = planar.index_select(0, sim.pursuit_rows) if xp is torch else planar[sim.pursuit_rows]
        pp = pursuit_on_paths(sim.pursuit, sub[:, 0:2], sub[:, 2], sub[:, 3], s_hint=s, config=sim.pursuit_config)
        steer = xp.clip(pp.steer + noise, -sim.steer_limit, sim.steer_limit)
        u = _with_steering(command, sim.pursuit_rows, steer)
        s = pp.s
    line, applied = _push_delayed(line, u, sim.pick)
    if sim.dbm is not None:
        x_dbm = dbm.step(x_dbm, applied[: sim.n_dbm], sim.dbm, DT)
    if sim.plant is not None:
        x_plant = plant.step_batch(x_plant, applied[sim.n_dbm:], sim.plant)
    return x_dbm, x_plant, line, s, planar, u


class _Stepper:
    """``_control_step``, through ``torch.compile`` when asked (one graph, no breaks). If a compiled
    call fails (compiling happens at the first call of each shape), it warns and runs eagerly from
    then on: the step is functional, so there is nothing to undo."""

    def __init__(self, compile: bool, *, backend: str | Callable = "inductor") -> None:
        self.compiled = compile
        self._fn = (torch.compile(_control_step, fullgraph=True, dynamic=False, backend=backend) if compile
                    else _control_step)

    def __call__(self, *args: Any) -> tuple[Array, ...]:
        if not self.compiled:
            return _control_step(*args)
        try:
            return self._fn(*args)
        except Exception as exc:
            first = str(exc).splitlines()[0] if str(exc) else ""
            warnings.warn(f"generate: the compiled control step failed ({type(exc).__name__}: {first}); "
                          "running it eagerly", RuntimeWarning)
            self.compiled, self._fn = False, _control_step
            return _control_step(*args)


def _as_numpy(obj: Any) -> Any:
    """Zero-copy numpy views of the CPU tensors in ``obj`` (nested NamedTuples and tuples)."""
    if isinstance(obj, torch.Tensor):
        return obj.numpy()
    if isinstance(obj, tuple):
        values = [_as_numpy(v) for v in obj]
        return type(obj)(*values) if hasattr(obj, "_fields") else tuple(values)
    return obj


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _export(rec: torch.Tensor, cmd: torch.Tensor, inv: np.ndarray, sloped: list[tuple[Any, np.ndarray]],
            ) -> tuple[np.ndarray, np.ndarray]:
    """Host arrays ``states (n, T, 13)`` and ``actions (n, T, 2)`` in vehicle order from the
    time-major records (internal order ``inv``), in slabs of vehicles; ``sloped``: ``(slope,
    vehicle ids)`` exported tilted onto their slope plane. On a CPU through numpy views."""
    steps, n = rec.shape[:2]
    states = np.empty((n, steps, 13), dtype=np.float32)
    actions = np.empty((n, steps, 2), dtype=np.float32)
    on_cpu = rec.device.type == "cpu"
    order: Array
    if on_cpu:  # numpy views: what follows is array-generic
        rec, cmd, order = rec.numpy(), cmd.numpy(), inv  # type: ignore[assignment]
    else:
        order = torch.as_tensor(inv, device=rec.device)
    xp = namespace(rec)
    slab = max(1, (1 << (22 if on_cpu else 26)) // (steps * 13))
    for lo in range(0, n, slab):
        hi = min(n, lo + slab)
        idx = order[lo:hi]
        planar = xp.moveaxis(rec[:, idx], 0, 1)
        s13 = from_planar(*(planar[..., i] for i in range(6)))
        for slope, ids in sloped:
            sel = ids[(ids >= lo) & (ids < hi)] - lo
            if sel.size:
                at = sel if on_cpu else torch.as_tensor(sel, device=rec.device)
                s13[at] = plant.to_state13(planar[at], slope=slope)
        a = xp.moveaxis(cmd[:, idx], 0, 1)
        if on_cpu:
            states[lo:hi], actions[lo:hi] = s13, a
        else:
            torch.from_numpy(states[lo:hi]).copy_(s13)
            torch.from_numpy(actions[lo:hi]).copy_(a)
    return states, actions


def _chunk(n: int, first_id: int, steps: int, rng: np.random.Generator, gen: torch.Generator,
           device: torch.device, config: GenerateConfig, bar: Any, *, stepper: Callable | None = None,
           times: dict[str, float] | None = None,
           backend: str | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Simulate ``n`` vehicles for ``steps`` states: host arrays ``states``, ``actions`` and labels.

    ``backend``: ``torch``, or ``numpy`` (zero-copy views of the CPU tensors: the same float32
    arithmetic, faster than torch's per-operation overhead at CPU batch sizes). The default is
    numpy on a CPU unless ``stepper`` is compiled.
    """
    rc = config.randomisation
    f32 = torch.float32
    stepper = stepper or _control_step
    times = times if times is not None else {}
    t0 = time.perf_counter()

    def dev(a: np.ndarray, dtype: torch.dtype = f32) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)

    # Everything per vehicle is drawn on the host first, in a fixed order.
    vehicles = sample_vehicles(n, rng, rc)
    is_dbm = _split(n, config.dbm_fraction, rng)
    is_pp = _split(n, config.pursuit_fraction, rng)
    terrains = randomised_terrains(config.terrain_variants, rng, rc)
    variant_of = rng.permutation(np.arange(n) % len(terrains))
    cornering_scale = rng.uniform(*rc.dbm_cornering_scale, n)
    dbm_fields = _dbm_params(vehicles, variant_of, terrains, cornering_scale)
    moving = rng.uniform(size=n) < config.moving_start_fraction
    v0 = np.where(moving, rng.uniform(*config.initial_speed, n), 0.0)
    px = rng.uniform(-config.start_spread, config.start_spread, n)
    py = rng.uniform(-config.start_spread, config.start_spread, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    path_of = np.full(n, -1, dtype=np.int64)
    paths = []
    pp_rows = np.flatnonzero(is_pp)
    if pp_rows.size:
        paths = [random_closed_path(rng, radius=config.path_radius) for _ in range(config.paths_per_chunk)]
        path_of[pp_rows] = rng.integers(0, len(paths), pp_rows.size)
        for p, path in enumerate(paths):
            rows = pp_rows[path_of[pp_rows] == p]
            at = path.at_arclength(rng.uniform(0.0, path.length, rows.size))
            lateral = rng.normal(0.0, 0.3, rows.size)
            px[rows] = at.point[:, 0] - lateral * np.sin(at.heading)
            py[rows] = at.point[:, 1] + lateral * np.cos(at.heading)
            yaw[rows] = at.heading + rng.normal(0.0, 0.1, rows.size)

    # Commands on the device, for the whole chunk at once.
    commands = torch.zeros((n, steps, 2), dtype=f32, device=device)
    ol_rows = np.flatnonzero(~is_pp)
    if ol_rows.size:
        ol = random_commands(ol_rows.size, steps, dt=DT, generator=gen, speed=config.speed,
                             steering=config.steering, initial_speed=dev(v0[ol_rows]), dtype=f32)
        commands[dev(ol_rows, torch.long)] = ol.actions
        del ol
    steer_noise = None
    if pp_rows.size:
        sp = config.pursuit_speed
        profile = random_speed_profile(pp_rows.size, steps, dt=DT, generator=gen, config=sp,
                                       initial=dev(v0[pp_rows]), dtype=f32)
        v_cmd = velocity_noise(profile.speed, generator=gen, std=sp.noise_std, v_min=sp.v_min, v_max=sp.v_max)
        commands[dev(pp_rows, torch.long), :, 0] = v_cmd
        del profile, v_cmd
        steer_noise = config.pursuit_steer_noise * torch.randn((n, steps), generator=gen, device=device, dtype=f32)

    # Internal layout: the DBM vehicles, then the plant's; per-step records are time-major.
    order = np.concatenate([np.flatnonzero(is_dbm), np.flatnonzero(~is_dbm)])
    inv = np.empty(n, dtype=np.int64)
    inv[order] = np.arange(n)
    n_dbm = int(is_dbm.sum())
    order_dev = dev(order, torch.long)
    cmd = commands[order_dev].transpose(0, 1).contiguous()          # (T, n, 2)
    del commands
    follow = np.flatnonzero(is_pp[order])                            # internal rows of the path followers
    noise = torch.zeros((steps, 0), dtype=f32, device=device)
    if steer_noise is not None:
        noise = steer_noise[dev(order[follow], torch.long)].transpose(0, 1).contiguous()   # (T, m)
    del steer_noise

    ref = torch.zeros((), dtype=f32, device=device)
    d_max = rc.delay_steps[1]
    delay = vehicles["delay_steps"][order]
    initial = torch.stack([dev(v0[order]), torch.zeros(n, dtype=f32, device=device)], -1)
    line = initial[:, None, :].expand(n, d_max + 1, 2).contiguous()
    pick = dev(d_max - delay, torch.long).view(n, 1, 1).expand(n, 1, 2).contiguous()

    dbm_rows, plant_rows = order[:n_dbm], order[n_dbm:]
    dbm_params = None
    x_dbm = torch.zeros((0, dbm.X_DIM), dtype=f32, device=device)
    if dbm_rows.size:
        # Converted once into the coefficient record that dbm.step takes as it is.
        dbm_params = dbm.coefficients(dbm.DBMParams(**{k: v[dbm_rows] for k, v in dbm_fields.items()}), ref)
        zeros = torch.zeros(dbm_rows.size, dtype=f32, device=device)
        x_dbm = torch.stack([dev(px[dbm_rows]), dev(py[dbm_rows]), dev(yaw[dbm_rows]), dev(v0[dbm_rows]),
                             zeros, zeros, dev(v0[dbm_rows])], -1)
    plant_batch = None
    x_plant = torch.zeros((0, plant.CORE_DIM), dtype=f32, device=device)
    if plant_rows.size:
        plant_batch = plant.plant_batch(_plant_params(vehicles, plant_rows), terrains, variant_of[plant_rows], ref,
                                        patch_slots=_patch_slots(config), as_floats=_BASE_COEFFS)
        x_plant = plant.initial_state(_plant_params(vehicles, plant_rows).as_arrays(ref), (plant_rows.size,),
                                      px=dev(px[plant_rows]), py=dev(py[plant_rows]), yaw=dev(yaw[plant_rows]),
                                      v_long=dev(v0[plant_rows]), like_array=ref)

    steer_limit = config.steering.steer_max
    # The driver assumes the target car's geometry whatever the vehicle (it does not know it).
    pp_config = PurePursuitConfig(steer_max=steer_limit)
    pursuit, s = None, None
    if follow.size:
        segments, width = random_closed_path_bounds(config.path_radius, window=pp_config.search_window)
        pursuit = path_batch(paths, path_of[order[follow]], like_array=ref, window=pp_config.search_window,
                             segments=segments, width=width)
        xy0 = torch.stack([dev(px[order[follow]]), dev(py[order[follow]])], -1)
        s = closest_on_paths(pursuit, xy0).s
    sim = _Sim(n_dbm, dbm_params, plant_batch, pick, pursuit, dev(follow, torch.long), pp_config, steer_limit)
    _sync(device)
    t1 = time.perf_counter()

    rec = torch.empty((steps, n, 6), dtype=f32, device=device)
    if backend is None:
        backend = "numpy" if device.type == "cpu" and not getattr(stepper, "compiled", False) else "torch"
    if backend == "numpy":
        if device.type != "cpu":
            raise ValueError(f"generate: the numpy backend runs on the CPU only, not on {device}")
        sim, x_dbm, x_plant, line, s, cmd_k, noise_k, rec_k = _as_numpy((sim, x_dbm, x_plant, line, s, cmd, noise, rec))
        run = _control_step
    else:
        cmd_k, noise_k, rec_k, run = cmd, noise, rec, stepper
    for k in range(steps):
        x_dbm, x_plant, line, s, planar, u = run(sim, x_dbm, x_plant, line, s, cmd_k[k], noise_k[k])
        rec_k[k] = planar
        cmd_k[k] = u
        if k == 0:
            _sync(device)
            times["first_step"] = times.get("first_step", 0.0) + time.perf_counter() - t1
        if k < steps - 1:
            bar.update(n)
    finite = torch.isfinite(rec).all(2).all(0).cpu().numpy()[inv]    # also the end of the chunk's device work
    t2 = time.perf_counter()
    if not finite.all():
        i = int(np.argmin(finite))
        raise FloatingPointError(
            f"generate: the {'dbm' if is_dbm[i] else 'plant'} rollout of vehicle {first_id + i} on terrain "
            f"{terrains[variant_of[i]].name!r} diverged (mass {vehicles['mass'][i]:.3g} kg, delay "
            f"{vehicles['delay_steps'][i]} steps); narrow the RandomisationConfig ranges")
    sloped = [(t.slope, np.flatnonzero(~is_dbm & (variant_of == v))) for v, t in enumerate(terrains)
              if t.slope.grade != 0.0]
    states_host, actions_host = _export(rec, cmd, inv, sloped)
    t3 = time.perf_counter()
    for name, dt_s in (("setup", t1 - t0), ("simulate", t2 - t1), ("export", t3 - t2)):
        times[name] = times.get(name, 0.0) + dt_s

    mu = np.array([t.mu for t in terrains])[variant_of]
    labels = {
        "vehicle": np.arange(first_id, first_id + n, dtype=np.int64),
        "model": np.where(is_dbm, "dbm", "plant"),
        "driver": np.where(is_pp, "pure_pursuit", "random_walk"),
        "terrain": np.array([t.name for t in terrains])[variant_of],
        "mu": mu,
        "mass": vehicles["mass"],
        "yaw_inertia": vehicles["yaw_inertia"],
        "l_f": vehicles["l_f"],
        "l_r": vehicles["l_r"],
        "com_height": vehicles["com_height"],
        "steer_max": vehicles["steer_max"],
        "drive_constant": vehicles["drive_constant"],
        "wheel_time_constant": vehicles["esc_time_constant"],
        "steer_time_constant": vehicles["steer_time_constant"],
        "delay_steps": vehicles["delay_steps"],
        # The DBM's values; for a plant vehicle, the ones of its linearisation (before dbm_cornering_scale).
        "cornering_stiffness_front": np.where(is_dbm, dbm_fields["cornering_stiffness_front"],
                                              dbm_fields["cornering_stiffness_front"] / cornering_scale),
        "cornering_stiffness_rear": np.where(is_dbm, dbm_fields["cornering_stiffness_rear"],
                                             dbm_fields["cornering_stiffness_rear"] / cornering_scale),
        "rolling_resistance": dbm_fields["rolling_resistance"],
        "drag_coefficient": vehicles["drag_coefficient"],
        "initial_speed": v0,
        "path": path_of,
    }
    return states_host, actions_host, labels


# --- the corpus ------------------------------------------------------------------------------------------


def _directory_bytes(path: FilePath) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _counts(values: np.ndarray) -> dict[str, int]:
    names, counts = np.unique(values, return_counts=True)
    return {str(k): int(c) for k, c in zip(names, counts)}


def default_chunk_size(device: torch.device, steps: int) -> int:
    """Vehicles per chunk when none is given: 4096 on a CPU; on CUDA the largest power of two up to
    2^20 whose chunk needs at most about 16 GiB of device memory (262,144 vehicles at 500 steps)."""
    if device.type != "cuda":
        return 4096
    chunk = _MAX_CHUNK
    while chunk > 1024 and chunk * steps * _DEVICE_BYTES_PER_VEHICLE_STEP > _CHUNK_DEVICE_BYTES:
        chunk //= 2
    return chunk


def generate_corpus(out: str | FilePath, *, vehicles: int, seconds: float, seed: int = 0, device: str = "auto",
                    config: GenerateConfig = GenerateConfig(), chunk_size: int | None = None,
                    shard_trajectories: int = 1024, overwrite: bool = False,
                    progress_bar: bool = True, compile: bool = False) -> Summary:
    """Simulate ``vehicles`` randomised vehicles for ``seconds`` each and write the corpus to ``out``.

    Returns the summary: counts, ``steps`` (states per trajectory), throughput, output size and the
    corpus ``manifest_hash``, plus ``time_s`` (seconds spent in chunk set-up, simulation, export to
    the host and writing; ``first_step`` is part of ``simulate`` and holds any compilation) and
    ``simulate_vehicle_steps_per_s`` (the simulation alone). ``chunk_size`` vehicles are simulated at
    a time (default ``default_chunk_size``); the output depends on it, on the seed and on the device.
    ``compile``: run the control step through ``torch.compile`` (off by default: see the module note).
    """
    if isinstance(vehicles, bool) or not isinstance(vehicles, (int, np.integer)) or vehicles < 1:
        raise ValueError(f"vehicles must be a positive integer, got {vehicles!r}")
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be a positive number, got {seconds!r}")
    steps = int(round(seconds / DT))
    if steps < 2:
        raise ValueError(f"seconds must cover at least two states ({2 * DT} s), got {seconds!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    out = FilePath(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"output directory {out} exists and is not empty; "
                         "pass overwrite=True (--overwrite) to replace it")
    dev = resolve_device(device)
    chunk = min(int(vehicles), chunk_size or default_chunk_size(dev, steps))
    stepper = _Stepper(bool(compile))
    n_chunks = -(-int(vehicles) // chunk)
    metadata = {"generator": "optcar generate", "optcar_version": __version__, "dt": DT, "seed": int(seed),
                "seconds": float(seconds), "vehicles": int(vehicles), "chunk_size": chunk,
                "device": dev.type, "config": record_to_mapping(config)}

    start = time.perf_counter()
    models, drivers, terrains = [], [], []
    try:
        writer = CorpusWriter(out, shard_trajectories=shard_trajectories, metadata=metadata, overwrite=overwrite)
    except FileExistsError as exc:
        raise ValueError(str(exc)) from None
    bar = progress(total=int(vehicles) * (steps - 1), desc="generate", unit="veh-step", unit_scale=True,
                   disable=not progress_bar)
    times = {"setup": 0.0, "first_step": 0.0, "simulate": 0.0, "export": 0.0, "write": 0.0}
    with writer, bar, torch.inference_mode():
        for c in range(n_chunks):
            n = min(chunk, int(vehicles) - c * chunk)
            rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(c,)))
            gen = torch.Generator(device=dev).manual_seed(int(rng.integers(0, 2**63 - 1)))
            states, actions, labels = _chunk(n, c * chunk, steps, rng, gen, dev, config, bar,
                                             stepper=stepper, times=times)
            t = time.perf_counter()
            writer.add(states, actions, labels=labels)
            del states, actions
            times["write"] += time.perf_counter() - t
            models.append(labels["model"])
            drivers.append(labels["driver"])
            terrains.append(labels["terrain"])
    t = time.perf_counter()
    elapsed = t - start
    corpus = open_corpus(out)
    return {
        "command": "generate",
        "out": str(out),
        "vehicles": int(vehicles),
        "trajectories": corpus.n_trajectories,
        "steps": corpus.steps,
        "dt": DT,
        "seconds": float(seconds),
        "seed": int(seed),
        "device": str(dev),
        "chunk_size": chunk,
        "chunks": n_chunks,
        "shards": len(corpus.shards),
        "vehicle_steps": int(vehicles) * (steps - 1),
        "elapsed_s": elapsed,
        "vehicle_steps_per_s": int(vehicles) * (steps - 1) / max(elapsed, 1e-9),
        "simulate_vehicle_steps_per_s": int(vehicles) * (steps - 1) / max(times["simulate"], 1e-9),
        "compiled": stepper.compiled,
        "time_s": times,
        "bytes": _directory_bytes(out),
        "manifest_hash": corpus.manifest_hash,
        "models": _counts(np.concatenate(models)),
        "drivers": _counts(np.concatenate(drivers)),
        "terrains": _counts(np.concatenate(terrains)),
    }
