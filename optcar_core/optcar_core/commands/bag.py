"""``optcar bag``: rosbag2 bags of the stack.

    optcar bag to-dataset BAG... --out DIR [--terrain NAME] [--json]   recorded driving -> a training corpus
    optcar bag info BAG [--json]                                        topics, types, counts and problems

Every MCAP chunk's CRC is verified. ``info`` lists each damaged chunk (file, byte offset,
log-time span, lost messages per topic) and each truncated file; ``to-dataset`` converts what the
intact chunks hold, names the damaged ones on stderr and records them in the corpus manifest
(``"complete": false`` and ``"lost"``, docs/data.md).

Exit status: ``info``: 0 for a whole bag, 1 when something of it is lost (damage) or it holds no
message. ``to-dataset``: 0 when something usable was read (problems, damage included, are reported
on stderr and in the summary), 1 when nothing usable remains. 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ..bags import BagError, open_bag
from ..defaults import HISTORY, HORIZON

__all__ = ["add_arguments", "run", "info", "load_actuation"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bag", required=True)
    to = sub.add_parser("to-dataset", help="convert bags into a trajectory corpus (the format of optcar generate)")
    to.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 directories or .mcap files")
    to.add_argument("--out", required=True, help="output corpus directory")
    to.add_argument("--terrain", default=None, help="terrain label of the trajectories (default 'unknown')")
    to.add_argument("--steps", type=int, default=None, help="states per corpus trajectory T (default 500)")
    to.add_argument("--history", type=int, default=None, help=f"M (default {HISTORY})")
    to.add_argument("--horizon", type=int, default=None, help=f"N (default {HORIZON})")
    to.add_argument("--odom-topic", default=None, help="odometry topic (default /odom)")
    to.add_argument("--cmd-topic", default=None, help="command topic (default /optcar/cmd)")
    to.add_argument("--teleop-topic", default=None,
                    help="hand-driving command topic, winning over --cmd-topic as in pwm_output's mux "
                         "(default /optcar/teleop/cmd; '' for none)")
    to.add_argument("--pwm-topic", default=None, help="pulse-width topic (default /optcar/pwm), read when the "
                                                      "bag has no command topic, or with --commands pwm")
    to.add_argument("--commands", choices=("auto", "cmd", "pwm"), default=None,
                    help="auto (default): the command topics, else the pulse widths; cmd; pwm")
    to.add_argument("--actuation", default=None, metavar="FILE",
                    help="the calibrated maps to invert the pulse widths with: a parameters file with an "
                         "actuation: block (config/vehicle.yaml, calibration.yaml) (default: the defaults)")
    to.add_argument("--overwrite", action="store_true", help="replace an existing corpus in --out")
    to.add_argument("--no-progress", action="store_true", help="no progress bar")
    to.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    inf = sub.add_parser("info", help="topics, message types and counts of a bag, and what is wrong with it")
    inf.add_argument("bag_path", metavar="BAG")
    inf.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def info(path: str) -> dict[str, Any]:
    """``{"bag", "topics": [{"name", "msgtype", "count"}], "messages", "intact", "files": [{"file", "bytes",
    "chunks", "unchecked_chunks", "complete"}], "damage": [Damage.as_dict()], "problems"}``; ``BagError``
    if unreadable. ``intact`` is false when anything was lost (``damage``)."""
    with open_bag(path) as bag:
        topics = [t._asdict() for t in bag.topics.values()]
        return {"bag": str(path), "topics": topics, "messages": sum(t["count"] for t in topics),
                "intact": bag.intact,
                "files": [{"file": s.file, "bytes": s.size, "chunks": s.chunks, "unchecked_chunks": s.unchecked,
                           "complete": s.complete} for s in bag.scans],
                "damage": [d.as_dict() for d in bag.damage], "problems": list(bag.problems)}


def _info_text(summary: dict[str, Any]) -> str:
    chunks = sum(f["chunks"] for f in summary["files"])
    unchecked = sum(f["unchecked_chunks"] for f in summary["files"])
    if not summary["files"]:
        state = "not MCAP: no chunk to verify"
    elif summary["intact"]:
        state = f"intact: {chunks} chunks" + (f", {unchecked} of them without a CRC (not verifiable)"
                                              if unchecked else ", CRCs verified")
    else:
        n, files = len(summary["damage"]), len(summary["files"])
        state = (f"DAMAGED: {n} damaged part{'s' * (n != 1)} ({chunks} chunks in {files} "
                 f"file{'s' * (files != 1)}); the counts below are what is readable")
    return "\n".join([f"bag {summary['bag']}: {summary['messages']} messages; {state}"] +
                     [f"  {t['name']:<32} {t['msgtype']:<40} {t['count']}" for t in summary["topics"]] +
                     [f"  problem: {p}" for p in summary["problems"]])


def _to_dataset_text(s: dict[str, Any]) -> str:
    lines = [f"corpus       {s['out']}: {s['trajectories']} trajectories x {s['steps']} states, "
             f"{s['windows']:,} windows ({s['stored_windows']:,} stored)",
             f"bags         {s['usable_bags']} of {s['bags']} usable; {s['segments']} segments, "
             f"{s['kept_seconds']:.1f} s kept, {s['dropped_seconds']:.1f} s dropped",
             f"time         {s['elapsed_s']:.2f} s for {s['odom_messages']:,} odometry messages",
             f"manifest     {s['manifest_hash']}"
             + ("" if s["complete"] else f" (complete: false: {len(s['lost'])} damaged parts of the bags lost)")]
    for r in s["reports"]:
        lines.append(f"  {r['bag']}: kept {len(r['kept'])} segments, dropped {len(r['dropped'])} spans, "
                     f"{len(r['splits'])} splits")
        reasons: dict[str, list[int]] = {}
        for d in r["dropped"]:
            reasons.setdefault(d["reason"], []).append(d["steps"])
        for reason, steps in reasons.items():
            lines.append(f"    dropped {reason}: {len(steps)} spans, {sum(steps)} grid states")
        for p in r["problems"]:
            lines.append(f"    problem: {p}")
    return "\n".join(lines)


def _config(args: argparse.Namespace):
    from ..data.from_bag import ToDatasetConfig

    overrides = {k: v for k, v in (("steps", args.steps), ("history", args.history), ("horizon", args.horizon),
                                   ("odom_topic", args.odom_topic), ("cmd_topic", args.cmd_topic),
                                   ("teleop_topic", args.teleop_topic), ("pwm_topic", args.pwm_topic),
                                   ("commands", args.commands)) if v is not None}
    if args.actuation is not None:
        overrides["actuation"] = load_actuation(args.actuation)
    return ToDatasetConfig(**overrides)


def load_actuation(path):
    """The ``ActuationConfig`` of a parameters file: its ``actuation:`` block under ``/**`` or
    ``pwm_output`` (``ros__parameters``), or at the top level; ``ConfigError`` naming the file otherwise."""
    from ..config import ConfigError, read_yaml, record_from_mapping
    from ..control.pwm import ActuationConfig

    data = read_yaml(path, "parameters")
    blocks = []
    if isinstance(data, dict):
        blocks.append(data.get("actuation"))
        for section in ("/**", "pwm_output", "/pwm_output"):
            params = (data.get(section) or {}).get("ros__parameters") if isinstance(data.get(section), dict) else None
            blocks.append((params or {}).get("actuation") if isinstance(params, dict) else None)
    found = [b for b in blocks if b is not None]
    if not found:
        raise ConfigError(f"{path}: no actuation: block (at the top, or under /** or pwm_output: ros__parameters:)")
    merged: dict = {}
    for block in found[::-1]:  # the top level wins over a section, as the more explicit one
        merged = _deep_merge(merged, block)
    return record_from_mapping(ActuationConfig, merged, source=f"{path}: actuation")


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run(args: argparse.Namespace) -> int:
    from ..cli import print_error
    from ..summary import emit

    if args.bag == "info":
        try:
            summary = info(args.bag_path)
        except BagError as exc:
            print_error("optcar bag info", exc, args)
            return 1
        emit(summary, as_json=args.json, text=_info_text(summary))
        return 0 if summary["messages"] and summary["intact"] else 1
    from ..data.from_bag import bags_to_dataset

    config = _config(args)  # a bad value (or --actuation file) is a ValueError: the CLI's one line, status 2
    try:
        summary = bags_to_dataset(args.bags, args.out, terrain=args.terrain, config=config,
                                  show_progress=not args.no_progress, overwrite=args.overwrite)
    except BagError as exc:
        for p in exc.problems:
            print(f"optcar bag to-dataset: problem: {p}", file=sys.stderr)
        print_error("optcar bag to-dataset", exc, args)
        return 1
    for r in summary["reports"]:
        for p in r["problems"]:
            print(f"optcar bag to-dataset: warning: {p}", file=sys.stderr)
    emit(summary, as_json=args.json, text=_to_dataset_text(summary))
    return 0
