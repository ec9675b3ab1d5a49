import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core.config import ConfigError, load_record
from optcar_core.control.cost import Cost, RefContext, TrackingCost, TrackingCostConfig
from optcar_core.reference import ReferencePath
from optcar_core.state import from_planar

N = 5
V_REF = 2.0
DT = 0.02
STEP = V_REF * DT  # 0.04 m of reference per horizon step
LINE = ReferencePath.straight(100.0, start=(0.0, 0.0), heading=0.0)


def config(**changes):
    base = dict(w_p=2.0, w_psi=3.0, w_v=0.5, v_ref=V_REF, dt=DT, horizon=N)
    return TrackingCostConfig(**{**base, **changes})


def discount_sum(gamma=0.97, n=N):
    # sum_{t=1..n} gamma^t = gamma (1 - gamma^n) / (1 - gamma); for 0.97, n = 5: 4.56760...
    return gamma * (1.0 - gamma**n) / (1.0 - gamma)


def trajectory(dx=0.0, dy=0.0, yaw=0.0, vx=V_REF, vy=0.0, *, x0=0.0, heading=0.0, dtype=torch.float64):
    """States 1..N exactly on the time-indexed reference of a straight line from (x0, 0) along ``heading``,
    then offset by (dx, dy) in the line's frame, yawed by ``yaw`` relative to it, with body velocity (vx, vy)."""
    t = torch.arange(1, N + 1, dtype=dtype)
    c, s = math.cos(heading), math.sin(heading)
    along = x0 + STEP * t + dx
    full = lambda v: torch.full((N,), float(v), dtype=dtype)  # noqa: E731
    px, py = c * along - s * dy, s * along + c * dy
    return from_planar(px, py, full(heading + yaw), full(vx), full(vy), full(0.0))[None]


def state_at(x, y, yaw=0.0, v=0.0, dtype=torch.float64):
    f = lambda v: torch.tensor(float(v), dtype=dtype)  # noqa: E731
    return from_planar(f(x), f(y), f(yaw), f(v), f(0.0), f(0.0))


def cost_of(traj, cfg=None, path=LINE, state=None, dtype=torch.float64):
    cost = TrackingCost(path, cfg or config(), dtype=dtype)
    ctx = cost.prepare(state_at(0.0, 0.0) if state is None else state)
    return cost(traj, torch.zeros(traj.shape[:-1] + (2,), dtype=dtype), ctx).numpy()


def test_on_the_reference_at_v_ref_costs_nothing():
    assert_allclose(cost_of(trajectory()), [0.0], atol=1e-12)


def test_lateral_offset_costs_w_p_times_15_d_squared_per_step():
    d = 0.3
    # w_p * 15 * d^2 * sum gamma^t = 2 * 15 * 0.09 * 4.5676 = 12.33...
    assert_allclose(cost_of(trajectory(dy=d)), [2.0 * 15.0 * d * d * discount_sum()], rtol=1e-10)
    assert_allclose(cost_of(trajectory(dy=-d)), [2.0 * 15.0 * d * d * discount_sum()], rtol=1e-10)


def test_longitudinal_offset_costs_w_p_e_squared():
    e = 0.5  # ahead of the reference point, and behind it
    assert_allclose(cost_of(trajectory(dx=e)), [2.0 * e * e * discount_sum()], rtol=1e-10)
    assert_allclose(cost_of(trajectory(dx=-e)), [2.0 * e * e * discount_sum()], rtol=1e-10)


def test_heading_offset_costs_w_psi_dpsi_squared():
    a = 0.2  # body velocity (v_ref, 0) keeps the speed at v_ref
    assert_allclose(cost_of(trajectory(yaw=a)), [3.0 * a * a * discount_sum()], rtol=1e-10)


def test_heading_error_is_wrapped_across_pi():
    # Line heading pi; vehicle yaw -pi + 0.1 is 0.1 rad counter-clockwise of it, not 2 pi - 0.1.
    line = ReferencePath.straight(50.0, start=(0.0, 0.0), heading=math.pi)
    traj = trajectory(yaw=0.1 - 2.0 * math.pi, heading=math.pi)
    assert_allclose(cost_of(traj, path=line, state=state_at(0.0, 0.0, math.pi)),
                    [3.0 * 0.01 * discount_sum()], rtol=1e-9)


def test_speed_offset_costs_w_v_and_speed_is_planar_body_speed():
    u = 1.5
    assert_allclose(cost_of(trajectory(vx=V_REF + u)), [0.5 * u * u * discount_sum()], rtol=1e-10)
    # hypot(vx, vy): a pure sideways slide at v_ref has no speed error.
    assert_allclose(cost_of(trajectory(vx=0.0, vy=V_REF)), [0.0], atol=1e-12)
    # hypot(1.2, 1.6) = 2.0
    assert_allclose(cost_of(trajectory(vx=1.2, vy=1.6)), [0.0], atol=1e-12)


