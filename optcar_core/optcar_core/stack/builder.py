"""The one controller builder: MPPI with its rollout model, tracking cost and command stage.

``build_controller(spec, path)`` is how every user gets a controller: the ``mppi_controller`` node
(through ``stack.controller.ControllerRuntime``), ``optcar eval closed-loop`` (``eval.closed_loop``)
and ``optcar bench mppi`` (``bench``). So what the car runs, what the closed loop evaluates and what
the benchmark times is one object, built one way. The ``Controller`` it returns holds:

- the rollout model, from ``ControllerSpec.model``:
  - ``"default"``: ``models.shipped.default_model()``, the shipped OptCar FT-RS checkpoint when the
    package ships one, else ``"dbm"``;
  - ``"dbm"``: the DBM (``control.rollout_models.DBMDynamics``) with the parameters of ``sysid``;
  - a checkpoint of arch optcar, anycar or nocontext: that FKD model (``FKDDynamics``);
  - a checkpoint of arch ikd: DBM-MPPI (``sysid``) plans, and the IKD model inverts the planned
    states into the command (appendix D), which is clipped to the MPPI action box;
- the DBM parameters, from ``ControllerSpec.sysid`` (``dbm_params``): a vehicle preset name, the path of
  a YAML file with the keys of ``DBMParams`` (the ``params.yaml`` that ``optcar sysid`` writes: what a
  real team has, and what the baselines get), or ``"plant:<terrain>"`` for the terrain plant's own
  linearisation on that terrain, an oracle of the simulation that has to be named explicitly;
- the DBM rollouts' input-delay compensation (``delay_steps``, ``DBMDynamics``): given, or (None) the
  command delay that ``optcar sysid`` identified and wrote into its file (``dbm.DELAY_KEY``);
- the paper's tracking cost (``control.cost.TrackingCost``) along ``path``, its horizon and ``dt``
  those of MPPI; without a path the cost refuses to score until ``set_path``;
- MPPI (``control.mppi``) and its reset plan (below).

``Controller.step(state, history)`` is one MPPI step and the command to apply: MPPI's first action,
or for an IKD model the first IKD command, clipped. It returns device tensors and never syncs with
the host. Nothing here assumes one episode: the shapes are those that the rollout models, the cost
and MPPI take.

The reset plan. By default (``reset_plan = "cruise"``) a reset plan is ``[v_ref, 0]`` at every step,
from a standing start (``a_{-1} = 0``), so the nominal sample is a rate-limited ramp up to ``v_ref``.
MPPI's own zero plan starts unreliably from rest: the tracking cost scores the planar speed
``hypot(vx, vy)``, and near standstill the paper's DBM slides sideways (its known standstill
artefact), so with a few dozen to a few hundred samples the best sample was often a reverse or a
sideways creep. On the terrain plant through the PWM chain, from rest, K = 32 and 64, seeds 0-3: with the
zero plan the car had not started after 1 s in 11 of 16 runs (N = 25 and 50); with the cruise plan it
drove off in 8 of 8 runs at N = 50 and 7 of 8 at N = 20. ``"zero"`` keeps MPPI's default.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Mapping, NamedTuple, NoReturn

import torch

from ..backend import Array, TensorOptions
from ..config import ConfigError
from ..control.cost import LIVE_FIELDS, Cost, TrackingCost, TrackingCostConfig
from ..control.mppi import MPPI, MPPIConfig, MPPIResult
from ..control.rollout_models import ATTENTION, DBMDynamics, Dynamics, FKDDynamics, History, IKDCommand
from ..defaults import HISTORY, resolve_device  # resolve_device: re-exported, it lives in defaults
from ..dynamics import dbm, plant
from ..dynamics.dbm import DBMParams
from ..models.checkpoint import load_checkpoint
from ..models.fkd import ARCHS, KinodynamicModel
from ..reference import ReferencePath
from ..state import STATE_DIM

__all__ = ["ControllerSpec", "Controller", "ControlStep", "build_controller", "dbm_params", "dbm_source",
           "identified", "identified_delay", "resolve_device", "DBM_SOURCES", "RESET_PLANS", "DTYPES"]

ACTION_DIM = 2
RESET_PLANS = ("cruise", "zero")
DTYPES = {"float32": torch.float32, "float64": torch.float64}
DBM_SOURCES = ("preset", "file", "plant linearisation (oracle)")  # what a sysid string names (dbm_source)
FORWARD = "fkd"  # ControllerSpec.arch: any forward model (optcar, anycar, nocontext), not an IKD


@dataclass(frozen=True)
class ControllerSpec:
    """What to build; every field has the runtime's default (``stack.controller.ControllerConfig``)."""

    model: str = "dbm"                # "dbm", "default", a shipped name or a checkpoint path (.pt)
    sysid: str = "target"             # DBM parameters: vehicle preset, YAML path (optcar sysid's) or "plant:<terrain>"
    arch: str | None = None           # the checkpoint arch expected: None any, "fkd" a forward model, or one arch
    device: str = "cpu"               # torch device, or "auto" (CUDA when available)
    dtype: str = "float32"            # of the whole controller: "float32" or "float64"
    history: int = HISTORY            # M given to the models (capped at the checkpoint's history)
    # actuation delay (control steps) that the DBM rollouts compensate; None: the command delay that
    # optcar sysid identified in the sysid file (dbm.DELAY_KEY), 0 where it names none
    delay_steps: int | None = 0
    reset_plan: str = "cruise"        # the plan after a reset: "cruise" ([v_ref, 0] throughout) or "zero"
    compile: bool = False             # torch.compile MPPI's math and the rollout model (at construction)
    compile_cost: bool = False        # torch.compile the tracking cost as well; off in the runtime, where a
    # topic reference builds a new cost (and would compile it) inside a control period
    bf16: bool = False                # run an FKD network under bf16 autocast (CUDA, or a CPU with bf16 units)
    kernel: bool | None = None        # DBM: the fused Triton rollout (None: wherever it runs, i.e. on CUDA)
    sample_chunk: int | None = None   # FKD: samples per network pass (None: FKDDynamics' per-device default)
    attention: str = "auto"           # FKD: the attention kernel (control.rollout_models.ATTENTION)
    mppi: MPPIConfig = field(default_factory=MPPIConfig)  # mppi.cuda_graph captures the whole step (CUDA)
    cost: TrackingCostConfig = field(default_factory=TrackingCostConfig)  # horizon and dt follow mppi

    def __post_init__(self) -> None:
        def fail(name: str, why: str) -> None:
            raise ValueError(f"ControllerSpec.{name} {why}, got {getattr(self, name)!r}")

        for name in ("model", "sysid", "device"):
            value = getattr(self, name)
            if not isinstance(value, (str, os.PathLike)) or not os.fspath(value):
                fail(name, "must be a non-empty string")
        if self.arch is not None and self.arch not in (FORWARD, *ARCHS):
            fail("arch", f"must be None or one of {', '.join((FORWARD, *ARCHS))}")
        if self.dtype not in DTYPES:
            fail("dtype", f"must be one of {', '.join(DTYPES)}")
        if not isinstance(self.mppi, MPPIConfig):
            fail("mppi", "must be an MPPIConfig")
        if not isinstance(self.cost, TrackingCostConfig):
            fail("cost", "must be a TrackingCostConfig")
        for name, low, high in (("history", 1, math.inf), ("delay_steps", 0, self.mppi.horizon - 1)):
            value = getattr(self, name)
            if name == "delay_steps" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                fail(name, f"must be an integer in [{low}, {high}]")
        if self.reset_plan not in RESET_PLANS:
            fail("reset_plan", f"must be one of {', '.join(RESET_PLANS)}")
        for name in ("compile", "compile_cost", "bf16"):
            if not isinstance(getattr(self, name), bool):
                fail(name, "must be true or false")
        if self.kernel is not None and not isinstance(self.kernel, bool):
            fail("kernel", "must be None, true or false")
        if self.sample_chunk is not None and (isinstance(self.sample_chunk, bool)
                                              or not isinstance(self.sample_chunk, int) or self.sample_chunk < 0):
            fail("sample_chunk", "must be None or an integer >= 0")
        if self.attention not in ATTENTION:
            fail("attention", f"must be one of {', '.join(ATTENTION)}")


