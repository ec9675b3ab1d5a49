r"""The MPPI state cost of the paper (section 5, "Deployment", Eq. mppi_cost), against a time-indexed reference.

Names used below:

- ``K`` sampled action sequences, ``N`` (the paper's ``H``) horizon steps, ``dt`` the step length.
- ``s0``: arc length of the vehicle's closest point on the reference path when the step is planned.
- The reference for horizon step ``t = 1..N`` is the path point at arc length ``s_t = s0 + v_ref t dt``
  (``ReferencePath.at_arclength``; a closed path wraps, an open one clamps at its end), with heading ``psi_ref,t``.
- ``e_long,t``, ``e_lat,t``, ``dpsi_t``: the predicted pose at step ``t`` minus the reference pose ``t``,
  in the reference's tangent frame (``reference.tangent_errors``: along the tangent, to its left, and
  the wrapped yaw difference).
- ``v_t = hypot(vx_t, vy_t)``: the planar speed of predicted state ``t`` (body-frame velocities).

The cost of one predicted trajectory ``s_1..s_N`` is::

    C = sum_{t=1..N} gamma^t [ w_p (e_long,t^2 + lateral_factor e_lat,t^2) + w_psi dpsi_t^2 + w_v (v_t - v_ref)^2 ]

with ``gamma = 0.97`` and ``lateral_factor = 15`` as in the paper. A path with a speed per vertex
(``ReferencePath.speed``, e.g. a reference file's) replaces the constant ``v_ref``: the reference advances at the
path's speed at ``s0`` (``s_t = s0 + v(s0) t dt``) and step ``t``'s speed error is against ``v(s_t)``.
The paper gives no values for ``w_p``, ``w_psi`` and ``w_v``; the defaults are unit weights, meant to
be set in the controller YAML.

``TrackingCost.prepare`` runs once per control step: it projects the current position onto the path
(searching only within ``search_window`` of the previous step's ``s0``, so the tracker stays on its
branch where the figure-8 crosses itself) and precomputes the ``N`` reference points and headings on
the cost's device. ``TrackingCost.__call__`` then scores ``K`` rollouts with batched tensor operations
only: no host synchronisation.

Live tuning. ``v_ref``, ``w_p``, ``w_psi``, ``w_v``, ``lateral_factor`` and ``gamma`` (``LIVE_FIELDS``)
live in device tensors that the scoring and ``prepare`` read, so ``set_live`` changes them in place
(``copy_``/``fill_``, no host sync) and a compiled function or a captured CUDA graph sees the new values
at its next call or replay, without recompiling or recapturing. ``config`` is kept in step.

CUDA graphs. The search hint lives in a persistent tensor that ``prepare`` updates in place, so once a
first (whole-path) search has set it, ``prepare`` is a fixed sequence of kernels that MPPI can capture
together with the rest of its step (``graph_ready``; ``snapshot``/``restore`` let it undo warm-up
steps). With ``compile=True`` the scoring and the windowed search are wrapped in ``torch.compile``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import torch
from torch import Tensor

from ..backend import Array, TensorOptions
from ..config import bounded, check_bounds
from ..defaults import DT, HORIZON, SIZE_LIMITS
from ..reference import ReferencePath, tangent_errors
from ..state import PX, PY, VX, VY, yaw_of

__all__ = ["Cost", "TrackingCostConfig", "RefContext", "CostTerms", "TrackingCost", "LIVE_FIELDS", "V_REF_MAX"]

# The fields of TrackingCostConfig that change at run time (TrackingCost.set_live).
LIVE_FIELDS = ("v_ref", "w_p", "w_psi", "w_v", "lateral_factor", "gamma")
# The highest reference speed the stack accepts [m/s] (cost.v_ref, a reference file's speeds): far above
# the car's 8 m/s command limit, low enough to catch a typo.
V_REF_MAX = 20.0
WEIGHT_MAX = 1e6  # the largest cost weight accepted: far beyond any tuning, low enough to catch a typo


@runtime_checkable
class Cost(Protocol):
    """What MPPI needs of a state cost: ``prepare`` once per step, then score rollouts."""

    def prepare(self, state: Tensor) -> Any:
        """Per-step reference context from the current 13-D state ``(13,)``."""
        ...

    def __call__(self, trajectory: Tensor, actions: Tensor, ref_context: Any) -> Tensor:
        """Costs ``(K,)`` of ``trajectory (K, N, 13)`` (states 1..N) under ``actions (K, N, 2)``."""
        ...


@dataclass(frozen=True)
class TrackingCostConfig:
    """Weights and reference timing of ``TrackingCost`` (YAML-loadable with ``optcar_core.config``)."""

    w_p: float = bounded(1.0, 0.0, WEIGHT_MAX)  # position error weight
    w_psi: float = bounded(1.0, 0.0, WEIGHT_MAX)  # heading error weight [1/rad^2]
    w_v: float = bounded(1.0, 0.0, WEIGHT_MAX)  # speed error weight [s^2/m^2]
    lateral_factor: float = bounded(15.0, 0.0, WEIGHT_MAX)  # e_lat^2 weighs this many times e_long^2 (paper: 15)
    gamma: float = bounded(0.97, 1e-6, 1.0)  # per-step discount (paper: 0.97)
    v_ref: float = bounded(2.0, 0.0, V_REF_MAX)  # reference speed [m/s]: the paper's runs use 2, 4 and 6
    dt: float = bounded(DT, 0.001, 1.0)  # step length [s]
    horizon: int = bounded(HORIZON, 1, SIZE_LIMITS["horizon"])  # N: reference points precomputed per step
    search_window: float = bounded(4.0, 0.01, 1000.0)  # [m] of arc length around the previous s0 searched

    def __post_init__(self) -> None:
        check_bounds(self)  # horizon an integer too


class RefContext(NamedTuple):
    """One control step's reference, on the cost's device and dtype."""

    s0: Tensor  # () arc length of the closest point to the current position
    distance: Tensor  # () distance from the current position to the path
    points: Tensor  # (N, 2) reference positions for steps 1..N
    headings: Tensor  # (N,) reference headings for steps 1..N
    speeds: Tensor  # (N,) reference speeds for steps 1..N (v_ref, or the path's own)


class CostTerms(NamedTuple):
    """Per-step errors ``(..., N)`` of predicted states against the reference."""

    e_long: Tensor
    e_lat: Tensor
    e_heading: Tensor
    e_speed: Tensor  # v_t - v_ref


class TrackingCost:
    """The paper's tracking cost over a time-indexed reference on ``path`` (see the module docstring).

    Stateful across steps: ``prepare`` remembers ``s0`` as the next step's search hint. Call
    ``reset`` when the vehicle is moved (a new run), optionally with the arc length to search around.
    """

    def __init__(self, path: ReferencePath, config: TrackingCostConfig = TrackingCostConfig(), *,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32, compile: bool = False):
        if not isinstance(path, ReferencePath):
            raise ValueError(f"TrackingCost path must be an optcar_core.reference.ReferencePath, "
                             f"got {type(path).__name__}")
        self.path = path
        self.config = config
        self.device = torch.device(device)
        self.dtype = dtype
        kw: TensorOptions = dict(device=self.device, dtype=dtype)
        self._steps = torch.arange(1, config.horizon + 1, **kw)
        # The live values, read by the compiled scoring and the captured graph (set_live writes in place):
        self._v_ref = torch.empty((), **kw)
        self._offsets = torch.empty(config.horizon, **kw)  # s_t - s0 = v_ref dt t
        self._weights = torch.empty(config.horizon, **kw)  # gamma^t
        self._w = torch.empty(4, **kw)  # [w_p, w_p * lateral_factor, w_psi, w_v]
        self._speed_steps = (config.dt * self._steps)  # t dt, for a path's own speed
        self._fill(config)
        self._hint = torch.zeros((), device=self.device, dtype=dtype)
        self._has_hint = False
        self._score = torch.compile(self._score_eager, dynamic=False) if compile else self._score_eager
        # the windowed search and the N reference points: ~90 small operations eager, a few kernels compiled
        self._reference = torch.compile(self._reference_eager, dynamic=False) if compile else self._reference_eager
        if compile:  # compile the windowed search now, not in the second control step (the first is eager)
            start = torch.tensor(path.xy[0], device=self.device, dtype=dtype)  # a copy: path.xy is read-only
            self._reference_eager(start, None)  # the path's device arrays first: their cache is guarded
            self._reference(start, self._hint)

    def _fill(self, c: TrackingCostConfig) -> None:
        """Write ``c``'s live values into the device tensors (in place: the graph keeps its buffers)."""
        self._v_ref.fill_(c.v_ref)
        self._offsets.copy_(self._steps * (c.v_ref * c.dt))
        self._weights.copy_(torch.pow(torch.full_like(self._steps, c.gamma), self._steps))
        self._w.copy_(torch.tensor([c.w_p, c.w_p * c.lateral_factor, c.w_psi, c.w_v], dtype=self.dtype))

    def set_live(self, **changes: float) -> TrackingCostConfig:
        """Change the live fields (``LIVE_FIELDS``) from the next step on; returns the new config. Another
        field, or a value the config refuses, is a ``ValueError`` and changes nothing."""
        other = sorted(set(changes) - set(LIVE_FIELDS))
        if other:
            raise ValueError(f"TrackingCost.set_live: {', '.join(other)} cannot change at run time "
                             f"(live: {', '.join(LIVE_FIELDS)})")
        # the config's own checks; only LIVE_FIELDS, all floats, get here
        config = dataclasses.replace(self.config, **changes)  # type: ignore[arg-type]
        self._fill(config)
        self.config = config
        return config

    def tracked_speed(self) -> Tensor:
        """``()`` the reference speed at the tracked point, on the cost's device (no host sync): for a path
        with its own speeds, the path's speed at the last ``prepare``'s ``s0`` (the speed the reference
        advances at in that step); otherwise the live ``v_ref``. Before the first ``prepare`` ``s0`` is 0."""
        if self.path.speed is None:
            return self._v_ref
        return self.path.speed_at(self._hint)  # type: ignore[return-value]  # a path with speeds: a tensor

    def reset(self, s_hint: float | Tensor | None = None) -> None:
        """Forget the previous step; the next ``prepare`` searches around ``s_hint`` or the whole path."""
        self._has_hint = s_hint is not None
        if self._has_hint:
            self._hint.copy_(torch.as_tensor(s_hint, device=self.device, dtype=self.dtype))

    @property
    def graph_ready(self) -> bool:
        """True once ``prepare`` is a fixed kernel sequence (a search hint is set): it may be captured."""
        return self._has_hint

    def snapshot(self) -> tuple[bool, Tensor]:
        """The state that ``prepare`` changes, for ``restore``."""
        return self._has_hint, self._hint.clone()

    def restore(self, snapshot: tuple[bool, Tensor]) -> None:
        self._has_hint = snapshot[0]
        self._hint.copy_(snapshot[1])

    def prepare(self, state: Array) -> RefContext:
        """The reference for the step planned from ``state (13,)`` (a tensor or array)."""
        state = torch.as_tensor(state, device=self.device, dtype=self.dtype)
        if state.shape != (13,):
            raise ValueError(f"TrackingCost.prepare state must have shape (13,), got {tuple(state.shape)}")
        if self._has_hint:
            context = self._reference(state[PX:PY + 1], self._hint)
        else:  # the first, whole-path search: once per run, eager
            context = self._reference_eager(state[PX:PY + 1], None)
        self._hint.copy_(context.s0)
        self._has_hint = True
        return context

    def _reference_eager(self, xy: Tensor, hint: Tensor | None) -> RefContext:
        if hint is None:
            near = self.path.closest(xy)
        else:
            near = self.path.closest(xy, hint_s=hint, window=self.config.search_window)
        if self.path.speed is None:
            ref = self.path.at_arclength(near.s + self._offsets)
            speeds = self._v_ref.expand(self._offsets.shape)
        else:  # the path's own speed: advance at v(s0), compare step t with v(s_t)
            # speed_at is None only for a path without speeds
            ref = self.path.at_arclength(near.s + self.path.speed_at(near.s) * self._speed_steps)  # type: ignore[operator]
            speeds = self.path.speed_at(ref.s)  # type: ignore[assignment]
        return RefContext(near.s, near.distance, ref.point, ref.heading, speeds)

    def terms(self, trajectory: Tensor, ref_context: RefContext) -> CostTerms:
        """Errors of ``trajectory (..., N', 13)``, ``N' <= N``, against the first ``N'`` reference steps."""
        if trajectory.ndim < 2 or trajectory.shape[-1] != 13:
            raise ValueError(f"trajectory must have shape (..., N, 13), got {tuple(trajectory.shape)}")
        steps = trajectory.shape[-2]
        if steps > ref_context.points.shape[0]:
            raise ValueError(f"trajectory has {steps} steps, more than the {ref_context.points.shape[0]} "
                             "reference steps of the context (TrackingCostConfig.horizon)")
        err = tangent_errors(trajectory[..., PX:PY + 1], yaw_of(trajectory),
                             ref_context.points[:steps], ref_context.headings[:steps])
        speed = torch.hypot(trajectory[..., VX], trajectory[..., VY])
        return CostTerms(err.e_long, err.e_lat, err.e_heading, speed - ref_context.speeds[:steps])

    def stage_costs(self, trajectory: Tensor, ref_context: RefContext) -> Tensor:
        """Undiscounted per-step costs ``(..., N')`` (the bracket of Eq. mppi_cost)."""
        w = self._w.to(trajectory.dtype)  # [w_p, w_p * lateral_factor, w_psi, w_v], live
        e = self.terms(trajectory, ref_context)
        return (w[0] * e.e_long * e.e_long + w[1] * e.e_lat * e.e_lat
                + w[2] * e.e_heading * e.e_heading + w[3] * e.e_speed * e.e_speed)

    def __call__(self, trajectory: Tensor, actions: Tensor, ref_context: RefContext) -> Tensor:
        """Costs ``(K,)`` of ``trajectory (K, N', 13)`` (states 1..N'); ``actions`` are not used here
        (MPPI adds its own control cost)."""
        return self._score(trajectory, ref_context)

    def _score_eager(self, trajectory: Tensor, ref_context: RefContext) -> Tensor:
        stage = self.stage_costs(trajectory, ref_context)
        return (stage * self._weights[: stage.shape[-1]].to(stage.dtype)).sum(-1)
