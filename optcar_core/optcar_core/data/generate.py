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

Vehicles are sampled around the target car (``plant.PlantParams()``, whose linearisation on the
road is ``dbm.load_params("target")``) with the ranges of ``RandomisationConfig``: a multiplier
``*_scale`` on the target value, or the value itself. Every range ``(lo, hi)`` is sampled
uniformly, independently per vehicle:

- ``mass = 12 kg * mass_scale``; ``yaw_inertia`` scales with ``m L^2`` (``L = l_f + l_r``), times
  ``inertia_scale``; ``L = 0.54 m * wheelbase_scale``, ``l_f = L * front_fraction``;
- ``com_height``, magic-formula ``B`` factors (front and rear lateral and the longitudinal one,
  each its own ``tire_stiffness_scale``), ``drive_constant``, motor force and power limits
  (``drive_limit_scale``), rolling resistance and drag: multipliers;
- ``steer_max`` (rad), the ESC lag (the DBM's ``wheel_time_constant``, s), the servo lag (s) and a
  transport delay of ``delay_steps`` control steps (integers, inclusive): values;
- terrains: ``terrain_variants`` per chunk, cycling through the presets (``terrains``, default all
  of ``terrain.terrain_presets()``) from a random offset, each with every friction coefficient
  (base and patches) times one ``mu_scale`` draw, clipped to ``mu_limits``. Vehicles are spread
  evenly over the variants; the plant runs one batch per variant.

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
the last one is issued but never applied. Arrays are float32, simulated batched in torch on the
chosen device, ``chunk_size`` vehicles at a time. Randomness: per chunk ``c``, a numpy generator
seeded from ``(seed, c)`` draws the vehicles, terrains, paths and starts, and a torch generator on
the device (seeded from it) draws the commands; the same seed, chunk size and device give
bit-identical arrays.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any, Callable

import numpy as np
import torch

from .. import __version__
from ..config import load_record, record_to_mapping
from ..control.pure_pursuit import PurePursuitConfig
from ..dynamics import dbm, plant
from ..dynamics.terrain import Terrain, load_terrain, terrain_presets
from ..summary import emit, progress
from .drivers import (
    PathFollower,
    SpeedProfileConfig,
    SteeringWalkConfig,
    random_closed_path,
    random_commands,
    random_speed_profile,
    velocity_noise,
)
from .store import CorpusWriter, open_corpus

__all__ = [
    "DT",
    "MODELS",
    "DRIVERS",
    "RandomisationConfig",
    "GenerateConfig",
    "sample_vehicles",
    "randomised_terrains",
    "resolve_device",
    "generate_corpus",
    "add_arguments",
    "run",
]

DT = 0.02
MODELS: tuple[str, ...] = ("dbm", "plant")
DRIVERS: tuple[str, ...] = ("random_walk", "pure_pursuit")

Range = tuple[float, float]


def _check_range(owner: str, name: str, value: tuple, *, positive: bool = False) -> None:
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi) or (positive and lo <= 0.0):
        need = "0 < lo <= hi" if positive else "lo <= hi"
        raise ValueError(f"{owner}.{name} must be (lo, hi) with {need}, got {value!r}")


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
    terrains: tuple[str, ...] = ()                 # preset names or YAML paths; () = every preset
    mu_scale: Range = (0.7, 1.3)
    mu_limits: Range = (0.15, 1.3)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name in ("terrains", "delay_steps"):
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


def sample_vehicles(n: int, rng: np.random.Generator, config: RandomisationConfig = RandomisationConfig(),
                    base: plant.PlantParams | None = None) -> dict[str, np.ndarray]:
    """``n`` random vehicles around ``base`` (default the target car): PlantParams fields as ``(n,)`` arrays.

    ``delay_steps`` is an int64 array; the other fields are float64. Fields without a range keep
    ``base``'s value (broadcast).
    """
    base = base if base is not None else plant.PlantParams()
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


def randomised_terrains(count: int, rng: np.random.Generator,
                        config: RandomisationConfig = RandomisationConfig()) -> list[Terrain]:
    """``count`` terrains cycling through the configured presets from a random offset, each with its
    friction coefficients (base and patches) times one ``mu_scale`` draw, clipped to ``mu_limits``."""
    names = list(config.terrains) or terrain_presets()
    presets = [load_terrain(name) for name in names]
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


# --- one chunk -----------------------------------------------------------------------------------------


def resolve_device(device: str) -> torch.device:
    """``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but CUDA is not available here (use --device cpu or auto)")
    return dev


def _split(n: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A random boolean mask with exactly ``round(n * fraction)`` True entries."""
    mask = np.zeros(n, dtype=bool)
    mask[: int(round(n * fraction))] = True
    return rng.permutation(mask)


