r"""Rollout models for MPPI behind one protocol: the paper's DBM baseline, any FKD checkpoint, and IKD commands.

Names used below:

- ``s_t`` the current 13-D state (``optcar_core.state``), ``a_t = [d_w, steer]`` an action, ``dt`` the
  step length, ``K`` sampled action sequences of ``N`` steps, ``M`` history steps.
- A ``History`` holds ``s_{t-M..t-1}`` and ``a_{t-M..t-1}``, oldest first: ``actions[k]`` was applied in
  ``states[k]`` and took the vehicle to ``states[k + 1]``; the last action led to the current state
  ``s_t``, which is NOT part of the history (it is what MPPI plans from, passed separately). This is
  exactly the models' ``encode(history_states, history_actions, current_state)`` convention.
- A rollout of ``actions (K, N, 2)`` from ``s_t`` returns the world-frame states ``s_{t+1..t+N}``
  ``(K, N, 13)``: action ``k`` is applied from state ``k`` to ``k + 1`` (state 0 being ``s_t``).

The protocol (``Dynamics``), used once per control step::

    context = dynamics.prepare(history, state)     # state optional: see FKDDynamics
    trajectory = dynamics.rollout(state, actions, context)   # as many times as MPPI iterates

``DBMDynamics`` (the DBM baseline inside MPPI). The DBM has a wheel-speed state ``v_w`` that the 13-D
state lacks; ``prepare`` estimates it by running the DBM's first-order wheel model, discretised with
forward Euler, over the history: ``v_w <- v_w + (dt / T_w) (clip(d_w) - v_w)``, starting from the
first history state's ``v_long``. With ``h = dt / T_w`` and ``a = 1 - h`` that is, after the ``M``
history actions, ``v_w = a^M v_long,0 + h sum_k a^(M-1-k) clip(d_w,k)``, which is how it is computed
(one batched expression, no per-step loop). An empty history gives ``v_w = v_long`` of the current
state (``dbm.from_state13``'s rolling-without-slip default).

Input delay. With ``delay_steps = D`` (the actuators' transport delay, in control steps) an action
takes effect ``D`` steps after it is issued, so the rollout from ``s_t`` applies the last ``D``
history actions ``a_{t-D..t-1}`` (already issued, not yet effective) first and then the candidate
sequence: ``[a_{t-D}, ..., a_{t-1}, u_0, ..., u_{N-D-1}]``. A history shorter than ``D`` is padded
with its oldest action (zeros for none).

``FKDDynamics`` (any ``optcar_core.models.fkd`` forward model). The context ``c`` is computed once per
step with batch 1 and broadcast over the ``K`` sequences (the history is never copied ``K`` times).
Positions and orientations come from ``fkd.to_world``. The model predicts poses only, so the body
velocities of predicted state ``k`` are backward differences of consecutive predicted poses, in the
body frame of pose ``k`` (pose 0 is ``s_t``)::

    v_k = R(q_k)^T (p_k - p_{k-1}) / dt = R(dq_k)^T dp_k / dt        omega_k = rotvec(dq_k) / dt

with ``dp_k``, ``dq_k`` the model's body-frame increments (``dq_k = q_{k-1}^-1 ⊗ q_k``).

``IKDCommand`` (appendix D's IKD baseline): a planner (DBM-MPPI) proposes the desired states
``s^des_{t+1..t+N}``; the IKD model inverts them into the commands ``a_{t..t+N-1}``.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import torch
from torch import Tensor
from torch.nn.attention import SDPBackend, sdpa_kernel

from ..backend import Array, clip
from ..defaults import DT
from ..dynamics import dbm
from ..dynamics.dbm import DBMParams
from ..geometry import quat_conj, quat_rotate, quat_to_rotvec
from ..models.fkd import FKD, IKD, Context, KinodynamicModel, to_world
from ..state import STATE_DIM, VX
from . import dbm_kernel

__all__ = ["History", "Dynamics", "DBMContext", "DBMDynamics", "FKDContext", "FKDDynamics", "IKDCommand",
           "ATTENTION", "CPU_SAMPLE_CHUNK", "cpu_has_bf16"]

ACTION_DIM = 2


class History(NamedTuple):
    """The last ``M`` states ``(M, 13)`` and the actions ``(M, 2)`` applied in them, oldest first.

    ``actions[k]`` was applied in ``states[k]``; ``actions[-1]`` led to the current state, which is not
    included. ``M`` may be 0.
    """

    states: Tensor
    actions: Tensor


@runtime_checkable
class Dynamics(Protocol):
    """What MPPI needs of a rollout model."""

    def prepare(self, history: History | None, state: Tensor | None = None) -> Any:
        """Per-step context from the history (None: none yet); ``state (13,)`` is the current state, if known."""
        ...

    def rollout(self, state: Tensor, actions: Tensor, context: Any) -> Tensor:
        """World-frame states ``(K, N, 13)`` after each of ``actions (K, N, 2)`` from ``state (13,)``."""
        ...


def _as_state(state: Array, device: torch.device, dtype: torch.dtype) -> Tensor:
    state = torch.as_tensor(state, device=device, dtype=dtype)
    if state.shape != (STATE_DIM,):
        raise ValueError(f"state must have shape ({STATE_DIM},), got {tuple(state.shape)}")
    return state


def _as_actions(actions: Array, device: torch.device, dtype: torch.dtype) -> Tensor:
    actions = torch.as_tensor(actions, device=device, dtype=dtype)
    if actions.ndim != 3 or actions.shape[-1] != ACTION_DIM:
        raise ValueError(f"actions must have shape (K, N, {ACTION_DIM}), got {tuple(actions.shape)}")
    return actions


def _as_history(history: History, device: torch.device, dtype: torch.dtype, *,
                max_steps: int | None = None) -> History:
    """``history`` as tensors of ``dtype`` on ``device``, checked; only its last ``max_steps`` rows."""
    if not isinstance(history, tuple) or len(history) != 2:
        raise ValueError(f"history must be a History(states, actions), got {type(history).__name__}")
    states = torch.as_tensor(history[0], device=device, dtype=dtype)
    actions = torch.as_tensor(history[1], device=device, dtype=dtype)
    if states.ndim != 2 or states.shape[-1] != STATE_DIM:
        raise ValueError(f"history.states must have shape (M, {STATE_DIM}), got {tuple(states.shape)}")
    if actions.ndim != 2 or actions.shape[-1] != ACTION_DIM:
        raise ValueError(f"history.actions must have shape (M, {ACTION_DIM}), got {tuple(actions.shape)}")
    if states.shape[0] != actions.shape[0]:
        raise ValueError(f"history.states ({states.shape[0]} rows) and history.actions "
                         f"({actions.shape[0]} rows) must have the same length M")
    if max_steps is not None and states.shape[0] > max_steps:
        states, actions = states[-max_steps:], actions[-max_steps:]
    return History(states, actions)


# --- DBM ----------------------------------------------------------------------------------------


class DBMContext(NamedTuple):
    v_w: Tensor | None  # () estimated wheel-edge speed at the current state; None for an empty history
    pending: Tensor | None = None  # (D, 2) issued actions not yet effective (delay_steps D > 0)


class DBMDynamics:
    """The paper's DBM (``optcar_core.dynamics.dbm``, RK4 steps of ``dt``) as an MPPI rollout model.

    ``params`` are one vehicle's, with float fields (as ``dbm.load_params`` and system identification
    give them); any array fields are converted once to the device and dtype here.

    ``kernel``: integrate with the fused Triton kernel of ``control.dbm_kernel`` (one launch for the
    whole horizon) instead of torch operations. None (the default) uses it wherever it can run
    on a CUDA device (``dbm_kernel.supports``: Triton, float32, float parameters); True requires it.
    """

    def __init__(self, params: DBMParams, *, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, dt: float = DT,
                 compile_for: tuple[int, int] | None = None, delay_steps: int = 0, kernel: bool | None = None):
        if not dt > 0.0:
            raise ValueError(f"DBMDynamics dt must be positive, got {dt!r}")
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, int) or delay_steps < 0:
            raise ValueError(f"DBMDynamics delay_steps must be an integer >= 0, got {delay_steps!r}")
        self.delay_steps = delay_steps
        self.device = torch.device(device)
        self.dtype = dtype
        self.dt = float(dt)
        self.params = params.as_arrays(torch.zeros((), device=self.device, dtype=dtype))
        fits = dbm_kernel.supports(params, self.device, dtype)
        if kernel and not fits:
            raise ValueError(f"DBMDynamics kernel=True needs Triton, float parameters, a steering limit of at most "
                             f"1 rad and float32 on CUDA (Triton present: {dbm_kernel.available()}, device "
                             f"{self.device}, dtype {dtype}, steer_max {params.steer_max!r})")
        self.kernel = (fits and self.device.type == "cuda") if kernel is None else bool(kernel)
        self._integrate = self._states
        self._step = None
        if compile_for is not None and not self.kernel:
            if self.device.type == "cuda":
                # One fused kernel per RK4 step, looped here (and replayed from MPPI's CUDA graph):
                # compiling the unrolled N-step rollout as one graph takes minutes on the GPU.
                self._step = torch.compile(self._rk4_step, dynamic=False)
            else:
                self._integrate = torch.compile(self._states, dynamic=False)
        if compile_for is not None:
            # Compile (torch) or JIT-compile (the Triton kernel, which specialises on K = 1) now, for the K
            # samples and MPPI's 1-sample plan rollout, so that it never falls inside a control period.
            samples, horizon = compile_for
            state = dbm.to_state13(torch.zeros(dbm.X_DIM, device=self.device, dtype=dtype))
            context = DBMContext(state[VX], self.pending_actions(None) if delay_steps else None)
            for k in (samples, 1):
                self.rollout(state, torch.zeros(k, horizon, ACTION_DIM, device=self.device, dtype=dtype), context)

    def wheel_speed(self, history: History) -> Tensor | None:
        """The Euler-discretised wheel model run over ``history`` (module docstring); ``()`` or None."""
        history = _as_history(history, self.device, self.dtype)
        steps = history.states.shape[0]
        if steps == 0:
            return None
        p = self.params
        if self.kernel and self.dt < p.wheel_time_constant:  # one launch instead of about six, same expression
            return dbm_kernel.wheel_speed(history.states[0, VX:VX + 1], history.actions[:, 0], p, self.dt)
        h = self.dt / p.wheel_time_constant
        a = 1.0 - h
        powers = torch.arange(steps - 1, -1, -1, device=self.device, dtype=self.dtype)  # M-1-k
        commands = clip(history.actions[:, 0], p.wheel_speed_min, p.wheel_speed_max)
        start = history.states[0, VX]
        return (a ** float(steps)) * start + (h * (a ** powers) * commands).sum(-1)

    def prepare(self, history: History | None, state: Tensor | None = None) -> DBMContext:
        """The wheel-speed estimate (None for no history) and the pending actions; ``state`` is
        accepted for the protocol."""
        v_w = None if history is None else self.wheel_speed(history)
        return DBMContext(v_w, self.pending_actions(history) if self.delay_steps else None)

    def pending_actions(self, history: History | None) -> Tensor:
        """``a_{t-D..t-1}`` ``(D, 2)``, padded with the oldest history action (zeros for none)."""
        d = self.delay_steps
        if history is None or len(history[1]) == 0:
            return torch.zeros(d, ACTION_DIM, device=self.device, dtype=self.dtype)
        actions = torch.as_tensor(history[1], device=self.device, dtype=self.dtype)[-d:]
        if actions.shape[0] < d:
            actions = torch.cat([actions[:1].expand(d - actions.shape[0], -1), actions])
        return actions

    def rollout(self, state: Array, actions: Array, context: DBMContext) -> Tensor:
        """DBM states ``s_{t+1..t+N}`` ``(K, N, 13)`` from ``state (13,)`` with the context's ``v_w``."""
        state = _as_state(state, self.device, self.dtype)
        actions = _as_actions(actions, self.device, self.dtype)
        pending = context.pending if self.delay_steps else None
        if self.delay_steps and pending is None:
            pending = self.pending_actions(None)
        if self.kernel:
            return dbm_kernel.rollout(state, context.v_w, actions, pending, self.params, self.dt)
        return self._integrate(dbm.from_state13(state, context.v_w), actions, pending)

    def _states(self, x0: Tensor, actions: Tensor, pending: Tensor | None = None) -> Tensor:
        x0 = x0.expand(actions.shape[0], dbm.X_DIM)
        if pending is not None:  # the input delay (module docstring)
            n = actions.shape[1]
            effective = torch.cat([pending.expand(actions.shape[0], -1, -1), actions], 1)[:, :n]
            actions = effective
        if self._step is None:
            return dbm.to_state13(dbm.rollout(x0, actions, self.params, self.dt))
        states, x = [], x0
        for k in range(actions.shape[1]):
            x = self._step(x, actions[:, k])
            states.append(x)
        return dbm.to_state13(torch.stack(states, 1))

    def _rk4_step(self, x: Tensor, u: Tensor) -> Tensor:
        return dbm.step(x, u, self.params, self.dt)


