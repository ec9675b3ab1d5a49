import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from numpy.testing import assert_allclose

from optcar_core.control.mppi import MPPI, MPPIConfig, interpolation_basis, limit_actions

INF = float("inf")


class Integrator:
    """Dynamics protocol on a toy system: ``(px, py)`` integrate the action, ``x_{t+1} = x_t + dt u_t``;
    the other 11 components of the state are carried along unchanged."""

    def __init__(self, dt):
        self.dt = dt
        self.prepared = 0

    def prepare(self, history, state=None):
        self.prepared += 1
        return {"history": history, "state": state}

    def rollout(self, state, actions, context):
        k, n, _ = actions.shape
        traj = state.expand(k, n, state.shape[-1]).clone()
        traj[..., 0:2] = state[0:2] + self.dt * torch.cumsum(actions, 1)
        return traj


class ToTarget:
    """Cost protocol: ``C = sum_t |p_t - g|^2`` over the horizon."""

    def __init__(self, goal):
        self.goal = goal
        self.prepared = 0

    def prepare(self, state):
        self.prepared += 1
        return torch.as_tensor(self.goal).to(state)

    def __call__(self, trajectory, actions, goal):
        return ((trajectory[..., 0:2] - goal) ** 2).sum((1, 2))


def free_config(**overrides):
    """No active limits, white noise: the setting in which the MPPI fixed point is known in closed form."""
    base = MPPIConfig(samples=1000, horizon=10, dt=0.1, lambda_=1.0, noise_sigma=(1.0, 1.0), knot_spacing=1,
                      action_min=(-50.0, -50.0), action_max=(50.0, 50.0), rate_max=(INF, INF), control_cost=1.0)
    return dataclasses.replace(base, **overrides)


def controller(config, goal=(1.0, -0.5), dtype=torch.float64):
    return MPPI(config, Integrator(config.dt), ToTarget(goal), dtype=dtype)


ZERO = torch.zeros(13, dtype=torch.float64)


def feasible(actions, previous, lo, hi, rate, tol=1e-9):
    """Box and rate limits of ``actions (K, N, 2)`` after ``previous (2,)``, with numpy."""
    a = np.asarray(actions)
    steps = np.diff(np.concatenate([np.broadcast_to(previous, a[:, :1].shape), a], 1), axis=1)
    return (a >= np.asarray(lo) - tol).all() and (a <= np.asarray(hi) + tol).all() \
        and (np.abs(steps) <= np.asarray(rate) + tol).all()


def test_interpolation_basis_by_hand():
    # Knots at steps 0, 2, 4 (N = 5, s = 2). Linear: step 1 is halfway, (0.5, 0.5).
    # Natural cubic through y = (0, 1, 0) at unit knot spacing: 4 M_1 = 6 (0 - 2 + 0), M_1 = -3, and halfway
    # (f = 1/2) S = 1/2 - f (1 - f) (1 + f) M_1 / 6 = 0.5 + 0.25 * 1.5 * 3 / 6 = 0.6875. For y = (1, 0, 0):
    # M_1 = 1, S = 0.5 - 0.25 * 1.5 / 6 = 0.40625; for y = (0, 0, 1), S = -0.25 * 1.5 / 6 = -0.09375.
    linear = interpolation_basis(5, 2, "linear", normalize=False)
    assert_allclose(linear[1], [0.5, 0.5, 0.0])
    cubic = interpolation_basis(5, 2, "cubic", normalize=False)
    assert_allclose(cubic[1], [0.40625, 0.6875, -0.09375])
    assert_allclose(cubic[[0, 2, 4]], np.eye(3))  # interpolating
    # Normalised rows keep the per-step std sigma: (0.5, 0.5) / sqrt(0.5).
    assert_allclose(interpolation_basis(5, 2, "linear")[1], [np.sqrt(0.5), np.sqrt(0.5), 0.0])
    basis = interpolation_basis(50, 5)
    assert basis.shape == (50, 11)  # knots at 0, 5, ..., 50
    assert_allclose(np.linalg.norm(basis, axis=1), 1.0)
    assert_allclose(interpolation_basis(7, 1), np.eye(7))  # white noise
    assert_allclose(interpolation_basis(1, 4), np.ones((1, 1)))  # one knot covers a one-step horizon


