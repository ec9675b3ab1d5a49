import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core.control.rollout_models import (
    DBMContext,
    DBMDynamics,
    Dynamics,
    FKDContext,
    FKDDynamics,
    History,
    IKDCommand,
)
from optcar_core.dynamics import dbm
from optcar_core.geometry import quat_conj, quat_from_yaw, quat_mul, quat_rotate, quat_to_rotvec
from optcar_core.models.fkd import FKDConfig, Normalisation, Stats, build_model
from optcar_core.state import POS, QUAT, from_planar

PARAMS = dbm.load_params()  # T_w = 0.25 s, wheel speed limits [-2, 8] m/s
DT = 0.02


def planar_state(px=1.0, py=-2.0, yaw=0.7, v_long=3.0, v_lat=0.2, r=0.5, dtype=torch.float64):
    t = lambda v: torch.tensor(v, dtype=dtype)  # noqa: E731
    return from_planar(t(px), t(py), t(yaw), t(v_long), t(v_lat), t(r))


def random_history(m, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    yaw = torch.cumsum(0.01 * torch.randn(m, generator=g, dtype=dtype), 0)
    xy = torch.cumsum(0.05 * torch.randn(m, 2, generator=g, dtype=dtype), 0)
    vel = 2.0 + 0.3 * torch.randn(m, 3, generator=g, dtype=dtype)
    states = from_planar(xy[:, 0], xy[:, 1], yaw, vel[:, 0], vel[:, 1] - 2.0, vel[:, 2] - 2.0)
    actions = torch.stack([3.0 + torch.randn(m, generator=g, dtype=dtype),
                           0.2 * torch.randn(m, generator=g, dtype=dtype)], -1)
    return History(states, actions)


def random_actions(k, n, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.stack([-2.0 + 10.0 * torch.rand(k, n, generator=g, dtype=dtype),
                        0.5 * (2.0 * torch.rand(k, n, generator=g, dtype=dtype) - 1.0)], -1)


# --- DBM -----------------------------------------------------------------------------------------


def test_dbm_rollout_equals_a_direct_dbm_rollout_per_sample():
    dyn = DBMDynamics(PARAMS, dtype=torch.float64)
    assert isinstance(dyn, Dynamics)
    history, state, actions = random_history(20), planar_state(), random_actions(6, 12)
    ctx = dyn.prepare(history)
    assert isinstance(ctx, DBMContext) and ctx.v_w.shape == ()
    traj = dyn.rollout(state, actions, ctx)
    assert traj.shape == (6, 12, 13) and traj.dtype == torch.float64
    x0 = dbm.from_state13(state, ctx.v_w)
    for k in range(6):
        x, expected = x0, []
        for j in range(12):  # action j takes state j to state j + 1
            x = dbm.step(x, actions[k, j], PARAMS, DT)
            expected.append(dbm.to_state13(x))
        assert_allclose(traj[k].numpy(), torch.stack(expected).numpy(), atol=1e-6, rtol=0)
    # The last action only changes the last state.
    changed = actions.clone()
    changed[:, -1] += torch.tensor([1.0, 0.1], dtype=torch.float64)
    other = dyn.rollout(state, changed, ctx)
    assert_allclose(other[:, :-1].numpy(), traj[:, :-1].numpy(), atol=0)
    assert np.all(np.abs(other[:, -1].numpy() - traj[:, -1].numpy()).max(-1) > 1e-6)


def test_wheel_speed_estimate_for_a_constant_command():
    dyn = DBMDynamics(PARAMS, dtype=torch.float64)
    n, v0, d = 30, 1.0, 5.0
    states = planar_state(v_long=v0).expand(n, 13).clone()
    states[1:, 7] = 4.0  # only the first state's v_long seeds the estimate
    history = History(states, torch.tensor([[d, 0.1]], dtype=torch.float64).expand(n, 2))
    # v_w = d + (v0 - d) (1 - dt/T_w)^n = 5 - 4 * 0.92^30 = 5 - 4 * 0.081966 = 4.672136
    assert_allclose(dyn.prepare(history).v_w.numpy(), d + (v0 - d) * (1.0 - DT / 0.25) ** n, rtol=1e-12)
    assert_allclose(dyn.prepare(history).v_w.numpy(), 4.672136, atol=1e-6)
    # Commands are clipped to the wheel-speed limits first: 12 m/s acts as 8.
    fast = History(states, torch.tensor([[12.0, 0.0]], dtype=torch.float64).expand(n, 2))
    assert_allclose(dyn.prepare(fast).v_w.numpy(), 8.0 + (v0 - 8.0) * 0.92**n, rtol=1e-12)


def test_wheel_speed_estimate_equals_the_euler_loop_for_varying_commands():
    dyn = DBMDynamics(PARAMS, dtype=torch.float64)
    history = random_history(50, seed=3)
    v_w = float(history.states[0, 7])
    for d in history.actions[:, 0].tolist():
        v_w += (DT / 0.25) * (min(max(d, -2.0), 8.0) - v_w)
    assert_allclose(dyn.prepare(history).v_w.numpy(), v_w, rtol=1e-12)


def test_dbm_empty_history_starts_the_wheels_at_v_long():
    dyn = DBMDynamics(PARAMS, dtype=torch.float64)
    empty = History(torch.zeros(0, 13, dtype=torch.float64), torch.zeros(0, 2, dtype=torch.float64))
    ctx = dyn.prepare(empty)
    assert ctx.v_w is None and dyn.prepare(None).v_w is None
    state, actions = planar_state(), random_actions(2, 3)
    expected = dbm.to_state13(dbm.rollout(dbm.from_state13(state).expand(2, 7), actions, PARAMS, DT))
    assert_allclose(dyn.rollout(state, actions, ctx).numpy(), expected.numpy(), atol=1e-12)


def test_dbm_float32_and_bad_shapes():
    dyn = DBMDynamics(PARAMS, dtype=torch.float32)
    ctx = dyn.prepare(random_history(10))  # float64 history is converted
    traj = dyn.rollout(planar_state(), random_actions(4, 5), ctx)
    assert traj.dtype == torch.float32 and traj.shape == (4, 5, 13)
    with pytest.raises(ValueError, match=r"actions must have shape \(K, N, 2\)"):
        dyn.rollout(planar_state(), torch.zeros(5, 2), ctx)
    with pytest.raises(ValueError, match="same length M"):
        dyn.prepare(History(torch.zeros(3, 13), torch.zeros(2, 2)))
    with pytest.raises(ValueError, match=r"history.states must have shape \(M, 13\)"):
        dyn.prepare(History(torch.zeros(3, 12), torch.zeros(3, 2)))


# --- FKD -----------------------------------------------------------------------------------------

SMALL = dict(history=8, horizon=6, d_model=16, heads=2, ff=32, encoder_layers=1, decoder_layers=1)


def moving_model(arch="optcar", seed=0):
    """A random small model whose predictions move: about 2.5 m/s forward, 1 rad/s of yaw rate."""
    torch.manual_seed(seed)
    model = build_model(FKDConfig(arch=arch, **SMALL))
    stats = Normalisation.identity()._asdict()
    stats["increment"] = Stats(torch.tensor([0.05, 0.0, 0.0, 0.0, 0.0, 0.01, 0.0]),
                               torch.tensor([0.02, 0.02, 0.005, 0.005, 0.005, 0.005, 0.005]))
    model.set_normalisation(Normalisation(**stats))
    with torch.no_grad():
        model.head.weight.mul_(20.0)  # the GPT init is tiny; make the outputs depend on the inputs
    return model


def test_fkd_rollout_shapes_unit_quaternions_and_dtype():
    dyn = FKDDynamics(moving_model(), dtype=torch.float32)
    assert isinstance(dyn, Dynamics)
    state = planar_state()
    ctx = dyn.prepare(random_history(8), state)
    assert isinstance(ctx, FKDContext) and ctx.c.shape == (1, 16)
    traj = dyn.rollout(state, random_actions(5, 6), ctx)
    assert traj.shape == (5, 6, 13) and traj.dtype == torch.float32 and torch.isfinite(traj).all()
    assert_allclose(traj[..., QUAT].norm(dim=-1).numpy(), 1.0, atol=1e-6)
    # The trajectory actually moves, by centimetres per step (the increments' mean is 0.05 m).
    steps = (traj[:, 1:, POS] - traj[:, :-1, POS]).norm(dim=-1)
    assert torch.all((steps > 1e-3) & (steps < 0.2)) and 0.02 < float(steps.mean()) < 0.08


def test_fkd_batched_rollout_equals_per_sample_rollouts():
    dyn = FKDDynamics(moving_model(), dtype=torch.float64)
    state, actions = planar_state(), random_actions(64, 6)
    ctx = dyn.prepare(random_history(8), state)
    batched = dyn.rollout(state, actions, ctx)
    single = torch.cat([dyn.rollout(state, actions[k:k + 1], ctx) for k in range(64)])
    assert_allclose(batched.numpy(), single.numpy(), atol=1e-10, rtol=0)
    assert batched[:, -1, POS].std(0).max() > 1e-3  # different actions, different predictions


def test_fkd_velocities_are_body_frame_finite_differences_of_the_predicted_poses():
    dyn = FKDDynamics(moving_model(), dtype=torch.float64)
    state = planar_state()
    traj = dyn.rollout(state, random_actions(3, 6), dyn.prepare(random_history(8), state))
    p = torch.cat([state[POS].expand(3, 1, 3), traj[..., POS]], 1)
    q = torch.cat([state[QUAT].expand(3, 1, 4), traj[..., QUAT]], 1)
    # v_k = R(q_k)^T (p_k - p_{k-1}) / dt;  omega_k = rotvec(q_{k-1}^-1 q_k) / dt
    v = quat_rotate(quat_conj(q[:, 1:]), p[:, 1:] - p[:, :-1]) / DT
    w = quat_to_rotvec(quat_mul(quat_conj(q[:, :-1]), q[:, 1:])) / DT
    assert_allclose(traj[..., 7:10].numpy(), v.numpy(), atol=1e-9)
    assert_allclose(traj[..., 10:13].numpy(), w.numpy(), atol=1e-9)
    assert float(traj[..., 7].mean()) > 1.0  # forward motion shows up as vx


@pytest.mark.parametrize("arch", ["optcar", "anycar", "nocontext"])
def test_fkd_prediction_moves_with_the_world_frame(arch):
    dyn = FKDDynamics(moving_model(arch), dtype=torch.float64)
    history, state, actions = random_history(8), planar_state(), random_actions(4, 6)
    base = dyn.rollout(state, actions, dyn.prepare(history, state))

    # Translate the whole history and current state.
    shift = torch.tensor([3.0, -2.0, 0.5], dtype=torch.float64)
    moved = lambda s: torch.cat([s[..., :3] + shift, s[..., 3:]], -1)  # noqa: E731
    out = dyn.rollout(moved(state), actions, dyn.prepare(History(moved(history.states), history.actions),
                                                         moved(state)))
    assert_allclose(out[..., POS].numpy(), (base[..., POS] + shift).numpy(), atol=1e-9)
    assert_allclose(out[..., 3:].numpy(), base[..., 3:].numpy(), atol=1e-9)

    # Rotate the world about +z: positions and orientations rotate, body velocities do not change.
    rot = quat_from_yaw(torch.tensor(1.1, dtype=torch.float64))
    turned = lambda s: torch.cat([quat_rotate(rot, s[..., :3]), quat_mul(rot, s[..., 3:7]), s[..., 7:]], -1)  # noqa: E731
    out = dyn.rollout(turned(state), actions, dyn.prepare(History(turned(history.states), history.actions),
                                                          turned(state)))
    assert_allclose(out[..., POS].numpy(), quat_rotate(rot, base[..., POS]).numpy(), atol=1e-9)
    assert_allclose(np.abs((out[..., QUAT] * quat_mul(rot, base[..., QUAT])).sum(-1).numpy()), 1.0, atol=1e-9)
    assert_allclose(out[..., 7:].numpy(), base[..., 7:].numpy(), atol=1e-8)


def test_fkd_encodes_once_per_step():
    model = moving_model()
    calls = []
    encode = model.encode
    model.encode = lambda *args: calls.append(args) or encode(*args)
    dyn = FKDDynamics(model, dtype=torch.float64)
    history, state, actions = random_history(8), planar_state(), random_actions(4, 6)

    ctx = dyn.prepare(history, state)
    first = [dyn.rollout(state, actions, ctx) for _ in range(3)]
    assert len(calls) == 1
    assert calls[0][0].shape == (1, 8, 13) and calls[0][2].shape == (1, 13)  # batch 1, not K

    lazy = dyn.prepare(history)  # current state not known yet: encoded by the first rollout
    assert len(calls) == 1 and lazy.c is None
    second = [dyn.rollout(state, actions, lazy) for _ in range(3)]
    assert len(calls) == 2
    assert_allclose(second[0].numpy(), first[0].numpy(), atol=0)

    # A different current state needs a different context (the history is expressed relative to it).
    other = planar_state(px=1.5)
    dyn.rollout(other, actions, lazy)
    assert len(calls) == 3


def test_fkd_history_longer_than_the_model_keeps_its_last_steps():
    dyn = FKDDynamics(moving_model(), dtype=torch.float64)
    long, state, actions = random_history(20), planar_state(), random_actions(2, 6)
    tail = History(long.states[-8:], long.actions[-8:])
    assert_allclose(dyn.rollout(state, actions, dyn.prepare(long, state)).numpy(),
                    dyn.rollout(state, actions, dyn.prepare(tail, state)).numpy(), atol=0)
    # Fewer steps than the model's history are fine (positions align with the latest step).
    assert dyn.rollout(state, actions, dyn.prepare(History(long.states[-3:], long.actions[-3:]), state)).shape \
        == (2, 6, 13)


def test_fkd_rejects_ikd_models_empty_histories_and_long_horizons():
    with pytest.raises(ValueError, match="needs an FKD model"):
        FKDDynamics(build_model(FKDConfig(arch="ikd", **SMALL)))
    dyn = FKDDynamics(moving_model(), dtype=torch.float64)
    with pytest.raises(ValueError, match="at least one history step"):
        dyn.prepare(History(torch.zeros(0, 13), torch.zeros(0, 2)))
    with pytest.raises(ValueError, match="at least one history step"):
        dyn.prepare(None)
    blind = FKDDynamics(moving_model("nocontext"), dtype=torch.float64)
    assert blind.rollout(planar_state(), random_actions(2, 6), blind.prepare(None)).shape == (2, 6, 13)
    ctx = dyn.prepare(random_history(8), planar_state())
    with pytest.raises(ValueError, match="horizon=6"):
        dyn.rollout(planar_state(), random_actions(2, 7), ctx)


# --- IKD -----------------------------------------------------------------------------------------


def test_ikd_command_inverts_planned_states_into_actions():
    torch.manual_seed(0)
    model = build_model(FKDConfig(arch="ikd", **SMALL))
    command = IKDCommand(model, dtype=torch.float64)
    history, state = random_history(12), planar_state()
    planned = DBMDynamics(PARAMS, dtype=torch.float64).rollout(
        state, random_actions(1, 6), DBMContext(None))[0]  # a DBM plan, states t+1..t+6
    actions = command(history, state, planned)
    assert actions.shape == (6, 2) and actions.dtype == torch.float64 and torch.isfinite(actions).all()
    # The same as the model's own forward pass on the last `history` steps, batch 1.
    expected = model(history.states[None, -8:], history.actions[None, -8:], state[None], planned[None])[0]
    assert_allclose(actions.numpy(), expected.detach().numpy(), atol=1e-12)
    with pytest.raises(ValueError, match=r"planned_states must have shape \(N, 13\)"):
        command(history, state, planned[None])
    with pytest.raises(ValueError, match="needs an IKD model"):
        IKDCommand(moving_model())


@pytest.mark.slow
def test_compiled_fkd_rollout_matches_eager_and_is_ready_at_construction():
    import torch

    from optcar_core.control.rollout_models import FKDDynamics, History
    from optcar_core.models.fkd import FKDConfig, build_model

    torch.manual_seed(0)
    model = build_model(FKDConfig(history=8, horizon=6, d_model=16, ff=32, heads=2))
    eager = FKDDynamics(model, sample_chunk=0)
    compiled = FKDDynamics(model, compile_for=(4, 6), sample_chunk=3)  # the chunks of 3 and 1 inside one graph
    state = torch.zeros(13)
    state[6], state[7] = 1.0, 2.0
    history = History(state.expand(8, -1).clone(), torch.rand(8, 2))
    actions = torch.rand(4, 6, 2)
    a = eager.rollout(state, actions, eager.prepare(history, state))
    b = compiled.rollout(state, actions, compiled.prepare(history, state))
    torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


def test_compiled_rollouts_are_warmed_up_at_construction(monkeypatch):
    """compile_for=(K, N) compiles and runs the DBM rollout for K samples and for the 1-sample plan
    rollout in the constructor; later rollouts go through the compiled function and match eager."""
    import optcar_core.control.rollout_models as module

    shapes = []

    def fake_compile(fn, **kwargs):
        def wrapped(x0, actions, pending=None):
            shapes.append(tuple(actions.shape))
            return fn(x0, actions, pending)
        return wrapped

    monkeypatch.setattr(module.torch, "compile", fake_compile)
    compiled = DBMDynamics(PARAMS, dtype=torch.float64, compile_for=(5, 7))
    assert shapes == [(5, 7, 2), (1, 7, 2)]
    eager = DBMDynamics(PARAMS, dtype=torch.float64)
    state, actions = planar_state(), random_actions(5, 7)
    ctx = eager.prepare(random_history(10), state)
    assert_allclose(compiled.rollout(state, actions, ctx).numpy(), eager.rollout(state, actions, ctx).numpy(), atol=0)
    assert shapes[-1] == (5, 7, 2)


@pytest.mark.parametrize("arch", ["optcar", "anycar", "nocontext"])
def test_fkd_rollout_in_sample_chunks_is_the_whole_rollout(arch):
    """The samples never meet inside the network, so chunks of 3, 3 and 1 of K = 7 give the same
    predictions as one pass."""
    model = moving_model(arch)
    whole = FKDDynamics(model, dtype=torch.float64, sample_chunk=0)
    chunked = FKDDynamics(model, dtype=torch.float64, sample_chunk=3)
    state, actions = planar_state(), random_actions(7, 6)
    history = random_history(10)
    expected = whole.rollout(state, actions, whole.prepare(history, state))
    got = chunked.rollout(state, actions, chunked.prepare(history, state))
    assert_allclose(got.numpy(), expected.numpy(), rtol=1e-12, atol=1e-12)


def test_fkd_sample_chunk_defaults_to_the_cpu_chunk_and_rejects_negatives():
    from optcar_core.control.rollout_models import CPU_SAMPLE_CHUNK

    assert FKDDynamics(moving_model(), device="cpu").sample_chunk == CPU_SAMPLE_CHUNK
    with pytest.raises(ValueError, match="sample_chunk must be >= 0"):
        FKDDynamics(moving_model(), sample_chunk=-1)


@pytest.mark.parametrize("arch", ["optcar", "anycar"])
def test_math_attention_predicts_what_the_default_kernel_predicts(arch):
    """The kernel is an implementation choice: the same softmax attention, so float64 predictions agree
    to rounding, encoder (bidirectional) and decoder (causal) alike."""
    model = moving_model(arch)
    default = FKDDynamics(model, dtype=torch.float64)
    math = FKDDynamics(model, dtype=torch.float64, attention="math")
    state, actions, history = planar_state(), random_actions(7, 6), random_history(10)
    expected = default.rollout(state, actions, default.prepare(history, state))
    got = math.rollout(state, actions, math.prepare(history, state))
    assert_allclose(got.numpy(), expected.numpy(), rtol=1e-10, atol=1e-10)


def ops_of(fn) -> set[str]:
    with torch.profiler.profile() as prof:
        fn()
    return {e.name for e in prof.events()}


@pytest.mark.slow
def test_math_attention_reaches_the_compiled_graph():
    """By default the network runs torch's fused CPU flash kernel; compiled with attention="math" it holds
    batched matmuls instead (the choice is traced into the graph, not only applied to eager calls)."""
    flash = "aten::_scaled_dot_product_flash_attention_for_cpu"
    state, actions, history = (planar_state(dtype=torch.float32), random_actions(4, 6, dtype=torch.float32),
                               random_history(8, dtype=torch.float32))
    default = FKDDynamics(moving_model())
    ctx = default.prepare(history, state)
    assert flash in ops_of(lambda: default.rollout(state, actions, ctx))
    math = FKDDynamics(moving_model(), compile_for=(4, 6), sample_chunk=0, attention="math")
    ctx = math.prepare(history, state)
    ops = ops_of(lambda: math.rollout(state, actions, ctx))
    assert any("CompiledFxGraph" in op for op in ops), sorted(ops)
    assert flash not in ops and "aten::bmm" in ops, sorted(ops)


def test_fkd_attention_names_the_kernels_and_refuses_cuda_only_ones_on_the_cpu():
    with pytest.raises(ValueError, match="attention must be one of .*'math'.*got 'fast'"):
        FKDDynamics(moving_model(), attention="fast")
    with pytest.raises(ValueError, match="'cudnn' needs CUDA"):
        FKDDynamics(moving_model(), device="cpu", attention="cudnn")


def test_fkd_autocast_takes_a_half_precision_dtype():
    with pytest.raises(ValueError, match="autocast must be"):
        FKDDynamics(moving_model(), autocast=torch.float64)


def test_fkd_bf16_on_a_cpu_without_bf16_units_warns():
    """Emulated bf16 is several times slower than float32 (docs/benchmarks.md): the user is told."""
    import warnings

    from optcar_core.control.rollout_models import cpu_has_bf16

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        FKDDynamics(moving_model(), device="cpu", autocast=torch.bfloat16)
    slow = [w for w in caught if issubclass(w.category, RuntimeWarning) and "no bf16 units" in str(w.message)]
    assert len(slow) == (0 if cpu_has_bf16() else 1)


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))]


