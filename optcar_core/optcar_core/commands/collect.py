"""``optcar collect``: drive the terrain plant with a data-collection policy into a bag (``collect``)."""

from __future__ import annotations

import argparse
from typing import Any

from ..collect import CollectConfig, collect, load_collect_config
from ..summary import emit, format_table

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--terrain", required=True, help="terrain preset (road, vegetation_dirt, wet_grass_slope, "
                                                         "cart_pulling) or a terrain YAML path")
    parser.add_argument("--minutes", type=float, default=5.0, help="simulated driving time (default 5 min)")
    parser.add_argument("--out", required=True, help="the new bag (a rosbag2 MCAP directory; must not exist)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the driver and the odometry noise (default 0)")
    parser.add_argument("--max-speed", type=float, default=None,
                        help="top speed in m/s (default: the terrain's safe speed, see optcar_core.collect)")
    parser.add_argument("--config", default=None, help="YAML file of CollectConfig fields (overrides the defaults)")
    parser.add_argument("--plot", default=None, help="write a PNG of the drive (bird's-eye view and speed)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _text(s: dict[str, Any]) -> str:
    rows = [{"maneuver": m, "segments": s["maneuver_segments"][m], "seconds": s["maneuver_seconds"][m]}
            for m in s["maneuver_seconds"]]
    lines = [
        f"bag          {s['out']} ({s['odom_messages']:,} /odom, {s['cmd_messages']:,} /optcar/cmd messages)",
        f"terrain      {s['terrain']}, {s['seconds']:g} s simulated in {s['simulate_s']:.1f} s, seed {s['seed']}",
        f"speed        max {s['max_speed']:.2f} m/s, mean {s['mean_speed']:.2f} m/s (top {s['top_speed']:.2f}, "
        f"safe {s['safe_speed']:.2f})",
        f"lateral acc  max {s['max_lateral_accel']:.2f} m/s^2 (driver's limit {s['lateral_accel_limit']:.2f})",
        f"range        {s['max_distance_from_start']:.1f} m from the start at most",
    ]
    if s.get("plot"):
        lines.append(f"plot         {s['plot']}")
    return "\n".join(lines) + "\n\n" + format_table(rows, ["maneuver", "segments", "seconds"])


def run(args: argparse.Namespace) -> int:
    config = load_collect_config(args.config) if args.config else CollectConfig()
    summary = collect(args.out, terrain=args.terrain, minutes=args.minutes, seed=args.seed, config=config,
                      max_speed=args.max_speed, plot=args.plot, show_progress=not args.no_progress)
    emit(summary, as_json=args.json, text=_text(summary))
    return 0
