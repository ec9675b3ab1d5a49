"""``optcar sysid``: identify the DBM's terrain parameters from recorded driving (``sysid``)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from ..config import load_record
from ..dynamics import dbm
from ..summary import Summary, emit, format_table
from ..sysid import (
    LOSSES,
    ONE_STEP_METRICS,
    OPEN_LOOP_METRICS,
    UNITS,
    SysIdConfig,
    identify,
    load_segments,
    params_header,
    plot_fit,
)

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, metavar="BAG|DIR",
                        help="rosbag2 bags (directory or .mcap) and/or corpus directories of one terrain")
    parser.add_argument("--vehicle", default="target",
                        help="DBM vehicle preset or YAML: fixed fields and the prior (default: target)")
    parser.add_argument("--out", required=True, metavar="PARAMS_YAML", help="where to write the identified parameters")
    parser.add_argument("--loss", choices=LOSSES, default=None, help="least_squares loss (default: linear)")
    parser.add_argument("--f-scale", type=float, default=None, help="robust loss margin in residual scales (default 1)")
    parser.add_argument("--max-nfev", type=int, default=None, help="least_squares evaluation limit")
    parser.add_argument("--delay-steps", type=int, default=None, metavar="D",
                        help="command delay in steps (default: identified over 0 .. max_delay_steps = 8)")
    parser.add_argument("--plot", default=None, metavar="PNG", help="write a figure of the fit")
    parser.add_argument("--config", default=None, metavar="YAML", help="SysIdConfig YAML (flags override it)")
    parser.add_argument("--terrain", default=None, help="only corpus trajectories with this terrain label")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _config(args: argparse.Namespace) -> SysIdConfig:
    config = load_record(SysIdConfig, args.config) if args.config else SysIdConfig()
    overrides = {name: value for name, value in (("loss", args.loss), ("f_scale", args.f_scale),
                                                 ("max_nfev", args.max_nfev), ("delay_steps", args.delay_steps))
                 if value is not None}
    try:
        return dataclasses.replace(config, **overrides)
    except ValueError as exc:
        raise ValueError(f"sysid flags: {exc}") from exc


def _text(summary: Summary) -> str:
    rows = [{"parameter": name, "unit": v["unit"], "prior": v["prior"], "fit": v["fit"], "ratio": v["fit"] / v["prior"]
             if v["prior"] else math.nan, "bounds": f"[{v['lower']:g}, {v['upper']:g}]",
             "at bound": "yes" if name in summary["at_bound"] else ""}
            for name, v in summary["identified"].items()]
    errors = [{"error": f"one-step {m}", "unit": UNITS[m], "prior": summary["one_step_rmse_before"][m],
               "fit": summary["one_step_rmse_after"][m]} for m in ONE_STEP_METRICS]
    errors += [{"error": f"1-s open-loop {m}", "unit": UNITS[m], "prior": summary["open_loop_rmse_before"][m],
                "fit": summary["open_loop_rmse_after"][m]} for m in OPEN_LOOP_METRICS]
    lines = [f"sysid        {summary['segments']} segments, {summary['transitions']} fit transitions "
             f"({summary['transition_seconds']:.1f} s), {summary['nfev']} evaluations in {summary['elapsed_s']:.2f} s: "
             f"{'converged' if summary['converged'] else 'NOT converged'} ({summary['message']})",
             f"delay        {summary['delay_steps']} steps ({summary['delay_steps'] * summary['config']['dt']:.3f} s, "
             + ("identified: 1-s open-loop position RMSE by delay "
                + ", ".join(f"{d} {e:.4g} m" for d, e in summary["delay_search"].items())
                if summary["delay_search"] else "given") + ")",
             f"written      {summary['out']}" + (f", plot {summary['plot']}" if summary.get("plot") else ""),
             "", format_table(rows, ["parameter", "unit", "prior", "fit", "ratio", "bounds", "at bound"]), "",
             f"errors on {summary['evaluated_on']} data ({summary['evaluation_transitions']} transitions, "
             f"{summary['open_loop_starts']} open-loop starts of {summary['config']['horizon']} steps)",
             format_table(errors, ["error", "unit", "prior", "fit"])]
    lines += [f"warning: {w}" for w in summary["warnings"]]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    config = _config(args)
    prior = dbm.load_params(args.vehicle)
    data = [os.fspath(p) for p in args.data]
    segments = load_segments(data, config, terrain=args.terrain, show_progress=not args.no_progress)
    result = identify(segments, prior, config, source=", ".join(data), show_progress=not args.no_progress)
    for w in result.warnings:
        print(f"optcar sysid: warning: {w}", file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    dbm.save_params(result.params, out, header=params_header(result, data=data, vehicle=args.vehicle),
                    delay_steps=result.delay_steps, lateral_envelope=result.lateral_envelope or None)
    plot = os.fspath(plot_fit(result, segments, args.plot)) if args.plot else None
    summary = {"command": "sysid", "out": os.fspath(out), "data": data, "vehicle": os.fspath(args.vehicle),
               "plot": plot, **result.as_dict(), "elapsed_s": time.perf_counter() - start}
    emit(summary, as_json=args.json, text=_text(summary))
    return 0