def test_limit_actions_by_hand():
    # v: from 0 with steps of at most 0.5: 0.5, 1.0, then back towards -1: 0.5, then up towards 9: 1.0.
    # steer: steps of 0.05 towards 0.3, 0.3, -0.3, 0: 0.05, 0.10, 0.05, then 0 (within 0.05 of 0.05).
    x = torch.tensor([[[2.0, 0.3], [2.0, 0.3], [-1.0, -0.3], [9.0, 0.0]]], dtype=torch.float64)
    lo, hi = torch.tensor([-2.0, -0.41], dtype=torch.float64), torch.tensor([8.0, 0.41], dtype=torch.float64)
    rate = torch.tensor([0.5, 0.05], dtype=torch.float64)
    out = limit_actions(x, torch.zeros(2, dtype=torch.float64), lo, hi, rate)
    assert_allclose(out[0].numpy(), [[0.5, 0.05], [1.0, 0.10], [0.5, 0.05], [1.0, 0.0]], atol=1e-12)
    # A previous action outside the box is clipped first: (10, 1) -> (8, 0.41); then 9 -> 8 (box), 0 -> 0.36.
    out = limit_actions(x[:, 3:], torch.tensor([10.0, 1.0], dtype=torch.float64), lo, hi, rate)
    assert_allclose(out[0].numpy(), [[8.0, 0.36]], atol=1e-12)
    # Feasible input comes back bit for bit.
    assert torch.equal(limit_actions(out, out[0, 0], lo, hi, rate), out)


def test_converges_to_the_analytic_optimum():
    # With gamma = 1 the MPPI update estimates the mean of q*(v) ~ exp(-C(v) / lambda) N(v; 0, Sigma), which
    # for this linear-quadratic problem is argmin J, J(v) = C(v) + lambda / 2 * sum_t v_t^T Sigma^-1 v_t.
    # Per axis, x = x0 + dt L v (L lower-triangular ones), so (dt^2 L^T L + lambda / (2 sigma^2) I) v* =
    # dt L^T (g - x0); J(0) = N |g|^2 = 10 * 1.25 = 12.5.
    n, dt, goal = 10, 0.1, np.array([1.0, -0.5])
    lower = np.tril(np.ones((n, n)))
    v_star = np.linalg.solve(dt**2 * lower.T @ lower + 0.5 * np.eye(n), dt * lower.T @ np.ones(n))[:, None] * goal

    def objective(v):
        return (((dt * np.cumsum(v, 0)) - goal) ** 2).sum() + 0.5 * (v**2).sum()

    best = objective(v_star)  # 7.369
    assert_allclose(objective(np.zeros((n, 2))), 12.5)
    first = controller(free_config(iterations=1)).step(ZERO)
    result = controller(free_config(iterations=8)).step(ZERO)
    # One pass from u = 0 is far from v*: the proposal is off target, few samples carry the weight. Refined
    # passes sample around the estimate and settle at the Monte Carlo floor (J* + 0.02 over seeds 0-15).
    assert 12.5 > objective(first.plan.numpy()) > best + 0.15
    assert best - 1e-9 < objective(result.plan.numpy()) < best + 0.05
    assert result.effective_samples.item() > 5 * first.effective_samples.item()
    assert_allclose(result.plan.numpy(), v_star, atol=0.15)
    direction = result.action.numpy() / np.linalg.norm(result.action.numpy())
    assert direction @ (goal / np.linalg.norm(goal)) > 0.995
    # The reported plan cost is the injected cost of the updated plan's own rollout.
    assert_allclose(result.cost_plan.item(), ((dt * np.cumsum(result.plan.numpy(), 0) - goal) ** 2).sum(), rtol=1e-9)
    assert_allclose(result.nominal_trajectory[:, 0:2].numpy(), dt * np.cumsum(result.plan.numpy(), 0), atol=1e-12)