def dbm_source(sysid: str) -> str:
    """What ``sysid`` names (one of ``DBM_SOURCES``): ``"plant:<terrain>"`` the plant's linearisation (an
    oracle); a ``.yaml``/``.yml`` name or any path with a folder in it a file; anything else a preset."""
    if sysid.startswith(plant.PLANT_SPEC):
        return DBM_SOURCES[2]
    if FilePath(sysid).suffix in (".yaml", ".yml") or os.sep in sysid or (os.altsep or os.sep) in sysid:
        return DBM_SOURCES[1]
    return DBM_SOURCES[0]


def identified(sysid: str, *, label: str = "sysid") -> dbm.Identified:
    """The DBM parameters that ``sysid`` names (``dbm_source``), and the command delay that ``optcar
    sysid`` identified with them (a file's ``dbm.DELAY_KEY``; None for a preset, the plant's
    linearisation or a file that names none). A missing, unreadable or malformed file, an unknown
    preset or terrain is a ``ConfigError`` that starts with ``label`` and names the file (and the field
    at fault)."""
    try:
        kind = dbm_source(sysid)
        if kind == DBM_SOURCES[2]:
            return dbm.Identified(plant.linearised_dbm_params(plant.PlantParams(), sysid[len(plant.PLANT_SPEC):]),
                                  None)
        if kind == DBM_SOURCES[1]:
            return dbm.load_identified(sysid)
        return dbm.Identified(dbm.load_params(sysid), None)
    except ValueError as exc:  # ConfigError included
        raise ConfigError(f"{label} {sysid!r}: {exc}") from exc


