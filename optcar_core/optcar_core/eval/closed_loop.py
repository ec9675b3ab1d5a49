"""In-process closed loop: plant + MPPI + reference, stepping at 50 Hz in simulated time.

``run_closed_loop`` drives a plant (the DBM with the target parameters, or the terrain plant on a
terrain preset) along the appendix-B figure-8 with MPPI, starting at rest on the curve at
theta = 0. The controller's rollout model is the DBM (the paper's DBM baseline), an FKD checkpoint,
or DBM-MPPI planning with an IKD model inverting the plan into commands (appendix D). Time is
simulated, so a run is deterministic for an MPPI seed (``mppi.seed``, the only randomness) on one
machine and thread count.

The DBM parameters of the dbm and ikd controllers. With ``dbm_params`` (``--dbm-params FILE``) they
come from a YAML file with the keys of ``dbm.DBMParams``, such as the one ``optcar sysid`` writes from
the collected bags: what a real team has, and what the baselines get in the project's protocol. By
default they are the plant's own linearisation on the terrain (``TerrainPlant.dbm_params()``), or the
true DBM when the plant is the DBM itself: both are oracles, fine for a quick look and for the
stack's own tests, not for a comparison of methods. ``ClosedLoopRun.dbm_params`` and the summary say
which was used.

The DBM controller compensates the plant's actuation delay (``DBMDynamics(delay_steps=...)``). With a
``dbm_params`` file it is the command delay that ``optcar sysid`` identified with the parameters
(``dbm.DELAY_KEY``), as a real team has it. Otherwise, and for a file that names none, it is the
plant's: the transport delay (2 steps) plus the 50 ms steering-servo lag counted as 2 more steps, so
4 (``plant_delay_steps``). Without it the DBM expects its steering to act about 50 ms sooner than it
does, over-steers, and at 4 m/s settles into a lateral limit cycle (TTE 0.26 m instead of 0.008 m on
the road; docs/benchmarks.md). The DBM plant itself has no delay. ``ClosedLoopRun.delay_steps`` says
which delay the rollouts assumed.

With ``actuation="pwm"`` each command goes through the actuation chain of ``control.pwm`` (PD
velocity loop, ESC and servo pulse maps, slew limits) and the plant is driven by the inverted
pulses, as the mock vehicle does; with ``"direct"`` the command reaches the plant as it is.

The controller is the runtime's: ``controller_for`` builds it with ``stack.builder.build_controller``
(as the ``mppi_controller`` node and ``optcar bench mppi`` do), so it starts from the same reset plan
(``[v_ref, 0]``, from a standing start), starts each step's rate limit from the command last applied,
and clips an IKD command to the action box. The history is ``stack.history.HistoryRing``, filled at the
start with the car at rest in its first state.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath

import numpy as np
import torch

from .. import metrics
from ..control.cost import TrackingCostConfig
from ..control.mppi import MPPIConfig
from ..control.pwm import ActuationConfig, PwmController, plant_command
from ..control.rollout_models import History
from ..defaults import DT, HISTORY
from ..dynamics import dbm, plant
from ..reference import ReferencePath, figure8_amplitude
from ..stack.builder import Controller, ControllerSpec, build_controller, dbm_params, identified_delay
from ..stack.history import HistoryRing
from ..state import PX, PY, VX, VY
from ..summary import progress

__all__ = ["ClosedLoopConfig", "ClosedLoopRun", "CONTROLLERS", "DBM_SOURCES", "reference_path", "plant_delay_steps",
           "load_dbm_params", "controller_for", "run_closed_loop"]

CONTROLLERS = ("dbm", "fkd", "ikd")
DBM_CONTROLLERS = ("dbm", "ikd")  # the controllers that roll out a DBM
DBM_SOURCES = ("file", "plant linearisation (oracle)", "true DBM (oracle)")  # where their parameters came from


@dataclass(frozen=True)
class ClosedLoopConfig:
    controller: str = "dbm"
    plant: str = "plant"          # "plant" (terrain plant) or "dbm" (the target DBM itself)
    terrain: str = "road"
    speed: float = 4.0            # v_ref, m/s
    seconds: float = 15.0
    amplitude: float | None = None  # figure-8 A; default 8.3 on road, 15 elsewhere
    history: int = HISTORY        # M, the history the controller sees
    actuation: str = "direct"     # "direct", or "pwm" through the PD loop and pulse maps
    delay_steps: int | None = None  # DBM rollout input delay; None: the plant's (module docstring)
    dbm_params: str | None = None  # YAML of the DBM controller's parameters (optcar sysid's output); None: the
    # plant's own, an oracle (module docstring). Only for the dbm and ikd controllers
    mppi: MPPIConfig = field(default_factory=MPPIConfig)  # its seed is the run's: the plant has no noise
    cost: TrackingCostConfig = field(default_factory=TrackingCostConfig)
    pwm: ActuationConfig = field(default_factory=ActuationConfig)

    def __post_init__(self) -> None:
        if self.delay_steps is not None and (isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps, int)
                                             or not 0 <= self.delay_steps < self.mppi.horizon):
            raise ValueError(f"ClosedLoopConfig.delay_steps must be an integer in [0, mppi.horizon), "
                             f"got {self.delay_steps!r}")
        if self.actuation not in ("direct", "pwm"):
            raise ValueError(f"ClosedLoopConfig.actuation must be 'direct' or 'pwm', got {self.actuation!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"ClosedLoopConfig.controller must be one of {', '.join(CONTROLLERS)}, "
                             f"got {self.controller!r}")
        if self.plant not in ("plant", "dbm"):
            raise ValueError(f"ClosedLoopConfig.plant must be 'plant' or 'dbm', got {self.plant!r}")
        if not 0.0 < self.speed <= 8.0:
            raise ValueError(f"ClosedLoopConfig.speed must be in (0, 8] m/s, got {self.speed!r}")
        if not self.seconds > 0.0:
            raise ValueError(f"ClosedLoopConfig.seconds must be positive, got {self.seconds!r}")
        if self.history < 1:
            raise ValueError(f"ClosedLoopConfig.history must be >= 1, got {self.history!r}")
        if self.dbm_params is not None:
            if not isinstance(self.dbm_params, (str, os.PathLike)) or not os.fspath(self.dbm_params):
                raise ValueError(f"ClosedLoopConfig.dbm_params must be a YAML file path or None, "
                                 f"got {self.dbm_params!r}")
            if self.controller not in DBM_CONTROLLERS:
                raise ValueError(f"ClosedLoopConfig.dbm_params is for the {' and '.join(DBM_CONTROLLERS)} "
                                 f"controllers; the {self.controller} controller rolls out no DBM")


@dataclass(frozen=True)
class ClosedLoopRun:
    t: np.ndarray           # (T,)
    states: np.ndarray      # (T, 13) the plant's 13-D state before each command
    actions: np.ndarray     # (T, 2) the commands applied
    solve_ms: np.ndarray    # (T,) wall time of each controller step (for information, not a benchmark)
    tte: float
    vte: float
    dbm_params: str | None = None  # the controller's DBM parameters: the file, "plant:<terrain>" (the plant's
    # linearisation) or "target" (the DBM plant's own); None for the fkd controller
    dbm_params_source: str | None = None  # what they are: one of DBM_SOURCES, None for the fkd controller
    delay_steps: int | None = None  # the command delay the DBM rollouts assumed; None for the fkd controller


def reference_path(cfg: ClosedLoopConfig, world: plant.TerrainPlant) -> ReferencePath:
    """The figure-8 of a run: ``cfg.amplitude``, else the amplitude for the plant's terrain."""
    amplitude = cfg.amplitude
    if amplitude is None:
        amplitude = figure8_amplitude(world.terrain.name)
    return ReferencePath.figure8(amplitude=amplitude)


