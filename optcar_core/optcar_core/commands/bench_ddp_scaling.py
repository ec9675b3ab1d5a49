"""``optcar bench ddp-scaling``: data-parallel pretraining vs process count, with a plot (``ddp_scaling``)."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..ddp_scaling import TARGET_FACTOR, bench_ddp_scaling
from ..summary import emit, format_table

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="corpus directory (optcar generate)")
    parser.add_argument("--processes", nargs="+", type=int, default=[1, 2, 4, 8],
                        help="process counts (one GPU or CPU core each)")
    parser.add_argument("--global-batch", type=int, default=4096, help="windows per optimizer step, all ranks")
    parser.add_argument("--epochs", type=int, default=3, help="epochs per run (>= 2 for a steady-state figure)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", choices=["cuda", "cpu"],
                        help="cuda: NCCL, one GPU per process; cpu: gloo")
    parser.add_argument("--target-val-loss", type=float, default=None,
                        help=f"default: the smallest count's final val_loss x {TARGET_FACTOR}")
    parser.add_argument("--arch", default=None, choices=["optcar", "anycar", "nocontext", "ikd"])
    parser.add_argument("--windows-per-epoch", type=int, default=None, help="passed to pretrain")
    parser.add_argument("--config", type=Path, default=None, help="TrainConfig YAML passed to pretrain")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compile", action="store_true", help="torch.compile the model (passed to pretrain)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/optcar-ddp-scaling"),
                        help="runs go to OUT/k/model.pt; the summary to OUT/ddp-scaling.json")
    parser.add_argument("--plot", type=Path, default=None, help="scaling plot (default OUT/ddp-scaling.png)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    plot = args.plot if args.plot is not None else args.out / "ddp-scaling.png"
    summary = bench_ddp_scaling(data=args.data, processes=args.processes, global_batch=args.global_batch,
                                epochs=args.epochs, device=args.device, out=args.out, seed=args.seed, arch=args.arch,
                                windows_per_epoch=args.windows_per_epoch, target_val_loss=args.target_val_loss,
                                config=args.config, compile_model=args.compile, plot=plot)
    with open(args.out / "ddp-scaling.json", "w") as f:
        emit(summary, as_json=True, stream=f)
    hw = f"{', '.join(sorted(set(summary['gpus'])))}" if summary["gpus"] else summary["hardware"]["cpu"]
    text = (format_table(summary["rows"], ["processes", "per_rank_batch", "windows_per_s", "efficiency",
                                           "epoch_to_target", "seconds_to_target", "final_val_loss",
                                           "max_rel_val_loss_diff"])
            + f"\n\nglobal batch {summary['global_batch']}, {summary['epochs']} epochs, {summary['backend']} on {hw}"
            + f"\nwindows/s over {summary['windows_per_s_over']}"
            + f"\ntarget val_loss {summary['target_val_loss']} ({summary['target_source']})"
            + "".join(f"\n{k}={v}" for k, v in summary["environment"].items())
            + f"\nplot: {summary.get('plot')}\nsummary: {args.out / 'ddp-scaling.json'}")
    emit(summary, as_json=args.json, text=text)
    return 0
