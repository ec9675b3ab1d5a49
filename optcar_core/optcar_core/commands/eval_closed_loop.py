"""``optcar eval closed-loop``: MPPI (DBM, FKD or IKD) along the figure-8 on a plant (``eval.closed_loop``)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from ..control.mppi import SELECTIONS, MPPIConfig
from ..defaults import DT
from ..dynamics import plant
from ..eval.closed_loop import CONTROLLERS, ClosedLoopConfig, ClosedLoopRun, reference_path, run_closed_loop
from ..state import PX, PY
from ..summary import emit, format_table

__all__ = ["add_arguments", "run"]


def _plot(runs: list[ClosedLoopRun], cfg: ClosedLoopConfig, out: FilePath) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = reference_path(cfg, plant.TerrainPlant(terrain=cfg.terrain, dt=DT))
    fig, ax = plt.subplots(figsize=(8, 6))
    ax.plot(path.xy[:, 0], path.xy[:, 1], "k--", lw=1, label="reference")
    for i, r in enumerate(runs):
        ax.plot(r.states[:, PX], r.states[:, PY], lw=1.3, label=f"run {i + 1}: TTE {r.tte:.3f} m")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{cfg.controller}-MPPI on the {cfg.plant} ({cfg.terrain}), v_ref = {cfg.speed:g} m/s")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", choices=CONTROLLERS, default="dbm")
    parser.add_argument("--model", type=FilePath, default=None, help="checkpoint for --controller fkd or ikd")
    parser.add_argument("--plant", choices=("plant", "dbm"), default="plant")
    parser.add_argument("--terrain", default="road")
    parser.add_argument("--actuation", choices=("direct", "pwm"), default="direct",
                        help="pwm: through the PD velocity loop and the ESC/servo pulse maps")
    parser.add_argument("--speed", type=float, default=4.0)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--repeats", type=int, default=3, help="runs with seeds seed, seed+1, ...")
    parser.add_argument("--samples", type=int, default=None, help="MPPI samples K (default from the config)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--delay-steps", type=int, default=None,
                        help="input delay of the DBM rollouts (default: the one identified in --dbm-params, "
                             "else the plant's transport delay + servo lag)")
    parser.add_argument("--dbm-params", default=None, metavar="FILE",
                        help="YAML of DBM parameters for --controller dbm or ikd, e.g. optcar sysid's output "
                             "(default: the plant's own linearisation, an oracle)")
    parser.add_argument("--selection", choices=SELECTIONS, default=MPPIConfig.selection,
                        help="MPPI's new plan: the cost-weighted mean of the samples, or the lowest-cost sample")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--plot", type=FilePath, default=None, help="write a bird's-eye PNG here")
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    if args.repeats < 1:
        raise ValueError("--repeats must be >= 1")
    runs, rows = [], []
    for r in range(args.repeats):
        mppi_cfg = MPPIConfig()
        changes: dict[str, Any] = {"seed": args.seed + r, "selection": args.selection}
        if args.samples is not None:
            changes["samples"] = args.samples
        mppi_cfg = dataclasses.replace(mppi_cfg, **changes)
        cfg = ClosedLoopConfig(controller=args.controller, plant=args.plant, terrain=args.terrain, speed=args.speed,
                               seconds=args.seconds, mppi=mppi_cfg, actuation=args.actuation,
                               delay_steps=args.delay_steps, dbm_params=args.dbm_params)
        result = run_closed_loop(cfg, model=args.model, device=args.device, show_progress=True)
        runs.append(result)
        rows.append({"run": r + 1, "seed": args.seed + r, "tte_m": result.tte, "vte_mps": result.vte,
                     "solve_ms_p50": float(np.percentile(result.solve_ms, 50))})
    if args.plot is not None:
        _plot(runs, cfg, args.plot)
    summary = {"command": "eval closed-loop", "controller": args.controller, "plant": args.plant,
               "terrain": args.terrain, "speed": args.speed, "seconds": args.seconds, "selection": args.selection,
               "dbm_params": runs[0].dbm_params, "dbm_params_source": runs[0].dbm_params_source,
               "delay_steps": runs[0].delay_steps, "runs": rows,
               "tte_mean_m": float(np.mean([r.tte for r in runs])),
               "vte_mean_mps": float(np.mean([r.vte for r in runs])),
               "plot": str(args.plot) if args.plot else None}
    text = format_table(rows, ["run", "seed", "tte_m", "vte_mps", "solve_ms_p50"]) + \
        f"\n\nmean TTE {summary['tte_mean_m']:.4f} m, mean VTE {summary['vte_mean_mps']:.4f} m/s"
    if summary["dbm_params"] is not None:
        text += (f"\nDBM parameters: {summary['dbm_params']} ({summary['dbm_params_source']}), "
                 f"command delay {summary['delay_steps']} steps")
    emit(summary, as_json=args.json, text=text)
    return 0
