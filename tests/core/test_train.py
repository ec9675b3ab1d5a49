import json
import math
import os
import socket
import subprocess
import sys

import pytest
import torch
from numpy.testing import assert_allclose
from test_metrics import _old_trainer_errors  # the pre-metrics trainer code, kept once as the reference

from optcar_core.data.windows import Window
from optcar_core.geometry import integrate, yaw_from_quat
from optcar_core.models.checkpoint import load_checkpoint
from optcar_core.models.fkd import FKDConfig, build_model
from optcar_core.train import DistContext, TrainConfig, evaluate, lr_factor, train, validate, window_loss

SMALL = FKDConfig(history=20, horizon=10, d_model=32, ff=64)


def config(**changes):
    base = dict(model=SMALL, epochs=3, batch_size=128, val_fraction=0.15, norm_windows=512, prefetch=0)
    return TrainConfig(**(base | changes))


def test_lr_schedule_by_hand():
    # warm-up 10 steps: step 0 -> 1/10, step 9 -> 1; then cosine over the remaining 90 steps:
    # step 55 is half way: floor + (1 - floor) * 0.5 * (1 + cos(pi / 2)) = 0.1 + 0.9 * 0.5 = 0.55
    assert_allclose([lr_factor(0, 100, 10, 0.1), lr_factor(9, 100, 10, 0.1)], [0.1, 1.0])
    assert_allclose(lr_factor(10, 100, 10, 0.1), 1.0)
    assert_allclose(lr_factor(55, 100, 10, 0.1), 0.55)
    assert_allclose(lr_factor(100, 100, 10, 0.1), 0.1)