@pytest.mark.parametrize("device", DEVICES)
def test_fkd_bf16_rollout_stays_close_to_fp32(device):
    """bf16 autocast changes the network's arithmetic only: poses integrate in fp32 and stay within a
    few centimetres of the fp32 rollout over the horizon (bf16 keeps 8 significand bits, ~0.4 % per op)."""
    model = moving_model()
    fp32 = FKDDynamics(model, device=device, dtype=torch.float32)
    bf16 = FKDDynamics(model, device=device, dtype=torch.float32, autocast=torch.bfloat16)
    history, state = random_history(8, dtype=torch.float32), planar_state(dtype=torch.float32).to(device)
    actions = random_actions(16, SMALL["horizon"], dtype=torch.float32).to(device)
    a = fp32.rollout(state, actions, fp32.prepare(history, state))
    b = bf16.rollout(state, actions, bf16.prepare(history, state))
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    travelled = (a[:, -1, :2] - state[:2]).norm(dim=-1).max()
    assert (b[..., :2] - a[..., :2]).norm(dim=-1).max() <= 0.05 * travelled + 1e-3


def test_input_delay_applies_the_pending_history_actions_first():
    """delay_steps = 2: the rollout of u_0..u_{N-1} equals the undelayed rollout of
    [a_{t-2}, a_{t-1}, u_0, ..., u_{N-3}] (the module docstring's sequence)."""
    history, state = random_history(10), planar_state()
    actions = random_actions(3, 6)
    delayed = DBMDynamics(PARAMS, dtype=torch.float64, delay_steps=2)
    plain = DBMDynamics(PARAMS, dtype=torch.float64)
    ctx = delayed.prepare(history, state)
    assert_allclose(ctx.pending.numpy(), history.actions[-2:].numpy())
    shifted = torch.cat([history.actions[-2:].expand(3, -1, -1), actions[:, :4]], 1)
    assert_allclose(delayed.rollout(state, actions, ctx).numpy(),
                    plain.rollout(state, shifted, plain.prepare(history, state)).numpy(), atol=0)
    short = delayed.pending_actions(History(history.states[:1], history.actions[:1]))
    assert_allclose(short.numpy(), history.actions[:1].expand(2, -1).numpy())  # padded with the oldest
    assert_allclose(delayed.pending_actions(None).numpy(), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="delay_steps"):
        DBMDynamics(PARAMS, delay_steps=-1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_dbm_compiled_per_step_on_cuda_matches_the_eager_rollout():
    """On CUDA ``compile_for`` compiles one RK4 step (looped N times), not the unrolled rollout:
    the states agree with the eager rollout to float32 rounding."""
    eager = DBMDynamics(PARAMS, device="cuda", dtype=torch.float32, kernel=False)
    compiled = DBMDynamics(PARAMS, device="cuda", dtype=torch.float32, compile_for=(8, 6), kernel=False)
    assert compiled._step is not None
    state = planar_state(dtype=torch.float32).cuda()
    actions = random_actions(8, 6, dtype=torch.float32).cuda()
    a = eager.rollout(state, actions, eager.prepare(None, state))
    b = compiled.rollout(state, actions, compiled.prepare(None, state))
    assert_allclose(b.cpu().numpy(), a.cpu().numpy(), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("freeze", [True, False])
def test_freezing_holds_the_weights_of_graphs_compiled_inside_it(freeze):
    """``FKDDynamics`` compiles under ``_freezing`` on CUDA (weights folded into the graph, so that their
    bf16 casts vanish from the step). The flag must reach dynamo's tracing, not only inductor:
    a frozen graph keeps computing with the weights it was compiled with, an unfrozen one sees changes."""
    from optcar_core.control.rollout_models import _freezing

    torch._dynamo.reset()
    net = torch.nn.Linear(4, 3)
    forward = torch.compile(lambda x: net(x), dynamic=False)
    x = torch.ones(2, 4)
    with torch.no_grad():
        with _freezing(freeze):
            before = forward(x).clone()
        net.weight.add_(1.0)
        after = forward(x)
    assert torch.equal(before, after) is freeze