def _simulate(step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor,
              to13: Callable[[torch.Tensor], torch.Tensor], commands: torch.Tensor, delay: torch.Tensor,
              initial_command: torch.Tensor, follower: PathFollower | None, pursuit_rows: torch.Tensor | None,
              steer_noise: torch.Tensor | None, steer_limit: float, bar: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll ``x0 (m, S)`` through ``commands (m, T, 2)``; closed-loop steering for ``pursuit_rows``."""
    m, steps = commands.shape[:2]
    d_max = int(delay.max()) if m else 0
    # history[:, j] holds the command issued d_max - j steps ago (j = d_max: this step's).
    history = initial_command[:, None, :].expand(m, d_max + 1, 2).clone()
    pick = (d_max - delay).view(m, 1, 1).expand(m, 1, 2)
    x = x0
    states, actions = [], []
    for k in range(steps):
        states.append(to13(x))
        u = commands[:, k].clone()
        if follower is not None:
            sub = x[pursuit_rows]
            steer = follower(sub[:, 0:2], sub[:, 2], sub[:, 3]) + steer_noise[:, k]
            u[pursuit_rows, 1] = steer.clamp(-steer_limit, steer_limit)
        actions.append(u)
        if k == steps - 1:
            break
        history = torch.cat([history[:, 1:], u[:, None]], 1)
        x = step(x, torch.gather(history, 1, pick)[:, 0])
        bar.update(m)
    return torch.stack(states, 1), torch.stack(actions, 1)


def _on_device(step: Callable, to13: Callable, params: Any, device: torch.device) -> tuple[Callable, Callable]:
    """``step(x, u)`` and ``to13(x)`` on torch tensors of ``device``, with ``params`` converted once.

    On a CPU the dynamics run on zero-copy numpy views of the tensors: the same float32 arithmetic,
    several times faster than torch for the small batches of a CPU run.
    """
    if device.type != "cpu":
        p = params.as_arrays(torch.zeros((), dtype=torch.float32, device=device))
        return (lambda x, u: step(x, u, p)), to13
    p = params.as_arrays(np.zeros((), dtype=np.float32))
    return (lambda x, u: torch.from_numpy(step(x.numpy(), u.numpy(), p)),
            lambda x: torch.from_numpy(to13(x.numpy())))


def _chunk(n: int, first_id: int, steps: int, rng: np.random.Generator, gen: torch.Generator,
           device: torch.device, config: GenerateConfig, bar: Any) -> tuple[np.ndarray, np.ndarray, dict]:
    rc = config.randomisation
    f32 = torch.float32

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

    # Commands on the device.
    commands = torch.zeros((n, steps, 2), dtype=f32, device=device)
    ol_rows = np.flatnonzero(~is_pp)
    if ol_rows.size:
        ol = random_commands(ol_rows.size, steps, dt=DT, generator=gen, speed=config.speed,
                             steering=config.steering, initial_speed=dev(v0[ol_rows]), dtype=f32)
        commands[dev(ol_rows, torch.long)] = ol.actions
    steer_noise = None
    if pp_rows.size:
        sp = config.pursuit_speed
        profile = random_speed_profile(pp_rows.size, steps, dt=DT, generator=gen, config=sp,
                                       initial=dev(v0[pp_rows]), dtype=f32)
        v_cmd = velocity_noise(profile.speed, generator=gen, std=sp.noise_std, v_min=sp.v_min, v_max=sp.v_max)
        commands[dev(pp_rows, torch.long), :, 0] = v_cmd
        steer_noise = config.pursuit_steer_noise * torch.randn((n, steps), generator=gen, device=device, dtype=f32)

    states = torch.zeros((n, steps, 13), dtype=f32, device=device)
    actions = torch.zeros((n, steps, 2), dtype=f32, device=device)
    ref = torch.zeros((), dtype=f32, device=device)
    steer_limit = config.steering.steer_max
    groups = [("dbm", np.flatnonzero(is_dbm), None)]
    groups += [("plant", np.flatnonzero(~is_dbm & (variant_of == v)), v) for v in range(len(terrains))]
    for model, rows, variant in groups:
        if rows.size == 0:
            continue
        if model == "dbm":
            params = dbm.DBMParams(**{k: v[rows] for k, v in dbm_fields.items()})
            x0 = torch.stack([dev(px[rows]), dev(py[rows]), dev(yaw[rows]), dev(v0[rows]),
                              *([torch.zeros(rows.size, dtype=f32, device=device)] * 2), dev(v0[rows])], -1)
            step, to13 = _on_device(lambda x, u, p: dbm.step(x, u, p, DT), dbm.to_state13, params, device)
        else:
            vehicle = _plant_params(vehicles, rows)
            terrain = terrains[variant]
            x0 = plant.initial_state(vehicle.as_arrays(ref), (rows.size,), px=dev(px[rows]), py=dev(py[rows]),
                                     yaw=dev(yaw[rows]), v_long=dev(v0[rows]), like_array=ref)
            step, to13 = _on_device(lambda x, u, p, t=terrain: plant.step(x, u, p, t, DT),
                                    lambda x, s=terrain.slope: plant.to_state13(x, slope=s), vehicle, device)
        local_pp = np.flatnonzero(is_pp[rows])
        follower = None
        if local_pp.size:
            # The driver assumes the target car's geometry whatever the vehicle (it does not know it).
            follower = PathFollower(paths, path_of[rows[local_pp]], config=PurePursuitConfig(steer_max=steer_limit))
        idx = dev(rows, torch.long)
        initial_command = torch.stack([dev(v0[rows]), torch.zeros(rows.size, dtype=f32, device=device)], -1)
        s, a = _simulate(step, x0, to13, commands[idx], dev(vehicles["delay_steps"][rows], torch.long),
                         initial_command, follower, dev(local_pp, torch.long) if local_pp.size else None,
                         steer_noise[idx][dev(local_pp, torch.long)] if local_pp.size else None, steer_limit, bar)
        states[idx] = s
        actions[idx] = a

    states_host = states.cpu().numpy()
    actions_host = actions.cpu().numpy()
    bad = ~np.isfinite(states_host).reshape(n, -1).all(1)
    if bad.any():
        i = int(np.argmax(bad))
        raise FloatingPointError(
            f"generate: the {'dbm' if is_dbm[i] else 'plant'} rollout of vehicle {first_id + i} on terrain "
            f"{terrains[variant_of[i]].name!r} diverged (mass {vehicles['mass'][i]:.3g} kg, delay "
            f"{vehicles['delay_steps'][i]} steps); narrow the RandomisationConfig ranges")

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


def generate_corpus(out: str | FilePath, *, vehicles: int, seconds: float, seed: int = 0, device: str = "auto",
                    config: GenerateConfig = GenerateConfig(), chunk_size: int | None = None,
                    shard_trajectories: int = 1024, overwrite: bool = False,
                    progress_bar: bool = True) -> dict[str, Any]:
    """Simulate ``vehicles`` randomised vehicles for ``seconds`` each and write the corpus to ``out``.

    Returns the summary: counts, ``steps`` (states per trajectory), throughput, output size and the
    corpus ``manifest_hash``. ``chunk_size`` vehicles are simulated at a time (default 4096 on a CPU,
    32768 on a GPU); the output depends on it, on the seed and on the device.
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
    chunk = min(int(vehicles), chunk_size or (32768 if dev.type == "cuda" else 4096))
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
    with writer, bar, torch.inference_mode():
        for c in range(n_chunks):
            n = min(chunk, int(vehicles) - c * chunk)
            rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(c,)))
            gen = torch.Generator(device=dev).manual_seed(int(rng.integers(0, 2**63 - 1)))
            states, actions, labels = _chunk(n, c * chunk, steps, rng, gen, dev, config, bar)
            writer.add(states, actions, labels=labels)
            models.append(labels["model"])
            drivers.append(labels["driver"])
            terrains.append(labels["terrain"])
    elapsed = time.perf_counter() - start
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
        "bytes": _directory_bytes(out),
        "manifest_hash": corpus.manifest_hash,
        "models": _counts(np.concatenate(models)),
        "drivers": _counts(np.concatenate(drivers)),
        "terrains": _counts(np.concatenate(terrains)),
    }


