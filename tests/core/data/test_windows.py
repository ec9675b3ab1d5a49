"""Tests for optcar_core.data.windows: window indexing, contents, targets, splits and sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose, assert_array_equal

from optcar_core import geometry as g, state as S
from optcar_core.data import CorpusWriter, Window, WindowIndex, WindowSampler, make_windows, open_corpus


def driving(rng: np.random.Generator, n: int, steps: int, dt: float = 0.02) -> np.ndarray:
    """Planar drives at 1-6 m/s with random turning, yaw wrapped to (-pi, pi] (so the stored
    quaternion flips sign at each wrap), starting anywhere within 50 m of the origin. The first
    drive turns left at 1.5 rad/s from a yaw of pi - 0.1, so it wraps within 0.07 s."""
    yaw_rate = np.cumsum(rng.normal(scale=0.3, size=(n, steps)), 1).clip(-2.0, 2.0)
    yaw_rate[0] = 1.5
    yaw0 = rng.uniform(-np.pi, np.pi, size=(n, 1))
    yaw0[0] = np.pi - 0.1
    yaw = yaw0 + np.cumsum(yaw_rate * dt, 1)
    speed = rng.uniform(1.0, 6.0, size=(n, 1)) + 0.0 * yaw
    px = rng.uniform(-50, 50, size=(n, 1)) + np.cumsum(speed * np.cos(yaw) * dt, 1)
    py = rng.uniform(-50, 50, size=(n, 1)) + np.cumsum(speed * np.sin(yaw) * dt, 1)
    wrapped = np.angle(np.exp(1j * yaw))
    return S.from_planar(px, py, wrapped, speed, 0.1 * speed, yaw_rate)


def make_corpus(path, *, n: int, steps: int, shard: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    states = driving(rng, n, steps)
    actions = rng.uniform([-2.0, -0.41], [8.0, 0.41], size=(n, steps, 2))
    with CorpusWriter(path, shard_trajectories=shard) as w:
        w.add(states, actions, labels={"traj_id": np.arange(n)})
    return open_corpus(path), states.astype(np.float32), actions.astype(np.float32)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """10 trajectories of T = 20 in shards of 4; with M = 5, N = 3 a window spans 9 states and
    each trajectory holds 20 - 9 + 1 = 12 windows (120 in all)."""
    return make_corpus(tmp_path_factory.mktemp("w") / "c", n=10, steps=20)


M, N = 5, 3


def test_counting_paper_sizes(tmp_path):
    # T = 400, M = 250, N = 50, stride 1: a window spans 301 states; 400 - 301 + 1 = 100 windows.
    c, _, _ = make_corpus(tmp_path / "a", n=3, steps=400)
    idx = WindowIndex(c)
    assert (idx.history, idx.horizon, idx.span, idx.windows_per_trajectory) == (250, 50, 301, 100)
    assert len(idx) == 300
    # stride 7: starts 0, 7, ..., 98 (98 + 301 = 399 <= 400): floor(99 / 7) + 1 = 15.
    assert WindowIndex(c, stride=7).windows_per_trajectory == 15
    assert len(WindowIndex(c, trajectories=[2, 0])) == 200
    with pytest.raises(ValueError, match="fewer than a window's history \\+ horizon \\+ 1 = 401"):
        WindowIndex(c, history=350)
    # T = span exactly: one window.
    assert WindowIndex(c, history=349).windows_per_trajectory == 1


def test_flat_index_maps_to_trajectory_and_start(small):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N, stride=2, trajectories=[7, 3, 3, 9])
    # Trajectories kept sorted and unique: [3, 7, 9]; starts 0, 2, ..., 10: 6 per trajectory.
    assert_array_equal(idx.trajectories, [3, 7, 9])
    assert len(idx) == 18
    traj, start = idx[np.array([0, 5, 6, 13, 17])]
    assert_array_equal(traj, [3, 3, 7, 9, 9])
    assert_array_equal(start, [0, 10, 0, 2, 10])
    with pytest.raises(IndexError):
        idx[np.array([18])]
    with pytest.raises(ValueError, match="trajectories must be in"):
        WindowIndex(c, history=M, horizon=N, trajectories=[10])


def test_window_contents_are_slices_of_the_raw_arrays(small):
    c, states, actions = small
    idx = WindowIndex(c, history=M, horizon=N)
    flat = np.array([0, 11, 12, 47, 119, 60])
    w = make_windows(c, idx, flat)
    assert isinstance(w, Window)
    traj, start = idx[flat]
    for b, (j, i) in enumerate(zip(traj, start)):
        t = i + M
        assert_array_equal(w.history_states[b].numpy(), states[j, t - M:t])
        assert_array_equal(w.history_actions[b].numpy(), actions[j, t - M:t])
        assert_array_equal(w.current_state[b].numpy(), states[j, t])
        assert_array_equal(w.future_actions[b].numpy(), actions[j, t:t + N])
        assert_array_equal(w.future_states[b].numpy(), states[j, t + 1:t + N + 1])
    assert_array_equal(w.trajectory.numpy(), traj)
    assert_array_equal(w.start.numpy(), start)
    shapes = [tuple(x.shape) for x in w]
    assert shapes == [(6, M, 13), (6, M, 2), (6, 13), (6, N, 2), (6, N, 13), (6, N, 3), (6, N, 4), (6,), (6,)]
    assert all(x.dtype == torch.float32 for x in w[:7]) and w.trajectory.dtype == torch.int64
    assert all(x.is_contiguous() for x in w)


def test_targets_integrate_back_to_the_future_poses(small):
    c, states, _ = small
    idx = WindowIndex(c, history=M, horizon=N)
    w = make_windows(c, idx, np.arange(len(idx)))
    # Wrapped yaw flips the stored quaternion's sign; the canonical dq still has Re >= 0.
    q = states[..., S.QUAT]
    assert ((q[:, 1:] * q[:, :-1]).sum(-1) < 0).any(), "fixture should contain a quaternion sign flip"
    assert (w.target_dq[..., 3] >= 0).all()
    p_rel, q_rel = g.integrate(w.target_dp.double(), w.target_dq.double())
    cur = w.current_state.double()
    p, q_w = g.compose(p_rel, q_rel, cur[:, None, S.POS], cur[:, None, S.QUAT])
    future = w.future_states.double()
    assert_allclose(p[:, 0].numpy(), cur[:, S.POS].numpy(), rtol=0, atol=1e-12)
    assert_allclose(p[:, 1:].numpy(), future[..., S.POS].numpy(), rtol=0, atol=1e-5)
    # Orientations equal as rotations (q or -q).
    assert_allclose(g.quat_geodesic(q_w[:, 1:], future[..., S.QUAT]).numpy(), 0.0, atol=1e-3)
    sign = torch.where((q_w[:, 1:] * future[..., S.QUAT]).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    assert_allclose((sign * q_w[:, 1:]).numpy(), future[..., S.QUAT].numpy(), rtol=0, atol=1e-5)


def test_targets_are_frame_free():
    """Moving the whole window by one rigid motion leaves the targets unchanged."""
    from optcar_core.data.windows import window_targets

    rng = np.random.default_rng(3)
    states = torch.from_numpy(driving(rng, 4, N + 1)).double()
    rot = g.quat_from_axis_angle(torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64),
                                 torch.tensor(2.1, dtype=torch.float64))
    moved = states.clone()
    moved[..., S.POS] = g.quat_rotate(rot, states[..., S.POS]) + torch.tensor([5.0, -3.0, 1.0], dtype=torch.float64)
    moved[..., S.QUAT] = g.quat_mul(rot, states[..., S.QUAT])
    dp0, dq0 = window_targets(states[:, 0], states[:, 1:])
    dp1, dq1 = window_targets(moved[:, 0], moved[:, 1:])
    assert_allclose(dp1.numpy(), dp0.numpy(), atol=1e-12)
    assert_allclose(dq1.numpy(), dq0.numpy(), atol=1e-12)


def test_split_is_disjoint_covering_and_deterministic(small):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N)
    train, val = idx.split(0.3, seed=1)
    # round(0.3 * 10) = 3 validation trajectories.
    assert val.trajectories.size == 3 and train.trajectories.size == 7
    assert not set(train.trajectories) & set(val.trajectories)
    assert sorted(set(train.trajectories) | set(val.trajectories)) == list(range(10))
    assert len(train) + len(val) == len(idx)
    t2, v2 = idx.split(0.3, seed=1)
    assert_array_equal(t2.trajectories, train.trajectories)
    assert_array_equal(v2.trajectories, val.trajectories)
    others = [tuple(idx.split(0.3, seed=s)[1].trajectories) for s in range(2, 8)]
    assert any(o != tuple(val.trajectories) for o in others)
    # A tiny fraction still gives one validation trajectory; 0 gives none.
    assert idx.split(0.01)[1].trajectories.size == 1
    assert idx.split(0.0)[1].trajectories.size == 0
    assert (train.history, train.horizon, train.stride) == (M, N, 1)
    with pytest.raises(ValueError, match="val_fraction"):
        idx.split(1.0)


def epoch_pairs(sampler: WindowSampler) -> list[tuple[int, int]]:
    return [(int(j), int(i)) for w in sampler for j, i in zip(w.trajectory, w.start)]


def test_one_epoch_visits_every_window_once(small):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N)
    sampler = WindowSampler(c, idx, batch_size=16, seed=0)
    assert len(sampler) == math.ceil(120 / 16) == 8
    sizes = [w.current_state.shape[0] for w in sampler]
    assert sizes == [16] * 7 + [8]
    pairs = epoch_pairs(sampler)
    expected = list(zip(*(a.tolist() for a in idx[np.arange(120)])))
    assert sorted(pairs) == sorted(expected)
    assert pairs != expected  # shuffled
    assert len(WindowSampler(c, idx, batch_size=16, drop_last=True)) == 7


def test_batches_deterministic_for_a_seed(small):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N)
    a = WindowSampler(c, idx, batch_size=32, seed=5)
    b = WindowSampler(c, idx, batch_size=32, seed=5)
    first = [w.future_states for w in a]
    for x, y in zip(first, (w.future_states for w in b)):
        assert torch.equal(x, y)
    assert epoch_pairs(a) == epoch_pairs(b)
    a.set_epoch(1)
    assert epoch_pairs(a) != epoch_pairs(b)
    b.set_epoch(1)
    assert epoch_pairs(a) == epoch_pairs(b)
    assert (epoch_pairs(WindowSampler(c, idx, batch_size=32, seed=6))
            != epoch_pairs(WindowSampler(c, idx, batch_size=32, seed=5)))
    ordered = WindowSampler(c, idx, batch_size=32, shuffle=False)
    assert_array_equal(ordered.epoch_indices().numpy(), np.arange(120))


def test_prefetch_thread_gives_the_same_batches(small):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N)
    plain = list(WindowSampler(c, idx, batch_size=7, seed=2))
    fetched = list(WindowSampler(c, idx, batch_size=7, seed=2, prefetch=3))
    assert len(plain) == len(fetched) == math.ceil(120 / 7)
    for x, y in zip(plain, fetched):
        assert all(torch.equal(u, v) for u, v in zip(x, y))
    # Abandoning the iterator early stops the thread cleanly.
    it = iter(WindowSampler(c, idx, batch_size=7, seed=2, prefetch=2))
    next(it)
    it.close()


def test_prefetch_thread_reraises_errors(small, monkeypatch):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N)
    sampler = WindowSampler(c, idx, batch_size=7, prefetch=2)

    def broken(*args, **kwargs):
        raise OSError("disk went away")

    monkeypatch.setattr(c, "gather", broken)
    with pytest.raises(OSError, match="disk went away"):
        list(sampler)


@pytest.mark.parametrize("world_size", [1, 3, 4, 7])
def test_distributed_ranks_are_disjoint_and_cover(small, world_size):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N)
    ranks = [WindowSampler(c, idx, batch_size=5, seed=9, rank=r, world_size=world_size) for r in range(world_size)]
    for s in ranks:
        s.set_epoch(2)
    per_rank = [s.epoch_indices().numpy() for s in ranks]
    # 120 windows: each rank gets floor(120 / world_size), the remainder (0, 0, 0, 1) is skipped.
    assert all(p.size == 120 // world_size for p in per_rank)
    assert len({len(s) for s in ranks}) == 1  # every rank runs the same number of steps
    union = np.concatenate(per_rank)
    assert np.unique(union).size == union.size == 120 - 120 % world_size
    # The ranks split one shared permutation.
    whole = WindowSampler(c, idx, batch_size=5, seed=9)
    whole.set_epoch(2)
    assert_array_equal(union, whole.epoch_indices().numpy()[:union.size])
    with pytest.raises(ValueError, match="rank"):
        WindowSampler(c, idx, batch_size=5, rank=world_size, world_size=world_size)


def test_default_paper_window_shapes(tmp_path):
    c, states, _ = make_corpus(tmp_path / "p", n=2, steps=305)
    idx = WindowIndex(c)
    w = next(iter(WindowSampler(c, idx, batch_size=6, seed=0)))
    assert tuple(w.history_states.shape) == (6, 250, 13) and tuple(w.future_states.shape) == (6, 50, 13)
    assert tuple(w.target_dp.shape) == (6, 50, 3) and tuple(w.target_dq.shape) == (6, 50, 4)
    j, i = int(w.trajectory[0]), int(w.start[0])
    assert_array_equal(w.current_state[0].numpy(), states[j, i + 250])
    moved = w.to("cpu")
    assert isinstance(moved, Window) and torch.equal(moved.target_dq, w.target_dq)


def test_resident_sampler_gives_the_same_batches_as_the_memory_mapped_one(tmp_path):
    from optcar_core.data.store import CorpusWriter, open_corpus
    from optcar_core.data.windows import ResidentCorpus, ResidentWindowSampler, WindowIndex, WindowSampler

    rng = np.random.default_rng(7)
    states = rng.normal(size=(10, 40, 13)).astype(np.float32)
    states[..., 3:7] /= np.linalg.norm(states[..., 3:7], axis=-1, keepdims=True)
    actions = rng.normal(size=(10, 40, 2)).astype(np.float32)
    with CorpusWriter(tmp_path / "c", shard_trajectories=3) as w:  # several shards
        w.add(states, actions)
    corpus = open_corpus(tmp_path / "c")
    index = WindowIndex(corpus, history=8, horizon=4, stride=3).split(0.2, seed=1)[0]
    assert ResidentCorpus.nbytes(corpus) == 10 * 40 * 15 * 4
    resident = ResidentCorpus(corpus, "cpu")
    a = list(WindowSampler(corpus, index, batch_size=7, seed=3))
    b = list(ResidentWindowSampler(resident, index, batch_size=7, seed=3))
    assert len(a) == len(b) > 1
    for wa, wb in zip(a, b):
        for name, x, y in zip(wa._fields, wa, wb):
            assert torch.equal(x, y), name


# --- trajectories shorter than T (Corpus.lengths) -------------------------------------------------

LENGTHS = np.array([20, 9, 8, 15, 2, 20, 10])  # T = 20; with M = 5, N = 3 a window spans 9 states


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """7 trajectories of T = 20 in shards of 3 with valid lengths ``LENGTHS``; the raw arrays hold
    NaN past each length, so a window that reached the padding would not match them."""
    rng = np.random.default_rng(3)
    states = driving(rng, 7, 20).astype(np.float32)
    actions = rng.uniform([-2.0, -0.41], [8.0, 0.41], size=(7, 20, 2)).astype(np.float32)
    path = tmp_path_factory.mktemp("mixed") / "c"
    with CorpusWriter(path, shard_trajectories=3) as w:
        w.add(states, actions, lengths=LENGTHS)
    pad = np.arange(20)[None, :] >= LENGTHS[:, None]
    states[pad], actions[pad] = np.nan, np.nan
    return open_corpus(path), states, actions


def brute_force(lengths: np.ndarray, trajectories, span: int, stride: int) -> list[tuple[int, int]]:
    return [(int(j), i) for j in sorted(set(trajectories)) for i in range(0, int(lengths[j]) - span + 1, stride)]


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
@pytest.mark.parametrize("trajectories", [None, [6, 1, 4, 1, 0], [4], [2, 5]])
def test_windows_respect_lengths_by_brute_force(mixed, stride, trajectories):
    c, _, _ = mixed
    idx = WindowIndex(c, history=M, horizon=N, stride=stride, trajectories=trajectories)
    expected = brute_force(LENGTHS, range(7) if trajectories is None else trajectories, M + N + 1, stride)
    assert len(idx) == len(expected)
    traj, start = idx[np.arange(len(idx))]
    assert list(zip(traj.tolist(), start.tolist())) == expected
    assert (start + idx.span <= LENGTHS[traj]).all()
    # The counts by hand for stride 1: L - 9 + 1 = [12, 1, 0, 7, 0, 12, 2], 34 in all.
    if stride == 1 and trajectories is None:
        assert_array_equal(idx.counts, [12, 1, 0, 7, 0, 12, 2])
        assert len(idx) == 34 and not idx.uniform and idx.windows_per_trajectory == 12
    with pytest.raises(IndexError):
        idx[np.array([len(idx)])]


def test_mixed_length_windows_are_slices_of_the_valid_part(mixed):
    c, states, actions = mixed
    idx = WindowIndex(c, history=M, horizon=N)
    w = make_windows(c, idx, np.arange(len(idx)))
    assert torch.isfinite(w.future_states).all() and torch.isfinite(w.future_actions).all()
    for b, (j, i) in enumerate(zip(w.trajectory.tolist(), w.start.tolist())):
        assert_array_equal(w.history_states[b].numpy(), states[j, i:i + M])
        assert_array_equal(w.current_state[b].numpy(), states[j, i + M])
        assert_array_equal(w.future_states[b].numpy(), states[j, i + M + 1:i + M + N + 1])  # NaN past L
        assert_array_equal(w.future_actions[b].numpy(), actions[j, i + M:i + M + N])


def test_mixed_length_samplers_visit_every_window_once(mixed):
    from optcar_core.data.windows import ResidentCorpus, ResidentWindowSampler

    c, _, _ = mixed
    idx = WindowIndex(c, history=M, horizon=N, stride=2)  # counts [6, 1, 0, 4, 0, 6, 1] = 18
    assert len(idx) == 18
    pairs = epoch_pairs(WindowSampler(c, idx, batch_size=5, seed=1))
    assert sorted(pairs) == brute_force(LENGTHS, range(7), M + N + 1, 2)
    a = list(WindowSampler(c, idx, batch_size=5, seed=1, prefetch=2))
    b = list(ResidentWindowSampler(ResidentCorpus(c, "cpu"), idx, batch_size=5, seed=1))
    assert len(a) == len(b) == 4
    for wa, wb in zip(a, b):
        for name, x, y in zip(wa._fields, wa, wb):
            assert torch.equal(x, y), name
    train, val = idx.split(0.3, seed=0)
    assert len(train) + len(val) == 18
    assert set(epoch_pairs(WindowSampler(c, train, batch_size=4))).isdisjoint(
        epoch_pairs(WindowSampler(c, val, batch_size=4)))


def test_full_length_corpus_keeps_the_divmod_map(small):
    c, _, _ = small
    idx = WindowIndex(c, history=M, horizon=N, stride=2)  # 10 trajectories of T = 20: 6 windows each
    assert idx.uniform
    assert_array_equal(idx.counts, np.full(10, 6))
    assert_array_equal(idx.cumulative, 6 * np.arange(11))
    flat = np.arange(len(idx))
    traj, start = idx[flat]
    assert_array_equal(traj, idx.trajectories[flat // 6])
    assert_array_equal(start, flat % 6 * 2)