def test_closed_loop_reaches_the_target_and_prepares_once_per_step():
    config = MPPIConfig(samples=256, horizon=20, dt=0.1, lambda_=0.1, noise_sigma=(0.5, 0.5), knot_spacing=4,
                        action_min=(-1.0, -1.0), action_max=(1.0, 1.0), rate_max=(0.3, 0.3), control_cost=0.1)
    mppi = controller(config, goal=(1.0, -0.5))
    state, plan_costs = ZERO.clone(), []
    for _ in range(25):
        result = mppi.step(state, history="h")
        plan_costs.append(result.cost_plan.item())
        state[0:2] += config.dt * result.action
    assert mppi.dynamics.prepared == 25 and mppi.cost.prepared == 25
    # The remaining cost of the plan falls as the point closes in (from 20 * 1.25 = 25 at rest).
    assert plan_costs[0] < 25.0 and plan_costs[-1] < 0.05 * plan_costs[0]
    assert all(b < a for a, b in zip(plan_costs[:10], plan_costs[1:10]))
    assert_allclose(state[0:2].numpy(), [1.0, -0.5], atol=0.1)  # it jitters about the target by ~0.05


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**16), previous=st.tuples(st.floats(-4.0, 10.0), st.floats(-0.6, 0.6)),
       start=st.tuples(st.floats(-4.0, 10.0), st.floats(-0.6, 0.6)), knots=st.sampled_from([1, 3, 5]),
       sigma=st.floats(0.05, 3.0))
def test_limits_hold_for_every_sample_and_the_action(seed, previous, start, knots, sigma):
    config = MPPIConfig(samples=64, horizon=12, noise_sigma=(sigma, sigma / 5), knot_spacing=knots, seed=seed)
    mppi = controller(config)
    nominal = torch.tensor(start, dtype=torch.float64).expand(12, 2) + torch.linspace(0, 3, 12)[:, None]
    mppi.reset(nominal)  # clipped to the box, but it breaks the rate limits: the step must project it
    result = mppi.step(ZERO, previous_action=torch.tensor(previous, dtype=torch.float64), return_samples=True)
    lo, hi, rate = config.action_min, config.action_max, config.rate_max
    a_prev = np.clip(previous, lo, hi)
    assert feasible(result.samples.actions.numpy(), a_prev, lo, hi, rate)
    assert feasible(result.plan.numpy()[None], a_prev, lo, hi, rate)
    assert feasible(result.action.numpy()[None, None], a_prev, lo, hi, rate)
    # The effective noise is the clamped sequence minus the (projected) nominal, and sample 0 is the nominal.
    noise = result.samples.noise
    assert torch.equal(noise[0], torch.zeros_like(noise[0]))
    assert_allclose((result.samples.actions - result.samples.actions[0]).numpy(), noise.numpy(), atol=1e-12)


def test_nominal_sample_weights_and_update():
    config = free_config(samples=200, lambda_=0.5, control_cost=0.7)
    mppi = controller(config)
    nominal = torch.linspace(-1.0, 1.0, 20, dtype=torch.float64).reshape(10, 2)
    mppi.reset(nominal)
    result = mppi.step(ZERO, return_samples=True)
    s = result.samples
    assert torch.equal(s.actions[0], nominal) and torch.equal(s.noise[0], torch.zeros_like(nominal))
    # S_k = C_k + gamma lambda sum_t u_t^T Sigma^-1 eps_kt with Sigma = I; w = softmax(-S / lambda).
    eps = (s.actions - nominal).numpy()
    total = s.state_costs.numpy() + 0.7 * 0.5 * np.einsum("na,kna->k", nominal.numpy(), eps)
    assert_allclose(s.costs.numpy(), total, rtol=1e-10)
    w = np.exp(-(total - total.min()) / 0.5)
    assert_allclose(result.weights.numpy(), w / w.sum(), rtol=1e-8, atol=1e-300)
    assert_allclose(result.weights.sum().item(), 1.0, rtol=1e-12)
    assert 1.0 <= result.effective_samples.item() <= 200.0
    # u + sum_k w_k eps_k is the weighted mean of the samples.
    assert_allclose(result.plan.numpy(), np.einsum("k,kna->na", w / w.sum(), s.actions.numpy()), atol=1e-10)
    assert_allclose(result.cost_min.item(), s.state_costs.min().item())
    assert_allclose(result.cost_mean.item(), s.state_costs.mean().item())


