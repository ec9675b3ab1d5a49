"""The trainer shared by pretraining and fine-tuning: ``optcar pretrain --data DIR --arch A --out CKPT``.

Read it top to bottom:

1. ``TrainConfig`` holds every knob (a dataclass, YAML-loadable; the flags of ``commands.pretrain``
   override it).
2. ``train`` opens the corpus, splits its trajectories into train and validation, builds the model
   (or loads ``init`` for fine-tuning), computes the normalisation statistics from a sample of
   training windows, and wraps the model in DistributedDataParallel when started by ``torchrun``.
3. Each epoch draws shuffled windows (``data.windows.WindowSampler``, disjoint per rank), runs
   AdamW with a linear warm-up then cosine annealing (per step), bf16 autocast on CUDA and
   gradient clipping, and reports loss and windows/s on a progress bar.
4. After each epoch it validates (ADE/FDE of position and yaw at horizons 10/25/50), then rank 0
   writes the checkpoint (``models.checkpoint``), the resume state next to it
   (``CKPT.train-state.pt``), a JSON line in ``CKPT.log.jsonl`` and the loss curve ``CKPT.loss.png``.

The loss is the paper's (appendix A): ``lambda_p * sum_k |dp^_k - dp_k|^2 + lambda_q * sum_k
d_geo(dq^_k, dq_k)`` for the forward models; IKD regresses the actions. ``--resume`` continues an
interrupted run from its last completed epoch, with the same optimizer, schedule and data order.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, cast

import numpy as np
import torch
import torch.distributed as dist

from . import metrics
from .config import record_to_mapping
from .data.store import open_corpus
from .data.windows import ResidentCorpus, ResidentWindowSampler, Window, WindowIndex, WindowSampler, make_windows
from .defaults import resolve_device
from .geometry import integrate, yaw_from_quat
from .models.checkpoint import load_checkpoint, save_checkpoint
from .models.fkd import FKDConfig, KinodynamicModel, build_model, compute_normalisation, parameter_count
from .models.loss import fkd_loss, ikd_loss
from .summary import Summary, progress

__all__ = ["COMPILE_MODES", "TrainConfig", "DistContext", "train", "evaluate", "validate", "validation_split",
           "window_loss", "lr_factor", "resolve_train_device", "sidecar", "EpochRecord"]

VAL_HORIZONS = (10, 25, 50)

# One epoch's line of the training log (``CKPT.log.jsonl``): ``epoch`` (an int), ``train_loss``, ``lr``,
# ``windows_per_s``, ``seconds`` and, with validation, ``val_loss`` and ``validate``'s errors; all numbers.
EpochRecord = dict[str, float]


COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


@dataclass(frozen=True)
class TrainConfig:
    model: FKDConfig = field(default_factory=FKDConfig)
    epochs: int = 10
    batch_size: int = 4096
    lr: float = 1e-3
    weight_decay: float = 1e-2
    warmup_fraction: float = 0.05  # of all optimizer steps
    min_lr_fraction: float = 0.0   # the cosine ends at lr * min_lr_fraction
    grad_clip: float = 1.0
    lambda_p: float = 1.0
    lambda_q: float = 0.3
    val_fraction: float = 0.05
    max_val_windows: int = 65536
    windows_per_epoch: int = 0     # 0: every training window once per epoch; else a random subset
    stride: int = 1
    norm_windows: int = 8192
    seed: int = 0
    bf16: bool = True              # autocast to bfloat16 on CUDA (ignored on CPU)
    compile: bool = False
    # torch.compile's mode with compile: default, reduce-overhead, max-autotune(-no-cudagraphs)
    compile_mode: str = "default"
    prefetch: int = 2
    resident: bool | None = None   # copy the corpus into device memory; None: when it fits on a GPU

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "stride", "norm_windows", "max_val_windows"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.windows_per_epoch < 0:
            raise ValueError(f"TrainConfig.windows_per_epoch must be >= 0, got {self.windows_per_epoch!r}")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"TrainConfig.{name} must be positive, got {getattr(self, name)!r}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"TrainConfig.compile_mode must be one of {', '.join(COMPILE_MODES)}, "
                             f"got {self.compile_mode!r}")
        for name in ("warmup_fraction", "min_lr_fraction", "val_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"TrainConfig.{name} must be in [0, 1), got {getattr(self, name)!r}")


def lr_factor(step: int, total: int, warmup: int, floor: float) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine from 1 down to ``floor`` at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress_ = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress_))


# --- distributed set-up -------------------------------------------------------------------------------


@dataclass(frozen=True)
class DistContext:
    """This process's place in a DDP run (``torchrun``'s RANK, WORLD_SIZE, LOCAL_RANK); one process by default."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device: str) -> DistContext:
    """Join the process group that ``torchrun`` describes in the environment (NCCL on GPUs, gloo on CPU)."""
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) == 1:
        return DistContext()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


