"""``optcar replay``: offline evaluation along a recorded bag (``eval.replay``): open-loop errors, would-be commands."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from ..defaults import DT
from ..eval.open_loop import DEFAULT_HORIZONS, DEFAULT_SPEED_BINS, format_report
from ..eval.replay import ReplayConfig, replay_bag
from ..summary import emit, format_table

__all__ = ["format_text", "add_arguments", "run"]


def format_text(summary: dict[str, Any]) -> str:
    """The terminal summary: ``eval.open_loop.format_report``'s tables, the commands, the files."""
    text = format_report(summary)
    cmd = summary.get("commands")
    if cmd is not None:
        text += "\n\nwould-be commands (" + f"{cmd['controller']}, K = {cmd['samples']}, levels {cmd['levels']})\n"
        text += format_table([{"instants": cmd["instants"], "driven": cmd["ok"], "mae_v_cmd [m/s]": cmd["mae_v_cmd"],
                               "mae_steer [rad]": cmd["mae_steer"]}],
                             ["instants", "driven", "mae_v_cmd [m/s]", "mae_steer [rad]"])
    if summary.get("report"):
        text += f"\n\nreport: {summary['report']}"
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="rosbag2 directory or .mcap file of a recorded drive")
    parser.add_argument("--model", action="append", default=[], type=Path, metavar="CKPT",
                        help="forward-model checkpoint (.pt); repeat for several, side by side")
    parser.add_argument("--out", required=True, type=Path, help="directory for report.md, the plots, summary.json")
    parser.add_argument("--dbm", default=None, metavar="PARAMS",
                        help="DBM parameters: vehicle preset, YAML path or plant:<terrain> "
                             "(default: plant:<terrain> with --terrain, else target)")
    parser.add_argument("--terrain", default=None, help="terrain of the drive (sets the default --dbm)")
    parser.add_argument("--stride", type=int, default=10, help="steps between open-loop instants")
    parser.add_argument("--horizons", nargs="+", type=int, default=list(DEFAULT_HORIZONS), help=f"steps of {DT:g} s")
    parser.add_argument("--speed-bins", nargs="+", type=float, default=list(DEFAULT_SPEED_BINS[:-1]),
                        help="bin edges in m/s; a last bin up to infinity is added")
    parser.add_argument("--block-seconds", type=float, default=5.0, help="time-block length of the breakdown")
    parser.add_argument("--samples", type=int, default=128, help="MPPI samples K of the would-be commands")
    parser.add_argument("--command-stride", type=int, default=50, help="steps between controller instants")
    parser.add_argument("--no-commands", action="store_true", help="skip the would-be commands")
    parser.add_argument("--controller-config", type=Path, default=None,
                        help="ControllerConfig YAML (reference, cost, MPPI); model, sysid and samples are replaced")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    edges = list(args.speed_bins)
    if not edges or edges[-1] != math.inf:
        edges.append(math.inf)
    config = ReplayConfig(stride=args.stride, horizons=tuple(args.horizons), speed_bins=tuple(edges),
                          block_seconds=args.block_seconds, samples=args.samples, command_stride=args.command_stride,
                          commands=not args.no_commands, device=args.device)
    summary = replay_bag(args.bag, checkpoints=args.model, dbm=args.dbm, terrain=args.terrain, config=config,
                         controller_config=args.controller_config, out_dir=args.out, show_progress=True)
    summary.pop("instant_list", None)
    if summary.get("commands"):
        summary["commands"].pop("steps", None)
    emit(summary, as_json=args.json, text=format_text(summary))
    return 0