def dbm_params(sysid: str, *, label: str = "sysid") -> DBMParams:
    """The DBM parameters that ``sysid`` names (``identified``)."""
    return identified(sysid, label=label).params


def identified_delay(sysid: str, *, label: str = "sysid") -> int | None:
    """The command delay identified with the parameters that ``sysid`` names (``identified``)."""
    return identified(sysid, label=label).delay_steps


class ControlStep(NamedTuple):
    command: torch.Tensor  # (A,) the command to apply: MPPI's first action, or the IKD's first command, clipped
    result: MPPIResult     # the MPPI step behind it (plan, nominal trajectory, weights, samples)


class _NoReference:
    """The cost before the first reference arrives (the runtime never lets MPPI reach it)."""

    def prepare(self, state: torch.Tensor) -> NoReturn:
        raise RuntimeError("no reference yet")

    def __call__(self, trajectory: torch.Tensor, actions: torch.Tensor, ref_context: object) -> NoReturn:
        raise RuntimeError("no reference yet")

    def reset(self, s_hint: object = None) -> None:
        pass


class _Tapped:
    """A dynamics object that keeps the last context it prepared (to report the FKD context)."""

    def __init__(self, inner: Dynamics) -> None:
        self.inner = inner
        self.last_context: object = None

    def prepare(self, history: History | None, state: torch.Tensor | None = None) -> object:
        self.last_context = None
        self.last_context = self.inner.prepare(history, state)
        return self.last_context

    def rollout(self, state: torch.Tensor, actions: torch.Tensor, context: object) -> torch.Tensor:
        return self.inner.rollout(state, actions, context)


