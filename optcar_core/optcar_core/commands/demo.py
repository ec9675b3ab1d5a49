"""``optcar demo``: the figure-8 in the hardware-free world (``eval.world_demo``), plotted."""

from __future__ import annotations

import argparse
from pathlib import Path as FilePath

import numpy as np

from ..eval.world_demo import DemoRun, run_demo
from ..reference import ReferencePath
from ..state import PX, PY, VX, VY
from ..summary import emit, format_table

__all__ = ["plot", "add_arguments", "run"]


def plot(path: ReferencePath, runs: list[DemoRun], out: FilePath, *, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5), gridspec_kw={"width_ratios": [1.4, 1, 1]})
    ax = axes[0]
    ax.plot(path.xy[:, 0], path.xy[:, 1], "k--", lw=1, label="reference")
    for r in runs:
        ax.plot(r.states[:, PX], r.states[:, PY], lw=1.5, label=r.name)
    ax.plot(*path.xy[0], "ko", ms=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right")
    ax.set_title("path")
    for r in runs:
        axes[1].plot(r.t, np.hypot(r.states[:, VX], r.states[:, VY]), label=r.name)
        axes[2].plot(r.t, r.cross_track, label=r.name)
    axes[1].axhline(runs[0].commands[0, 0], color="k", ls="--", lw=1, label="v_ref")
    axes[1].set_xlabel("t [s]")
    axes[1].set_ylabel("speed [m/s]")
    axes[1].legend()
    axes[1].set_title("speed")
    axes[2].set_xlabel("t [s]")
    axes[2].set_ylabel("distance to reference [m]")
    axes[2].set_title("cross-track error")
    axes[2].legend()
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--terrain", default="road", help="terrain preset or YAML path (default road)")
    parser.add_argument("--speed", type=float, default=4.0, help="commanded speed v_ref [m/s] (default 4)")
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated time (default 20)")
    parser.add_argument("--amplitude", type=float, default=None,
                        help="figure-8 amplitude A [m] (default 8.3 on road, 15 elsewhere)")
    parser.add_argument("--out", type=FilePath, default=FilePath("runs/demo"), help="output folder")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    if not 0.0 < args.speed <= 8.0:
        raise ValueError(f"--speed must be in (0, 8] m/s, got {args.speed}")
    if not args.seconds > 0.0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    path, runs = run_demo(terrain=args.terrain, v_ref=args.speed, seconds=args.seconds, amplitude=args.amplitude)
    figure = args.out / "demo.png"
    title = (f"pure pursuit on the figure-8 (A = {path.xy[:, 0].max():.1f} m), terrain {args.terrain}, "
             f"v_ref = {args.speed:g} m/s")
    plot(path, runs, figure, title=title)
    rows = [r.summary(path, args.speed) for r in runs]
    summary = {"demo": "world", "terrain": args.terrain, "v_ref": args.speed, "seconds": args.seconds,
               "figure": str(figure), "runs": rows,
               "note": "in-process world demo; the ROS demo arrives with the ROS node stack"}
    text = (format_table(rows, ["model", "tte_m", "vte_mps", "max_cross_track_m", "distance_m"])
            + f"\n\nplot: {figure}\n(in-process world demo: the ROS demo arrives with the ROS node stack)")
    emit(summary, as_json=args.json, text=text)
    return 0