def test_small_temperature_picks_the_best_sample():
    mppi = controller(free_config(samples=100, lambda_=1e-8))
    result = mppi.step(ZERO, return_samples=True)
    best = int(torch.argmin(result.samples.state_costs))
    assert result.weights[best].item() == pytest.approx(1.0)
    assert_allclose(result.plan.numpy(), result.samples.actions[best].numpy(), atol=1e-12)


class FixedCosts:
    """Cost protocol that scores sample ``k`` with ``costs[k]``, whatever it drives."""

    def __init__(self, costs):
        self.costs = torch.tensor(costs, dtype=torch.float64)

    def prepare(self, state):
        return None

    def __call__(self, trajectory, actions, ref_context):
        return self.costs[:trajectory.shape[0]].to(trajectory)


def three_samples(selection, costs=(2.0, 0.5, 1.0)):
    config = free_config(samples=3, horizon=4, lambda_=1.0, control_cost=0.0, plan_rollout=False,
                         selection=selection)
    return MPPI(config, Integrator(config.dt), FixedCosts(costs), dtype=torch.float64)


def test_weighted_is_the_default_selection():
    assert MPPIConfig().selection == "weighted"
    assert MPPIConfig() == MPPIConfig(selection="weighted")


def test_best_selection_executes_the_lowest_cost_samples_first_action():
    # Three samples scored S = (2.0, 0.5, 1.0) whatever they drive (gamma = 0: S is the state cost).
    # "best": b = argmin S = 1. The plan is sample 1's sequence itself, the action its first step, the
    #   weights (0, 1, 0), and the warm start is that sequence shifted one step earlier.
    # "weighted", lambda = 1: w_k ~ exp(-(S_k - 0.5)) = (e^-1.5, 1, e^-0.5) = (0.223130, 1, 0.606531),
    #   summing to 1.829661, so w = (0.121952, 0.546549, 0.331498), and the action is sum_k w_k a_k0.
    best, weighted = three_samples("best"), three_samples("weighted")
    rb, rw = best.step(ZERO, return_samples=True), weighted.step(ZERO, return_samples=True)
    actions = rb.samples.actions
    assert torch.equal(actions, rw.samples.actions)  # same seed, same plan: the same three samples
    assert_allclose(rb.weights.numpy(), [0.0, 1.0, 0.0], atol=0)
    assert torch.equal(rb.action, actions[1, 0])
    assert torch.equal(rb.plan, actions[1])
    assert torch.equal(best.plan, torch.cat([actions[1, 1:], actions[1, -1:]]))
    assert torch.equal(best.previous_action, actions[1, 0])
    assert rb.effective_samples.item() == pytest.approx(1.0)
    w = np.array([0.121952, 0.546549, 0.331498])
    assert_allclose(rw.weights.numpy(), w, rtol=1e-5)
    assert_allclose(rw.action.numpy(), w @ actions[:, 0].numpy(), rtol=1e-5)
    assert not torch.allclose(rb.action, rw.action)  # the two rules differ on this problem


def test_best_selection_skips_non_finite_costs_and_falls_back_to_the_nominal():
    # NaN and inf count as the largest finite cost: b = argmin (big, 3, big) = 1.
    mppi = three_samples("best", costs=(float("nan"), 3.0, float("inf")))
    result = mppi.step(ZERO, return_samples=True)
    assert torch.equal(result.action, result.samples.actions[1, 0])
    # Every cost non-finite: the first index of the tie, sample 0, the nominal (here the zero plan).
    mppi = three_samples("best", costs=(float("nan"),) * 3)
    result = mppi.step(ZERO, return_samples=True)
    assert torch.equal(result.plan, torch.zeros(4, 2, dtype=torch.float64))
    assert_allclose(result.weights.numpy(), [1.0, 0.0, 0.0], atol=0)