class Controller:
    """MPPI with its rollout model, cost and command stage, as ``build_controller`` assembles it.

    Attributes: ``spec``; ``device`` and ``dtype``; ``mppi`` (whose ``dynamics`` wraps the rollout model:
    ``mppi.dynamics.inner is dynamics``); ``dynamics`` the rollout model; ``network`` the FKD or IKD model
    (None for the DBM); ``ikd`` the IKD command stage (None unless an IKD model); ``dbm`` the DBM
    parameters rolled out (None for an FKD model); ``model_name`` (``"dbm"`` or ``"<arch>:<file name>"``);
    ``model_history`` the checkpoint's M (None for a model without a history); ``history`` the rows the
    models use (``spec.history``, capped at ``model_history``); ``cost_config`` the cost's settings.
    """

    def __init__(self, spec: ControllerSpec, *, device: torch.device, dtype: torch.dtype, mppi: MPPI,
                 dynamics: Dynamics, network: KinodynamicModel | None, ikd: IKDCommand | None, dbm: DBMParams | None,
                 model_name: str, model_history: int | None, cost_config: TrackingCostConfig,
                 path: ReferencePath | None) -> None:
        self.spec, self.device, self.dtype = spec, device, dtype
        self.mppi, self.dynamics, self.network, self.ikd, self.dbm = mppi, dynamics, network, ikd, dbm
        self.model_name, self.model_history, self.cost_config = model_name, model_history, cost_config
        self.history = spec.history if model_history is None else min(spec.history, model_history)
        self._path = path
        kw: TensorOptions = dict(dtype=dtype, device=device)
        self._action_min = torch.tensor(mppi.config.action_min, **kw)
        self._action_max = torch.tensor(mppi.config.action_max, **kw)
        self._reset_nominal = torch.zeros((mppi.config.horizon, ACTION_DIM), **kw)
        if spec.reset_plan == "cruise":
            self._reset_nominal[:, 0] = cost_config.v_ref
        self.reset()

    # --- reference ----------------------------------------------------------------------------------

    @property
    def path(self) -> ReferencePath | None:
        """The reference path the cost tracks (None before the first ``set_path``)."""
        return self._path

    def set_path(self, path: ReferencePath) -> None:
        """Track ``path`` from now on: a new cost with the current settings (live ones included). The MPPI
        plan is kept (a warm start); the closest-point search starts afresh; captured graphs are dropped
        (``MPPI.set_cost``)."""
        self.mppi.set_cost(_tracking_cost(path, self.cost_config, self.spec, self.device, self.dtype))
        self._path = path

    # --- live tuning ----------------------------------------------------------------------------------

    def tune(self, *, lambda_: float | None = None, **cost: float) -> None:
        """Change MPPI's temperature ``lambda_`` and the cost's live fields (``control.cost.LIVE_FIELDS``:
        ``v_ref``, the weights, ``gamma``) from the next step on, in the device tensors that the compiled
        code and the captured graph read: no rebuild, no recompilation, no recapture. The reset plan
        ("cruise") follows ``v_ref``. Every value is checked before any is applied: a bad one is a
        ``ValueError`` that changes nothing."""
        other = sorted(set(cost) - set(LIVE_FIELDS))
        if other:
            raise ValueError(f"Controller.tune: cost field(s) {', '.join(other)} cannot change at run time "
                             f"(live: {', '.join(LIVE_FIELDS)}, and lambda_)")
        # the records' own checks, before anything changes; only LIVE_FIELDS, all floats, get here
        cost_config = dataclasses.replace(self.cost_config, **cost)  # type: ignore[arg-type]
        if lambda_ is not None:
            dataclasses.replace(self.mppi.config, lambda_=lambda_)
        if cost:
            live = getattr(self.mppi.cost, "set_live", None)
            if callable(live):  # a TrackingCost (before the first reference there is none)
                live(**cost)
            self.cost_config = cost_config
            if self.spec.reset_plan == "cruise":
                self._reset_nominal[:, 0].fill_(cost_config.v_ref)
        if lambda_ is not None:
            self.mppi.set_temperature(lambda_)

    # --- stepping -------------------------------------------------------------------------------------

    def reset(self) -> None:
        """A new run: MPPI back to its reset plan and seed, a standing start (``a_{-1} = 0``), and the
        cost's closest-point hint forgotten."""
        self.mppi.reset(self._reset_nominal, previous_action=torch.zeros(ACTION_DIM))
        reset_cost = getattr(self.mppi.cost, "reset", None)
        if callable(reset_cost):
            reset_cost()

    def step(self, state: torch.Tensor, history: History | None, *, previous_action: Array | None = None,
             return_samples: bool = False) -> ControlStep:
        """One MPPI step from ``state`` given ``history`` (``control.rollout_models.History``, oldest first, the
        current state apart) and the command to apply. ``previous_action`` is ``a_{-1}``, the action the
        car was last given, where the rate limit starts (None: MPPI's own last action). No host sync."""
        result = self.mppi.step(state, history, previous_action=previous_action, return_samples=return_samples)
        command = result.action
        if self.ikd is not None:
            if history is None:
                raise ValueError("an IKD controller needs a history")
            command = self.ikd(history, state, result.nominal_trajectory)[..., 0, :]
            command = torch.clamp(command, min=self._action_min, max=self._action_max)
        return ControlStep(command, result)

    def context(self) -> torch.Tensor | None:
        """The FKD context ``(d,)`` of the last step: optcar's summary token, the mean of anycar's tokens;
        None for the DBM, an IKD model and nocontext."""
        if self.ikd is not None:
            return None
        ctx = getattr(self.mppi.dynamics, "last_context", None)
        c = getattr(ctx, "c", None)
        if not isinstance(c, torch.Tensor):
            return None
        return c[0] if c.ndim == 2 else c[0].mean(0)

    def reference_speed(self) -> torch.Tensor | None:
        """``()`` the reference speed the cost tracked in the last step, on the device (no host sync): the
        path's own speed at the car's closest point for a path with speeds (a reference file's), else the
        live ``v_ref`` (``TrackingCost.tracked_speed``); None before the first reference."""
        tracked = getattr(self.mppi.cost, "tracked_speed", None)
        return tracked() if callable(tracked) else None

    def warm_up(self) -> bool:
        """One step at rest at the path's start with a full history, then ``reset``: first-call
        allocations, compilation and (``mppi.cuda_graph``) the graph capture happen here, not in a
        control period. False (nothing done) without a path."""
        if self._path is None:
            return False
        start = self._path.start_pose()
        state = torch.zeros(STATE_DIM, dtype=self.dtype, device=self.device)
        state[0], state[1], state[5], state[6] = start.x, start.y, math.sin(0.5 * start.yaw), math.cos(0.5 * start.yaw)
        m = self.history  # the shape of every step once the history is full
        history = History(state.expand(m, -1).clone(), torch.zeros(m, ACTION_DIM, dtype=self.dtype, device=self.device))
        try:
            self.step(state, history).command.cpu()
            if self.mppi.config.cuda_graph:
                self.mppi.capture(state, history)
        finally:
            self.reset()
        return True


