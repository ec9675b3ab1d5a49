"""``optcar bench soak``: the ROS stack in lockstep for N minutes, its memory and loop time (``soak``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..soak import run_soak
from ..summary import emit

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, required=True, help="wall-clock minutes to run")
    parser.add_argument("--out", type=Path, required=True, help="new folder: soak.csv, loop.csv, soak.png, soak.json")
    parser.add_argument("--model", default="dbm", help="the controller's model (dbm, a shipped name, a .pt)")
    parser.add_argument("--samples", type=int, default=None, help="MPPI samples K (default: sim.yaml's)")
    parser.add_argument("--terrain", default="road")
    parser.add_argument("--speed", type=float, default=4.0)
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between RSS samples")
    parser.add_argument("--warmup", type=float, default=0.1, help="fraction of the run left out of the slopes")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    s = run_soak(minutes=args.minutes, out=args.out, model=args.model, samples=args.samples, terrain=args.terrain,
                 speed=args.speed, interval=args.interval, warmup=args.warmup, quiet=args.quiet)
    lines = [f"soak: {s['wall_s']:.0f} s wall, {s['simulated_s'] or 0:.0f} s simulated, {s['steps']} steps, "
             f"TTE {s['tte_m']}"]
    lines += [f"  {name}: RSS {p['rss_mib_first']:.0f} -> {p['rss_mib_last']:.0f} MiB "
              f"({p['rss_mib_slope_per_hour']:+.1f} MiB/h after the warm-up)" for name, p in s["processes"].items()]
    if "loop_p50_ms_first_quarter" in s:
        lines.append(f"  loop p50 {s['loop_p50_ms_first_quarter']:.1f} -> {s['loop_p50_ms_last_quarter']:.1f} ms, "
                     f"p99 {s['loop_p99_ms_first_quarter']:.1f} -> {s['loop_p99_ms_last_quarter']:.1f} ms "
                     "(first -> last quarter)")
    emit(s, as_json=args.json, text="\n".join(lines))
    return 0
