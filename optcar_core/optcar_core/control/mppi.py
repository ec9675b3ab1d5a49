"""Model predictive path integral control (MPPI), information-theoretic form.

The controller knows no vehicle and no reference: a dynamics object and a cost object are injected
(the protocols in ``control/rollout_models.py`` and ``control/cost.py``)::

    context = dynamics.prepare(history, state)                 once per control step
    trajectory = dynamics.rollout(state, actions, context)     (K, N, 2) -> (K, N, 13), states 1..N
    ref_context = cost.prepare(state)                          once per control step
    state_cost = cost(trajectory, actions, ref_context)        -> (K,)

Names used below and in the code:

- ``K`` samples (action sequences) per iteration, ``N`` the horizon in steps, ``A = 2`` the action
  size (``[v_cmd, steer]``).
- ``u (N, A)`` the nominal plan, ``eps_k (N, A)`` the perturbation of sample ``k``, so that sample
  ``k`` drives ``u + eps_k``. Sample 0 is the nominal itself (``eps_0 = 0``).
- ``Sigma = diag(sigma^2)`` the per-step noise covariance, ``lambda`` the temperature and ``gamma``
  the control-cost weight (``config.control_cost``).
- The total cost of sample ``k`` is the injected state cost plus the control-cost term of the
  information-theoretic derivation: ``S_k = C(tau_k) + gamma * lambda * sum_t u_t^T Sigma^-1 eps_kt``.
  With ``gamma = 1`` (the textbook form) the update estimates the mean of the optimal distribution
  ``q*(v) ~ exp(-C(v) / lambda) N(v; 0, Sigma)``: zero action is the prior, so the term acts like
  ``lambda / 2 * sum_t v_t^T Sigma^-1 v_t`` and drags the speed command towards 0. For a car that
  has to hold 2-6 m/s that drag outweighs the tracking cost (with ``TrackingCost``'s unit weights even
  ``gamma = 0.02`` held the car at 2.1 instead of 3 m/s), so the default is ``gamma = 0``: the
  weighting alone, as in Williams et al.'s later ``lambda (1 - alpha)`` form with ``alpha -> 1``.
- The weights are ``w_k = exp(-(S_k - min_j S_j) / lambda) / sum_j exp(-(S_j - min_j S_j) / lambda)``
  (they sum to 1; subtracting the minimum only keeps ``exp`` in range). Non-finite costs count as
  the largest finite number: they get no weight unless every sample is non-finite.
- The update is ``u <- u + sum_k w_k eps_k`` (``config.selection = "weighted"``, the default).
- ``config.selection = "best"`` is the paper's rule instead: the plan becomes the lowest-cost sample
  itself, ``u <- u + eps_b`` with ``b = argmin_k S_k`` (non-finite costs counted as above; the first
  index on a tie, so the nominal sample when every cost is non-finite). Its first action is executed
  and it is the warm start of the next step. The weights are then the one-hot vector of ``b``, so the
  update formula above still holds and ``effective_samples`` is 1. The argmin is a device tensor that
  indexes the noise on the device: no host sync, and it captures into the CUDA graph like the rest.

References: G. Williams, A. Aldrich, E. Theodorou, "Model predictive path integral control using
covariance variable importance sampling", arXiv:1509.01149 (2015); G. Williams et al.,
"Information theoretic MPC for model-based reinforcement learning", ICRA 2017.

Smooth noise. The perturbations are drawn i.i.d. ``N(0, sigma^2)`` at spline knots every
``knot_spacing`` steps and interpolated over the horizon (natural cubic spline or linear), then each
step's interpolation weights are scaled to unit norm so that every step keeps the marginal standard
deviation ``sigma``. That choice over coloured (1/f^beta) noise: interpolation is one fixed
``(N, knots)`` matrix, so sampling is a single matmul of static shape (no FFT, fewer random numbers),
its smoothness is set in steps that mean something for a servo and a speed loop, and
``knot_spacing = 1`` falls back to white noise exactly.

Limits. Each perturbed sequence is made feasible before its rollout, step by step:
``a_t = clip(clip(u_t + eps_t, a_{t-1} - rate_max, a_{t-1} + rate_max), action_min, action_max)``,
with ``a_{-1}`` the previously applied action (clipped to the box). The effective perturbation
``eps_k = a_k - u`` is what enters the cost and the update. The nominal plan is projected the same
way first, so the nominal sample has exactly zero noise, and since the box and rate limits are
convex the updated plan, a weighted mean of feasible sequences (or one of them), is feasible too (it
is projected once more, only to absorb rounding).

Warm start. After each step the plan is shifted left by one step and its last action repeated.
``config.iterations`` sampling passes refine the plan within one step; the dynamics and cost
contexts are prepared once per step.

The whole step runs on the controller's device with static shapes, and nothing inside it copies to
the host. With ``config.compile`` the sampling, update and projection math is wrapped in
``torch.compile`` (and compiled at construction).

CUDA graphs. With ``config.cuda_graph`` (CUDA only) the whole step -- ``dynamics.prepare``,
``cost.prepare``, sampling, rollouts, cost, update, plan rollout and warm-start shift -- is captured
once into a ``torch.cuda.CUDAGraph`` per history length and then replayed: one launch per control
step instead of hundreds. In the graph ``dynamics.prepare`` is a branch of its own, run beside
``cost.prepare`` and the sampling, and joined before the first rollout. Inputs are copied into the
graph's static buffers; the returned ``MPPIResult`` then holds the graph's output buffers, which the
next step overwrites (read what you need, e.g. ``result.action``, before stepping again). Capture
happens on the first step whose cost is ``graph_ready`` (``TrackingCost`` after its first whole-path
search), or at once with ``capture(state, history)``. The warm-up runs that capture needs are undone
(plan, ``a_{-1}``, the random stream and the cost's ``snapshot``), so capturing does not change the
controller's behaviour. A step with an explicit ``reference_context`` runs eagerly.

Live tuning. The temperature ``lambda`` is a device tensor that the update reads, so
``set_temperature`` changes it in place for the next step: no recompilation, no recapture. ``set_cost``
replaces the cost object; it drops the captured graphs (they hold the old cost's kernels and buffers),
which are captured again at the next step that may be captured.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, cast

import numpy as np
import torch

from ..backend import Array, TensorOptions
from ..config import bounded, check_bounds
from ..defaults import DT, HORIZON, SIZE_LIMITS

if TYPE_CHECKING:  # the protocols live beside this module; MPPI only calls their methods
    from .cost import Cost
    from .rollout_models import Dynamics, History

__all__ = [
    "MPPIConfig",
    "MPPISamples",
    "MPPIResult",
    "MPPI",
    "interpolation_basis",
    "limit_actions",
]

ACTION_DIM = 2
INTERPOLATIONS = ("cubic", "linear")
SELECTIONS = ("weighted", "best")  # how the samples make the new plan (module docstring)


@dataclass(frozen=True)
class MPPIConfig:
    """MPPI settings; every field is a YAML key (see ``config.load_record``)."""

    samples: int = bounded(600, 2, SIZE_LIMITS["samples"])  # K, the nominal sample included
    horizon: int = bounded(HORIZON, 1, SIZE_LIMITS["horizon"])  # N steps
    dt: float = bounded(DT, 0.001, 1.0)  # s per step; the limits below are per step
    # temperature, in units of the cost (tuned on the figure-8 at 2 m/s with TrackingCost's unit weights)
    lambda_: float = bounded(0.1, 1e-9, 1e9)
    noise_sigma: tuple[float, float] = (0.8, 0.06)  # per-step std of [v_cmd (m/s), steer (rad)]; 0.06 tracked
    # the road figure-8 at 4 m/s 25-30 % better than 0.12 (smoother steering), see docs/benchmarks.md
    knot_spacing: int = bounded(5, 1, 1000)  # steps between noise knots; 1 gives white noise
    interpolation: str = "cubic"  # between knots: "cubic" (natural spline) or "linear"
    action_min: tuple[float, float] = (-2.0, -0.41)
    action_max: tuple[float, float] = (8.0, 0.41)
    rate_max: tuple[float, float] = (0.5, 0.05)  # largest change of [v_cmd, steer] in one step
    control_cost: float = bounded(0.0, 0.0, 1e6)  # gamma, weight of the information-theoretic control-cost term
    iterations: int = bounded(1, 1, 100)  # sampling passes per control step
    seed: int = bounded(0, 0, 2**31 - 1)
    compile: bool = False  # wrap the sampling, update and projection math in torch.compile
    cuda_graph: bool = False  # capture the whole step into a CUDA graph and replay it (CUDA only)
    plan_rollout: bool = True  # roll the updated plan out once more for nominal_trajectory and cost_plan;
    # False: they are the nominal sample's (the plan before this step's update), which saves one rollout a
    # step: on a GPU that is as many kernel launches as the K-sample rollout (an IKD planner needs True)
    selection: str = "weighted"  # the new plan: "weighted" (the cost-weighted mean of the samples) or "best"
    # (the lowest-cost sample, as the paper's MPPI executes "the first action of the lowest-cost sequence")

    def __post_init__(self) -> None:
        def fail(field: str, why: str) -> None:
            raise ValueError(f"MPPIConfig.{field} {why}, got {getattr(self, field)!r}")

        check_bounds(self)  # the integer fields too (samples, horizon, knot_spacing, iterations, seed)
        if self.interpolation not in INTERPOLATIONS:
            fail("interpolation", f"must be one of {', '.join(INTERPOLATIONS)}")
        if self.selection not in SELECTIONS:
            fail("selection", f"must be one of {', '.join(SELECTIONS)}")
        for name in ("noise_sigma", "action_min", "action_max", "rate_max"):
            value = getattr(self, name)
            if not isinstance(value, (tuple, list)) or len(value) != ACTION_DIM:
                fail(name, f"must hold {ACTION_DIM} numbers [v_cmd, steer]")
            if any(isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) for v in value):
                fail(name, "must hold numbers")
        if not all(math.isfinite(s) and s > 0.0 for s in self.noise_sigma):
            fail("noise_sigma", "must be positive and finite")
        if not all(math.isfinite(v) for v in (*self.action_min, *self.action_max)):
            raise ValueError(f"MPPIConfig.action_min and action_max must be finite, got "
                             f"{self.action_min!r} and {self.action_max!r}")
        if not all(lo < hi for lo, hi in zip(self.action_min, self.action_max)):
            raise ValueError(f"MPPIConfig.action_min must be below action_max in every component, got "
                             f"{self.action_min!r} and {self.action_max!r}")
        if not all(r > 0.0 for r in self.rate_max):  # inf means no rate limit
            fail("rate_max", "must be positive (inf for none)")


class MPPISamples(NamedTuple):
    """The last iteration's samples, for visualisation and tests."""

    actions: torch.Tensor  # (K, N, A) feasible action sequences; [0] is the nominal
    noise: torch.Tensor  # (K, N, A) effective perturbations eps_k = actions_k - u
    trajectories: torch.Tensor  # (K, N, 13) their rollouts
    state_costs: torch.Tensor  # (K,) the injected cost C(tau_k)
    costs: torch.Tensor  # (K,) S_k, the state cost plus the control-cost term