def _tracking_cost(path: ReferencePath, config: TrackingCostConfig, spec: ControllerSpec, device: torch.device,
                   dtype: torch.dtype) -> TrackingCost:
    return TrackingCost(path, config, device=device, dtype=dtype, compile=spec.compile_cost)


def build_controller(spec: ControllerSpec, path: ReferencePath | None = None, *,
                     network: KinodynamicModel | None = None, names: Mapping[str, str] | None = None) -> Controller:
    """The controller that ``spec`` describes, tracking ``path`` (None: no reference yet, ``set_path``).

    ``network`` is an FKD or IKD model to use instead of loading the checkpoint ``spec.model`` (a model
    never saved, such as the benchmark's randomly initialised one); ``spec.model`` then only names it.
    ``names`` maps spec fields to the caller's names for them (its config field or flag), which the
    errors use; by default ``ControllerSpec.<field>``. A checkpoint whose ``dt`` differs from MPPI's or
    whose horizon is shorter, or of another arch than ``spec.arch``, is a ``ValueError``.
    """
    if not isinstance(spec, ControllerSpec):
        raise ValueError(f"build_controller: spec must be a ControllerSpec, got {type(spec).__name__}")

    def label(name: str) -> str:
        return (names or {}).get(name, f"ControllerSpec.{name}")

    device = resolve_device(os.fspath(spec.device), label=label("device"))
    dtype = DTYPES[spec.dtype]
    mppi_cfg = dataclasses.replace(spec.mppi, compile=spec.mppi.compile or spec.compile)
    cost_cfg = dataclasses.replace(spec.cost, horizon=mppi_cfg.horizon, dt=mppi_cfg.dt)
    compile_for = (mppi_cfg.samples, mppi_cfg.horizon) if spec.compile else None
    model = os.fspath(spec.model)
    if model == "default":  # the shipped OptCar FT-RS when the package ships it, else the DBM
        from ..models.shipped import default_model
        model = default_model()
    if network is None and model != "dbm":
        expect = spec.arch if spec.arch != FORWARD else None
        network, _ = load_checkpoint(model, map_location=device, expect_arch=expect)
    if network is not None and not isinstance(network, KinodynamicModel):
        raise ValueError(f"build_controller: network must be an FKD or IKD model, got {type(network).__name__}")

    def planner() -> tuple[DBMDynamics, DBMParams]:
        ident = identified(os.fspath(spec.sysid), label=label("sysid"))
        params, found = ident.params, ident.delay_steps
        delay = spec.delay_steps
        if delay is None:
            delay = found or 0
            if delay >= mppi_cfg.horizon:
                raise ConfigError(f"{label('sysid')} {os.fspath(spec.sysid)!r}: its identified command delay "
                                  f"({delay} steps) must be below the MPPI horizon ({mppi_cfg.horizon})")
        return DBMDynamics(params, device=device, dtype=dtype, dt=mppi_cfg.dt, delay_steps=delay,
                           compile_for=compile_for, kernel=spec.kernel), params

    ikd: IKDCommand | None = None
    params: DBMParams | None = None
    dynamics: DBMDynamics | FKDDynamics
    model_history: int | None = None  # the model's M, None for a model without a history
    if network is None:
        dynamics, params = planner()
        model_name = "dbm"
    else:
        mc = network.config
        if spec.arch == FORWARD and mc.arch == "ikd":
            raise ValueError(f"{model}: an IKD checkpoint, where a forward model (optcar, anycar, nocontext) "
                             "is expected")
        if spec.arch not in (None, FORWARD, mc.arch):
            raise ValueError(f"{model}: a model of arch {mc.arch!r}, where {spec.arch!r} is expected")
        if abs(mc.dt - mppi_cfg.dt) > 1e-9:
            raise ValueError(f"{model}: the model's dt ({mc.dt} s) differs from mppi.dt ({mppi_cfg.dt} s)")
        if mc.horizon < mppi_cfg.horizon:
            raise ValueError(f"{model}: the model predicts {mc.horizon} steps, fewer than mppi.horizon "
                             f"({mppi_cfg.horizon})")
        if network.has_history:
            model_history = mc.history
        if mc.arch == "ikd":
            ikd = IKDCommand(network, device=device, dtype=dtype)
            mppi_cfg = dataclasses.replace(mppi_cfg, plan_rollout=True)  # the IKD inverts the updated plan
            dynamics, params = planner()
        else:
            dynamics = FKDDynamics(network, device=device, dtype=dtype, compile_for=compile_for,
                                   autocast=torch.bfloat16 if spec.bf16 else None, sample_chunk=spec.sample_chunk,
                                   attention=spec.attention)
        model_name = f"{mc.arch}:{FilePath(model).name}"
    cost: Cost = _NoReference() if path is None else _tracking_cost(path, cost_cfg, spec, device, dtype)
    mppi = MPPI(mppi_cfg, _Tapped(dynamics), cost, device=device, dtype=dtype)
    return Controller(spec, device=device, dtype=dtype, mppi=mppi, dynamics=dynamics, network=network, ikd=ikd,
                      dbm=params, model_name=model_name, model_history=model_history, cost_config=cost_cfg, path=path)
