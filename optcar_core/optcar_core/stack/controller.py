"""The controller runtime behind the mppi_controller node: one ``step`` per control period.

``ControllerRuntime`` gets its controller from ``stack.builder.build_controller`` (the one builder,
which ``eval.closed_loop`` and ``bench`` use too): MPPI with the paper's tracking cost against a
reference, and one rollout model:

- ``model = "dbm"``: the DBM with the parameters named by ``sysid``: a vehicle preset, a YAML path (the
  ``params.yaml`` that ``optcar sysid`` writes: the identified DBM, what the car and the baselines
  should use), or ``"plant:<terrain>"`` for the terrain plant's own linearisation on that terrain (an
  oracle of the simulation);
- a checkpoint path of arch optcar, anycar or nocontext: that FKD model;
- a checkpoint path of arch ikd: DBM-MPPI (``sysid``) plans, and the IKD model inverts the planned
  states into the command (appendix D). The command is clipped to the MPPI action box.

What is left here is the part of a control period around the controller: checking the history
arrays, holding neutral, the one host sync, the rollouts, context and tracked reference speed
(``ControlOutput.v_ref``) for visualisation, the loop statistics, and the reference (the figure-8,
laid at ``reference.origin`` and ``reference.yaw``; a CSV or YAML file, ``reference_file``; or the
points of a path topic, in the odom frame ``frame_id``).

Live tuning: ``tune`` changes ``LIVE_PARAMETERS`` (``cost.v_ref``, the cost weights, ``cost.gamma`` and
``mppi.lambda_``) between steps, in the device tensors the captured step reads (``Controller.tune``); the
runtime's ``config`` follows. Everything else needs a new runtime.

Names used below: ``n`` history rows given to ``step`` (oldest first, ``actions[k]`` applied in
``states[k]``, the current state apart, as ``control.rollout_models.History``); ``M`` the rows used
(``ControllerConfig.history``, capped at the checkpoint's own history length); ``M_min`` the rows needed
before driving (``min_history``, by default ``M`` for a model with a history and 1 otherwise); ``K``,
``N`` MPPI's samples and horizon.

``step`` never raises. Too short a history, or no reference yet, gives the neutral action ``[0, 0]``
with ``Level.WARN`` and does not run MPPI. An exception inside the MPPI step (or a non-finite action or
plan) gives neutral with ``Level.ERROR``, counts in ``errors`` and resets MPPI, so the next step starts
again from the reset plan. A neutral step that follows a driving one also resets MPPI (and the cost's
closest-point hint): the old plan is stale once the car has been held at neutral. The last history
action is passed to MPPI as the previously applied action (its rate limit starts from what the car was
actually given). The loop time of every step, neutral ones included, goes into ``stats``.

The reset plan (``reset_plan``, by default ``"cruise"``) is the builder's: ``stack.builder`` says why.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any, Mapping, NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike

from ..backend import TensorOptions
from ..config import ConfigError, bounded, check_bounds, read_yaml, record_from_mapping
from ..control.cost import LIVE_FIELDS, TrackingCostConfig
from ..control.mppi import MPPI, MPPIConfig
from ..control.rollout_models import History
from ..defaults import DT, HISTORY, SIZE_LIMITS
from ..frames import ODOM_FRAME, check_frame
from ..reference import DEFAULT_SAMPLES, FIGURE8_WIDTH, ROAD_AMPLITUDE, ReferencePath
from ..reference_file import load_reference_file
from ..state import STATE_DIM
from .builder import RESET_PLANS, Controller, ControllerSpec, build_controller
from .loop_stats import LoopStats

__all__ = ["ReferenceConfig", "ControllerConfig", "Level", "ControlOutput", "ControllerRuntime",
           "load_controller_config", "LIVE_PARAMETERS", "REFERENCE_KINDS"]

ACTION_DIM = 2
REFERENCE_KINDS = ("figure8", "topic", "file")
# What changes at run time (ControllerRuntime.tune), by its dotted name (the node's parameter names).
LIVE_PARAMETERS = tuple(f"cost.{name}" for name in LIVE_FIELDS) + ("mppi.lambda_",)
# How the builder's errors name the fields: as this config's (the node's parameters).
_NAMES = {name: f"ControllerConfig.{name}" for name in ("sysid", "device")}


def _number(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _integer(value: object, low: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, int) and value >= low


@dataclass(frozen=True)
class ReferenceConfig:
    """Where the reference comes from: the figure-8 (``ReferencePath.figure8``, moved to ``origin`` and turned by
    ``yaw``), a CSV or YAML file (``reference_file``), or a path topic."""

    # "figure8", "file" (``file``), or "topic" (points arrive through set_reference_points)
    kind: str = "figure8"
    # figure-8 A (m); defaults.figure8_amplitude(terrain) gives the paper's per terrain
    amplitude: float = bounded(ROAD_AMPLITUDE, 0.1, 1000.0)
    width: float = FIGURE8_WIDTH      # figure-8 width factor w
    samples: int = DEFAULT_SAMPLES    # figure-8 vertices
    theta_start: float = 0.0          # figure-8 theta at s = 0
    origin: tuple[float, float] = (0.0, 0.0)  # m: the figure-8's centre in the odom frame
    yaw: float = bounded(0.0, -2.0 * math.pi, 2.0 * math.pi)  # rad: the figure-8's turn about its centre
    file: str = ""                    # kind "file": a .csv or .yaml of x, y[, speed] (reference_file)
    closed_tolerance: float = 0.5     # m: a topic or file path whose ends are this close is closed

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.kind not in REFERENCE_KINDS:
            raise ValueError(f"ReferenceConfig.kind must be one of {', '.join(REFERENCE_KINDS)}, got {self.kind!r}")
        for name in ("amplitude", "width"):
            if not (_number(getattr(self, name)) and getattr(self, name) > 0.0):
                raise ValueError(f"ReferenceConfig.{name} must be a positive number, got {getattr(self, name)!r}")
        if not _integer(self.samples, 8):
            raise ValueError(f"ReferenceConfig.samples must be an integer >= 8, got {self.samples!r}")
        if not _number(self.theta_start):
            raise ValueError(f"ReferenceConfig.theta_start must be a finite number, got {self.theta_start!r}")
        if not (_number(self.closed_tolerance) and self.closed_tolerance >= 0.0):
            raise ValueError(f"ReferenceConfig.closed_tolerance must be a number >= 0, got {self.closed_tolerance!r}")
        if (not isinstance(self.origin, (tuple, list)) or len(self.origin) != 2
                or not all(_number(v) for v in self.origin)):
            raise ValueError(f"ReferenceConfig.origin must be two finite numbers [x, y] (m), got {self.origin!r}")
        if not isinstance(self.file, (str, os.PathLike)):
            raise ValueError(f"ReferenceConfig.file must be a path, got {self.file!r}")
        if (self.kind == "file") != bool(os.fspath(self.file)):
            raise ValueError(f"ReferenceConfig.file must be set with kind 'file' and only then, got kind "
                             f"{self.kind!r} and file {os.fspath(self.file)!r}")

    def path(self, frame_id: str = "") -> ReferencePath | None:
        """The reference path of kind "figure8" or "file" (in the odom frame ``frame_id``, which a file's
        own ``frame_id`` must match); None for "topic". A bad file is a ``ValueError`` naming it."""
        if self.kind == "figure8":
            fig8 = ReferencePath.figure8(self.amplitude, self.width, self.samples, theta_start=self.theta_start)
            if tuple(self.origin) == (0.0, 0.0) and self.yaw == 0.0:
                return fig8
            return fig8.transformed(tuple(self.origin), self.yaw)
        if self.kind == "file":
            return load_reference_file(os.fspath(self.file), closed_tolerance=self.closed_tolerance,
                                       frame_id=frame_id)
        return None


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of the controller runtime; every field is a YAML key or a node parameter (dotted for the
    nested records: ``mppi.samples``, ``cost.v_ref``, ``reference.kind``)."""

    model: str = "dbm"                # "dbm", or a checkpoint path (.pt) of arch optcar/anycar/nocontext/ikd
    sysid: str = "target"             # DBM parameters: vehicle preset, YAML path (optcar sysid's) or "plant:<terrain>"
    device: str = "cpu"               # torch device, or "auto" (CUDA when available)
    history: int = bounded(HISTORY, 1, SIZE_LIMITS["history"])  # M given to FKD models (capped at the checkpoint's)
    # rows needed before driving (at most history); None: M for a model with a history, else 1
    min_history: int | None = bounded(None, 0, SIZE_LIMITS["history"])
    period: float = bounded(DT, 0.001, 1.0)  # s, the control period and deadline; must equal mppi.dt
    rollout_markers: int = bounded(16, 0, 1000)  # sampled rollouts returned for visualisation when asked
    compile: bool = False             # torch.compile the MPPI math and the FKD rollout
    bf16: bool = False                # run an FKD network under bf16 autocast (CUDA, or a CPU with bf16 units)
    reset_plan: str = "cruise"        # the plan after a reset: "cruise" ([v_ref, 0] throughout) or "zero"
    # actuation delay (control steps) that DBM rollouts compensate; None (-1 as a node parameter): the
    # command delay that optcar sysid identified in the sysid file, 0 where it names none
    delay_steps: int | None = bounded(0, 0, 50)
    frame_id: str = ODOM_FRAME        # the odom frame: the reference, the plan and the rollouts are in it
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    cost: TrackingCostConfig = field(default_factory=TrackingCostConfig)  # horizon and dt follow mppi
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)

    def __post_init__(self) -> None:
        def fail(name: str, why: str) -> None:
            raise ValueError(f"ControllerConfig.{name} {why}, got {getattr(self, name)!r}")

        check_bounds(self)  # history, min_history and rollout_markers integers too
        for name in ("model", "sysid", "device"):
            value = getattr(self, name)
            if not isinstance(value, (str, os.PathLike)) or not os.fspath(value):
                fail(name, "must be a non-empty string")
        if self.min_history is not None and self.min_history > self.history:
            fail("min_history", f"must not exceed history ({self.history})")
        if self.delay_steps is not None and (not _integer(self.delay_steps, 0)
                                             or self.delay_steps >= getattr(self.mppi, "horizon", 1 << 30)):
            fail("delay_steps", f"must be an integer below mppi.horizon ({self.mppi.horizon})")
        for name in ("compile", "bf16"):
            if not isinstance(getattr(self, name), bool):
                fail(name, "must be true or false")
        if not isinstance(self.frame_id, str) or not self.frame_id:
            fail("frame_id", "must be a non-empty frame name")
        if self.reset_plan not in RESET_PLANS:
            fail("reset_plan", f"must be one of {', '.join(RESET_PLANS)}")
        for name, cls in (("mppi", MPPIConfig), ("cost", TrackingCostConfig), ("reference", ReferenceConfig)):
            if not isinstance(getattr(self, name), cls):
                fail(name, f"must be a {cls.__name__}")
        # The warm start shifts the plan by one MPPI step per control period.
        if abs(self.mppi.dt - self.period) > 1e-9:
            raise ValueError(f"ControllerConfig.period ({self.period!r} s) must equal mppi.dt ({self.mppi.dt!r} s): "
                             "the plan is shifted by one step per control period")

    def spec(self) -> ControllerSpec:
        """What ``stack.builder.build_controller`` builds for this runtime (the reference apart)."""
        return ControllerSpec(model=os.fspath(self.model), sysid=os.fspath(self.sysid), device=os.fspath(self.device),
                              history=self.history, delay_steps=self.delay_steps, reset_plan=self.reset_plan,
                              compile=self.compile, bf16=self.bf16, mppi=self.mppi, cost=self.cost)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str = "controller config") -> "ControllerConfig":
        """From a mapping of fields; nested records as mappings or as dotted keys (``"mppi.samples"``),
        the form that ROS 2 parameters take. Errors (``ConfigError``) name the field."""
        return record_from_mapping(cls, _nest(data, source), source=source)