def test_errors_add_up():
    d, e, a, u = 0.1, 0.2, 0.05, 0.3
    # Yawing the body by a does not change the tangent-frame position errors or the speed.
    per_step = 2.0 * (e * e + 15.0 * d * d) + 3.0 * a * a + 0.5 * u * u
    assert_allclose(cost_of(trajectory(dx=e, dy=d, yaw=a, vx=V_REF + u)), [per_step * discount_sum()], rtol=1e-10)


def test_discount_weights_step_t_by_gamma_to_the_t():
    d = 0.4
    traj = trajectory()
    traj[0, 2, 1] += d  # step t = 3 only (index 2: the trajectory holds states 1..N)
    # gamma = 0.5: 0.5^3 * w_p * 15 * d^2 = 0.125 * 2 * 15 * 0.16 = 0.6
    assert_allclose(cost_of(traj, config(gamma=0.5)), [0.6], rtol=1e-10)
    traj = trajectory()
    traj[0, 0, 1] += d  # step t = 1: 0.5 * 4.8 = 2.4
    assert_allclose(cost_of(traj, config(gamma=0.5)), [2.4], rtol=1e-10)


def test_reference_is_indexed_by_time_ahead_of_the_closest_point():
    cost = TrackingCost(LINE, config(), dtype=torch.float64)
    ctx = cost.prepare(state_at(1.0, 0.3, yaw=0.4, v=5.0))  # 0.3 m left of the line at s = 1
    assert_allclose(ctx.s0.numpy(), 1.0, atol=1e-12)
    assert_allclose(ctx.distance.numpy(), 0.3, atol=1e-12)
    # s_t = 1 + 0.04 t, t = 1..5, on the x axis, heading 0; independent of the vehicle's speed.
    assert_allclose(ctx.points.numpy(), np.stack([1.0 + 0.04 * np.arange(1, 6), np.zeros(5)], -1), atol=1e-12)
    assert_allclose(ctx.headings.numpy(), np.zeros(5), atol=1e-12)
    assert_allclose(cost(trajectory(x0=1.0), None, ctx).numpy(), [0.0], atol=1e-12)


def test_time_indexed_reference_follows_a_curve():
    circle = ReferencePath.circle(5.0, samples=4000)
    cfg = config(v_ref=5.0, horizon=10)
    cost = TrackingCost(circle, cfg, dtype=torch.float64)
    ctx = cost.prepare(state_at(5.0, 0.0, math.pi / 2))
    # Arc length 5 * 0.02 t = 0.1 t on a radius-5 circle: angle 0.02 t, heading angle + pi/2.
    phi = 0.02 * np.arange(1, 11)
    assert_allclose(ctx.points.numpy(), 5.0 * np.stack([np.cos(phi), np.sin(phi)], -1), atol=1e-5)
    assert_allclose(ctx.headings.numpy(), phi + math.pi / 2, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_shapes_device_and_dtype(dtype):
    k = 7
    cost = TrackingCost(LINE, config(), device="cpu", dtype=dtype)
    assert isinstance(cost, Cost)
    ctx = cost.prepare(state_at(0.0, 0.0, dtype=torch.float64).numpy())  # arrays are accepted too
    assert isinstance(ctx, RefContext)
    for tensor, shape in ((ctx.s0, ()), (ctx.distance, ()), (ctx.points, (N, 2)), (ctx.headings, (N,))):
        assert tensor.shape == shape and tensor.dtype == dtype and tensor.device.type == "cpu"
    offsets = torch.linspace(-0.5, 0.5, k, dtype=torch.float64)
    traj = torch.cat([trajectory(dy=float(d)) for d in offsets]).to(dtype)
    out = cost(traj, torch.zeros(k, N, 2, dtype=dtype), ctx)
    assert out.shape == (k,) and out.dtype == dtype
    expected = 2.0 * 15.0 * offsets.numpy() ** 2 * discount_sum()
    assert_allclose(out.numpy(), expected, rtol=1e-5 if dtype == torch.float32 else 1e-10, atol=1e-6)


def test_shorter_trajectory_uses_the_first_reference_steps_and_longer_raises():
    cost = TrackingCost(LINE, config(gamma=0.5), dtype=torch.float64)
    ctx = cost.prepare(state_at(0.0, 0.0))
    traj = trajectory(dy=0.2)[:, :2]
    # (0.5 + 0.25) * 2 * 15 * 0.04 = 0.9
    assert_allclose(cost(traj, None, ctx).numpy(), [0.9], rtol=1e-10)
    with pytest.raises(ValueError, match="more than the 5 reference steps"):
        cost(torch.zeros(1, N + 1, 13, dtype=torch.float64), None, ctx)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., N, 13\)"):
        cost(torch.zeros(1, N, 12, dtype=torch.float64), None, ctx)
    with pytest.raises(ValueError, match=r"state must have shape \(13,\)"):
        cost.prepare(torch.zeros(12))


