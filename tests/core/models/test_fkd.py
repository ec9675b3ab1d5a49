"""Tests for optcar_core.models.fkd: config, shapes, frame invariance, FiLM at init, MPPI broadcasting,
normalisation and overfitting a small DBM data set."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core import geometry as g
from optcar_core.config import ConfigError, record_from_mapping, record_to_mapping
from optcar_core.dynamics import dbm
from optcar_core.models import fkd
from optcar_core.models.fkd import ARCHS, FKDConfig, Normalisation, Stats, build_model, parameter_count
from optcar_core.models.loss import fkd_loss

M, N = 20, 10  # small history and horizon keep these tests fast


def small(arch: str, **changes) -> FKDConfig:
    return FKDConfig(arch=arch, history=M, horizon=N, **changes)


def make(config: FKDConfig, seed: int = 0) -> torch.nn.Module:
    """``build_model`` with a fixed initialisation, so float32 round-off is the same on every run."""
    torch.manual_seed(seed)
    return build_model(config)


def random_states(gen: torch.Generator, shape: tuple[int, ...], *, dtype=torch.float32) -> torch.Tensor:
    """13-D states with full 3-D orientations (both quaternion signs) and random body velocities."""
    p = 3.0 * torch.randn(shape + (3,), generator=gen, dtype=torch.float64)
    q = torch.randn(shape + (4,), generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    vel = torch.randn(shape + (6,), generator=gen, dtype=torch.float64)
    return torch.cat([p, q, vel], -1).to(dtype)


def random_inputs(arch: str, batch: int, *, history: int = M, horizon: int = N, seed: int = 0, dtype=torch.float32):
    """``(history_states, history_actions, current_state, future)``; future is states for ikd, else actions."""
    gen = torch.Generator().manual_seed(seed)
    hs = random_states(gen, (batch, history), dtype=dtype)
    ha = torch.randn(batch, history, 2, generator=gen).to(dtype)
    cs = random_states(gen, (batch,), dtype=dtype)
    future = (random_states(gen, (batch, horizon), dtype=dtype) if arch == "ikd"
              else torch.randn(batch, horizon, 2, generator=gen).to(dtype))
    return hs, ha, cs, future


@torch.no_grad()
def randomise(model: torch.nn.Module, seed: int = 0, scale: float = 0.05) -> torch.nn.Module:
    """Perturb every parameter, so FiLM is no longer the identity and the context matters."""
    gen = torch.Generator().manual_seed(seed)
    for p in model.parameters():
        p.add_(scale * torch.randn(p.shape, generator=gen).to(p.dtype))
    return model


def outputs(model, *inputs) -> list[torch.Tensor]:
    out = model(*inputs)
    return [out] if isinstance(out, torch.Tensor) else list(out)


# --- config ---------------------------------------------------------------------------------------


def test_config_defaults_are_the_papers_and_round_trip_through_a_plain_dict():
    config = FKDConfig()
    assert (config.arch, config.d_model, config.history, config.horizon) == ("optcar", 64, 250, 50)
    assert (config.encoder_layers, config.decoder_layers, config.heads, config.ff) == (2, 2, 4, 256)
    assert (config.dropout, config.dt) == (0.0, 0.02)
    other = FKDConfig(arch="anycar", d_model=32, history=7, horizon=3, heads=2, dropout=0.1)
    mapping = record_to_mapping(other)
    assert all(isinstance(v, (str, int, float)) for v in mapping.values())
    assert record_from_mapping(FKDConfig, mapping) == other


@pytest.mark.parametrize("changes, field", [
    (dict(arch="gpt"), "arch"),
    (dict(d_model=0), "d_model"),
    (dict(history=-1), "history"),
    (dict(horizon=2.5), "horizon"),
    (dict(heads=True), "heads"),
    (dict(d_model=64, heads=5), "divisible"),
    (dict(dropout=1.0), "dropout"),
    (dict(dt=0.0), "dt"),
])
def test_config_validation_names_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        FKDConfig(**changes)


def test_config_from_a_bad_mapping_raises_config_error():
    with pytest.raises(ConfigError, match="arch"):
        record_from_mapping(FKDConfig, {"arch": "transformer"})
    with pytest.raises(ConfigError, match="layers"):
        record_from_mapping(FKDConfig, {"layers": 3})


# --- shapes ---------------------------------------------------------------------------------------


def test_full_size_shapes_and_parameter_counts_for_every_arch():
    batch, d = 2, 64
    counts = {}
    for arch in ARCHS:
        model = make(FKDConfig(arch=arch))
        assert model.config.arch == arch
        counts[arch] = parameter_count(model)
        hs, ha, cs, future = random_inputs(arch, batch, history=250, horizon=50)
        with torch.no_grad():
            c = model.encode(hs, ha, cs)
            expected_c = {"optcar": (batch, d), "ikd": (batch, d), "anycar": (batch, 250, d), "nocontext": None}[arch]
            assert (None if c is None else tuple(c.shape)) == expected_c
            out = model(hs, ha, cs, future)
        if arch == "ikd":
            assert out.shape == (batch, 50, 2)
        else:
            assert [tuple(t.shape) for t in out] == [(batch, 50, 3), (batch, 50, 4), (batch, 50, 3), (batch, 50, 4)]
            assert_allclose(out.dq.norm(dim=-1).numpy(), 1.0, atol=1e-6)
            assert_allclose(out.quaternions.norm(dim=-1).numpy(), 1.0, atol=1e-5)
    # Paper: "about 300K parameters" for OptCar; the no-context ablation has no history encoder.
    assert 200_000 < counts["optcar"] < 400_000
    assert counts["nocontext"] < counts["optcar"] / 2
    assert abs(counts["anycar"] - counts["optcar"]) < 0.05 * counts["optcar"]


@pytest.mark.parametrize("arch", ["optcar", "anycar", "nocontext"])
def test_positions_and_quaternions_integrate_the_increments_from_the_origin(arch):
    model = randomise(make(small(arch))).double()
    with torch.no_grad():
        pred = model(*random_inputs(arch, 3, dtype=torch.float64))
    assert_allclose(pred.dq.norm(dim=-1).numpy(), 1.0, atol=1e-12)
    # Eq. euler written out: q_k = q_{k-1} ⊗ dq_k, p_k = p_{k-1} + R(q_{k-1}) dp_k from (0, q_id).
    p, q = torch.zeros(3, 3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(3, 4)
    for k in range(N):
        p = p + (g.quat_to_matrix(q) @ pred.dp[:, k, :, None])[..., 0]
        q = g.quat_mul(q, pred.dq[:, k])
        assert_allclose(pred.positions[:, k].numpy(), p.numpy(), atol=1e-12)
        assert_allclose(pred.quaternions[:, k].numpy(), q.numpy(), atol=1e-12)


@pytest.mark.parametrize("arch", ARCHS)
def test_decoder_masks_and_shorter_history_and_horizon_are_accepted(arch):
    """A forward model's step k sees only future steps <= k (an action moves only later states); IKD's
    command k sees the whole desired future (a command shows only after the plant's delay)."""
    model = randomise(make(small(arch))).double()
    hs, ha, cs, future = random_inputs(arch, 2, dtype=torch.float64)
    with torch.no_grad():
        full = outputs(model, hs, ha, cs, future)
        prefix = outputs(model, hs, ha, cs, future[:, :4])
        changed_tail = future.clone()
        changed_tail[:, 4:] += 1.0
        tail = outputs(model, hs, ha, cs, changed_tail)
        assert outputs(model, hs[:, -5:], ha[:, -5:], cs, future)[0].shape[1] == N
    assert not torch.allclose(full[0][:, 4:], tail[0][:, 4:])
    for a, b, c in zip(full, prefix, tail):
        if arch == "ikd":
            assert prefix[0].shape[1] == 4
            assert not torch.allclose(a[:, :4], c[:, :4])  # the first commands depend on the tail
        else:
            assert_allclose(a[:, :4].numpy(), b.numpy(), atol=1e-12)  # step k sees only steps <= k
            assert_allclose(a[:, :4].numpy(), c[:, :4].numpy(), atol=1e-12)


def test_a_new_ikd_reads_the_history_states_not_its_commands():
    """``for_arch``: a new IKD's context does not depend on the history's commands (it cannot copy the
    last one), a forward model's does; a config without the field (a checkpoint from before) reads them."""
    assert [FKDConfig.for_arch(a).history_actions for a in ARCHS] == [a != "ikd" for a in ARCHS]
    assert FKDConfig.for_arch("ikd", d_model=32, ff=64).d_model == 32
    assert record_from_mapping(FKDConfig, {"arch": "ikd"}).history_actions  # the old IKD's config
    with pytest.raises(ValueError, match="history_actions"):
        FKDConfig(history_actions="no")
    for arch in ("ikd", "optcar"):
        model = randomise(make(FKDConfig.for_arch(arch, history=M, horizon=N))).double()
        assert hasattr(model, "embed_history_action") == (arch != "ikd")
        hs, ha, cs, future = random_inputs(arch, 2, dtype=torch.float64)
        with torch.no_grad():
            a, b = model.encode(hs, ha, cs), model.encode(hs, 0.5 * ha, cs)
            moved = model.encode(hs + 0.1, ha, cs)
        assert torch.equal(a, b) == (arch == "ikd")
        assert not torch.allclose(a, moved)  # the states always count


def test_inputs_are_checked_with_clear_errors():
    model = make(small("optcar"))
    hs, ha, cs, fa = random_inputs("optcar", 2)
    with pytest.raises(ValueError, match="history_states"):
        model.encode(hs[..., :12], ha, cs)
    with pytest.raises(ValueError, match="batch size"):
        model.encode(hs, ha[:1], cs)
    with pytest.raises(ValueError, match="history=20"):
        model.encode(torch.cat([hs, hs], 1), torch.cat([ha, ha], 1), cs)
    c = model.encode(hs, ha, cs)
    with pytest.raises(ValueError, match="horizon=10"):
        model.rollout(cs, torch.cat([fa, fa], 1), c)
    with pytest.raises(ValueError, match="context c"):
        model.rollout(cs, fa, None)
    with pytest.raises(ValueError, match="batch sizes"):
        model.rollout(cs, fa[:1].expand(3, -1, -1), c)
    with pytest.raises(ValueError, match="nocontext"):
        make(small("nocontext")).rollout(cs, fa, c)
    with pytest.raises(ValueError, match="IKD"):
        fkd.FKD(small("ikd"))


# --- frame invariance -----------------------------------------------------------------------------


def move_world(states: torch.Tensor, yaw: float, shift: tuple[float, float, float]) -> torch.Tensor:
    """States seen from a world frame that is rotated by ``yaw`` about z and translated by ``shift``."""
    q_z = g.quat_from_yaw(torch.tensor(yaw, dtype=states.dtype))
    p = g.quat_rotate(q_z, states[..., 0:3]) + torch.tensor(shift, dtype=states.dtype)
    q = g.quat_mul(q_z.expand(states.shape[:-1] + (4,)), states[..., 3:7])
    return torch.cat([p, q, states[..., 7:]], -1)


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_predictions_do_not_change_when_the_world_is_translated_and_rotated_about_z(arch, dtype, tol):
    model = randomise(make(small(arch)), scale=0.02).to(dtype)
    hs, ha, cs, future = random_inputs(arch, 4, seed=1, dtype=dtype)
    yaw, shift = 2.3, (4.0, -3.0, 0.5)
    moved = [move_world(hs, yaw, shift), ha, move_world(cs, yaw, shift),
             move_world(future, yaw, shift) if arch == "ikd" else future]
    with torch.no_grad():
        before = outputs(model, hs, ha, cs, future)
        after = outputs(model, *moved)
    for a, b in zip(before, after):
        assert_allclose(b.numpy(), a.numpy(), rtol=tol, atol=tol)
    if arch != "ikd":
        # World-frame predictions move with the world: p' = R_z p + t, q' = q_z ⊗ q.
        p_world, q_world = fkd.to_world(fkd.Prediction(*before), cs)
        p_moved, q_moved = fkd.to_world(fkd.Prediction(*after), moved[2])
        padding = torch.zeros(p_world.shape[:-1] + (6,), dtype=dtype)
        expected = move_world(torch.cat([p_world, q_world, padding], -1), yaw, shift)
        assert_allclose(p_moved.numpy(), expected[..., :3].numpy(), rtol=tol, atol=10 * tol)
        assert_allclose(q_moved.numpy(), expected[..., 3:7].numpy(), rtol=tol, atol=tol)
    # Gravity is physical: rolling the world by 0.5 rad about x does change the prediction.
    roll = g.quat_from_axis_angle(torch.tensor([1.0, 0.0, 0.0], dtype=dtype), torch.tensor(0.5, dtype=dtype))
    rolled = torch.cat([cs[:, :3], g.quat_mul(roll.expand(4, 4), cs[:, 3:7]), cs[:, 7:]], -1)
    with torch.no_grad():
        tilted = outputs(model, hs, ha, rolled, future)
    assert (tilted[0] - before[0]).abs().max() > 1e-3


# --- FiLM at init and the context bottleneck ------------------------------------------------------


def test_film_decoder_at_init_is_exactly_the_unconditioned_decoder():
    model = make(small("optcar"))
    films = [m for m in model.modules() if isinstance(m, fkd.FiLM)]
    assert len(films) == 2 * model.config.decoder_layers
    hs, ha, cs, fa = random_inputs("optcar", 3)
    with torch.no_grad():
        c = model.encode(hs, ha, cs)
        for film in films:
            gamma, beta = film(c)
            assert torch.equal(gamma, torch.ones_like(gamma)) and torch.equal(beta, torch.zeros_like(beta))
        pred = model.rollout(cs, fa, c)
        # Any other context gives the same rollout...
        assert all(torch.equal(a, b) for a, b in zip(pred, model.rollout(cs, fa, 3.0 * c + 1.0)))
        # ...and so does the no-context decoder holding the same weights (its keys are a subset).
        plain = make(small("nocontext"))
        shared = {k: v for k, v in model.state_dict().items() if k in plain.state_dict()}
        plain.load_state_dict(shared, strict=True)
        assert all(torch.equal(a, b) for a, b in zip(pred, plain.rollout(cs, fa, None)))
        # Once FiLM has learned something, the context (and so the history) matters.
        randomise(model)
        c = model.encode(hs, ha, cs)
        other = model.encode(hs.flip(0), ha.flip(0), cs)
        assert (model.rollout(cs, fa, c).dp - model.rollout(cs, fa, other).dp).abs().max() > 1e-4


def test_stacked_film_parameters_are_each_blocks_own():
    """film_parameters computes every block's gamma/beta in one product over the stacked FiLM weights:
    the same numbers as each block's FiLM layers, and the same block outputs (float64: to round-off)."""
    model = randomise(make(small("optcar"))).double()
    hs, ha, cs, _ = random_inputs("optcar", 3, dtype=torch.float64)
    h = torch.randn(3, 7, model.config.d_model, dtype=torch.float64)
    with torch.no_grad():
        c = model.encode(hs, ha, cs)
        films = model.film_parameters(c)
        assert len(films) == model.config.decoder_layers
        for block, film in zip(model.decoder, films):
            own = (*block.film1(c), *block.film2(c))
            for a, b in zip(film, own):
                assert a.shape == b.shape == (3, 1, model.config.d_model)
                assert_allclose(a.numpy(), b.numpy(), rtol=0, atol=1e-12)
            assert_allclose(block(h, c, film).numpy(), block(h, c).numpy(), rtol=0, atol=1e-12)


# --- MPPI: one context, K rollouts ----------------------------------------------------------------


@pytest.mark.parametrize("arch", ["optcar", "anycar", "ikd"])
def test_rollout_broadcasts_one_context_over_k_samples(arch):
    k = 600
    # float64, so that the two ways of batching agree to round-off rather than to float32 noise.
    model = randomise(make(small(arch))).double()
    hs, ha, cs, _ = random_inputs(arch, 1, seed=2, dtype=torch.float64)
    future = random_inputs(arch, k, seed=3, dtype=torch.float64)[3]
    calls = {"encoder": 0, "film_batches": set()}
    hooks = [model.encoder[0].register_forward_hook(lambda *_: calls.__setitem__("encoder", calls["encoder"] + 1))]
    film_parameters = model.film_parameters

    def counted(c):
        calls["film_batches"].add(c.shape[0])
        return film_parameters(c)
    model.film_parameters = counted
    with torch.no_grad():
        c = model.encode(hs, ha, cs)
        assert calls["encoder"] == 1
        broadcast = model.rollout(cs, future, c)
        assert calls["encoder"] == 1  # rollout never re-encodes the history
        if arch != "anycar":
            assert calls["film_batches"] == {1}  # gamma/beta computed once, shape (1, 1, d)
        repeated = model.rollout(cs.repeat(k, 1), future, c.repeat((k,) + (1,) * (c.ndim - 1)))
    for h in hooks:
        h.remove()
    for a, b in zip(*(([x] if isinstance(x, torch.Tensor) else x) for x in (broadcast, repeated))):
        assert a.shape[0] == k
        assert_allclose(a.numpy(), b.numpy(), rtol=0, atol=1e-10)


# --- normalisation --------------------------------------------------------------------------------


def test_normalisation_defaults_to_identity_and_is_applied_and_kept_in_the_state_dict():
    model = make(small("optcar"))
    for name, (mean, std) in model.normalisation()._asdict().items():
        assert torch.equal(mean, torch.zeros(fkd.STREAMS[name])) and torch.equal(std, torch.ones(fkd.STREAMS[name]))
    model = randomise(model).double()
    hs, ha, cs, fa = random_inputs("optcar", 2, dtype=torch.float64)
    with torch.no_grad():
        base = model(hs, ha, cs, fa)
        stats = Normalisation.identity()._asdict()
        # Actions fed as (a - m) / s: the model with these stats on a*s + m sees what it saw before.
        m, s = torch.tensor([1.5, -0.1], dtype=torch.float64), torch.tensor([2.0, 0.3], dtype=torch.float64)
        stats["future_action"] = Stats(m, s)
        # Increments come out as mean + std * head: a mean of 0.1 m in x shifts every dp_x by 0.1 m.
        stats["increment"] = Stats(torch.tensor([0.1, 0, 0, 0, 0, 0, 0.0]), torch.ones(7))
        model.set_normalisation(Normalisation(**stats))
        moved = model(hs, ha, cs, fa * s + m)
    assert_allclose(moved.dp.numpy(), (base.dp + torch.tensor([0.1, 0.0, 0.0])).numpy(), atol=1e-12)
    assert_allclose(moved.dq.numpy(), base.dq.numpy(), atol=1e-12)
    assert torch.equal(model.state_dict()["norm_future_action_mean"], m)
    assert torch.equal(model.state_dict()["norm_increment_std"], torch.ones(7, dtype=torch.float64))
    bad = Normalisation.identity()._replace(current_state=Stats(torch.zeros(8), torch.ones(8)))
    with pytest.raises(ValueError, match="current_state.mean"):
        model.set_normalisation(bad)


def test_compute_normalisation_matches_the_feature_statistics():
    hs, ha, cs, fa = random_inputs("optcar", 8)
    dp = 0.1 * torch.randn(8, N, 3)
    dq = g.quat_from_rotvec(0.05 * torch.randn(8, N, 3))
    dq[0, 0] = -dq[0, 0]  # the sign of a target increment does not matter
    stats = fkd.compute_normalisation(hs, ha, cs, fa, dp, dq)
    features = fkd.pose_features(hs, cs).reshape(-1, 15).double()
    assert_allclose(stats.history_state.mean.numpy(), features.mean(0).numpy(), atol=1e-6)
    assert_allclose(stats.history_action.std.numpy(), ha.reshape(-1, 2).double().std(0, correction=0).numpy(),
                    rtol=1e-5)
    # Increments in the head's space [dp, dq_xyz, dq_w - 1] with dq_w >= 0.
    target = fkd.increment_targets(dp, dq)
    assert (target[..., 6] <= 0).all() and (target[..., 6] > -0.01).all()
    assert_allclose(stats.increment.mean.numpy(), target.reshape(-1, 7).double().mean(0).numpy(), atol=1e-7)
    # A constant feature (gravity on flat ground) gets the floor, not a zero std.
    flat = torch.zeros(8, 13)
    flat[:, 6] = 1.0
    assert_allclose(fkd.compute_normalisation(hs, ha, flat, fa).current_state.std[6:].numpy(), 1e-2)
    assert_allclose(stats.future_state.std.numpy(), 1.0)  # not given: identity
    with pytest.raises(ValueError, match="true_dp and true_dq"):
        fkd.compute_normalisation(hs, ha, cs, fa, dp)


# --- learning -------------------------------------------------------------------------------------


def dbm_windows(count: int, history: int, horizon: int, seed: int = 0):
    """Windows cut from DBM rollouts under random-walk commands, at random world poses."""
    gen = torch.Generator().manual_seed(seed)

    def uniform(*shape):
        return torch.rand(*shape, generator=gen, dtype=torch.float64)

    def normal(*shape):
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    steps = history + horizon
    speed = 1.0 + 3.0 * uniform(count)
    zero = torch.zeros(count, dtype=torch.float64)
    x0 = torch.stack([5 * normal(count), 5 * normal(count), math.pi * (2 * uniform(count) - 1), speed,
                      zero, zero, speed], -1)
    v_cmd = (speed[:, None] + torch.cumsum(0.15 * normal(count, steps), -1)).clamp(0.5, 6.0)
    steer = torch.cumsum(0.04 * normal(count, steps), -1).clamp(-0.41, 0.41)
    actions = torch.stack([v_cmd, steer], -1)
    trajectory = dbm.to_state13(torch.cat([x0[:, None], dbm.rollout(x0, actions, dbm.load_params("target"), 0.02)], 1))
    dp, dq = g.state_increments(trajectory[:, history:])
    windows = (trajectory[:, :history], actions[:, :history], trajectory[:, history], actions[:, history:], dp, dq)
    return tuple(t.float() for t in windows)


@pytest.mark.slow
def test_optcar_overfits_a_small_dbm_data_set():
    hs, ha, cs, fa, dp, dq = dbm_windows(32, M, N)
    model = make(small("optcar"))
    model.set_normalisation(fkd.compute_normalisation(hs, ha, cs, fa, dp, dq))
    steps = 150
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    # Cosine decay: the geodesic term behaves like an L1 loss, which a constant step size keeps noisy.
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.5 * (1.0 + math.cos(math.pi * i / steps)))
    losses = []
    for _ in range(steps):
        pred = model(hs, ha, cs, fa)
        loss = fkd_loss(pred.dp, pred.dq, dp, dq).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("arch", ARCHS)
def test_forward_makes_no_host_sync_on_cuda(arch):
    model = make(small(arch)).cuda()
    inputs = [t.cuda() for t in random_inputs(arch, 2)]
    outputs(model, *inputs)  # warm-up (lazy init may sync)
    torch.cuda.set_sync_debug_mode("error")
    try:
        outputs(model, *inputs)
    finally:
        torch.cuda.set_sync_debug_mode("default")


def test_model_runs_in_float64():
    model = randomise(make(small("optcar"))).double()
    pred = model(*random_inputs("optcar", 2, dtype=torch.float64))
    assert pred.positions.dtype == torch.float64
    assert dataclasses.asdict(model.config)["arch"] == "optcar"
