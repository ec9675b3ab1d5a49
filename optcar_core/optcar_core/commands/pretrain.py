"""``optcar pretrain``: train an FKD/IKD model on a corpus (``train.train``; torchrun for several processes)."""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from ..config import ConfigError, load_record
from ..models.fkd import ARCHS, FKDConfig
from ..summary import emit, format_table
from ..train import COMPILE_MODES, TrainConfig, train

__all__ = ["add_arguments", "config_from_args", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="corpus directory (optcar generate)")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint file to write (.pt)")
    parser.add_argument("--arch", choices=ARCHS, default=None, help="model architecture (default optcar)")
    parser.add_argument("--config", type=Path, default=None, help="TrainConfig YAML; flags below override it")
    parser.add_argument("--init", type=Path, default=None, help="start from this checkpoint (fine-tuning)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run of --out")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda (torchrun: one GPU per process)")
    for name, kind in (("epochs", int), ("batch-size", int), ("lr", float), ("weight-decay", float),
                       ("val-fraction", float), ("windows-per-epoch", int), ("stride", int), ("seed", int),
                       ("history", int), ("horizon", int), ("d-model", int)):
        parser.add_argument(f"--{name}", type=kind, default=None)
    parser.add_argument("--stop-after-seconds", type=float, default=None,
                        help="end after the last epoch that fits this many seconds; continue with --resume")
    parser.add_argument("--compile", action="store_true", help="torch.compile the model")
    parser.add_argument("--compile-mode", default=None, choices=COMPILE_MODES,
                        help="torch.compile mode (implies --compile); `optcar bench train` compares them")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    cfg = load_record(TrainConfig, args.config) if args.config else TrainConfig()
    model_changes = {k: v for k, v in (("arch", args.arch), ("history", args.history), ("horizon", args.horizon),
                                       ("d_model", args.d_model)) if v is not None}
    if args.arch is not None:  # a new model of that arch: an IKD reads no history commands (FKDConfig.for_arch)
        model_changes["history_actions"] = FKDConfig.for_arch(args.arch).history_actions
    changes = {k.replace("-", "_"): getattr(args, k.replace("-", "_")) for k in
               ("epochs", "batch_size", "lr", "weight_decay", "val_fraction", "windows_per_epoch", "stride", "seed")
               if getattr(args, k) is not None}
    if args.compile or args.compile_mode:
        changes["compile"] = True
    if args.compile_mode:
        changes["compile_mode"] = args.compile_mode
    try:
        return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **model_changes), **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"optcar pretrain: {exc}") from exc


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    summary = train(cfg, data=args.data, out=args.out, device=args.device, init=args.init, resume=args.resume,
                    stop_after_seconds=args.stop_after_seconds)
    if "RANK" in os.environ and int(os.environ["RANK"]) != 0:
        return 0
    last = summary["last"] or {}
    rows = [{"metric": k, "value": v} for k, v in last.items() if k != "epoch"]
    text = (f"trained {summary['arch']} ({summary['parameters']:,} parameters) for {summary['epochs']} epochs on "
            f"{summary['train_windows']:,} windows, {summary['world_size']} process(es) on {summary['device']}\n"
            + format_table(rows, ["metric", "value"])
            + f"\n\ncheckpoint: {summary['out']}\nlog: {summary['log']}\nplot: {summary['plot']}")
    emit(summary, as_json=args.json, text=text)
    return 0