def test_best_selection_drives_the_integrator_to_the_target():
    mppi = controller(free_config(samples=256, selection="best", control_cost=0.0))
    state = ZERO.clone()
    for _ in range(40):
        result = mppi.step(state)
        state = state.clone()
        state[0:2] += 0.1 * result.action
    assert_allclose(state[0:2].numpy(), [1.0, -0.5], atol=0.15)


def test_non_finite_costs_get_no_weight():
    class Broken(ToTarget):
        def __call__(self, trajectory, actions, goal):
            c = super().__call__(trajectory, actions, goal)
            c[1::2] = float("nan")
            return c

    mppi = MPPI(free_config(samples=50), Integrator(0.1), Broken((1.0, 0.0)), dtype=torch.float64)
    result = mppi.step(ZERO, return_samples=True)
    assert torch.isfinite(result.plan).all()
    assert (result.weights[1::2] == 0).all() and result.weights.sum().item() == pytest.approx(1.0)


def test_warm_start_shift_and_previous_action():
    mppi = controller(MPPIConfig(samples=32, horizon=8))
    result = mppi.step(ZERO)
    expected = torch.cat([result.plan[1:], result.plan[-1:]])
    assert torch.equal(mppi.plan, expected)
    assert torch.equal(mppi.previous_action, result.action)
    assert torch.equal(result.action, result.plan[0])
    mppi.shift()
    assert torch.equal(mppi.plan, torch.cat([expected[1:], expected[-1:], expected[-1:]])[:8])


def test_reset_and_determinism_under_a_seed():
    config = MPPIConfig(samples=64, horizon=10, knot_spacing=3, seed=7)
    a, b = controller(config, dtype=torch.float32), controller(config, dtype=torch.float32)
    state = torch.zeros(13)
    ra = [a.step(state).action for _ in range(3)]
    rb = [b.step(state).action for _ in range(3)]
    assert all(torch.equal(x, y) for x, y in zip(ra, rb))
    other = controller(dataclasses.replace(config, seed=8), dtype=torch.float32).step(state).action
    assert not torch.equal(other, ra[0])
    a.reset()  # back to the plan of zeros and the seed's stream
    assert torch.equal(a.plan, torch.zeros(10, 2)) and torch.equal(a.previous_action, torch.zeros(2))
    assert torch.equal(a.step(state).action, ra[0])
    assert a.step(state).action.dtype == torch.float32


def test_smooth_noise_keeps_sigma_per_step():
    sigma = (0.4, 0.05)
    config = MPPIConfig(samples=4000, horizon=30, noise_sigma=sigma, knot_spacing=5, action_min=(-50.0, -50.0),
                        action_max=(50.0, 50.0), rate_max=(INF, INF), control_cost=0.0)
    noise = controller(config).step(ZERO, return_samples=True).samples.noise[1:].numpy()
    # Unit-norm interpolation rows: every step keeps std sigma (4000 samples: about 1.1% standard error).
    assert_allclose(noise.std(0), np.broadcast_to(sigma, (30, 2)), rtol=0.06)
    white = controller(dataclasses.replace(config, knot_spacing=1)).step(ZERO, return_samples=True).samples.noise
    # Second differences of white noise have std sqrt(6) sigma; the spline's are far smaller.
    assert np.abs(np.diff(noise, 2, axis=1)).mean() < 0.2 * np.abs(np.diff(white.numpy(), 2, axis=1)).mean()


@pytest.mark.parametrize("field, value, match", [
    ("samples", 1, "samples"),
    ("horizon", 0, "horizon"),
    ("knot_spacing", 0, "knot_spacing"),
    ("iterations", 0, "iterations"),
    ("seed", -1, "seed"),
    ("dt", 0.0, "dt"),
    ("lambda_", -1.0, "lambda_"),
    ("control_cost", -0.1, "control_cost"),
    ("interpolation", "quadratic", "interpolation"),
    ("noise_sigma", (1.0,), "noise_sigma"),
    ("noise_sigma", (1.0, 0.0), "noise_sigma"),
    ("action_min", (9.0, -0.41), "action_min"),
    ("action_max", (INF, 0.41), "action_max"),
    ("rate_max", (0.5, 0.0), "rate_max"),
    ("samples", 2.5, "samples"),
    ("selection", "median", "selection must be one of weighted, best"),
])
def test_config_validation(field, value, match):
    with pytest.raises(ValueError, match=match):
        MPPIConfig(**{field: value})