def test_branch_hint_keeps_the_tracker_on_its_branch_at_the_figure8_crossing():
    path = ReferencePath.figure8(8.3)  # 2000 vertices uniform in theta; the crossing is theta = pi/2 and 3 pi/2
    s_a, s_b = float(path.s[500]), float(path.s[1500])
    heading_a = float(path.heading[500])
    heading_b = float(path.heading[1500])
    assert abs(math.remainder(heading_a - heading_b, 2 * math.pi)) > 1.0  # two distinct branches

    for s_branch, other in ((s_a, s_b), (s_b, s_a)):
        cost = TrackingCost(path, config(horizon=3), dtype=torch.float64)
        # Approach the crossing along one branch in 0.5 m control steps (the first search is global).
        for ds in (-2.0, -1.5, -1.0, -0.5, 0.0):
            p = path.at_arclength(s_branch + ds).point
            ctx = cost.prepare(state_at(p[0], p[1]))
            assert_allclose(ctx.s0.numpy(), s_branch + ds, atol=1e-6)
        # Drift 0.2 m off the crossing onto the other branch: globally that branch is nearest
        # (distance 0), but the hint keeps the tracker on its own.
        p = path.at_arclength(other + 0.2).point
        assert float(path.closest(p).distance) < 1e-9
        assert abs(float(path.closest(p).s) - other) < 0.3
        ctx = cost.prepare(state_at(p[0], p[1]))
        assert abs(float(ctx.s0) - s_branch) < 0.3
        # The reference then runs along the vehicle's own branch.
        assert_allclose(float(ctx.headings[0]), float(path.at_arclength(float(ctx.s0)).heading), atol=0.05)

    # The last pass tracked branch b, and p lies on branch a. reset() forgets the hint, so p now
    # projects onto branch a; reset(s) searches around s again.
    cost.reset()
    assert abs(float(cost.prepare(state_at(p[0], p[1])).s0) - s_a) < 0.3
    cost.reset(s_b)
    assert abs(float(cost.prepare(state_at(p[0], p[1])).s0) - s_b) < 0.3


def test_config_round_trips_through_yaml_and_rejects_bad_values(tmp_path):
    f = tmp_path / "cost.yaml"
    f.write_text("w_p: 4.0\nw_psi: 1.5\nw_v: 0.25\nv_ref: 6\nhorizon: 30\n")
    cfg = load_record(TrackingCostConfig, f)
    assert cfg == TrackingCostConfig(w_p=4.0, w_psi=1.5, w_v=0.25, v_ref=6.0, horizon=30)
    assert (cfg.gamma, cfg.lateral_factor, cfg.dt) == (0.97, 15.0, 0.02)
    f.write_text("w_lat: 1.0\n")
    with pytest.raises(ConfigError, match="unknown field"):
        load_record(TrackingCostConfig, f)
    for bad in (dict(w_p=-1.0), dict(gamma=1.5), dict(gamma=0.0), dict(dt=0.0), dict(horizon=0),
                dict(search_window=0.0), dict(v_ref=float("nan"))):
        with pytest.raises(ValueError, match="TrackingCostConfig." + next(iter(bad))):
            TrackingCostConfig(**bad)


@pytest.mark.slow
def test_compiled_search_compiles_at_construction_not_in_a_control_step():
    """compile=True compiles the windowed search in the constructor: the steps that follow (the first one
    searches the whole path eagerly, the later ones the window) trace nothing new."""
    from torch._dynamo.utils import counters

    path = ReferencePath.figure8(amplitude=8.3)
    cost = TrackingCost(path, TrackingCostConfig(v_ref=4.0), compile=True)
    compiled = counters["stats"]["unique_graphs"]
    start = path.start_pose()
    for k in range(3):
        pose = (start.x + 0.1 * k, start.y, start.yaw, 3.0, 0.0, 0.0)
        cost.prepare(from_planar(*(torch.tensor(v) for v in pose)).float())
    assert counters["stats"]["unique_graphs"] == compiled


# --------------------------------------------------------------------------- live tuning, path speeds