def plant_delay_steps(vehicle: plant.PlantParams) -> int:
    """The input delay, in control steps, that a DBM rollout should assume for this plant: the
    transport delay plus the servo's first-order lag counted as its time constant in steps."""
    return vehicle.delay_steps + int(round(vehicle.steer_time_constant / DT))


def load_dbm_params(path: str | os.PathLike) -> dbm.DBMParams:
    """DBM parameters from the YAML file at ``path`` (the keys of ``DBMParams``, as ``optcar sysid``
    writes them). A missing, unreadable or malformed file raises ``ConfigError`` naming the file (and
    the field, where one is at fault)."""
    return dbm_params(_as_file(path), label=_DBM_PARAMS)


_DBM_PARAMS = "ClosedLoopConfig.dbm_params (--dbm-params)"


def _as_file(path: str | os.PathLike) -> str:
    """``path`` as the builder reads a file (a bare name without a .yaml suffix would name a preset)."""
    text = os.fspath(path)
    return text if os.sep in text or FilePath(text).suffix in (".yaml", ".yml") else os.path.join(os.curdir, text)


def _plant(cfg: ClosedLoopConfig):
    """(step(x, u), observe(x) -> 13-D, x0, reference) for the chosen plant."""
    world = plant.TerrainPlant(terrain=cfg.terrain, dt=DT)
    path = reference_path(cfg, world)
    start = path.start_pose()
    if cfg.plant == "dbm":
        params = dbm.load_params("target")
        x0 = np.array([start.x, start.y, start.yaw, 0.0, 0.0, 0.0, 0.0])
        return (lambda x, u: dbm.step(x, u, params, DT)), dbm.to_state13, x0, path
    x0 = world.initial_state(px=start.x, py=start.y, yaw=start.yaw)
    return world.step, world.to_state13, x0, path