def resolve_train_device(device: str, ctx: DistContext) -> torch.device:
    """The training device: ``defaults.resolve_device`` checks the name (a bad one or an absent CUDA is a
    ``ValueError``); a bare ``cuda`` (or ``auto`` on CUDA) gets its index, this process's GPU under DDP
    (``cuda:LOCAL_RANK``) and the current one otherwise (``torch.cuda.set_device`` and
    ``mem_get_info`` refuse a device without one); a CUDA device becomes the current one."""
    dev = resolve_device(device, label="--device")
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", ctx.local_rank if ctx.world > 1 else torch.cuda.current_device())
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return dev


def _all_mean(values: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    if ctx.world > 1:
        values = values.clone()
        dist.all_reduce(values)
        values /= ctx.world
    return values


# --- one batch ----------------------------------------------------------------------------------------


def window_loss(model: Callable[..., Any], arch: str, w: Window, cfg: TrainConfig) -> torch.Tensor:
    """The training loss of one batch of windows: the IKD's on future actions, or the FKD's on future
    states (the trainer, ``bench train`` and the tests compute it here)."""
    if arch == "ikd":
        pred = model(w.history_states, w.history_actions, w.current_state, w.future_states)
        return ikd_loss(pred, w.future_actions)
    pred = model(w.history_states, w.history_actions, w.current_state, w.future_actions)
    return fkd_loss(pred.dp, pred.dq, w.target_dp, w.target_dq, lambda_p=cfg.lambda_p, lambda_q=cfg.lambda_q).total


@torch.no_grad()
def evaluate(model: KinodynamicModel, w: Window, *,
             horizons: tuple[int, ...] = VAL_HORIZONS) -> dict[str, torch.Tensor]:
    """Per-window errors at each horizon, as tensors of shape ``(B,)`` (no host sync).

    Forward models: ``ade_pos_h``/``fde_pos_h`` (m) over the first ``h`` steps of the trajectory in
    the current body frame, ``ade_yaw_h``/``fde_yaw_h`` (rad), by ``metrics.horizon_errors``. IKD:
    ``mae_v_h`` and ``mae_steer_h``. The horizons are ``metrics.fitting_horizons`` of the windows.
    """
    arch = model.config.arch
    horizons = metrics.fitting_horizons(horizons, w.future_actions.shape[1])
    if arch == "ikd":
        err = (model(w.history_states, w.history_actions, w.current_state, w.future_states).float()
               - w.future_actions).abs()
        return {**metrics.horizon_means(err[..., 0], horizons, name="mae_v"),
                **metrics.horizon_means(err[..., 1], horizons, name="mae_steer")}
    pred = model(w.history_states, w.history_actions, w.current_state, w.future_actions)
    true_p, true_q = integrate(w.target_dp, w.target_dq)
    pos_err = metrics.position_errors(pred.positions.float(), true_p[:, 1:])
    yaw_err = metrics.yaw_errors(yaw_from_quat(pred.quaternions.float()), yaw_from_quat(true_q[:, 1:]))
    return metrics.horizon_errors(pos_err, yaw_err, horizons)


def validate(model: KinodynamicModel, sampler: WindowSampler, cfg: TrainConfig, ctx: DistContext,
             autocast: torch.autocast) -> dict[str, float]:
    """Mean validation loss and ``evaluate`` errors over this rank's windows, averaged over ranks.

    The sums stay on the sampler's device (``metrics.RunningMeans``) until the one all-reduce.
    """
    model.eval()
    running = metrics.RunningMeans()
    with torch.no_grad():
        for w in sampler:
            with autocast:
                loss = window_loss(model, cfg.model.arch, w, cfg)
            running.add(w.current_state.shape[0], evaluate(model, w), batch_means={"val_loss": loss})
    model.train()
    if not running.windows:
        return {}
    names, totals = running.totals()
    if ctx.world > 1:
        dist.all_reduce(totals)
    return metrics.RunningMeans.means_of(names, totals)


# --- files --------------------------------------------------------------------------------------------


def validation_split(index: WindowIndex, cfg: TrainConfig) -> tuple[WindowIndex, WindowIndex]:
    """The training and validation windows: ``index.split(val_fraction, seed)`` by trajectory, the
    validation part then cut to whole trajectories holding at most about ``max_val_windows`` windows
    (fewer in a short, padded one)."""
    train_index, val_index = index.split(cfg.val_fraction, seed=cfg.seed)
    if len(val_index) > cfg.max_val_windows:
        keep = max(1, int(np.searchsorted(val_index.cumulative[1:], cfg.max_val_windows, side="right")))
        val_index = val_index.subset(val_index.trajectories[:keep])
    return train_index, val_index


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def sidecar(out: Path, suffix: str) -> Path:
    """A file beside checkpoint ``out``: ``model.pt`` with ``.log.jsonl`` is ``model.pt.log.jsonl``."""
    return out.with_name(out.name + suffix)


def _plot_losses(log: list[EpochRecord], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in log]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(epochs, [r["train_loss"] for r in log], "o-", label="train")
    if all("val_loss" in r for r in log):
        a.plot(epochs, [r["val_loss"] for r in log], "s-", label="validation")
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_ylabel("loss")
    a.legend()
    a.set_title("loss")
    keys = sorted({k for r in log for k in r if k.startswith(("ade_pos_", "mae_v_"))},
                  key=lambda k: int(k.rsplit("_", 1)[1]))
    for k in keys:
        b.plot(epochs, [r.get(k, float("nan")) for r in log], "o-", label=k)
    b.set_xlabel("epoch")
    b.set_ylabel("validation error")
    b.set_yscale("log")
    if keys:
        b.legend()
    b.set_title("validation")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- the loop -----------------------------------------------------------------------------------------


def train(cfg: TrainConfig, *, data: str | Path, out: str | Path, device: str = "auto", init: str | Path | None = None,
          resume: bool = False, quiet: bool = False, stop_after_epochs: int | None = None,
          stop_after_seconds: float | None = None) -> Summary:
    """Train ``cfg.model`` on the corpus at ``data`` and write the checkpoint ``out``; returns the summary.

    ``stop_after_epochs`` ends the run early as an interruption would (the schedule still spans
    ``cfg.epochs``), so that ``resume=True`` can continue it. ``stop_after_seconds`` does the same at
    the end of the last epoch that can finish within that many seconds of the loop's start (judged by
    the epoch just run), so that a machine lent for minutes at a time trains in resumable chunks.
    """
    out = Path(out)
    ctx = _init_distributed(device if device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    dev = resolve_train_device(device, ctx)
    torch.manual_seed(cfg.seed + ctx.rank)
    corpus = open_corpus(data)
    index = WindowIndex(corpus, history=cfg.model.history, horizon=cfg.model.horizon, stride=cfg.stride)
    train_index, val_index = validation_split(index, cfg)
    if len(train_index) == 0:
        raise ValueError(f"{data}: no training windows (corpus has {corpus.n_trajectories} trajectories)")

    state_path = sidecar(out, ".train-state.pt")
    log_path = sidecar(out, ".log.jsonl")
    start_epoch = 0
    log: list[EpochRecord] = []
    if resume:
        if not (out.is_file() and state_path.is_file()):
            raise ValueError(f"--resume: {out} or {state_path} is missing; nothing to resume")
        model, _ = load_checkpoint(out, expect_arch=cfg.model.arch)
        if model.config != cfg.model:
            raise ValueError(f"--resume: {out} was trained with {model.config}, not {cfg.model}")
    elif init is not None:
        model, _ = load_checkpoint(init, expect_arch=cfg.model.arch)
        if (model.config.history, model.config.horizon) != (cfg.model.history, cfg.model.horizon):
            raise ValueError(f"--init {init}: history/horizon {model.config.history}/{model.config.horizon} "
                             f"differ from the config's {cfg.model.history}/{cfg.model.horizon}")
        cfg = dataclasses.replace(cfg, model=model.config)
    else:
        model = build_model(cfg.model)
        rng = np.random.default_rng(cfg.seed)
        sample = rng.choice(len(train_index), size=min(cfg.norm_windows, len(train_index)), replace=False)
        w = make_windows(corpus, train_index, np.sort(sample))
        if cfg.model.arch == "ikd":
            stats = compute_normalisation(w.history_states, w.history_actions, w.current_state, w.future_actions,
                                          future_states=w.future_states)
        else:
            stats = compute_normalisation(w.history_states, w.history_actions, w.current_state, w.future_actions,
                                          w.target_dp, w.target_dq)
        model.set_normalisation(stats)
    model = model.to(dev).train()
    net: Callable[..., Any] = model  # the model, or its DDP wrapper, or torch.compile's function
    if ctx.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    if cfg.compile:
        net = torch.compile(net, mode=cfg.compile_mode)

    resident = cfg.resident if cfg.resident is not None else (dev.type == "cuda" and ResidentCorpus.fits(corpus, dev))
    if resident:
        copy = ResidentCorpus(corpus, dev)

        def sampler(index: WindowIndex, **kw: Any) -> WindowSampler:
            return ResidentWindowSampler(copy, index, rank=ctx.rank, world_size=ctx.world, **kw)
    else:
        def sampler(index: WindowIndex, **kw: Any) -> WindowSampler:
            return WindowSampler(corpus, index, device=dev, prefetch=cfg.prefetch, rank=ctx.rank,
                                 world_size=ctx.world, **kw)

    train_sampler = sampler(train_index, batch_size=cfg.batch_size, seed=cfg.seed, drop_last=True)
    if len(train_sampler) == 0:  # fewer windows than one batch: train on what there is
        train_sampler = sampler(train_index, batch_size=cfg.batch_size, seed=cfg.seed, drop_last=False)
    val_sampler = None
    if len(val_index) >= ctx.world:
        val_sampler = sampler(val_index, batch_size=cfg.batch_size, shuffle=False)
    steps_per_epoch = len(train_sampler)
    if cfg.windows_per_epoch:
        steps_per_epoch = min(steps_per_epoch, max(1, cfg.windows_per_epoch // (cfg.batch_size * ctx.world)))
    total_steps = steps_per_epoch * cfg.epochs
    warmup = max(1, int(cfg.warmup_fraction * total_steps))
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    for name, p in model.named_parameters():
        (no_decay if p.ndim < 2 else decay).append(p)
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr,
                                  fused=dev.type == "cuda")
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total_steps, warmup, cfg.min_lr_fraction))
    if resume:
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch = int(state["epoch"])
        log = ([json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
               if log_path.is_file() else [])
        log = [r for r in log if r["epoch"] <= start_epoch]

    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=cfg.bf16 and dev.type == "cuda")
    show = ctx.main and not quiet
    started = time.perf_counter()
    windows_seen = 0
    last_epoch = cfg.epochs if stop_after_epochs is None else min(cfg.epochs, stop_after_epochs)
    for epoch in range(start_epoch, last_epoch):
        train_sampler.set_epoch(epoch)
        loss_sum = torch.zeros((), device=dev)
        bar = progress(total=steps_per_epoch, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", disable=not show)
        t0 = time.perf_counter()
        n_windows = 0
        for step, w in enumerate(train_sampler):
            if step >= steps_per_epoch:
                break
            with autocast:
                loss = window_loss(net, cfg.model.arch, w, cfg)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            loss_sum += loss.detach()
            n_windows += w.current_state.shape[0]
            if show and (step % 10 == 0 or step == steps_per_epoch - 1):
                elapsed = time.perf_counter() - t0
                bar.set_postfix(loss=f"{loss.item():.4g}",
                                windows_per_s=f"{n_windows * ctx.world / max(elapsed, 1e-9):,.0f}")
            bar.update(1)
        bar.close()
        epoch_seconds = time.perf_counter() - t0
        windows_seen += n_windows * ctx.world
        train_loss = float(_all_mean(loss_sum / max(1, steps_per_epoch), ctx))
        lr = cast(float, scheduler.get_last_lr()[0])  # a float: the optimizer's lr is TrainConfig.lr, not a tensor
        record: EpochRecord = {"epoch": epoch + 1, "train_loss": train_loss, "lr": lr,
                               "windows_per_s": n_windows * ctx.world / max(epoch_seconds, 1e-9),
                               "seconds": epoch_seconds}
        if val_sampler is not None:
            record.update(validate(model, val_sampler, cfg, ctx, autocast))
        log.append(record)
        if ctx.main:
            metadata = {"data_manifest_hash": corpus.manifest_hash, "data": str(Path(data).resolve()),
                        "git_commit": _git_commit(), "epochs": epoch + 1, "train_config": record_to_mapping(cfg),
                        "losses": [{k: r[k] for k in ("epoch", "train_loss", "val_loss") if k in r} for r in log],
                        "init": str(init) if init else None, "world_size": ctx.world}
            save_checkpoint(out, model, metadata=metadata)
            torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "epoch": epoch + 1},
                       state_path)
            log_path.write_text("".join(json.dumps(r) + "\n" for r in log))
            _plot_losses(log, sidecar(out, ".loss.png"))
        if ctx.world > 1:
            dist.barrier()
        if stop_after_seconds is not None and epoch + 1 < last_epoch:
            late = time.perf_counter() - started + epoch_seconds > stop_after_seconds
            if _all_mean(torch.tensor(float(late), device=dev), ctx) > 0.0:  # every rank stops together
                break

    summary = {"command": "pretrain", "arch": cfg.model.arch, "out": str(out), "parameters": parameter_count(model),
               "epochs": cfg.epochs, "epochs_done": log[-1]["epoch"] if log else 0,
               "resumed_from_epoch": start_epoch if resume else None,
               "train_windows": len(train_index), "val_windows": len(val_index), "world_size": ctx.world,
               "device": str(dev), "data_path": "resident" if resident else "memory-mapped",
               "seconds": time.perf_counter() - started,
               "windows_per_s": windows_seen / max(time.perf_counter() - started, 1e-9),
               "first": log[0] if log else None, "last": log[-1] if log else None,
               "log": str(log_path), "plot": str(sidecar(out, ".loss.png")), "data_manifest_hash": corpus.manifest_hash}
    return summary
