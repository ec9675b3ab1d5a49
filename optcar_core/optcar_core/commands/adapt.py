"""``optcar adapt``: bags -> sysid -> synthetic data -> fine-tuning -> report, in one command (``adapt``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..adapt import AdaptConfig, adapt
from ..finetune import RECIPES
from ..summary import emit, format_table

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bags", required=True, type=Path,
                        help="folder of bags (optcar collect, or recorded; per-terrain subfolders if unlabelled)")
    parser.add_argument("--init", required=True, type=Path, help="the pretrained checkpoint to specialise")
    parser.add_argument("--recipe", default="ft-rs", choices=tuple(RECIPES), help="the fine-tuning recipe")
    parser.add_argument("--out", required=True, type=Path, help="work and report folder (run again to resume)")
    parser.add_argument("--vehicle", default="target", help="DBM vehicle YAML: fixed parameters and sysid prior")
    parser.add_argument("--holdout", type=float, default=0.2, help="share of real trajectories held out (0.2)")
    parser.add_argument("--synth-windows", type=int, default=400_000, help="synthetic windows over all terrains")
    parser.add_argument("--synth-min-speed", type=float, default=None, metavar="V",
                        help="synthetic speed profiles from V to 8 m/s, forward only (default: the paper's -2 to 8)")
    parser.add_argument("--synth-max-speed", type=float, default=None, metavar="V",
                        help="synthetic speed profiles up to V m/s (default: the paper's 8)")
    parser.add_argument("--synth-envelope-factor", type=float, default=None, metavar="F",
                        help="synthetic turns within F times the lateral acceleration of each terrain's real "
                             "driving (default: the paper's steering, which the DBM turns at any acceleration)")
    parser.add_argument("--epochs", type=int, default=None, help="fine-tuning epochs (default: the recipe's 200)")
    parser.add_argument("--windows-per-epoch", type=int, default=None, help="fine-tuning windows per epoch (0: all)")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sysid-from", type=Path, default=None, metavar="DIR",
                        help="the --out of an earlier adapt run: terrains with the same training data take its fit")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--stop-after-seconds", type=float, default=None,
                        help="end the fine-tuning after the last whole epoch that fits; run again to continue")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    config = AdaptConfig(recipe=args.recipe, vehicle=args.vehicle, holdout=args.holdout,
                         synth_windows=args.synth_windows, synth_min_speed=args.synth_min_speed,
                         synth_max_speed=args.synth_max_speed,
                         synth_envelope_factor=args.synth_envelope_factor, epochs=args.epochs,
                         windows_per_epoch=args.windows_per_epoch, batch_size=args.batch_size, seed=args.seed)
    summary = adapt(bags=args.bags, init=args.init, out=args.out, config=config, device=args.device,
                    quiet=args.quiet or args.json, stop_after_seconds=args.stop_after_seconds,
                    sysid_from=args.sysid_from)
    if not summary["finished"]:
        emit(summary, as_json=args.json, text=f"adapt: stopped at the time budget; run again to continue ({args.out})")
        return 0
    rows = []
    for name, r in (summary["open_loop"] or {}).items():
        rows.append({"model": name, **{k: f"{v:.4g}" for k, v in r["overall"].items()
                                       if k in ("ade_pos_10", "ade_pos_50", "fde_pos_50")}})
    text = (f"adapted with recipe {summary['recipe']} on {', '.join(summary['terrains'])}: {summary['model']}\n"
            + (format_table(rows, ["model", "ade_pos_10", "ade_pos_50", "fde_pos_50"]) + "\n" if rows else "")
            + f"report: {summary['report']}\n"
            + (f"{len(summary['warnings'])} warning(s):\n  " + "\n  ".join(summary["warnings"])
               if summary["warnings"] else ""))
    emit(summary, as_json=args.json, text=text)
    return 0