def test_set_live_changes_the_cost_in_place_as_a_cost_built_with_the_new_values():
    """v_ref, the weights and gamma change in the same device tensors (a compiled scorer or a captured
    graph keeps reading them) and score as a cost built with them; another field is refused."""
    traj = trajectory(dx=0.1, dy=0.2, yaw=0.05, vx=3.0)
    cost = TrackingCost(LINE, config(), dtype=torch.float64)
    buffers = (cost._v_ref, cost._offsets, cost._weights, cost._w)
    new = dict(v_ref=3.0, w_p=0.5, w_psi=2.0, w_v=4.0, lateral_factor=10.0, gamma=0.9)
    assert cost.set_live(**new) == config(**new) == cost.config
    assert all(a is b for a, b in zip(buffers, (cost._v_ref, cost._offsets, cost._weights, cost._w)))
    fresh = TrackingCost(LINE, config(**new), dtype=torch.float64)
    zeros = torch.zeros(traj.shape[:-1] + (2,), dtype=torch.float64)
    got = cost(traj, zeros, cost.prepare(state_at(0.0, 0.0)))
    assert_allclose(got.numpy(), fresh(traj, zeros, fresh.prepare(state_at(0.0, 0.0))).numpy(), rtol=1e-12)
    # by hand: the trajectory sits at 0.04 t + 0.1 along the line (2 m/s spacing, dx = 0.1), the reference at
    # v_ref = 3 m/s is at 0.06 t, so e_long = 0.1 - 0.02 t; e_lat = 0.2, dpsi = 0.05, e_speed = 3 - 3 = 0;
    # C = sum_t 0.9^t [0.5 (e_long^2 + 10 * 0.2^2) + 2 * 0.05^2]
    t = np.arange(1, N + 1)
    by_hand = np.sum(0.9**t * (0.5 * ((0.1 - 0.02 * t) ** 2 + 10.0 * 0.04) + 2.0 * 0.0025))
    assert_allclose(got.numpy(), [by_hand], rtol=1e-9)
    with pytest.raises(ValueError, match="horizon cannot change at run time"):
        cost.set_live(horizon=10)
    with pytest.raises(ValueError, match=r"v_ref must be a number in \[0, 20\], got -1.0"):
        cost.set_live(v_ref=-1.0)
    assert cost.config == config(**new)


def test_a_path_with_speeds_sets_the_reference_speed_and_its_advance():
    # a 100 m line whose speed rises linearly from 2 m/s at s = 0 to 12 m/s at s = 100: v(s) = 2 + 0.1 s.
    # From s0 = 0 the reference advances at v(s0) = 2 m/s: s_t = 0.04 t, and step t compares with
    # v(s_t) = 2 + 0.004 t (v_ref = 5 of the config is not used).
    line = ReferencePath.from_points(np.array([[0.0, 0.0], [100.0, 0.0]]), speed=np.array([2.0, 12.0]))
    cost = TrackingCost(line, config(v_ref=5.0), dtype=torch.float64)
    ctx = cost.prepare(state_at(0.0, 0.0))
    t = np.arange(1, N + 1)
    assert_allclose(ctx.points[:, 0].numpy(), 0.04 * t, rtol=1e-12)
    assert_allclose(ctx.speeds.numpy(), 2.0 + 0.004 * t, rtol=1e-12)
    # on the reference points at exactly those speeds: no cost at all
    traj = trajectory()
    traj[0, :, 7] = torch.tensor(2.0 + 0.004 * t)
    assert_allclose(cost(traj, torch.zeros(1, N, 2, dtype=torch.float64), ctx).numpy(), [0.0], atol=1e-12)


def test_the_compiled_scorer_reads_the_live_values_without_recompiling():
    """compile=True: the live values are tensor inputs of the compiled scorer and search, not constants;
    after set_live the compiled cost scores as an eager one built with the new values, and nothing is
    traced again."""
    from torch._dynamo.utils import counters

    traj = trajectory(dx=0.1, dy=0.2, yaw=0.05, vx=3.0, dtype=torch.float32)
    zeros = torch.zeros(traj.shape[:-1] + (2,))
    cost = TrackingCost(LINE, config(), compile=True)
    cost.prepare(state_at(0.0, 0.0, dtype=torch.float32))  # the whole-path search (eager)
    cost(traj, zeros, cost.prepare(state_at(0.0, 0.0, dtype=torch.float32)))
    compiled = counters["stats"]["unique_graphs"]
    for new in (dict(v_ref=3.0, w_p=0.5), dict(lateral_factor=4.0, gamma=0.8, w_v=3.0)):
        cost.set_live(**new)
        fresh = TrackingCost(LINE, cost.config)
        got = cost(traj, zeros, cost.prepare(state_at(0.0, 0.0, dtype=torch.float32)))
        want = fresh(traj, zeros, fresh.prepare(state_at(0.0, 0.0, dtype=torch.float32)))
        assert_allclose(got.numpy(), want.numpy(), rtol=1e-5)
    assert counters["stats"]["unique_graphs"] == compiled
