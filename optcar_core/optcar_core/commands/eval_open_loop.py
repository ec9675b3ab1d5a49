"""``optcar eval open-loop``: prediction errors of checkpoints on the same corpus windows (``eval.open_loop``)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..defaults import DT
from ..eval.open_loop import DEFAULT_HORIZONS, DEFAULT_SPEED_BINS, evaluate_open_loop, format_report, plot_open_loop
from ..summary import emit

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", nargs="+", required=True, type=Path, metavar="CKPT",
                        help="checkpoint files (.pt), evaluated side by side on the same windows")
    parser.add_argument("--data", required=True, type=Path, help="corpus directory (optcar generate)")
    parser.add_argument("--horizons", nargs="+", type=int, default=list(DEFAULT_HORIZONS), help=f"steps of {DT:g} s")
    parser.add_argument("--speed-bins", nargs="+", type=float, default=list(DEFAULT_SPEED_BINS[:-1]),
                        help="bin edges in m/s of the current speed; a last bin up to infinity is added")
    parser.add_argument("--split", choices=("all", "val"), default="all",
                        help="val: only the trajectories every checkpoint's training held out")
    parser.add_argument("--max-windows", type=int, default=50_000, help="random subset of this many (0: all)")
    parser.add_argument("--stride", type=int, default=5, help="steps between window starts")
    parser.add_argument("--batch-size", type=int, default=2048)
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1")
    parser.add_argument("--seed", type=int, default=0, help="seed of the window subset")
    parser.add_argument("--by-label", nargs="+", default=[], metavar="LABEL",
                        help="also break the errors down by these trajectory labels (e.g. model terrain)")
    parser.add_argument("--plot", type=Path, default=None, help="write error vs horizon per checkpoint (.png)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    edges = list(args.speed_bins)
    if not edges or edges[-1] != math.inf:
        edges.append(math.inf)
    summary = evaluate_open_loop(args.model, args.data, horizons=args.horizons, speed_bins=edges, split=args.split,
                                 max_windows=args.max_windows, stride=args.stride, batch_size=args.batch_size,
                                 device=args.device, seed=args.seed, by_label=args.by_label, show_progress=True)
    text = format_report(summary)
    if args.plot is not None:
        summary["plot"] = str(plot_open_loop(summary, args.plot))
        text += f"\n\nplot: {summary['plot']}"
    emit(summary, as_json=args.json, text=text)
    return 0
