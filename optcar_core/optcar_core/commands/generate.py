"""``optcar generate``: simulate the pretraining corpus of randomised vehicles (``data.generate``)."""

from __future__ import annotations

import argparse
from typing import Any

from ..config import load_record
from ..data.generate import GenerateConfig, generate_corpus
from ..summary import emit

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output corpus directory")
    parser.add_argument("--vehicles", type=int, required=True, help="randomised vehicles (one trajectory each)")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each trajectory (default 10 s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda or cuda:N")
    parser.add_argument("--chunk", type=int, default=None,
                        help="vehicles simulated at once (default 4096 on CPU; on CUDA up to 1,048,576 within "
                             "about 16 GiB: 262,144 at 500 steps)")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                        help="torch.compile the control step (default: off; see optcar_core.data.generate)")
    parser.add_argument("--shard", type=int, default=1024, help="trajectories per shard (default 1024)")
    parser.add_argument("--config", default=None, help="YAML file of GenerateConfig fields (overrides the defaults)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing corpus in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _text(s: dict[str, Any]) -> str:
    def counts(d: dict[str, int]) -> str:
        return ", ".join(f"{k} {v:,}" for k, v in d.items())

    size = s["bytes"] / 2**20
    rows = [
        ("corpus", s["out"]),
        ("vehicles", f"{s['vehicles']:,} ({counts(s['models'])}; {counts(s['drivers'])})"),
        ("terrains", counts(s["terrains"])),
        ("trajectories", f"{s['trajectories']:,} x {s['steps']} states ({s['seconds']:g} s at dt {s['dt']} s), "
                         f"{s['shards']} shard(s)"),
        ("throughput", f"{s['vehicle_steps_per_s']:,.0f} vehicle-steps/s on {s['device']} "
                       f"({s['elapsed_s']:.1f} s in all); simulation alone "
                       f"{s['simulate_vehicle_steps_per_s']:,.0f}{' (compiled)' if s['compiled'] else ''}"),
        ("time", ", ".join(f"{k} {v:.2f} s" for k, v in s["time_s"].items())),
        ("size", f"{size:,.1f} MiB" if size >= 1.0 else f"{s['bytes'] / 1024:,.1f} KiB"),
        ("manifest", s["manifest_hash"]),
    ]
    return "\n".join(f"{name:<13}{value}" for name, value in rows)


def run(args: argparse.Namespace) -> int:
    config = load_record(GenerateConfig, args.config) if args.config else GenerateConfig()
    summary = generate_corpus(args.out, vehicles=args.vehicles, seconds=args.seconds, seed=args.seed,
                              device=args.device, config=config, chunk_size=args.chunk,
                              shard_trajectories=args.shard, overwrite=args.overwrite,
                              progress_bar=not args.no_progress, compile=args.compile)
    emit(summary, as_json=args.json, text=_text(summary))
    return 0
