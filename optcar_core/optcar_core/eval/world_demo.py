"""``optcar demo``: drive the figure-8 in the hardware-free world and plot what happened.

A pure-pursuit driver follows the appendix-B figure-8 at a commanded speed, once on the DBM and
once on the terrain plant, both starting at rest at theta = 0. The DBM uses the parameters
linearised from the plant on the same terrain (the best a DBM can do there), so the gap between
the two runs is what the plant has and the DBM lacks: tire saturation, load transfer, lags.
This is the in-process stand-in for the ROS demo, which arrives with the ROS node stack.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Callable

import numpy as np

from .. import metrics
from ..control.pure_pursuit import PurePursuitConfig, pure_pursuit
from ..defaults import DT
from ..dynamics import dbm, plant
from ..reference import Path, figure8_amplitude
from ..state import PX, PY, VX, VY, yaw_of
from ..summary import emit, format_table, progress

__all__ = ["DemoRun", "drive", "run_demo", "add_arguments", "run"]


@dataclass(frozen=True)
class DemoRun:
    name: str
    t: np.ndarray          # (T,)
    states: np.ndarray     # (T, 13)
    commands: np.ndarray   # (T, 2) [v_cmd, steer]
    cross_track: np.ndarray  # (T,)

    def summary(self, path: Path, v_ref: float) -> dict[str, float | str]:
        xy = self.states[:, [PX, PY]]
        speed = np.hypot(self.states[:, VX], self.states[:, VY])
        settled = self.t >= 2.0  # VTE after the launch from rest
        return {"model": self.name, "tte_m": float(metrics.tte(xy, path)),
                "vte_mps": float(metrics.vte(speed[settled], v_ref)),
                "max_cross_track_m": float(np.max(self.cross_track)),
                "distance_m": float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))}


def drive(name: str, step: Callable[[np.ndarray, np.ndarray], np.ndarray], x0: np.ndarray,
          observe: Callable[[np.ndarray], np.ndarray], path: Path, *, v_ref: float, seconds: float,
          config: PurePursuitConfig = PurePursuitConfig()) -> DemoRun:
    """Pure pursuit at ``v_ref`` along ``path`` for ``seconds`` on any ``step(x, u)`` model."""
    n = int(round(seconds / DT))
    x, s = x0, np.asarray(0.0)
    states, commands, cross = [], [], []
    for _ in progress(range(n), desc=name, unit="step", leave=False):
        obs = observe(x)
        cmd = pure_pursuit(obs[[PX, PY]], yaw_of(obs), np.hypot(obs[VX], obs[VY]), path, s_hint=s, config=config)
        s = cmd.s
        u = np.array([v_ref, float(cmd.steer)])
        states.append(obs)
        commands.append(u)
        cross.append(float(cmd.cross_track))
        x = step(x, u)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"{name}: the state became non-finite at t = {len(states) * DT:.2f} s")
    return DemoRun(name, np.arange(n) * DT, np.array(states), np.array(commands), np.array(cross))


def run_demo(*, terrain: str, v_ref: float, seconds: float,
             amplitude: float | None = None) -> tuple[Path, list[DemoRun]]:
    world = plant.TerrainPlant(terrain=terrain, dt=DT)
    if amplitude is None:
        amplitude = figure8_amplitude(world.terrain.name)
    path = Path.figure8(amplitude=amplitude)
    start = path.start_pose()
    params = world.dbm_params()
    x_dbm = np.array([start.x, start.y, start.yaw, 0.0, 0.0, 0.0, 0.0])
    runs = [
        drive("dbm", lambda x, u: dbm.step(x, u, params, DT), x_dbm, dbm.to_state13, path,
              v_ref=v_ref, seconds=seconds),
        drive("plant", world.step, world.initial_state(px=start.x, py=start.y, yaw=start.yaw), world.to_state13,
              path, v_ref=v_ref, seconds=seconds),
    ]
    return path, runs


def plot(path: Path, runs: list[DemoRun], out: FilePath, *, title: str) -> None:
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