def test_protocol_and_shape_errors():
    with pytest.raises(ValueError, match="dynamics lacks prepare, rollout"):
        MPPI(MPPIConfig(), object(), ToTarget((0.0, 0.0)))
    mppi = controller(MPPIConfig(samples=8, horizon=5))
    with pytest.raises(ValueError, match="nominal must have shape"):
        mppi.reset(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="previous_action"):
        mppi.step(ZERO, previous_action=torch.zeros(3))
    with pytest.raises(ValueError, match="state must be"):
        mppi.step(torch.zeros(2, 13))

    class Short(Integrator):
        def rollout(self, state, actions, context):
            return super().rollout(state, actions, context)[:, :-1]

    with pytest.raises(ValueError, match="dynamics.rollout returned shape"):
        MPPI(MPPIConfig(samples=8, horizon=5), Short(0.02), ToTarget((0.0, 0.0))).step(torch.zeros(13))


def test_config_round_trips_through_yaml(tmp_path):
    from optcar_core.config import ConfigError, load_record, save_record

    config = MPPIConfig(samples=64, lambda_=0.5, rate_max=(0.5, INF), interpolation="linear", compile=False,
                        selection="best")
    save_record(config, tmp_path / "mppi.yaml")
    assert load_record(MPPIConfig, tmp_path / "mppi.yaml") == config
    (tmp_path / "bad.yaml").write_text("noise_sigma: [0.5, -1.0]\n")
    with pytest.raises(ConfigError, match="bad.yaml.*noise_sigma"):
        load_record(MPPIConfig, tmp_path / "bad.yaml")


def test_compiled_math_is_warmed_up_at_construction(monkeypatch):
    """With compile=True every compiled function runs once in the constructor, not in the first step."""
    import optcar_core.control.mppi as mppi_module

    calls = []

    def fake_compile(fn, **kwargs):
        def wrapped(*args):
            calls.append(fn.__name__)
            return fn(*args)
        return wrapped

    monkeypatch.setattr(mppi_module.torch, "compile", fake_compile)

    class Zero:
        def prepare(self, history, state=None):
            return None

        def rollout(self, state, actions, context):
            return torch.zeros(actions.shape[0], actions.shape[1], 13)

        def __call__(self, trajectory, actions, ref):
            return trajectory[..., 0].sum(-1)

    zero = Zero()
    mppi_module.MPPI(mppi_module.MPPIConfig(samples=8, horizon=6, compile=True), zero, zero)
    assert calls == ["_perturb", "_update", "_project", "_conclude"]


def test_cuda_graph_needs_a_cuda_device():
    zero = Integrator(0.1)
    with pytest.raises(ValueError, match="cuda_graph needs a CUDA device"):
        MPPI(MPPIConfig(samples=8, horizon=6, cuda_graph=True), zero, ToTarget((0.0, 0.0)))


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def figure8_controller(device, **config):
    from optcar_core.control.cost import TrackingCost, TrackingCostConfig
    from optcar_core.control.rollout_models import DBMDynamics
    from optcar_core.dynamics import dbm
    from optcar_core.reference import ReferencePath

    path = ReferencePath.figure8(amplitude=8.3)
    start = path.start_pose()
    state = torch.tensor(dbm.to_state13(np.array([start.x, start.y, start.yaw, 3.0, 0.0, 0.0, 3.0])),
                         dtype=torch.float32, device=device)
    cost = TrackingCost(path, TrackingCostConfig(v_ref=3.0, horizon=30), device=device)
    dynamics = DBMDynamics(dbm.load_params("target"), device=device)
    mppi = MPPI(MPPIConfig(samples=256, horizon=30, **config), dynamics, cost, device=device)
    return mppi, state


