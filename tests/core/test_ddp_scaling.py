import json
import math
import os
import subprocess
import sys

import pytest
import torch
from numpy.testing import assert_allclose

from optcar_core.config import save_record
from optcar_core.ddp_scaling import (
    DDPScalingError,
    ScalingRun,
    bench_ddp_scaling,
    check_process_counts,
    child_environment,
    curve_agreement,
    pretrain_command,
    scaling_rows,
    steady_windows_per_s,
    time_to_target,
)
from optcar_core.models.checkpoint import load_checkpoint
from optcar_core.models.fkd import FKDConfig
from optcar_core.train import TrainConfig

# three epochs: 100 windows/s for 2 s, 200 for 1 s, 300 for 2 s
LOG = [{"epoch": 1, "windows_per_s": 100.0, "seconds": 2.0, "val_loss": 1.0},
       {"epoch": 2, "windows_per_s": 200.0, "seconds": 1.0, "val_loss": 0.5},
       {"epoch": 3, "windows_per_s": 300.0, "seconds": 2.0, "val_loss": 0.4}]


def test_steady_state_throughput_excludes_the_first_epoch():
    # (200 * 1 + 300 * 2) windows / (1 + 2) s = 800 / 3
    wps, which = steady_windows_per_s(LOG)
    assert_allclose(wps, 800 / 3)
    assert "epoch 1 excluded" in which
    # a single epoch is all there is
    wps, which = steady_windows_per_s(LOG[:1])
    assert_allclose(wps, 100.0)
    assert "only epoch" in which


def test_time_to_target_and_curve_agreement_by_hand():
    # val_loss 0.5 is first reached in epoch 2, after 2 + 1 = 3 training seconds
    assert time_to_target(LOG, 0.5) == (2, 3.0)
    assert time_to_target(LOG, 0.3) == (None, None)
    assert time_to_target(LOG, None) == (None, None)
    # against a reference 1.0, 0.4, 0.5: |0.5 - 0.4| / 0.4 = 0.25 and |0.4 - 0.5| / 0.5 = 0.2
    ref = [dict(r, val_loss=v) for r, v in zip(LOG, (1.0, 0.4, 0.5))]
    assert_allclose(curve_agreement(LOG, ref), 0.25)