class MPPIResult(NamedTuple):
    action: torch.Tensor  # (A,) the first action of the updated plan: apply this one
    plan: torch.Tensor  # (N, A) the updated plan (before the warm-start shift)
    # (N, 13) the rollout of the updated plan (plan_rollout=False: of the nominal sample)
    nominal_trajectory: torch.Tensor
    cost_plan: torch.Tensor  # () the injected cost of that trajectory
    cost_min: torch.Tensor  # () least state cost among the last iteration's samples
    cost_mean: torch.Tensor  # () mean state cost of the last iteration's samples
    weights: torch.Tensor  # (K,) the last iteration's weights w_k (selection "best": one-hot of the lowest cost)
    effective_samples: torch.Tensor  # () 1 / sum_k w_k^2, between 1 and K
    samples: MPPISamples | None  # only with step(..., return_samples=True)


def interpolation_basis(horizon: int, knot_spacing: int, kind: str = "cubic", *,
                        normalize: bool = True) -> np.ndarray:
    """``(N, knots)`` matrix mapping knot values to per-step values, each row scaled to unit norm
    unless ``normalize`` is false.

    Knots sit at steps ``0, s, 2s, ...`` up to the first one at or past ``N - 1``. ``kind`` is
    ``"cubic"`` (natural cubic spline) or ``"linear"``; with ``s = 1`` both give the identity.
    """
    if horizon < 1 or knot_spacing < 1:
        raise ValueError(f"interpolation_basis: horizon and knot_spacing must be >= 1, got {horizon}, {knot_spacing}")
    if kind not in INTERPOLATIONS:
        raise ValueError(f"interpolation_basis: kind must be one of {', '.join(INTERPOLATIONS)}, got {kind!r}")
    n_knots = -(-(horizon - 1) // knot_spacing) + 1
    t = np.arange(horizon, dtype=np.float64) / knot_spacing  # in knot units
    if n_knots == 1:
        return np.ones((horizon, 1))
    i = np.minimum(np.floor(t).astype(int), n_knots - 2)  # segment index
    f = t - i  # position inside the segment, in [0, 1]
    basis = np.zeros((horizon, n_knots))
    rows = np.arange(horizon)
    basis[rows, i] += 1.0 - f
    basis[rows, i + 1] += f
    if kind == "cubic" and n_knots > 2:
        # Natural spline, unit knot spacing: M_{j-1} + 4 M_j + M_{j+1} = 6 (y_{j-1} - 2 y_j + y_{j+1}),
        # M_0 = M_last = 0, and S(t) = linear part - f (1 - f) ((2 - f) M_i + (1 + f) M_{i+1}) / 6.
        m = n_knots - 2
        tri = 4.0 * np.eye(m) + np.eye(m, k=1) + np.eye(m, k=-1)
        second = np.zeros((n_knots, n_knots))
        second[1:-1] = 6.0 * (np.eye(n_knots)[:-2] - 2.0 * np.eye(n_knots)[1:-1] + np.eye(n_knots)[2:])
        moments = np.zeros((n_knots, n_knots))  # M as a linear map of the knot values
        moments[1:-1] = np.linalg.solve(tri, second[1:-1])
        basis -= ((f * (1.0 - f))[:, None]
                  * ((2.0 - f)[:, None] * moments[i] + (1.0 + f)[:, None] * moments[i + 1]) / 6.0)
    return basis / np.linalg.norm(basis, axis=1, keepdims=True) if normalize else basis


def limit_actions(actions: torch.Tensor, previous: torch.Tensor, action_min: torch.Tensor,
                  action_max: torch.Tensor, rate_max: torch.Tensor, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Feasible sequences from ``actions (K, N, A)``, applied after ``previous (A,)``.

    ``a_t = clip(clip(x_t, a_{t-1} - rate_max, a_{t-1} + rate_max), action_min, action_max)``
    with ``a_{-1} = clip(previous, action_min, action_max)``. A feasible input comes back unchanged
    (bit for bit). Writes into ``out`` when given.
    """
    out = torch.empty_like(actions) if out is None else out
    prev = torch.clamp(previous, min=action_min, max=action_max).expand_as(actions[:, 0])
    for t in range(actions.shape[1]):  # the rate limit chains step to step; N is static
        prev = torch.clamp(torch.clamp(actions[:, t], min=prev - rate_max, max=prev + rate_max),
                           min=action_min, max=action_max)
        out[:, t] = prev
    return out


def _perturb(knots: torch.Tensor, basis: torch.Tensor, sigma: torch.Tensor, plan: torch.Tensor,
             previous: torch.Tensor, action_min: torch.Tensor, action_max: torch.Tensor,
             rate_max: torch.Tensor, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The projected nominal ``u (N, A)``, the feasible samples ``(K, N, A)`` and their ``eps``."""
    nominal = limit_actions(plan[None], previous, action_min, action_max, rate_max)[0]
    eps = torch.matmul(basis, knots) * sigma  # (N, k) @ (K, k, A) -> (K, N, A)
    eps = torch.cat([torch.zeros_like(eps[:1]), eps[1:]])  # sample 0 is the nominal (fused: no zero-fill launch)
    raw = nominal + eps
    actions = limit_actions(raw, previous, action_min, action_max, rate_max, out=out)
    return nominal, actions, actions - nominal


def _project(plan: torch.Tensor, previous: torch.Tensor, action_min: torch.Tensor, action_max: torch.Tensor,
             rate_max: torch.Tensor) -> torch.Tensor:
    return limit_actions(plan[None], previous, action_min, action_max, rate_max)[0]


def _shifted(plan: torch.Tensor) -> torch.Tensor:
    """The warm start: ``plan (N, A)`` one step earlier, its last action repeated."""
    return torch.cat([plan[1:], plan[-1:]])


def _conclude(plan: torch.Tensor, previous: torch.Tensor, action_min: torch.Tensor, action_max: torch.Tensor,
              rate_max: torch.Tensor, state_costs: torch.Tensor, weights: torch.Tensor, plan_out: torch.Tensor,
              previous_out: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The last iteration's bookkeeping in one function (one compiled graph, not a dozen launches): the
    projected plan, its first action and the sample statistics; the warm-start shift of the plan is
    written into ``plan_out`` and the action into ``previous_out``."""
    plan = _project(plan, previous, action_min, action_max, rate_max)
    plan_out.copy_(_shifted(plan))
    previous_out.copy_(plan[0])
    return (plan, plan[0].clone(), state_costs.min(), state_costs.mean(), weights.square().sum().reciprocal())


def _update(state_costs: torch.Tensor, noise: torch.Tensor, nominal: torch.Tensor, sigma_inv2: torch.Tensor,
            control_weight: float, lambda_: torch.Tensor,
            best: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Total costs ``S (K,)``, weights ``w (K,)`` and the updated plan ``u + sum_k w_k eps_k``.

    ``best``: the weights are the one-hot vector of ``argmin_k S_k`` and the plan is that sample,
    ``u + eps_b``, picked on the device (an ``index_select``, no host sync). ``lambda_`` is a 0-d tensor
    (live: ``MPPI.set_temperature``)."""
    control = (noise * (nominal * sigma_inv2)).sum(dim=(1, 2))
    costs = state_costs + (control_weight * lambda_) * control
    big = torch.finfo(costs.dtype).max
    finite = torch.where(torch.isfinite(costs), costs, torch.full_like(costs, big))
    if best:
        index = torch.argmin(finite).reshape(1)  # the first one on a tie
        weights = (torch.arange(costs.shape[0], device=costs.device) == index).to(costs.dtype)
        return costs, weights, nominal + noise.index_select(0, index)[0]
    weights = torch.exp(-(finite - finite.min()) / lambda_)
    weights = weights / weights.sum()
    return costs, weights, nominal + torch.einsum("k,kna->na", weights, noise)


class MPPI:
    """An MPPI controller over ``[v_cmd, steer]`` sequences with injected dynamics and cost.

    ``step`` returns the action to apply now; the plan is kept, shifted, as the next step's nominal.
    """

    def __init__(self, config: MPPIConfig, dynamics: Dynamics, cost: Cost, *,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> None:
        if not isinstance(config, MPPIConfig):
            raise ValueError(f"MPPI: config must be an MPPIConfig, got {type(config).__name__}")
        for name, obj, methods in (("dynamics", dynamics, ("prepare", "rollout")),
                                   ("cost", cost, ("prepare", "__call__"))):
            missing = [m for m in methods if not callable(getattr(obj, m, None))]
            if missing:
                raise ValueError(f"MPPI: {name} lacks {', '.join(missing)} (see the protocol in control/{name}.py)")
        if not dtype.is_floating_point:
            raise ValueError(f"MPPI: dtype must be floating, got {dtype}")
        self.config, self.dynamics, self.cost = config, dynamics, cost
        self.device, self.dtype = torch.device(device), dtype
        c = config
        kw: TensorOptions = dict(device=self.device, dtype=dtype)
        self._sigma = torch.tensor(c.noise_sigma, **kw)
        self._sigma_inv2 = self._sigma.reciprocal().square()
        self._lambda = torch.full((), c.lambda_, **kw)  # live (set_temperature): the graph reads it at replay
        self._min = torch.tensor(c.action_min, **kw)
        self._max = torch.tensor(c.action_max, **kw)
        self._rate = torch.tensor(c.rate_max, **kw)
        self._basis = torch.as_tensor(interpolation_basis(c.horizon, c.knot_spacing, c.interpolation), **kw)
        self._knots = torch.empty((c.samples, self._basis.shape[1], ACTION_DIM), **kw)
        self._actions = torch.empty((c.samples, c.horizon, ACTION_DIM), **kw)
        self._plan = torch.zeros((c.horizon, ACTION_DIM), **kw)
        self._previous = torch.zeros(ACTION_DIM, **kw)
        self._generator = torch.Generator(device=self.device)
        self._perturb = _perturb
        self._update = _update
        self._project = _project
        self._conclude = _conclude
        if c.compile:
            self._perturb = torch.compile(_perturb, dynamic=False)
            self._update = torch.compile(_update, dynamic=False)
            self._project = torch.compile(_project, dynamic=False)
            self._conclude = torch.compile(_conclude, dynamic=False)
        if c.cuda_graph and self.device.type != "cuda":
            raise ValueError(f"MPPI: config.cuda_graph needs a CUDA device, got {self.device}")
        self._graphs: dict[_HistoryKey, _CapturedStep] = {}
        self._fork = torch.cuda.Stream(self.device) if c.cuda_graph else None
        self.reset()
        if c.compile:
            self._warm_up()

    def _warm_up(self) -> None:
        """Run the compiled math once on zeros, so that compilation never falls inside a control period."""
        c = self.config
        knots = torch.zeros_like(self._knots)
        nominal, _, noise = self._perturb(knots, self._basis, self._sigma, self._plan, self._previous, self._min,
                                          self._max, self._rate, torch.empty_like(self._actions))
        costs, weights, _ = self._update(torch.zeros(c.samples, device=self.device, dtype=self.dtype), noise, nominal,
                                         self._sigma_inv2, c.control_cost, self._lambda, c.selection == "best")
        self._project(self._plan, self._previous, self._min, self._max, self._rate)
        # With the step's own buffers, aliased as in the step (a_{-1} is read and written): a call with
        # other aliasing would recompile at the first step. The buffers are put back afterwards.
        saved = self._plan.clone(), self._previous.clone()
        self._conclude(self._plan.clone(), self._previous, self._min, self._max, self._rate, costs, weights,
                       self._plan, self._previous)
        self._plan.copy_(saved[0])
        self._previous.copy_(saved[1])

    def set_temperature(self, lambda_: float) -> None:
        """The temperature ``lambda`` from the next step on (in place: compiled code and captured graphs
        read the same tensor). A value ``MPPIConfig`` refuses is a ``ValueError`` and changes nothing."""
        config = dataclasses.replace(self.config, lambda_=lambda_)
        self._lambda.fill_(config.lambda_)
        self.config = config

    def set_cost(self, cost: Cost) -> None:
        """Score with ``cost`` from the next step on; the captured CUDA graphs, which hold the old cost,
        are dropped (captured again when the new cost is ``graph_ready``)."""
        if not callable(getattr(cost, "prepare", None)) or not callable(cost):
            raise ValueError("MPPI.set_cost: cost lacks prepare or __call__ (see the protocol in control/cost.py)")
        self.cost = cost
        self._graphs.clear()

    @property
    def plan(self) -> torch.Tensor:
        """A copy of the current nominal plan ``(N, A)``."""
        return self._plan.clone()

    @property
    def previous_action(self) -> torch.Tensor:
        """A copy of ``a_{-1}``, the action that the rate limit starts from."""
        return self._previous.clone()

    def reset(self, nominal: Array | None = None, *, previous_action: Array | None = None) -> None:
        """Back to the plan ``nominal (N, A)`` (zeros by default, clipped to the box) and the seed's
        random stream. ``a_{-1}`` becomes ``previous_action``, by default the plan's first action."""
        c = self.config
        if nominal is None:
            self._plan.zero_()
        else:
            nominal = torch.as_tensor(nominal, dtype=self.dtype, device=self.device)
            if nominal.shape != (c.horizon, ACTION_DIM):
                raise ValueError(f"MPPI.reset: nominal must have shape ({c.horizon}, {ACTION_DIM}), "
                                 f"got {tuple(nominal.shape)}")
            self._plan.copy_(nominal)
        self._plan.copy_(torch.clamp(self._plan, min=self._min, max=self._max))
        self._set_previous(self._plan[0] if previous_action is None else previous_action, "reset")
        self._generator.manual_seed(c.seed)  # captured graphs read the registered generator's state at replay

    def shift(self) -> None:
        """Warm start: the plan moves one step earlier and its last action is repeated."""
        self._plan.copy_(_shifted(self._plan))

    def step(self, state: Array, history: History | None = None, reference_context: object = None, *,
             previous_action: Array | None = None, return_samples: bool = False) -> MPPIResult:
        """Plan from ``state (13,)`` and return the action to apply now.

        ``history`` goes to ``dynamics.prepare(history, state)`` untouched. ``reference_context`` defaults to
        ``cost.prepare(state)``; pass one to reuse it. ``previous_action`` overrides ``a_{-1}``
        (by default the action this controller returned last, or the reset one), e.g. with the last
        action of the history when something else drove the car.
        """
        state = torch.as_tensor(state, dtype=self.dtype, device=self.device)
        if state.ndim != 1:
            raise ValueError(f"MPPI.step: state must be one state vector (13,), got shape {tuple(state.shape)}")
        if previous_action is not None:
            self._set_previous(previous_action, "step")
        if self.config.cuda_graph and reference_context is None and getattr(self.cost, "graph_ready", True):
            captured = self._graphs.get(_history_key(history))
            if captured is None:
                captured = self._capture(state, history)
            captured.load(state, history)
            captured.graph.replay()
            return captured.result if return_samples else captured.result._replace(samples=None)
        return self._step(state, history, reference_context, return_samples)

    def capture(self, state: Array, history: History | None = None) -> None:
        """Capture the CUDA graph for histories shaped like ``history`` now (``config.cuda_graph``),
        from a representative ``state``; the controller's state is left as it was."""
        if not self.config.cuda_graph:
            raise ValueError("MPPI.capture needs config.cuda_graph")
        state = torch.as_tensor(state, dtype=self.dtype, device=self.device)
        cost_state = self._cost_snapshot()
        if not getattr(self.cost, "graph_ready", True):
            self.cost.prepare(state)  # the first, whole-path search, undone below
        self._capture(state, history)
        self._cost_restore(cost_state)

    def _capture(self, state: torch.Tensor, history: History | None) -> _CapturedStep:
        inputs = _CapturedStep.inputs(state, history, self.device, self.dtype)
        saved = (self._plan.clone(), self._previous.clone(), self._generator.get_state(), self._cost_snapshot())
        current = torch.cuda.current_stream(self.device)
        side = torch.cuda.Stream(self.device)
        side.wait_stream(current)
        with torch.cuda.stream(side):  # warm-up outside the graph (lazy initialisation, compilation)
            for _ in range(3):
                self._step(inputs[0], inputs[1], None, True)
        # and the forked stream's own lazy state (library workspaces are per stream), before it is captured
        assert self._fork is not None  # made with config.cuda_graph, the only way here
        self._fork.wait_stream(side)
        with torch.cuda.stream(self._fork):
            self.dynamics.prepare(inputs[1], inputs[0])
        current.wait_stream(side)
        current.wait_stream(self._fork)
        self._plan.copy_(saved[0])
        self._previous.copy_(saved[1])
        self._generator.set_state(saved[2])
        self._cost_restore(saved[3])
        graph = torch.cuda.CUDAGraph()
        graph.register_generator_state(self._generator)
        with torch.cuda.graph(graph):
            result = self._step(inputs[0], inputs[1], None, True)
        self._cost_restore(saved[3])
        captured = _CapturedStep(graph, inputs[0], inputs[1], result)
        self._graphs[_history_key(history)] = captured
        return captured

    def _cost_snapshot(self) -> object:
        snapshot = getattr(self.cost, "snapshot", None)
        return None if snapshot is None else snapshot()

    def _cost_restore(self, saved: object) -> None:
        if saved is not None:
            self.cost.restore(saved)  # type: ignore[attr-defined]  # optional in Cost: there with snapshot

    def _step(self, state: torch.Tensor, history: History | None, reference_context: object,
              return_samples: bool) -> MPPIResult:
        c = self.config
        # While a CUDA graph is captured, dynamics.prepare (the FKD encoder: dozens of kernels) goes on a
        # forked stream: the graph then runs it beside the cost's preparation and the sampling, which
        # do not need its context, and joins the two before the first rollout.
        fork = self._fork if self._fork is not None and torch.cuda.is_current_stream_capturing() else None
        if fork is not None:
            fork.wait_stream(torch.cuda.current_stream(self.device))
        with contextlib.nullcontext() if fork is None else torch.cuda.stream(fork):
            context = self.dynamics.prepare(history, state)
        ref_context = self.cost.prepare(state) if reference_context is None else reference_context
        for iteration in range(c.iterations):
            torch.randn(self._knots.shape, generator=self._generator, out=self._knots)  # knots[0] unused: the nominal
            nominal, actions, noise = self._perturb(self._knots, self._basis, self._sigma, self._plan, self._previous,
                                                    self._min, self._max, self._rate, self._actions)
            if fork is not None and iteration == 0:
                torch.cuda.current_stream(self.device).wait_stream(fork)
            trajectories = self.dynamics.rollout(state, actions, context)
            if tuple(trajectories.shape[:2]) != (c.samples, c.horizon):
                raise ValueError(f"MPPI.step: dynamics.rollout returned shape {tuple(trajectories.shape)}, "
                                 f"expected ({c.samples}, {c.horizon}, 13)")
            state_costs = self.cost(trajectories, actions, ref_context)
            if tuple(state_costs.shape) != (c.samples,):
                raise ValueError(f"MPPI.step: cost returned shape {tuple(state_costs.shape)}, expected ({c.samples},)")
            costs, weights, plan = self._update(state_costs, noise, nominal, self._sigma_inv2, c.control_cost,
                                                self._lambda, c.selection == "best")
            if iteration < c.iterations - 1:
                self._plan.copy_(self._project(plan, self._previous, self._min, self._max, self._rate))
        # the projected plan, and in the controller's buffers the warm start of the next step: a_{-1} its
        # first action, the nominal the plan shifted one step earlier with its last action repeated
        plan, action, cost_min, cost_mean, effective = self._conclude(
            plan, self._previous, self._min, self._max, self._rate, state_costs, weights, self._plan, self._previous)
        if c.plan_rollout:
            nominal_trajectory = self.dynamics.rollout(state, plan[None], context)[0]
            cost_plan = self.cost(nominal_trajectory[None], plan[None], ref_context)[0]
        else:  # the nominal sample (knots[0] = 0) of the last iteration
            nominal_trajectory, cost_plan = trajectories[0], state_costs[0]
        samples = None
        if return_samples:
            samples = MPPISamples(actions.clone(), noise, trajectories, state_costs, costs)
        return MPPIResult(action=action, plan=plan, nominal_trajectory=nominal_trajectory, cost_plan=cost_plan,
                          cost_min=cost_min, cost_mean=cost_mean, weights=weights, effective_samples=effective,
                          samples=samples)

    def _set_previous(self, action: Array, where: str) -> None:
        action = torch.as_tensor(action, dtype=self.dtype, device=self.device)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"MPPI.{where}: previous_action must have shape ({ACTION_DIM},), "
                             f"got {tuple(action.shape)}")
        self._previous.copy_(torch.clamp(action, min=self._min, max=self._max))


# Captured graphs are kept per history shape (None: no history).
_HistoryKey = tuple[int, ...] | None


def _history_key(history: History | None) -> _HistoryKey:
    return None if history is None else tuple(history[0].shape)


class _CapturedStep(NamedTuple):
    """One captured step: the graph, its static inputs and its output buffers."""

    graph: torch.cuda.CUDAGraph
    state: torch.Tensor
    history: History | None  # a History of static tensors, or None
    result: MPPIResult

    @staticmethod
    def inputs(state: torch.Tensor, history: History | None, device: torch.device,
               dtype: torch.dtype) -> tuple[torch.Tensor, History | None]:
        if history is None:
            return state.clone(), None
        fields = [torch.as_tensor(h, device=device, dtype=dtype).clone() for h in history]
        # a plain tuple of the two tensors stands in for a History
        return state.clone(), type(history)(*fields) if hasattr(history, "_fields") else cast("History", tuple(fields))

    def load(self, state: torch.Tensor, history: History | None) -> None:
        self.state.copy_(state)
        if history is not None:
            # captured for this history's shape, so with static tensors of its own
            for static, value in zip(cast("History", self.history), history):
                static.copy_(torch.as_tensor(value), non_blocking=True)