@CUDA
@pytest.mark.parametrize("selection", ["weighted", "best"])
def test_cuda_graph_replays_the_eager_step(selection):
    """The captured step is the eager step: same actions, plans and weights over several steps, with
    the capture (and its warm-up runs) leaving the controller's state untouched."""
    eager, state = figure8_controller("cuda", selection=selection)
    graphed, _ = figure8_controller("cuda", cuda_graph=True, selection=selection)
    history = (state.expand(40, -1).clone(), torch.tensor([[3.0, 0.0]], device="cuda").expand(40, -1).clone())
    graphed.capture(state, history)
    assert len(graphed._graphs) == 1
    assert_allclose(graphed.plan.cpu(), eager.plan.cpu())
    for _ in range(5):
        a = eager.step(state, history)
        b = graphed.step(state, history)
        assert_allclose(b.action.cpu(), a.action.cpu(), atol=1e-5)
        assert_allclose(b.plan.cpu(), a.plan.cpu(), atol=1e-5)
        assert_allclose(b.weights.cpu(), a.weights.cpu(), atol=1e-6)
        state = a.nominal_trajectory[0].clone()
    assert len(graphed._graphs) == 1  # one graph per history shape, replayed


@CUDA
def test_cuda_graph_captures_lazily_after_the_first_search():
    """Without capture(), the first step (whole-path search) runs eagerly and the second captures."""
    graphed, state = figure8_controller("cuda", cuda_graph=True, compile=True)
    graphed.step(state, None)
    assert graphed._graphs == {}
    graphed.step(state, None)
    assert list(graphed._graphs) == [None]



def test_without_the_plan_rollout_the_trajectory_is_the_nominal_samples():
    """plan_rollout=False changes what nominal_trajectory reports, never the action: the same seed gives
    the same actions and plans, and the reported trajectory is the rollout of the plan the step started
    from (the nominal sample), with that sample's cost."""
    full, state = figure8_controller("cpu")
    lean, _ = figure8_controller("cpu", plan_rollout=False)
    for _ in range(3):
        start_plan = lean._project(lean._plan, lean._previous, lean._min, lean._max, lean._rate).clone()
        a = full.step(state, None)
        b = lean.step(state, None, return_samples=True)
        assert_allclose(b.action.numpy(), a.action.numpy(), atol=0)
        assert_allclose(b.plan.numpy(), a.plan.numpy(), atol=0)
        expected = lean.dynamics.rollout(state, start_plan[None], lean.dynamics.prepare(None, state))[0]
        assert_allclose(b.nominal_trajectory.numpy(), expected.numpy(), atol=1e-5)
        assert_allclose(b.cost_plan.numpy(), b.samples.state_costs[0].numpy())
        state = a.nominal_trajectory[0].clone()


@CUDA
def test_best_selection_makes_no_host_sync():
    """The argmin stays on the device: the update under the sync debug mode raises on any host sync (the
    captured-graph test above proves it for the whole step, since a sync cannot be captured)."""
    from optcar_core.control.mppi import _update

    costs = torch.tensor([2.0, float("nan"), 0.5, 1.0], device="cuda")
    noise = torch.randn(4, 6, 2, device="cuda")
    nominal = torch.randn(6, 2, device="cuda")
    lambda_ = torch.tensor(0.1, device="cuda")  # the live temperature is a device tensor
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        _, weights, plan = _update(costs, noise, nominal, torch.ones(2, device="cuda"), 0.0, lambda_, True)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert_allclose(weights.cpu().numpy(), [0.0, 0.0, 1.0, 0.0], atol=0)
    assert_allclose(plan.cpu().numpy(), (nominal + noise[2]).cpu().numpy(), atol=0)


@pytest.mark.slow
def test_compiled_best_selection_matches_the_eager_one():
    """selection "best" through the compiled math (compile=True) gives the eager step's actions and plans."""
    config = MPPIConfig(samples=16, horizon=8, selection="best")
    eager = MPPI(config, Integrator(0.1), ToTarget((1.0, 0.5)))
    compiled = MPPI(dataclasses.replace(config, compile=True), Integrator(0.1), ToTarget((1.0, 0.5)))
    for _ in range(3):
        a, b = eager.step(torch.zeros(13)), compiled.step(torch.zeros(13))
        assert_allclose(b.action.numpy(), a.action.numpy(), atol=1e-6)
        assert_allclose(b.plan.numpy(), a.plan.numpy(), atol=1e-6)
        assert torch.equal(b.weights, a.weights)