def _nest(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``{"mppi.samples": 32}`` -> ``{"mppi": {"samples": 32}}``; plain keys pass through."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a mapping of ControllerConfig fields, got {type(data).__name__}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        parts = str(key).split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{source}: field '{'.'.join(parts[:i + 1])}' is given both as a value "
                                  f"and as a record (key {key!r})")
            node = child
        leaf = parts[-1]
        if isinstance(value, Mapping):
            value = _nest(value, f"{source}: field '{key}'")
            existing = node.get(leaf)
            if isinstance(existing, dict):
                existing.update(value)
                continue
        elif isinstance(node.get(leaf), dict):
            raise ConfigError(f"{source}: field '{key}' is given both as a value and as a record")
        node[leaf] = value
    return out


def load_controller_config(source: str | FilePath | Mapping[str, Any]) -> ControllerConfig:
    """A ``ControllerConfig`` from a YAML file path or a mapping (node parameters, dotted keys allowed)."""
    if isinstance(source, Mapping):
        return ControllerConfig.from_mapping(source)
    return ControllerConfig.from_mapping(read_yaml(source, "ControllerConfig"), source=str(source))


class Level(enum.Enum):
    """How a step went; the values are diagnostic_msgs/DiagnosticStatus levels."""

    OK = 0
    WARN = 1
    ERROR = 2