# --- FKD ----------------------------------------------------------------------------------------


@dataclass(eq=False)
class FKDContext:
    """One control step's history and its context ``c`` (computed once, for one current state)."""

    history: History
    c: Context = None
    state: Any = None  # the current-state object ``c`` was computed for (None: not encoded yet)


class FKDDynamics:
    """A forward kinodynamic model (arch optcar, anycar or nocontext) as an MPPI rollout model.

    The model is moved to ``device`` and ``dtype`` and put in eval mode (in place). A history longer
    than the model's ``config.history`` is cut to its last steps.

    ``prepare(history, state)`` encodes at once. ``prepare(history)`` alone (the current state not
    passed) defers the encoding to the first ``rollout``, which encodes with its ``state`` and keeps
    ``c`` in the context; later rollouts with the same state object reuse it, a different state object
    is encoded afresh. Either way one step costs one ``encode``.

    ``compile_for=(K, N)`` compiles the encoder and the rollout (model, integration and velocities)
    with ``torch.compile`` for K samples and for the 1-sample plan rollout, and runs both once here,
    so that compilation never falls inside a control period. Other shapes still work, eagerly
    recompiled on first use. On CUDA the compiled graphs hold the weights frozen (inductor's
    ``freezing``): a model whose weights change later needs a new ``FKDDynamics``.

    ``autocast`` (``torch.bfloat16``) runs the network under ``torch.autocast`` on the model's device
    (CUDA, or a CPU whose bf16 matrix units, such as AMX, make it pay); the increments are integrated
    into poses and velocities in ``dtype``.

    ``sample_chunk`` runs the K samples through the network that many at a time, inside the same
    (compiled) call; the predictions are the same, since the samples never meet. On the CPU
    (default ``CPU_SAMPLE_CHUNK``) that keeps each GEMM's output small enough to stay in cache and lets
    the compiled graph reuse one chunk's buffers for the next, instead of page-faulting fresh ones
    (docs/benchmarks.md has the figures). On CUDA (default: no chunking) it would only add kernel
    launches.

    ``attention`` picks the kernel of the network's ``scaled_dot_product_attention`` (``ATTENTION``):
    ``"auto"`` leaves the choice to torch; ``"math"`` writes it as matmuls and a softmax, which
    inductor can fuse with its neighbours (on CUDA that replaces cuDNN's flash kernel for 16-wide heads,
    which docs/benchmarks.md lists as the next thing to time); the others force one fused kernel.
    """

    def __init__(self, model: KinodynamicModel, *, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, compile_for: tuple[int, int] | None = None,
                 autocast: torch.dtype | None = None,
                 sample_chunk: int | None = None, attention: str = "auto"):
        if not isinstance(model, FKD):
            raise ValueError(f"FKDDynamics needs an FKD model (arch optcar, anycar or nocontext), "
                             f"got {type(model).__name__}")
        self.device = torch.device(device)
        self.dtype = dtype
        self.model = model.to(device=self.device, dtype=dtype).eval()
        self.dt = float(model.config.dt)
        if autocast is not None and autocast not in (torch.bfloat16, torch.float16):
            raise ValueError(f"FKDDynamics autocast must be torch.bfloat16 or torch.float16, got {autocast}")
        if autocast is torch.bfloat16 and self.device.type == "cpu" and not cpu_has_bf16():
            # emulated bf16 is several times slower than float32 (docs/benchmarks.md, the CPU figures)
            warnings.warn("FKDDynamics: this CPU has no bf16 units (AVX512-BF16 or AMX), so bf16 autocast is "
                          "emulated and several times slower than float32; leave bf16 off here", RuntimeWarning,
                          stacklevel=2)
        self.autocast = autocast
        if sample_chunk is None:
            sample_chunk = CPU_SAMPLE_CHUNK if self.device.type == "cpu" else 0
        if sample_chunk < 0:
            raise ValueError(f"FKDDynamics sample_chunk must be >= 0 (0: no chunking), got {sample_chunk}")
        self.sample_chunk = int(sample_chunk)
        self.attention = _attention_backend(attention, self.device)
        self._predict = self._states
        self._encoder = self._context
        if compile_for is not None:
            samples, horizon = compile_for
            # On CUDA the weights are frozen into the compiled graphs (constant-folded, e.g. their bf16
            # casts under autocast: a faster step, docs/benchmarks.md). The model's weights must then not
            # change after construction; build a new FKDDynamics for new weights.
            self._predict = torch.compile(self._states, dynamic=False)
            self._encoder = torch.compile(self._context, dynamic=False)
            m = self.model.config.history if self.model.has_history else 0
            state = torch.zeros(STATE_DIM, device=self.device, dtype=dtype)
            state[6] = 1.0
            history = History(state.expand(m, -1).contiguous(),  # contiguous like a real history: no recompile
                              torch.zeros(m, ACTION_DIM, device=self.device, dtype=dtype))
            with _freezing(self.device.type == "cuda"):  # read while the first calls trace and compile
                context = self.prepare(history, state)
                for k in (samples, 1):
                    self.rollout(state, torch.zeros(k, horizon, ACTION_DIM, device=self.device, dtype=dtype), context)

    def prepare(self, history: History | None, state: Array | None = None) -> FKDContext:
        if history is None:  # only arch nocontext does without one
            history = History(torch.zeros(0, STATE_DIM), torch.zeros(0, ACTION_DIM))
        history = _as_history(history, self.device, self.dtype, max_steps=self.model.config.history)
        if self.model.has_history and history.states.shape[0] == 0:
            raise ValueError(f"FKDDynamics: arch {self.model.config.arch!r} needs at least one history step")
        context = FKDContext(history)
        if state is not None:
            self._encode(context, state)
        return context

    @torch.no_grad()
    def _encode(self, context: FKDContext, state: Array) -> None:
        current = _as_state(state, self.device, self.dtype)
        context.c = self._encoder(context.history.states, context.history.actions, current)
        context.state = state

    def _network(self):
        if self.autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.autocast)

    def _attention_kernel(self):
        # entered inside the compiled functions, so that dynamo traces the choice into the graph
        backend = ATTENTION[self.attention]
        return contextlib.nullcontext() if backend is None else sdpa_kernel([backend])

    def _context(self, states: Tensor, actions: Tensor, current: Tensor) -> Context:
        with self._network(), self._attention_kernel():
            c = self.model.encode(states[None], actions[None], current[None])
        return c if c is None or self.autocast is None else _cast(c, self.dtype)

    @torch.no_grad()
    def rollout(self, state: Array, actions: Array, context: FKDContext) -> Tensor:
        """World-frame predicted states ``(K, N, 13)`` (body velocities by finite differences, module docstring)."""
        if context.state is not state:
            self._encode(context, state)
        current = _as_state(state, self.device, self.dtype)[None]
        return self._predict(current, _as_actions(actions, self.device, self.dtype), context.c)

    def _states(self, current: Tensor, actions: Tensor, c: Any) -> Tensor:
        chunk = self.sample_chunk
        if 0 < chunk < actions.shape[0]:
            return torch.cat([self._chunk_states(current, actions[i:i + chunk], c)
                              for i in range(0, actions.shape[0], chunk)])
        return self._chunk_states(current, actions, c)

    def _chunk_states(self, current: Tensor, actions: Tensor, c: Any) -> Tensor:
        with self._network(), self._attention_kernel():
            pred = self.model.rollout(current, actions, c)
        if self.autocast is not None:
            pred = _cast(pred, self.dtype)
        positions, quaternions = to_world(pred, current)
        linear = quat_rotate(quat_conj(pred.dq), pred.dp) / self.dt
        angular = quat_to_rotvec(pred.dq) / self.dt
        return torch.cat([positions, quaternions, linear, angular], -1)


