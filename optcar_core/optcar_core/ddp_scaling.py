"""Data-parallel scaling of pretraining: ``optcar bench ddp-scaling --data DIR --processes 1 2 4 8``.

For each process count ``k`` the benchmark runs the real trainer under ``torchrun``::

    python -m torch.distributed.run --standalone --nproc-per-node k -m optcar_core.cli pretrain \\
        --data DIR --out OUT/k/model.pt --batch-size G/k --epochs E --seed S --json ...

with the same global batch ``G``, corpus, seed and epochs, so that every run takes the same
optimizer steps on the same amount of data (``--batch-size`` is per process; DDP averages the
gradients of the ``k`` per-rank batches, which is the gradient of the global batch). Each run's
``model.pt.log.jsonl`` (one record per epoch: ``train_loss``, ``val_loss``, ``windows_per_s``,
``seconds``) and its ``--json`` summary (the last stdout line of rank 0) are then compared:

- **windows/s** in steady state: ``sum_e windows_e / sum_e seconds_e`` over epochs 2..E (the first
  epoch holds start-up, allocator warm-up and compilation), or over epoch 1 when ``E = 1``;
  ``windows_e = windows_per_s_e * seconds_e``. The trainer's epoch ``seconds`` cover the training
  steps only, not validation or checkpoint writing.
- **scaling efficiency** ``eff_k = W_k / ((k / k0) * W_k0)`` with ``k0`` the smallest process
  count (normally 1, where it is ``W_k / (k * W_1)``).
- **time to target**: the cumulative training seconds through the first epoch whose
  ``val_loss <= target``; the target is ``--target-val-loss`` or, by default, the baseline run's
  final ``val_loss * 1.05``.
- **loss-curve agreement**: ``max_e |val_k(e) - val_k0(e)| / val_k0(e)`` over the epochs both have.

The child environment is the caller's, with ``NCCL_NVLS_ENABLE=0`` (NVLink multicast off) unless
it is set, and on CPU ``OMP_NUM_THREADS=1`` unless set, so that one process stands for one device
and ``k`` processes use ``k`` cores. The summary records every ``NCCL_*``/``TORCH_NCCL_*``
variable the runs saw and the GPU names, so a benchmark entry can name the hardware and settings.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple, Sequence

import torch

from .summary import JSONObject, Summary, progress

if TYPE_CHECKING:
    from .train import EpochRecord

__all__ = ["DDPScalingError", "ScalingRun", "available_workers", "check_process_counts", "child_environment",
           "pretrain_command", "steady_windows_per_s", "time_to_target", "curve_agreement", "scaling_rows",
           "run_one", "bench_ddp_scaling", "plot_ddp_scaling"]

TARGET_FACTOR = 1.05
ENV_PREFIXES = ("NCCL_", "TORCH_NCCL_")


class DDPScalingError(ValueError):
    """A bad flag of ``optcar bench ddp-scaling``, or a training run that failed (names its log)."""


class ScalingRun(NamedTuple):
    processes: int
    per_rank_batch: int    # from the checkpoint's train_config (what the trainer really used)
    world_size: int        # from the checkpoint's metadata
    log: list[EpochRecord]
    summary: Summary  # pretrain's --json summary
    wall_s: float          # the whole torchrun subprocess, start-up included
    checkpoint: str
    command: list[str]


# --- checks and commands ------------------------------------------------------------------------------


def available_workers(device: str) -> int:
    """GPUs visible to this process (``cuda``) or CPU cores it may run on (``cpu``)."""
    if device == "cuda":
        return torch.cuda.device_count()
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def check_process_counts(processes: Sequence[int], *, global_batch: int, device: str,
                         available: int | None = None) -> list[int]:
    """The process counts, sorted; a ``DDPScalingError`` naming the flag when one cannot run."""
    if device not in ("cpu", "cuda"):
        raise DDPScalingError(f"--device must be cpu or cuda, got {device!r}")
    if global_batch < 1:
        raise DDPScalingError(f"--global-batch must be >= 1, got {global_batch}")
    if not processes:
        raise DDPScalingError("--processes: give at least one process count")
    if len(set(processes)) != len(processes):
        raise DDPScalingError(f"--processes: {list(processes)} repeats a count")
    available = available_workers(device) if available is None else available
    what = "GPUs" if device == "cuda" else "CPU cores"
    for k in processes:
        if k < 1:
            raise DDPScalingError(f"--processes: {k} is not a positive process count")
        if k > available:
            raise DDPScalingError(f"--processes: {k} exceeds the {available} {what} present (--device {device})")
        if global_batch % k:
            raise DDPScalingError(f"--global-batch {global_batch} is not divisible by --processes {k}")
    return sorted(processes)


def child_environment(device: str, base: dict[str, str] | None = None) -> tuple[dict[str, str], list[str]]:
    """The environment of the training runs and the names this benchmark set (not inherited)."""
    env = dict(os.environ if base is None else base)
    added = []
    defaults = {"NCCL_NVLS_ENABLE": "0"}
    if device == "cpu":
        defaults["OMP_NUM_THREADS"] = "1"
    for name, value in defaults.items():
        if name not in env:
            env[name] = value
            added.append(name)
    return env, added


def pretrain_command(*, data: str | Path, out: str | Path, processes: int, per_rank_batch: int, epochs: int,
                     device: str, seed: int, arch: str | None = None, windows_per_epoch: int | None = None,
                     config: str | Path | None = None, compile_model: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes),
           "-m", "optcar_core.cli", "pretrain", "--data", str(data), "--out", str(out),
           "--batch-size", str(per_rank_batch), "--epochs", str(epochs), "--seed", str(seed),
           "--device", device, "--json"]
    if arch is not None:
        cmd += ["--arch", arch]
    if windows_per_epoch is not None:
        cmd += ["--windows-per-epoch", str(windows_per_epoch)]
    if config is not None:
        cmd += ["--config", str(config)]
    if compile_model:
        cmd.append("--compile")
    return cmd


# --- the figures --------------------------------------------------------------------------------------


def steady_windows_per_s(log: Sequence[EpochRecord]) -> tuple[float, str]:
    """Windows/s over epochs 2..E (or epoch 1 when there is one), and which epochs that was."""
    if not log:
        raise DDPScalingError("an empty training log has no throughput")
    epochs = list(log[1:]) if len(log) > 1 else list(log)
    windows = sum(r["windows_per_s"] * r["seconds"] for r in epochs)
    seconds = sum(r["seconds"] for r in epochs)
    which = (f"epochs {epochs[0]['epoch']}-{epochs[-1]['epoch']} (epoch 1 excluded: start-up)" if len(log) > 1
             else "epoch 1 (the only epoch, start-up included)")
    return windows / max(seconds, 1e-12), which


def time_to_target(log: Sequence[EpochRecord], target: float | None) -> tuple[int | None, float | None]:
    """``(epoch, cumulative training seconds)`` of the first epoch with ``val_loss <= target``."""
    if target is None:
        return None, None
    elapsed = 0.0
    for r in log:
        elapsed += r["seconds"]
        if r.get("val_loss") is not None and r["val_loss"] <= target:
            return int(r["epoch"]), elapsed
    return None, None


def curve_agreement(log: Sequence[EpochRecord], reference: Sequence[EpochRecord]) -> float | None:
    """``max_e |val(e) - ref(e)| / ref(e)`` over the epochs both logs validated."""
    ref = {r["epoch"]: r["val_loss"] for r in reference if r.get("val_loss") is not None}
    diffs = [abs(r["val_loss"] - ref[r["epoch"]]) / abs(ref[r["epoch"]])
             for r in log if r.get("val_loss") is not None and r["epoch"] in ref and ref[r["epoch"]] != 0]
    return max(diffs) if diffs else None


def scaling_rows(runs: Sequence[ScalingRun], *, target: float | None) -> list[JSONObject]:
    """One row per run: throughput, efficiency against the smallest count, time to ``target``, agreement."""
    base = min(runs, key=lambda r: r.processes)
    base_wps, _ = steady_windows_per_s(base.log)
    rows = []
    for r in sorted(runs, key=lambda r: r.processes):
        wps, _ = steady_windows_per_s(r.log)
        epoch, seconds = time_to_target(r.log, target)
        final = r.log[-1].get("val_loss")
        rows.append({"processes": r.processes, "per_rank_batch": r.per_rank_batch, "windows_per_s": wps,
                     "efficiency": wps / (r.processes / base.processes * base_wps),
                     "epoch_to_target": epoch, "seconds_to_target": seconds, "final_val_loss": final,
                     "max_rel_val_loss_diff": curve_agreement(r.log, base.log),
                     "train_seconds": sum(x["seconds"] for x in r.log), "wall_s": r.wall_s})
    return rows


# --- running ------------------------------------------------------------------------------------------


def _last_json_line(text: str) -> JSONObject | None:
    for line in reversed(text.strip().splitlines()):
        try:
            value = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict):
            return value
    return None


def run_one(cmd: list[str], *, out: Path, processes: int, env: dict[str, str]) -> ScalingRun:
    """Run one ``torchrun ... pretrain`` command; its stdout/stderr go to ``out``'s folder."""
    from .models.checkpoint import load_checkpoint

    folder = out.parent
    folder.mkdir(parents=True, exist_ok=True)
    for suffix in ("", ".log.jsonl", ".loss.png", ".train-state.pt"):  # a stale run must not be read back
        out.with_name(out.name + suffix).unlink(missing_ok=True)
    stdout_path, stderr_path = folder / "pretrain.stdout.log", folder / "pretrain.stderr.log"
    start = time.perf_counter()
    with open(stdout_path, "w") as so, open(stderr_path, "w") as se:
        done = subprocess.run(cmd, stdout=so, stderr=se, env=env, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        tail = stderr_path.read_text()[-2000:]
        raise DDPScalingError(f"{processes}-process run failed (exit {done.returncode}); see {stderr_path}:\n{tail}")
    summary = _last_json_line(stdout_path.read_text())
    if summary is None:
        raise DDPScalingError(f"{stdout_path}: no JSON summary line from pretrain --json")
    log_path = out.with_name(out.name + ".log.jsonl")
    log = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    _, meta = load_checkpoint(out)
    return ScalingRun(processes, int(meta["train_config"]["batch_size"]), int(meta["world_size"]), log, summary,
                      wall, str(out), cmd)


def _gpu_names(count: int) -> list[str]:
    # Asked only after the runs: this process then holds no CUDA context on a GPU they use.
    if not torch.cuda.is_available():
        return []
    return [torch.cuda.get_device_name(i) for i in range(min(count, torch.cuda.device_count()))]


def _nccl_version() -> str | None:
    try:
        v = torch.cuda.nccl.version()
    except Exception:  # a build without NCCL raises; which exception depends on the build
        return None
    return ".".join(map(str, v)) if isinstance(v, tuple) else str(v)


def bench_ddp_scaling(*, data: str | Path, processes: Sequence[int], global_batch: int, epochs: int, device: str,
                      out: str | Path, seed: int = 0, arch: str | None = None, windows_per_epoch: int | None = None,
                      target_val_loss: float | None = None, config: str | Path | None = None,
                      compile_model: bool = False, plot: str | Path | None = None,
                      quiet: bool = False) -> Summary:
    """Run pretraining at every process count and return the scaling summary (see the module docstring)."""
    from .bench import hardware

    if epochs < 1:
        raise DDPScalingError(f"--epochs must be >= 1, got {epochs}")
    if not Path(data).is_dir():
        raise DDPScalingError(f"--data {data}: no such corpus directory")
    counts = check_process_counts(processes, global_batch=global_batch, device=device)
    out = Path(out)
    env, added = child_environment(device)
    runs: list[ScalingRun] = []
    bar = progress(total=len(counts), desc="ddp scaling", unit="run", disable=quiet)
    for k in counts:
        cmd = pretrain_command(data=data, out=out / str(k) / "model.pt", processes=k,
                               per_rank_batch=global_batch // k, epochs=epochs, device=device, seed=seed, arch=arch,
                               windows_per_epoch=windows_per_epoch, config=config, compile_model=compile_model)
        r = run_one(cmd, out=out / str(k) / "model.pt", processes=k, env=env)
        if (r.world_size, r.per_rank_batch) != (k, global_batch // k):
            raise DDPScalingError(f"{r.checkpoint}: trained with {r.world_size} process(es) at per-rank batch "
                                  f"{r.per_rank_batch}, not {k} at {global_batch // k}")
        wps, _ = steady_windows_per_s(r.log)
        line = (f"ddp-scaling: {k} process(es), per-rank batch {r.per_rank_batch}: {r.wall_s:.1f} s, "
                f"{wps:,.0f} windows/s, final val_loss {r.log[-1].get('val_loss', float('nan')):.4g}")
        if not quiet:
            bar.write(line, file=sys.stderr)
        bar.update(1)
        runs.append(r)
    bar.close()

    base = runs[0]
    base_final = base.log[-1].get("val_loss")
    if target_val_loss is not None:
        target, target_source = float(target_val_loss), "--target-val-loss"
    elif base_final is not None:
        target = base_final * TARGET_FACTOR
        target_source = f"the {base.processes}-process run's final val_loss x {TARGET_FACTOR}"
    else:
        target, target_source = None, "none (the runs did not validate)"
    rows = scaling_rows(runs, target=target)
    _, steady = steady_windows_per_s(base.log)
    hw = hardware()
    gpus = _gpu_names(max(counts)) if device == "cuda" else []
    summary: Summary = {
        "benchmark": "ddp-scaling", "device": device, "backend": "nccl" if device == "cuda" else "gloo",
        "data": str(Path(data).resolve()), "data_manifest_hash": base.summary.get("data_manifest_hash"),
        "arch": base.summary.get("arch"), "parameters": base.summary.get("parameters"),
        "global_batch": global_batch, "epochs": epochs, "seed": seed, "windows_per_epoch": windows_per_epoch,
        "baseline_processes": base.processes,
        "windows_per_s_over": steady,
        "efficiency": f"windows_per_s(k) / ((k / {base.processes}) * windows_per_s({base.processes}))",
        "target_val_loss": target, "target_source": target_source,
        "time_to_target": "cumulative training seconds (validation and checkpointing excluded) through the "
                          "first epoch with val_loss <= target",
        "rows": rows,
        "runs": [{"processes": r.processes, "per_rank_batch": r.per_rank_batch, "world_size": r.world_size,
                  "checkpoint": r.checkpoint, "wall_s": r.wall_s, "data_path": r.summary.get("data_path"),
                  "command": r.command, "log": r.log, "summary": r.summary} for r in runs],
        "environment": {k: v for k, v in sorted(env.items()) if k.startswith(ENV_PREFIXES) or k == "OMP_NUM_THREADS"},
        "environment_set_by_bench": added,
        "gpus": gpus, "cuda": torch.version.cuda, "nccl": _nccl_version() if device == "cuda" else None,
        "hardware": hw,
    }
    if plot is not None:
        where = gpus[0] if gpus else hw["cpu"]
        plot_ddp_scaling(runs, rows, plot, target=target,
                         title=f"data-parallel pretraining, global batch {global_batch}, {device} ({where})")
        summary["plot"] = str(plot)
    return summary


# --- the plot -----------------------------------------------------------------------------------------


def plot_ddp_scaling(runs: Sequence[ScalingRun], rows: Sequence[JSONObject], path: str | Path, *,
                     target: float | None, title: str) -> None:
    """Windows/s and efficiency vs process count; every run's val-loss curve vs epoch and vs training time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ks = [r["processes"] for r in rows]
    wps = [r["windows_per_s"] for r in rows]
    ax = axes[0, 0]
    ax.plot(ks, wps, "o-", label="measured")
    ax.plot(ks, [wps[0] * k / ks[0] for k in ks], "k:", label="linear")
    ax.set_xlabel("processes")
    ax.set_ylabel("windows/s (steady state)")
    ax.set_xticks(ks)
    ax.legend()
    ax.set_title("throughput")
    ax = axes[0, 1]
    ax.plot(ks, [r["efficiency"] for r in rows], "o-")
    ax.axhline(1.0, color="k", ls=":", lw=0.8)
    ax.set_ylim(0.0, max(1.1, max(r["efficiency"] for r in rows) * 1.05))
    ax.set_xlabel("processes")
    ax.set_ylabel("scaling efficiency")
    ax.set_xticks(ks)
    ax.set_title("efficiency")
    for r in sorted(runs, key=lambda r: r.processes):
        val = [(x["epoch"], x["val_loss"]) for x in r.log if x.get("val_loss") is not None]
        if not val:
            continue
        elapsed, t = 0.0, {}
        for x in r.log:
            elapsed += x["seconds"]
            t[x["epoch"]] = elapsed
        axes[1, 0].plot([e for e, _ in val], [v for _, v in val], "o-", label=f"{r.processes} process(es)")
        axes[1, 1].plot([t[e] for e, _ in val], [v for _, v in val], "o-", label=f"{r.processes} process(es)")
    axes[1, 0].xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    for ax, xlabel in ((axes[1, 0], "epoch"), (axes[1, 1], "training time [s] (validation excluded)")):
        if target is not None:
            ax.axhline(target, color="k", ls="--", lw=0.8, label="target")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("validation loss")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    axes[1, 0].set_title("validation loss vs epoch")
    axes[1, 1].set_title("validation loss vs training time")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