def controller_for(cfg: ClosedLoopConfig, *, model: str | FilePath | None = None,
                   device: str = "cpu") -> tuple[Controller, str | None, str | None]:
    """The controller of a closed-loop run, from ``stack.builder.build_controller``, and its DBM
    parameters' name and kind (``ClosedLoopRun.dbm_params``, ``dbm_params_source``; None for fkd).

    The dbm and ikd controllers roll out the DBM of ``cfg.dbm_params`` (a file), or by default the
    plant's own: ``plant:<terrain>`` on the terrain plant, the target DBM on the DBM plant (oracles)."""
    world = plant.TerrainPlant(terrain=cfg.terrain, dt=DT)
    name: str | None
    source: str | None
    if cfg.plant == "dbm":
        sysid, name, source = "target", "target", DBM_SOURCES[2]
        delay_steps = 0
    else:
        sysid, name = f"{plant.PLANT_SPEC}{cfg.terrain}", f"{plant.PLANT_SPEC}{world.terrain.name}"
        source = DBM_SOURCES[1]
        delay_steps = plant_delay_steps(world.vehicle)
    if cfg.dbm_params is not None:
        sysid, name, source = _as_file(cfg.dbm_params), os.fspath(cfg.dbm_params), DBM_SOURCES[0]
        # (a dbm_params file is for the DBM controllers only: ClosedLoopConfig refuses it otherwise)
        identified = identified_delay(sysid, label=_DBM_PARAMS)
        if identified is not None:
            delay_steps = identified
    if cfg.delay_steps is not None:
        delay_steps = cfg.delay_steps
    if cfg.controller not in DBM_CONTROLLERS:
        name = source = None
    if cfg.controller == "dbm":
        checkpoint, arch = "dbm", None
    elif model is None:
        raise ValueError(f"--controller {cfg.controller} needs --model CKPT"
                         + (" of arch ikd" if cfg.controller == "ikd" else ""))
    else:
        checkpoint, arch = os.fspath(model), cfg.controller
    spec = ControllerSpec(model=checkpoint, arch=arch, sysid=sysid, device=device, history=cfg.history,
                          delay_steps=delay_steps, mppi=cfg.mppi, cost=dataclasses.replace(cfg.cost, v_ref=cfg.speed))
    names = {"sysid": _DBM_PARAMS if cfg.dbm_params is not None else "ClosedLoopConfig.terrain", "device": "--device"}
    return build_controller(spec, reference_path(cfg, world), names=names), name, source


def run_closed_loop(cfg: ClosedLoopConfig, *, model: str | FilePath | None = None, device: str = "cpu",
                    show_progress: bool = False) -> ClosedLoopRun:
    controller, dbm_name, dbm_source = controller_for(cfg, model=model, device=device)
    dev, dtype = controller.device, controller.dtype
    step_plant, observe, x, path = _plant(cfg)
    pwm = PwmController(cfg.pwm) if cfg.actuation == "pwm" else None

    n = int(round(cfg.seconds / DT))
    state = observe(x)
    ring = HistoryRing(cfg.history)
    ring.fill(0.0, state, np.zeros(2), dt=DT)
    states, actions, solve_ms = [], [], []
    for k in progress(range(n), desc=f"closed loop ({cfg.controller})", unit="step", disable=not show_progress,
                      leave=False):
        state = observe(x)
        _, past_states, past_actions = ring.arrays()
        history = History(torch.as_tensor(past_states, dtype=dtype, device=dev),
                          torch.as_tensor(past_actions, dtype=dtype, device=dev))
        started = time.perf_counter()
        command, _ = controller.step(torch.as_tensor(state, dtype=dtype, device=dev), history,
                                     previous_action=history.actions[-1])
        u = command.detach().cpu().double().numpy()  # the one host sync of the step
        solve_ms.append((time.perf_counter() - started) * 1e3)
        states.append(state)
        actions.append(u)
        ring.push(k * DT, state, u)
        if pwm is not None:
            pulses = pwm.update(float(u[0]), float(u[1]), float(state[VX]), DT)
            x = step_plant(x, np.array(plant_command(pulses, cfg.pwm)))
        else:
            x = step_plant(x, u)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"the plant state became non-finite at t = {len(states) * DT:.2f} s")
    states_a = np.array(states)
    speed = np.hypot(states_a[:, VX], states_a[:, VY])
    return ClosedLoopRun(np.arange(n) * DT, states_a, np.array(actions), np.array(solve_ms),
                         float(metrics.tte(states_a[:, [PX, PY]], path)), float(metrics.vte(speed, cfg.speed)),
                         dbm_name, dbm_source, getattr(controller.dynamics, "delay_steps", None))