def test_compiled_steps_trace_nothing_after_construction():
    """compile=True compiles at construction with the step's own buffer aliasing (``_conclude`` reads and
    writes a_{-1}): the first steps compile nothing, so no compilation falls inside a control period."""
    from torch._dynamo.utils import counters

    mppi = MPPI(MPPIConfig(samples=16, horizon=8, compile=True), Integrator(0.1), ToTarget((1.0, 0.5)))
    compiled = counters["stats"]["unique_graphs"]
    for _ in range(3):
        mppi.step(torch.zeros(13))
    assert counters["stats"]["unique_graphs"] == compiled


# --------------------------------------------------------------------------- live tuning


def test_set_temperature_is_live_and_equals_a_controller_built_with_it():
    """After set_temperature(0.05) the step is the step of a controller built with lambda = 0.05 (same
    seed, same samples), and the config follows; a bad value changes nothing."""
    tuned, fresh = controller(free_config(samples=64, lambda_=1.0)), controller(free_config(samples=64, lambda_=0.05))
    buffer = tuned._lambda
    tuned.set_temperature(0.05)
    assert tuned._lambda is buffer and tuned._lambda.item() == 0.05 and tuned.config.lambda_ == 0.05
    a, b = tuned.step(ZERO), fresh.step(ZERO)
    assert_allclose(a.weights.numpy(), b.weights.numpy(), rtol=1e-12, atol=1e-300)
    assert_allclose(a.plan.numpy(), b.plan.numpy(), rtol=1e-12)
    with pytest.raises(ValueError, match=r"lambda_ must be a number in \[1e-09, 1e\+09\], got -1.0"):
        tuned.set_temperature(-1.0)
    assert tuned._lambda.item() == 0.05 and tuned.config.lambda_ == 0.05


def test_compiled_steps_trace_nothing_after_a_temperature_change():
    """lambda is a tensor input of the compiled update, not a constant: changing it recompiles nothing."""
    from torch._dynamo.utils import counters

    mppi = MPPI(MPPIConfig(samples=16, horizon=8, compile=True), Integrator(0.1), ToTarget((1.0, 0.5)))
    mppi.step(torch.zeros(13))
    compiled = counters["stats"]["unique_graphs"]
    for lam in (0.5, 0.01, 2.0):
        mppi.set_temperature(lam)
        mppi.step(torch.zeros(13))
    assert counters["stats"]["unique_graphs"] == compiled


@CUDA
def test_a_captured_graph_reads_the_live_temperature_and_cost_weights():
    """The replayed graph sees set_temperature and TrackingCost.set_live without a recapture: it matches
    an eager controller built with the new values. set_cost drops the graphs (they hold the old cost)."""
    graphed, state = figure8_controller("cuda", cuda_graph=True)
    history = (state.expand(40, -1).clone(), torch.tensor([[3.0, 0.0]], device="cuda").expand(40, -1).clone())
    graphed.capture(state, history)
    graph = graphed._graphs[(40, 13)]
    graphed.set_temperature(0.02)
    graphed.cost.set_live(v_ref=5.0, w_v=2.0, lateral_factor=10.0)
    eager, _ = figure8_controller("cuda", lambda_=0.02)
    eager.cost.set_live(v_ref=5.0, w_v=2.0, lateral_factor=10.0)
    for _ in range(3):
        a, b = eager.step(state, history), graphed.step(state, history)
        assert_allclose(b.action.cpu(), a.action.cpu(), atol=1e-5)
        assert_allclose(b.plan.cpu(), a.plan.cpu(), atol=1e-5)
        state = a.nominal_trajectory[0].clone()
    assert graphed._graphs[(40, 13)] is graph  # replayed, not recaptured
    graphed.set_cost(graphed.cost)
    assert graphed._graphs == {}
