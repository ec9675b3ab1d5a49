"""``optcar finetune``: fine-tune a pretrained model with a named recipe (``finetune``)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Mapping

from ..finetune import RECIPES, finetune
from ..summary import emit, format_table

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--init", required=True, type=Path, metavar="CKPT",
                        help="pretrained checkpoint (.pt) to start from")
    parser.add_argument("--data", required=True, nargs="+", type=Path, metavar="DIR",
                        help="corpus directories: optcar bag to-dataset (real), optcar synth (synthetic)")
    parser.add_argument("--out", required=True, type=Path, metavar="CKPT", help="checkpoint file to write (.pt)")
    parser.add_argument("--recipe", choices=tuple(RECIPES), default="ft-rs",
                        help="; ".join(f"{r.name}: {r.description}" for r in RECIPES.values()))
    parser.add_argument("--config", type=Path, default=None, help="TrainConfig YAML; flags below override it")
    for name, kind in (("epochs", int), ("lr", float), ("batch-size", int), ("windows-per-epoch", int)):
        parser.add_argument(f"--{name}", type=kind, default=None)
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run of --out")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _text(summary: Mapping[str, Any]) -> str:
    t = summary["train"]
    lines = [f"fine-tuned {summary['arch']} from {summary['init']} with recipe {summary['recipe']} for "
             f"{t['epochs']} epochs on {t['train_windows']:,} windows ({summary['train_data']}) on {t['device']}", ""]
    lines.append(format_table([{k: s.get(k, "") for k in ("path", "kind", "trajectories", "windows", "real_minutes")}
                               for s in summary["data"]],
                              ["path", "kind", "trajectories", "windows", "real_minutes"]))
    v = summary["validation"]
    if v["before"]:
        rows = [{"metric": k, "before": b, "after": v["after"].get(k, ""),
                 "change": f"{100 * v['change'][k]:+.1f}%" if k in v["change"] else ""}
                for k, b in v["before"].items()]
        lines += ["", f"held-out validation ({v['windows']:,} windows of {v['trajectories']} trajectories)",
                  format_table(rows, ["metric", "before", "after", "change"])]
    for source, g in v.get("by_source", {}).items():
        rows = [{"metric": k, "before": b, "after": g["after"].get(k, "")} for k, b in g["before"].items()
                if k.startswith(("ade_pos", "fde_pos", "mae_"))]
        lines += ["", f"held-out {source} ({g['windows']:,} windows)",
                  format_table(rows, ["metric", "before", "after"])]
    lines += ["", f"checkpoint: {summary['out']}", f"log: {t['log']}", f"plot: {t['plot']}"]
    lines += [f"warning: {w}" for w in summary["warnings"]]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    overrides = {k: getattr(args, k) for k in ("epochs", "lr", "batch_size", "windows_per_epoch")
                 if getattr(args, k) is not None}
    summary = finetune(init=args.init, data=args.data, out=args.out, recipe=args.recipe, overrides=overrides,
                       resume=args.resume, device=args.device, config=args.config)
    if "RANK" in os.environ and int(os.environ["RANK"]) != 0:
        return 0
    emit(summary, as_json=args.json, text=_text(summary))
    return 0
