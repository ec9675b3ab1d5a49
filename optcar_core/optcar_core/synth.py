r"""``optcar synth``: targeted synthetic rollouts of system-identified DBMs (paper section 4.3).

    optcar synth --params road=road.yaml grass=grass.yaml ... --out DIR [--windows 400000]
                 [--seconds 10] [--seed K] [--plot PNG] [--json]

Each ``--params`` file is a DBM identified on one terrain (``optcar sysid``), given as
``TERRAIN=PATH`` or as a path whose file stem names the terrain. For each terrain ``e`` the
calibrated model ``F_psi_e`` is rolled out from randomised initial speeds under randomised commands
(the paper's implementation details):

- speed: a Bézier velocity profile within ``[-2, 8]`` m/s plus white velocity noise of
  ``sigma = 0.2`` m/s, clipped to the limits (``data.drivers.random_commands``);
- steering: a reflected random walk within ``±0.41`` rad;
- ``seconds`` (10 s) at ``dt = 0.02`` per trajectory, starting at the profile's first speed with
  the wheel speed matched (rolling), at the origin with a random heading.

Beyond the paper, ``SynthConfig.envelope_factor`` (``--envelope-factor F``) keeps the rollouts inside
the lateral acceleration that the identified DBM was fitted on: the DBM's tires have no friction
limit, so a random walk at full steering at 6 m/s turns it at two or three g, which no car on these
terrains does, and a model fine-tuned on that learns grip that is not there. With ``a_env`` the data's
envelope that ``optcar sysid`` wrote into the file (``dbm.ENVELOPE_KEY``), the steering at each step
is scaled by ``min(1, delta_lim / steer_max)``, ``tan(delta_lim) = L F a_env / v^2`` with ``L = l_f +
l_r`` (a bicycle at ``v`` on steering ``delta`` turns with ``v^2 tan(delta) / L``) and ``v`` the
fastest noise-free commanded speed of the last ``ENVELOPE_MEMORY_S`` (the car's speed follows its
commands with lags of about a second, so after a slowing command it is still fast): the same walk,
narrowed where it would leave the envelope. The
speeds keep their full range: the synthetic data still reach the speeds the real driving lacks, on
turns within the grip the data showed.

The trajectory count follows from the window budget: a trajectory of ``T = seconds / dt`` states gives
``T - (M + N)`` windows of history ``M`` and horizon ``N`` (the model's 250 and 50), so the default
400K windows over four terrains is 500 rollouts of 500 states per terrain. The corpus has the format
of ``optcar generate`` (docs/data.md) with ``"generator": "optcar synth"`` in its metadata and the
labels ``terrain``, ``model = "synthetic"`` and ``params`` (the file), so that the fine-tuning recipes
can tell it from real data. Generation is deterministic for a seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from . import __version__
from .config import ConfigError, is_positive_number, record_to_mapping
from .data.drivers import Commands, SpeedProfileConfig, SteeringWalkConfig, random_commands
from .data.store import CorpusWriter, open_corpus
from .defaults import DT, HISTORY, HORIZON
from .dynamics import dbm
from .summary import progress

__all__ = ["GENERATOR", "ENVELOPE_MEMORY_S", "SynthConfig", "TerrainParams", "parse_params", "synth_commands",
           "within_envelope", "rollouts", "synthesise"]

GENERATOR = "optcar synth"
ENVELOPE_MEMORY_S = 2.0  # s: the commanded speeds that bound the car's speed now (module docstring)


@dataclass(frozen=True)
class SynthConfig:
    """What ``optcar synth`` rolls out (defaults: the paper's implementation details)."""

    windows: int = 400_000         # over all terrains; sets the trajectory count (module docstring)
    seconds: float = 10.0          # per trajectory
    dt: float = DT
    history: int = HISTORY         # M, for the window count only
    horizon: int = HORIZON         # N
    speed: SpeedProfileConfig = field(default_factory=SpeedProfileConfig)       # [-2, 8] m/s, sigma 0.2
    steering: SteeringWalkConfig = field(default_factory=SteeringWalkConfig)   # ±0.41 rad
    chunk: int = 256               # rollouts integrated at a time
    # None: the paper's steering. A factor F > 0: turns within F times each file's lateral-acceleration
    # envelope (module docstring); a file without one is an error
    envelope_factor: float | None = None

    def __post_init__(self) -> None:
        for name in ("windows", "history", "horizon", "chunk"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"SynthConfig.{name} must be a positive integer, got {value!r}")
        for name in ("seconds", "dt"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"SynthConfig.{name} must be a positive number, got {value!r}")
        if self.envelope_factor is not None and not is_positive_number(self.envelope_factor):
            raise ValueError(f"SynthConfig.envelope_factor must be None or a positive number, "
                             f"got {self.envelope_factor!r}")
        if self.steps <= self.history + self.horizon:
            raise ValueError(f"SynthConfig.seconds = {self.seconds} s gives {self.steps} states, not more than "
                             f"history + horizon = {self.history + self.horizon}: no window would fit")

    @property
    def steps(self) -> int:
        return int(round(self.seconds / self.dt))

    @property
    def windows_per_trajectory(self) -> int:
        return self.steps - (self.history + self.horizon)

    def trajectories_per_terrain(self, terrains: int) -> int:
        return max(1, math.ceil(self.windows / (terrains * self.windows_per_trajectory)))


class TerrainParams(NamedTuple):
    terrain: str
    path: Path
    params: dbm.DBMParams
    delay_steps: int = 0  # the command delay identified with the parameters (``sysid``): see ``rollouts``
    lateral_envelope: float | None = None  # m/s^2, of the data of the fit (``sysid``): see ``rollouts``


def parse_params(items: list[str] | tuple[str, ...]) -> list[TerrainParams]:
    """``TERRAIN=PATH`` or ``PATH`` (the terrain is the file stem) -> loaded DBM parameters, with the command
    delay (0 where the file names none) and the lateral-acceleration envelope that sysid wrote beside them."""
    out: list[TerrainParams] = []
    for item in items:
        name, sep, given = item.partition("=")
        path = Path(given if sep else name)
        terrain = name if sep else path.stem
        if not terrain:
            raise ValueError(f"--params {item!r}: empty terrain name (give TERRAIN=PATH)")
        if not path.is_file():
            raise ValueError(f"--params {item!r}: {path} is not a file")
        try:
            found = dbm.load_identified(path)
        except (ConfigError, ValueError, TypeError) as exc:
            raise ValueError(f"--params {path}: not DBM parameters: {exc}") from None
        out.append(TerrainParams(terrain, path, found.params, found.delay_steps or 0, found.lateral_envelope))
    if not out:
        raise ValueError("optcar synth: no --params given")
    names = [t.terrain for t in out]
    if len(set(names)) != len(names):
        raise ValueError(f"optcar synth: a terrain is given twice in --params: {names}")
    return out


def synth_commands(n: int, config: SynthConfig, rng: np.random.Generator) -> Commands:
    """The randomised commands ``(n, T, 2)`` and their noise-free Bézier profiles."""
    return random_commands(n, config.steps, dt=config.dt, generator=rng, speed=config.speed,
                           steering=config.steering)


def within_envelope(commands: np.ndarray, speed: np.ndarray, params: dbm.DBMParams, lateral_limit: float
                    ) -> np.ndarray:
    """``commands (n, T, 2)`` with the steering scaled so that a bicycle at the commanded ``speed (n, T)``
    turns at no more than ``lateral_limit`` m/s^2 (module docstring); the speeds unchanged."""
    wheelbase = float(params.l_f) + float(params.l_r)
    v2 = np.maximum(speed * speed, 1e-6)
    limit = np.arctan(wheelbase * lateral_limit / v2)
    scale = np.minimum(1.0, limit / float(params.steer_max))
    out = commands.copy()
    out[..., 1] *= scale
    return out


def rollouts(params: dbm.DBMParams, n: int, config: SynthConfig, rng: np.random.Generator, *,
             delay_steps: int = 0, lateral_envelope: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` rollouts of the DBM: 13-D states ``(n, T, 13)`` and the commands ``(n, T, 2)`` (float64).

    The command recorded at step k is the one sent then (the corpus convention); it acts from state
    ``k + delay_steps`` on, as on the car whose delay sysid identified with ``params`` (the first
    command is held before it, the car rolling at its speed), so that the synthetic data and the real
    data have one response time. The last ``delay_steps + 1`` commands are never applied. With
    ``config.envelope_factor``, the steering keeps the turns within that factor of ``lateral_envelope``
    (``within_envelope``), which must then be given.
    """
    drawn = synth_commands(n, config, rng)
    commands = drawn.actions
    if config.envelope_factor is not None:
        if lateral_envelope is None:
            raise ValueError("synth rollouts: SynthConfig.envelope_factor needs the data's lateral_envelope")
        memory = max(1, int(round(ENVELOPE_MEMORY_S / config.dt)))
        speed = np.abs(np.asarray(drawn.profile.speed))
        padded = np.concatenate([np.repeat(speed[:, :1], memory - 1, 1), speed], 1)
        fastest = np.lib.stride_tricks.sliding_window_view(padded, memory, axis=1).max(-1)
        commands = within_envelope(commands, fastest, params, config.envelope_factor * lateral_envelope)
    v0 = commands[:, 0, 0]
    yaw0 = rng.uniform(-math.pi, math.pi, n)
    x0 = np.stack([np.zeros(n), np.zeros(n), yaw0, v0, np.zeros(n), np.zeros(n), v0], -1)
    acting = dbm.delayed_commands(commands, delay_steps)
    traj = dbm.rollout(x0, acting[:, :-1], params, config.dt)      # states 1 .. T-1
    planar = np.concatenate([x0[:, None], traj], 1)
    if not np.isfinite(planar).all():
        bad = int(np.flatnonzero(~np.isfinite(planar).all((1, 2)))[0])
        raise FloatingPointError(f"optcar synth: a DBM rollout diverged (trajectory {bad}); check the parameters")
    return dbm.to_state13(planar), commands


def synthesise(out: str | Path, terrains: list[TerrainParams], *, config: SynthConfig = SynthConfig(), seed: int = 0,
               overwrite: bool = False, show_progress: bool = True) -> dict[str, Any]:
    """Write the synthetic corpus for ``terrains`` to ``out``; returns the summary (coverage included)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    start = time.perf_counter()
    per_terrain = config.trajectories_per_terrain(len(terrains))
    if config.envelope_factor is not None:
        missing = [str(t.path) for t in terrains if t.lateral_envelope is None]
        if missing:
            raise ValueError(f"optcar synth: the envelope factor needs each file's '{dbm.ENVELOPE_KEY}' "
                             f"(written by optcar sysid), and {', '.join(missing)} has none")
    metadata = {"generator": GENERATOR, "optcar_version": __version__, "dt": config.dt, "seed": seed,
                "config": record_to_mapping(config),
                "params": {t.terrain: {"path": str(t.path), "delay_steps": t.delay_steps,
                                      "lateral_envelope": t.lateral_envelope, **record_to_mapping(t.params)}
                           for t in terrains}}
    try:
        writer = CorpusWriter(out, metadata=metadata, overwrite=overwrite)
    except FileExistsError as exc:
        raise ValueError(str(exc)) from None
    coverage: dict[str, dict[str, float]] = {}
    bar = progress(total=per_terrain * len(terrains), desc="synth", unit="rollout", disable=not show_progress)
    with writer, bar:
        for i, t in enumerate(terrains):
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i,)))
            speeds, slips, lateral = [], [], []
            done = 0
            while done < per_terrain:
                n = min(config.chunk, per_terrain - done)
                states, actions = rollouts(t.params, n, config, rng, delay_steps=t.delay_steps,
                                           lateral_envelope=t.lateral_envelope)
                writer.add(states.astype(np.float32), actions.astype(np.float32),
                           labels={"terrain": t.terrain, "model": "synthetic", "params": str(t.path)})
                vx, vy, r = states[..., 7], states[..., 8], states[..., 12]
                speeds.append(np.abs(vx).ravel())
                moving = np.abs(vx) > 0.5
                slips.append(np.abs(np.arctan2(vy, np.abs(vx)))[moving])
                lateral.append(np.abs(vx * r).ravel())
                done += n
                bar.update(n)
            speed, slip, lat = (np.concatenate(a) for a in (speeds, slips, lateral))
            coverage[t.terrain] = {"trajectories": per_terrain, "speed_p50": float(np.median(speed)),
                                   "speed_max": float(speed.max()), "above_6_m_s": float((speed > 6.0).mean()),
                                   "slip_p95_rad": float(np.percentile(slip, 95)) if slip.size else 0.0,
                                   "lateral_accel_p95": float(np.percentile(lat, 95))}
    corpus = open_corpus(out)
    windows = corpus.n_trajectories * config.windows_per_trajectory
    return {"command": "synth", "out": str(out), "terrains": [t.terrain for t in terrains],
            "trajectories": corpus.n_trajectories, "trajectories_per_terrain": per_terrain,
            "steps": corpus.steps, "dt": config.dt, "seconds": config.seconds, "windows": windows,
            "seed": seed, "elapsed_s": time.perf_counter() - start, "manifest_hash": corpus.manifest_hash,
            "coverage": coverage}