def test_efficiency_is_throughput_over_k_times_the_baseline():
    def fake(k, scale):
        log = [dict(r, windows_per_s=r["windows_per_s"] * scale) for r in LOG]
        return ScalingRun(k, 64 // k, k, log, {}, 1.0, "", [])

    # 4 processes at 3.2x the 1-process throughput: 3.2 / 4 = 0.8
    rows = scaling_rows([fake(4, 3.2), fake(1, 1.0)], target=0.5)
    assert [r["processes"] for r in rows] == [1, 4]
    assert_allclose([r["efficiency"] for r in rows], [1.0, 0.8])
    assert_allclose(rows[1]["windows_per_s"], 3.2 * 800 / 3)
    assert rows[1]["epoch_to_target"] == 2 and rows[1]["max_rel_val_loss_diff"] == 0.0


def test_bad_process_counts_are_clear_errors(monkeypatch):
    with pytest.raises(DDPScalingError, match=r"--global-batch 128 is not divisible by --processes 3"):
        check_process_counts([1, 3], global_batch=128, device="cpu", available=4)
    with pytest.raises(DDPScalingError, match=r"--processes: 8 exceeds the 2 CPU cores"):
        check_process_counts([1, 8], global_batch=128, device="cpu", available=2)
    with pytest.raises(DDPScalingError, match="--processes"):
        check_process_counts([1, 1], global_batch=128, device="cpu", available=2)
    with pytest.raises(DDPScalingError, match="--processes: 0"):
        check_process_counts([0], global_batch=128, device="cpu", available=2)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(DDPScalingError, match=r"--processes: 4 exceeds the 2 GPUs present \(--device cuda\)"):
        check_process_counts([1, 2, 4], global_batch=4096, device="cuda")
    assert check_process_counts([2, 1], global_batch=4096, device="cuda") == [1, 2]
    assert issubclass(DDPScalingError, ValueError)


def test_child_environment_turns_nvlink_multicast_off_unless_set():
    env, added = child_environment("cpu", {"NCCL_DEBUG": "WARN"})
    assert env == {"NCCL_DEBUG": "WARN", "NCCL_NVLS_ENABLE": "0", "OMP_NUM_THREADS": "1"}
    assert added == ["NCCL_NVLS_ENABLE", "OMP_NUM_THREADS"]
    env, added = child_environment("cuda", {"NCCL_NVLS_ENABLE": "1"})
    assert env == {"NCCL_NVLS_ENABLE": "1"} and added == []


def test_pretrain_command_is_torchrun_with_the_per_rank_batch():
    cmd = pretrain_command(data="c", out="o/4/model.pt", processes=4, per_rank_batch=1024, epochs=3, device="cuda",
                           seed=0, arch="optcar", windows_per_epoch=100)
    assert cmd[1:6] == ["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "4"]
    assert cmd[cmd.index("--batch-size") + 1] == "1024" and cmd[cmd.index("--device") + 1] == "cuda"
    assert cmd[cmd.index("--windows-per-epoch") + 1] == "100" and "--json" in cmd


def run_optcar(*args, env=None):
    return subprocess.run([sys.executable, "-m", "optcar_core.cli", *args], capture_output=True, text=True,
                          env=env, timeout=300)


@pytest.fixture(scope="module")
def scaling(walk_corpus, tmp_path_factory):
    """``optcar bench ddp-scaling`` at 1 and 2 gloo processes, 2 epochs, global batch 128, a tiny model."""
    root = tmp_path_factory.mktemp("ddp")
    small = TrainConfig(model=FKDConfig(history=20, horizon=10, d_model=32, ff=64), val_fraction=0.15,
                        norm_windows=512, prefetch=0)
    save_record(small, root / "small.yaml")
    env = {k: v for k, v in os.environ.items() if k not in ("NCCL_NVLS_ENABLE", "OMP_NUM_THREADS")}
    env["NCCL_DEBUG"] = "WARN"  # passed through and recorded
    done = run_optcar("bench", "ddp-scaling", "--data", str(walk_corpus), "--processes", "1", "2",
                      "--global-batch", "128", "--epochs", "2", "--device", "cpu", "--config", str(root / "small.yaml"),
                      "--out", str(root / "runs"), "--plot", str(root / "scaling.png"), "--json", env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1]), root, done.stderr


def test_ddp_scaling_summary_has_both_runs_and_consistent_figures(scaling):
    summary, root, stderr = scaling
    rows, runs = summary["rows"], summary["runs"]
    assert [r["processes"] for r in rows] == [1, 2] and [r["processes"] for r in runs] == [1, 2]
    assert summary["backend"] == "gloo" and summary["global_batch"] == 128
    assert stderr.count("ddp-scaling: ") >= 2  # a progress line per run
    # two epochs: the steady state is epoch 2 alone, so windows/s is that epoch's figure
    assert "epoch 1 excluded" in summary["windows_per_s_over"]
    for row, run in zip(rows, runs):
        assert_allclose(row["windows_per_s"], run["log"][1]["windows_per_s"])
    eff = rows[1]["efficiency"]
    assert math.isfinite(eff) and eff > 0
    assert_allclose(eff, rows[1]["windows_per_s"] / (2 * rows[0]["windows_per_s"]))
    assert rows[0]["efficiency"] == pytest.approx(1.0)
    # the default target is the 1-process final val_loss x 1.05, which that run reaches by its last epoch
    assert_allclose(summary["target_val_loss"], 1.05 * runs[0]["log"][-1]["val_loss"])
    assert "x 1.05" in summary["target_source"]
    assert rows[0]["epoch_to_target"] in (1, 2)
    assert_allclose(rows[0]["seconds_to_target"],
                    sum(r["seconds"] for r in runs[0]["log"][:rows[0]["epoch_to_target"]]))
    assert summary["environment"]["NCCL_NVLS_ENABLE"] == "0" and summary["environment"]["NCCL_DEBUG"] == "WARN"
    assert "NCCL_NVLS_ENABLE" in summary["environment_set_by_bench"]
    saved = json.loads((root / "runs" / "ddp-scaling.json").read_text())
    assert saved["rows"] == rows


def test_two_process_run_used_half_the_global_batch_per_rank(scaling):
    summary, root, _ = scaling
    for k, per_rank in ((1, 128), (2, 64)):
        _, meta = load_checkpoint(root / "runs" / str(k) / "model.pt")
        assert meta["world_size"] == k and meta["train_config"]["batch_size"] == per_rank
        assert meta["data_manifest_hash"] == summary["data_manifest_hash"]
    assert [r["per_rank_batch"] for r in summary["rows"]] == [128, 64]


def test_loss_curves_agree_loosely_and_the_plot_exists(scaling):
    summary, root, _ = scaling
    logs = [run["log"] for run in summary["runs"]]
    # Same global batch, seed and steps, but rank r takes a contiguous slice of each epoch's order, so
    # the batches differ from the 1-process run's: the curves agree only statistically (here ~0.4).
    diff = max(abs(a["val_loss"] - b["val_loss"]) / b["val_loss"] for a, b in zip(logs[1], logs[0]))
    assert_allclose(summary["rows"][1]["max_rel_val_loss_diff"], diff)
    assert diff < 0.6
    for log in logs:
        assert log[-1]["val_loss"] < log[0]["val_loss"]
    assert (root / "scaling.png").stat().st_size > 10000 and summary["plot"] == str(root / "scaling.png")


def test_cli_refuses_a_count_that_does_not_divide_the_global_batch(walk_corpus, tmp_path):
    done = run_optcar("bench", "ddp-scaling", "--data", str(walk_corpus), "--processes", "1", "2",
                      "--global-batch", "127", "--device", "cpu", "--out", str(tmp_path))
    assert done.returncode == 2 and "--global-batch 127 is not divisible by --processes 2" in done.stderr


def test_a_failed_run_is_an_error_that_names_its_log(walk_corpus, tmp_path):
    with pytest.raises(DDPScalingError, match=r"1-process run failed .*pretrain\.stderr\.log"):
        bench_ddp_scaling(data=walk_corpus, processes=[1], global_batch=128, epochs=1, device="cpu", out=tmp_path,
                          config=tmp_path / "missing.yaml", quiet=True)
    assert "missing.yaml" in (tmp_path / "1" / "pretrain.stderr.log").read_text()