class ControlOutput(NamedTuple):
    action: np.ndarray                # (2,) [v_cmd, steer]; neutral = zeros
    level: Level
    message: str
    plan: np.ndarray | None           # (N, 13) nominal predicted trajectory
    rollouts: np.ndarray | None       # (k, N, 13) a subset of the samples (only with want_rollouts)
    context: np.ndarray | None        # (d,) the FKD context c_t (None for the DBM and IKD)
    loop_ms: float
    rollout_costs: np.ndarray | None = None  # (k,) S_k of those rollouts (with them), for colouring
    # m/s, the reference speed the cost tracks: in a driving step the reference's own speed at the car's
    # closest point (a reference with speeds) or the live cost.v_ref; in a neutral step cost.v_ref, or
    # None for a reference with its own speeds (no point is tracked then)
    v_ref: float | None = None


class ControllerRuntime:
    """MPPI with its model, cost and reference, stepped once per control period (module docstring)."""

    def __init__(self, config: ControllerConfig = ControllerConfig()) -> None:
        if not isinstance(config, ControllerConfig):
            raise ValueError(f"ControllerRuntime: config must be a ControllerConfig, got {type(config).__name__}")
        self.config = c = config
        path = c.reference.path(c.frame_id)
        self.controller: Controller = build_controller(c.spec(), path, names=_NAMES)
        self.device, self.dtype = self.controller.device, self.controller.dtype
        self.model_name = self.controller.model_name
        self.history = self.controller.history
        model_history = self.controller.model_history
        if c.min_history is not None:
            self.min_history = c.min_history
        else:
            self.min_history = self.history if model_history is not None else 1
        if self.min_history > self.history:
            raise ValueError(f"ControllerConfig.min_history ({self.min_history}) exceeds the history used "
                             f"({self.history}, the checkpoint's limit)")
        if model_history is not None and self.min_history < 1:
            raise ValueError(f"ControllerConfig.min_history must be >= 1 for {self.model_name}, which needs a history")
        samples = self.mppi.config.samples
        k = min(c.rollout_markers, samples)
        self._marker_index = torch.as_tensor(np.unique(np.round(np.linspace(0, samples - 1, k)).astype(int)),
                                             device=self.device) if k else None
        self.stats = LoopStats(deadline_ms=c.period * 1e3)
        self.errors = 0
        self._fresh = True  # MPPI is at its reset plan

    @property
    def mppi(self) -> MPPI:
        """The controller's MPPI (its ``dynamics.inner`` is the rollout model)."""
        return self.controller.mppi

    # --- reference ----------------------------------------------------------------------------------

    @property
    def path(self) -> ReferencePath | None:
        """The reference path in use (None before the first points of kind "topic")."""
        return self.controller.path

    def set_reference_points(self, points: ArrayLike, *, frame_id: str | None = None) -> None:
        """Track the path through ``points (n, 2)`` (odom frame) from now on, whatever the reference kind.

        The path is closed when its ends meet within ``reference.closed_tolerance``. The MPPI plan is kept
        (a warm start); the closest-point search starts afresh. Bad points raise ``ValueError``; points in
        a ``frame_id`` other than ``config.frame_id`` raise ``frames.FrameError`` naming both (no tf2).
        """
        if frame_id is not None:
            check_frame(frame_id, self.config.frame_id, "the reference path")
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
            raise ValueError(f"reference points must have shape (n >= 2, 2), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("reference points must be finite")
        closed = pts.shape[0] >= 3 and float(np.hypot(*(pts[-1] - pts[0]))) <= self.config.reference.closed_tolerance
        self.controller.set_path(ReferencePath.from_points(pts, closed=closed))

    # --- live tuning ----------------------------------------------------------------------------------

    def tune(self, changes: Mapping[str, Any]) -> ControllerConfig:
        """Apply ``changes`` (dotted name -> value, names in ``LIVE_PARAMETERS``) from the next step on,
        without rebuilding the controller; returns the new config. A name that is not live, or a value the
        records refuse, is a ``ValueError`` and changes nothing."""
        frozen = sorted(set(changes) - set(LIVE_PARAMETERS))
        if frozen:
            raise ValueError(f"{', '.join(frozen)}: cannot change at run time (live: {', '.join(LIVE_PARAMETERS)})")
        cost = {name[len("cost."):]: value for name, value in changes.items() if name.startswith("cost.")}
        lambda_ = changes.get("mppi.lambda_")
        c = self.config
        config = dataclasses.replace(c, cost=dataclasses.replace(c.cost, **cost),
                                     mppi=dataclasses.replace(c.mppi, lambda_=c.mppi.lambda_ if lambda_ is None
                                                              else lambda_))
        self.controller.tune(lambda_=lambda_, **cost)
        self.config = config
        return config

    # --- stepping -------------------------------------------------------------------------------------

    def reset(self) -> None:
        """A new run, or the history was reset: MPPI back to its reset plan and seed, a standing start
        (``a_{-1} = 0``), and the cost's closest-point hint forgotten."""
        self.controller.reset()
        self._fresh = True

    def step(self, *, states: ArrayLike, actions: ArrayLike, current_state: ArrayLike,
             want_rollouts: bool = False) -> ControlOutput:
        """The command for ``current_state (13,)`` given the history ``states (n, 13)`` and ``actions (n, 2)``
        (oldest first, ``n`` may be below ``M``; only the last ``M`` rows are used). Never raises."""
        started = time.perf_counter()
        try:
            out = self._step(states, actions, current_state, want_rollouts)
        except Exception as exc:  # the control loop must go on: report, go neutral, start afresh
            out = self._failed(f"{type(exc).__name__}: {exc}")
        loop_ms = (time.perf_counter() - started) * 1e3
        self.stats.record(loop_ms)
        return out._replace(loop_ms=loop_ms)

    def warm_up(self) -> bool:
        """One MPPI step at rest at the reference's start, then ``reset``: first-call allocations and
        compilation happen here, not in a control period. False (nothing done) without a reference."""
        done = self.controller.warm_up()
        if done:
            self.reset()
        return done

    def _neutral(self, level: Level, message: str) -> ControlOutput:
        path = self.path
        v_ref = self.config.cost.v_ref if path is None or path.speed is None else None
        return ControlOutput(np.zeros(ACTION_DIM), level, message, None, None, None, 0.0, v_ref=v_ref)

    def _failed(self, message: str) -> ControlOutput:
        self.errors += 1
        try:
            self.reset()
        except Exception as exc:  # pragma: no cover - MPPI.reset does not fail on a valid runtime
            message += f" (and the reset failed: {type(exc).__name__}: {exc})"
        return self._neutral(Level.ERROR, message)

    def _hold(self, message: str) -> ControlOutput:
        if not self._fresh:
            self.reset()
        return self._neutral(Level.WARN, message)

    def _step(self, states: ArrayLike, actions: ArrayLike, current_state: ArrayLike,
              want_rollouts: bool) -> ControlOutput:
        states = np.asarray(states)
        actions = np.asarray(actions)
        current = np.asarray(current_state)
        if states.ndim != 2 or states.shape[1] != STATE_DIM:
            raise ValueError(f"history states must have shape (n, {STATE_DIM}), got {states.shape}")
        if actions.shape != (states.shape[0], ACTION_DIM):
            raise ValueError(f"history actions must have shape ({states.shape[0]}, {ACTION_DIM}), got {actions.shape}")
        if current.shape != (STATE_DIM,):
            raise ValueError(f"current_state must have shape ({STATE_DIM},), got {current.shape}")
        if self.path is None:
            return self._hold("no reference yet")
        rows = min(states.shape[0], self.history)
        if rows < self.min_history:
            return self._hold(f"history {rows}/{self.min_history} steps")
        states, actions = states[states.shape[0] - rows:], actions[actions.shape[0] - rows:]
        for name, value in (("current_state", current), ("history states", states), ("history actions", actions)):
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} hold non-finite values")

        kw: TensorOptions = dict(dtype=self.dtype, device=self.device)
        history = History(torch.as_tensor(states, **kw), torch.as_tensor(actions, **kw))
        state = torch.as_tensor(current, **kw)
        previous = history.actions[-1] if rows else None  # what the car was actually given
        self._fresh = False
        command, result = self.controller.step(state, history, previous_action=previous, return_samples=want_rollouts)
        speed = self.controller.reference_speed()  # () on the device, in the same sync
        if speed is None:  # pragma: no cover - there is a TrackingCost once a path is set
            speed = torch.tensor(self.config.cost.v_ref, **kw)
        parts = [command.reshape(-1), result.nominal_trajectory.reshape(-1), speed.reshape(-1)]
        context = self.controller.context()
        if context is not None:
            parts.append(context)
        host = torch.cat(parts).detach().to("cpu", torch.float64).numpy()  # the one host sync of the step
        n_plan = result.nominal_trajectory.numel()
        v_ref, rest = float(host[ACTION_DIM + n_plan]), ACTION_DIM + n_plan + 1  # then the context
        action, plan = host[:ACTION_DIM], host[ACTION_DIM:ACTION_DIM + n_plan].reshape(-1, STATE_DIM)
        if not (np.all(np.isfinite(action)) and np.all(np.isfinite(plan))):
            bad = "action" if not np.all(np.isfinite(action)) else "plan"
            raise FloatingPointError(f"MPPI gave a non-finite {bad}")
        rollouts = costs = None
        if want_rollouts and self._marker_index is not None and result.samples is not None:
            shown = torch.cat([result.samples.trajectories[self._marker_index].reshape(len(self._marker_index), -1),
                               result.samples.costs[self._marker_index].reshape(-1, 1)], dim=1)
            host_shown = shown.detach().to("cpu", torch.float64).numpy()  # a second sync, only while someone looks
            rollouts = host_shown[:, :-1].reshape(len(self._marker_index), -1, STATE_DIM)
            costs = host_shown[:, -1].copy()
        return ControlOutput(action.copy(), Level.OK, "ok", plan.copy(), rollouts,
                             host[rest:].copy() if context is not None else None, 0.0, costs,
                             v_ref)