@pytest.mark.slow
def test_training_reduces_loss_and_writes_checkpoint_log_and_plot(walk_corpus, tmp_path):
    out = tmp_path / "m.pt"
    summary = train(config(epochs=4), data=walk_corpus, out=out, device="cpu", quiet=True)
    assert summary["last"]["train_loss"] < 0.7 * summary["first"]["train_loss"]
    assert summary["last"]["val_loss"] < summary["first"]["val_loss"]
    model, meta = load_checkpoint(out, expect_arch="optcar")
    assert meta["epochs"] == 4 and len(meta["losses"]) == 4
    assert meta["data_manifest_hash"] == summary["data_manifest_hash"]
    assert model.config == SMALL
    # normalisation statistics were computed from the data, not left at identity
    std = model.normalisation().increment.std
    assert not torch.allclose(std, torch.ones_like(std))
    log = [json.loads(line) for line in (tmp_path / "m.pt.log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2, 3, 4]
    assert {"ade_pos_10", "fde_pos_10", "ade_yaw_10", "fde_yaw_10"} <= set(log[-1])
    assert (tmp_path / "m.pt.loss.png").stat().st_size > 5000


@pytest.mark.slow
def test_resume_continues_where_the_run_stopped(walk_corpus, tmp_path):
    full = tmp_path / "full.pt"
    train(config(epochs=2), data=walk_corpus, out=full, device="cpu", quiet=True)
    part = tmp_path / "part.pt"
    train(config(epochs=2), data=walk_corpus, out=part, device="cpu", quiet=True, stop_after_epochs=1)
    assert load_checkpoint(part)[1]["epochs"] == 1
    summary = train(config(epochs=2), data=walk_corpus, out=part, device="cpu", quiet=True, resume=True)
    assert summary["resumed_from_epoch"] == 1
    a, meta = load_checkpoint(full)
    b, meta_b = load_checkpoint(part)
    assert meta_b["epochs"] == 2
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert_allclose(y.numpy(), x.numpy(), rtol=1e-4, atol=1e-5, err_msg=name)


@pytest.mark.slow
def test_a_time_budget_stops_after_whole_epochs_and_resume_finishes_the_run(walk_corpus, tmp_path):
    out = tmp_path / "timed.pt"
    # A budget of 0 s: the first epoch always runs, then the next would overrun it, so the run stops.
    summary = train(config(epochs=3), data=walk_corpus, out=out, device="cpu", quiet=True, stop_after_seconds=0.0)
    assert summary["epochs_done"] == 1 and load_checkpoint(out)[1]["epochs"] == 1
    summary = train(config(epochs=3), data=walk_corpus, out=out, device="cpu", quiet=True, resume=True,
                    stop_after_seconds=1e6)
    assert summary["resumed_from_epoch"] == 1 and summary["epochs_done"] == 3


def test_resume_without_a_run_is_a_clear_error(walk_corpus, tmp_path):
    with pytest.raises(ValueError, match="nothing to resume"):
        train(config(), data=walk_corpus, out=tmp_path / "none.pt", device="cpu", quiet=True, resume=True)


@pytest.mark.slow
def test_ikd_trains(walk_corpus, tmp_path):
    summary = train(config(model=FKDConfig(arch="ikd", history=20, horizon=10, d_model=32, ff=64), epochs=2),
                    data=walk_corpus, out=tmp_path / "ikd.pt", device="cpu", quiet=True)
    assert summary["last"]["train_loss"] < summary["first"]["train_loss"]
    assert "mae_v_10" in summary["last"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_gloo_ddp_run(walk_corpus, tmp_path):
    out = tmp_path / "ddp.pt"
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(free_port()), "-m", "optcar_core.cli", "pretrain", "--data", str(walk_corpus),
           "--out", str(out), "--device", "cpu", "--epochs", "2", "--batch-size", "64", "--history", "20",
           "--horizon", "10", "--d-model", "32", "--val-fraction", "0.15", "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["world_size"] == 2
    _, meta = load_checkpoint(out)
    assert meta["world_size"] == 2 and meta["epochs"] == 2
    assert math.isfinite(meta["losses"][-1]["train_loss"])


@pytest.mark.slow
def test_resident_data_path_trains_exactly_like_the_memory_mapped_one(walk_corpus, tmp_path):
    a = train(config(epochs=1, resident=False), data=walk_corpus, out=tmp_path / "a.pt", device="cpu", quiet=True)
    b = train(config(epochs=1, resident=True), data=walk_corpus, out=tmp_path / "b.pt", device="cpu", quiet=True)
    assert (a["data_path"], b["data_path"]) == ("memory-mapped", "resident")
    assert_allclose(b["last"]["train_loss"], a["last"]["train_loss"], rtol=1e-5)
    assert_allclose(b["last"]["ade_pos_10"], a["last"]["ade_pos_10"], rtol=1e-5)


# ------------------------------------------------- validation metrics against the former trainer code


def _random_windows(batches: int, b: int, m: int, n: int) -> list[Window]:
    """Windows of random states and actions with small unit rotation increments (real part last, >= 0)."""
    g = torch.Generator().manual_seed(1)
    out = []
    for _ in range(batches):
        dq = 0.1 * torch.randn(b, n, 4, generator=g)
        dq[..., 3] = 1.0
        dq = dq / dq.norm(dim=-1, keepdim=True)
        hs, cur = torch.randn(b, m, 13, generator=g), torch.randn(b, 13, generator=g)
        hs[..., 3:7], cur[:, 3:7] = torch.tensor([0.0, 0, 0, 1]), torch.tensor([0.0, 0, 0, 1])
        out.append(Window(hs, torch.randn(b, m, 2, generator=g), cur, torch.randn(b, n, 2, generator=g),
                          torch.randn(b, n, 13, generator=g), 0.05 * torch.randn(b, n, 3, generator=g), dq,
                          torch.zeros(b, dtype=torch.int64), torch.zeros(b, dtype=torch.int64)))
    return out


def _old_evaluate(model, w, horizons):
    """``train.evaluate`` as written before it called ``metrics``."""
    horizons = tuple(h for h in horizons if h <= w.future_actions.shape[1]) or (w.future_actions.shape[1],)
    out = {}
    if model.config.arch == "ikd":
        err = (model(w.history_states, w.history_actions, w.current_state, w.future_states).float()
               - w.future_actions).abs()
        for h in horizons:
            out[f"mae_v_{h}"] = err[:, :h, 0].mean(1)
            out[f"mae_steer_{h}"] = err[:, :h, 1].mean(1)
        return out
    pred = model(w.history_states, w.history_actions, w.current_state, w.future_actions)
    true_p, true_q = integrate(w.target_dp, w.target_dq)
    return _old_trainer_errors(pred.positions.float(), true_p[:, 1:], yaw_from_quat(pred.quaternions.float()),
                               yaw_from_quat(true_q[:, 1:]), horizons)


def _old_validate(model, windows, cfg):
    """``train._validate``'s sums and means (one process) as written before ``metrics.RunningMeans``."""
    sums, count = {}, torch.zeros((), dtype=torch.float64)
    with torch.no_grad():
        for w in windows:
            b = w.current_state.shape[0]
            loss = window_loss(model, cfg.model.arch, w, cfg)
            sums["val_loss"] = sums.get("val_loss", torch.zeros_like(count)) + loss.double() * b
            for name, err in _old_evaluate(model, w, (10, 25, 50)).items():
                sums[name] = sums.get(name, torch.zeros_like(count)) + err.double().sum()
            count += b
    names = sorted(sums)
    totals = torch.stack([sums[n] for n in names] + [count])
    return {n: float(v) for n, v in zip(names, (totals[:-1] / totals[-1]).tolist())}


class _Batches(list):
    device = torch.device("cpu")


@pytest.mark.parametrize("arch", ["optcar", "ikd"])
def test_validation_names_and_values_are_the_former_trainers(arch):
    # Three batches of 37 windows, horizon 50: the logged names (ade_pos_10 ... fde_yaw_50, val_loss,
    # or IKD's mae_*) and their values equal, bit for bit, what the trainer computed before it used
    # metrics.horizon_errors and metrics.RunningMeans.
    cfg = TrainConfig(model=FKDConfig(arch=arch, history=20, horizon=50, d_model=16, ff=32, heads=2,
                                      encoder_layers=1, decoder_layers=1), batch_size=37)
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    windows = _random_windows(3, 37, 20, 50)
    for horizons in ((10, 25, 50), (5, 50, 70), (60,)):
        new, old = evaluate(model, windows[0], horizons=horizons), _old_evaluate(model, windows[0], horizons)
        assert set(new) == set(old)
        for k in old:
            assert new[k].dtype == old[k].dtype and torch.equal(new[k], old[k]), (horizons, k)
    logged = validate(model, _Batches(windows), cfg, DistContext(), torch.autocast("cpu", enabled=False))
    families = ("ade_pos", "fde_pos", "ade_yaw", "fde_yaw") if arch != "ikd" else ("mae_v", "mae_steer")
    assert set(logged) == {"val_loss"} | {f"{f}_{h}" for f in families for h in (10, 25, 50)}
    assert logged == _old_validate(model, windows, cfg)
    assert validate(model, _Batches(), cfg, DistContext(), torch.autocast("cpu", enabled=False)) == {}