# --- CLI ---------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output corpus directory")
    parser.add_argument("--vehicles", type=int, required=True, help="randomised vehicles (one trajectory each)")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each trajectory (default 10 s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda or cuda:N")
    parser.add_argument("--chunk", type=int, default=None,
                        help="vehicles simulated at once (default 4096 on CPU, 32768 on CUDA)")
    parser.add_argument("--shard", type=int, default=1024, help="trajectories per shard (default 1024)")
    parser.add_argument("--config", default=None, help="YAML file of GenerateConfig fields (overrides the defaults)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing corpus in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _text(s: dict[str, Any]) -> str:
    def counts(d: dict[str, int]) -> str:
        return ", ".join(f"{k} {v:,}" for k, v in d.items())

    size = s["bytes"] / 2**20
    rows = [
        ("corpus", s["out"]),
        ("vehicles", f"{s['vehicles']:,} ({counts(s['models'])}; {counts(s['drivers'])})"),
        ("terrains", counts(s["terrains"])),
        ("trajectories", f"{s['trajectories']:,} x {s['steps']} states ({s['seconds']:g} s at dt {s['dt']} s), "
                         f"{s['shards']} shard(s)"),
        ("throughput", f"{s['vehicle_steps_per_s']:,.0f} vehicle-steps/s on {s['device']} "
                       f"({s['elapsed_s']:.1f} s in all)"),
        ("size", f"{size:,.1f} MiB" if size >= 1.0 else f"{s['bytes'] / 1024:,.1f} KiB"),
        ("manifest", s["manifest_hash"]),
    ]
    return "\n".join(f"{name:<13}{value}" for name, value in rows)


def run(args: argparse.Namespace) -> int:
    config = load_record(GenerateConfig, args.config) if args.config else GenerateConfig()
    summary = generate_corpus(args.out, vehicles=args.vehicles, seconds=args.seconds, seed=args.seed,
                              device=args.device, config=config, chunk_size=args.chunk,
                              shard_trajectories=args.shard, overwrite=args.overwrite,
                              progress_bar=not args.no_progress)
    emit(summary, as_json=args.json, text=_text(summary))
    return 0