CPU_SAMPLE_CHUNK = 32  # FKDDynamics' samples per network pass on the CPU (docs/benchmarks.md)

ATTENTION = {"auto": None, "math": SDPBackend.MATH, "flash": SDPBackend.FLASH_ATTENTION,
             "efficient": SDPBackend.EFFICIENT_ATTENTION, "cudnn": SDPBackend.CUDNN_ATTENTION}
"""``FKDDynamics(attention=...)``'s kernels (``"auto"``: torch's choice); torch has no efficient or cuDNN one on
the CPU."""


def _attention_backend(name: str, device: torch.device) -> str:
    if name not in ATTENTION:
        raise ValueError(f"FKDDynamics attention must be one of {list(ATTENTION)}, got {name!r}")
    if device.type == "cpu" and name in ("efficient", "cudnn"):
        raise ValueError(f"FKDDynamics attention {name!r} needs CUDA; on the CPU use 'auto', 'math' or 'flash'")
    return name


def cpu_has_bf16() -> bool:
    """Whether this CPU computes in bf16 natively (AVX512-BF16 or AMX), so that CPU autocast pays."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _freezing(enabled: bool) -> Any:
    """Inductor's weight freezing for the compilations inside this block (dynamo reads the global flag
    while it traces, so ``torch.compile(options=...)`` alone does not freeze)."""
    if not enabled:
        return contextlib.nullcontext()
    from torch._inductor import config as inductor_config

    return inductor_config.patch(freezing=True)


def _cast(value: Any, dtype: torch.dtype) -> Any:
    """Tensors (also inside tuples such as a Prediction or a context) cast to ``dtype``."""
    if isinstance(value, Tensor):
        return value.to(dtype)
    if isinstance(value, tuple):
        cast = [_cast(v, dtype) for v in value]
        return type(value)(*cast) if hasattr(value, "_fields") else tuple(cast)
    return value


# --- IKD ----------------------------------------------------------------------------------------


class IKDCommand:
    """Appendix D: the commands ``a_{t..t+N-1}`` ``(N, 2)`` that an IKD model gives for planned states.

    ``__call__(history, state, planned_states (N, 13))``: ``planned_states`` are ``s^des_{t+1..t+N}`` in
    the world frame, e.g. the nominal trajectory of a DBM-MPPI step from ``state``. The commands are
    returned as the model emits them (not clipped to the action limits). The model is moved to
    ``device`` and ``dtype`` and put in eval mode (in place).
    """

    def __init__(self, ikd_model: KinodynamicModel, *, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32):
        if not isinstance(ikd_model, IKD):
            raise ValueError(f"IKDCommand needs an IKD model (arch 'ikd'), got {type(ikd_model).__name__}")
        self.device = torch.device(device)
        self.dtype = dtype
        self.model = ikd_model.to(device=self.device, dtype=dtype).eval()

    @torch.no_grad()
    def __call__(self, history: History, state: Array, planned_states: Array) -> Tensor:
        history = _as_history(history, self.device, self.dtype, max_steps=self.model.config.history)
        if history.states.shape[0] == 0:
            raise ValueError("IKDCommand needs at least one history step")
        current = _as_state(state, self.device, self.dtype)[None]
        planned = torch.as_tensor(planned_states, device=self.device, dtype=self.dtype)
        if planned.ndim != 2 or planned.shape[-1] != STATE_DIM:
            raise ValueError(f"planned_states must have shape (N, {STATE_DIM}), got {tuple(planned.shape)}")
        c = self.model.encode(history.states[None], history.actions[None], current)
        return self.model.rollout(current, planned[None], c)[0]
