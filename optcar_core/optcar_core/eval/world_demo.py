"""``optcar demo``: drive the figure-8 in the hardware-free world (the command and its plot: ``commands.demo``).

A pure-pursuit driver follows the appendix-B figure-8 at a commanded speed, once on the DBM and
once on the terrain plant, both starting at rest at theta = 0. The DBM uses the parameters
linearised from the plant on the same terrain (the best a DBM can do there), so the gap between
the two runs is what the plant has and the DBM lacks: tire saturation, load transfer, lags.
This is the in-process stand-in for the ROS demo, which arrives with the ROS node stack.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import metrics
from ..control.pure_pursuit import PurePursuitConfig, pure_pursuit
from ..defaults import DT
from ..dynamics import dbm, plant
from ..reference import ReferencePath, figure8_amplitude
from ..state import PX, PY, VX, VY, yaw_of
from ..summary import progress

__all__ = ["DemoRun", "drive", "run_demo"]


@dataclass(frozen=True)
class DemoRun:
    name: str
    t: np.ndarray          # (T,)
    states: np.ndarray     # (T, 13)
    commands: np.ndarray   # (T, 2) [v_cmd, steer]
    cross_track: np.ndarray  # (T,)

    def summary(self, path: ReferencePath, v_ref: float) -> dict[str, float | str]:
        xy = self.states[:, [PX, PY]]
        speed = np.hypot(self.states[:, VX], self.states[:, VY])
        settled = self.t >= 2.0  # VTE after the launch from rest
        return {"model": self.name, "tte_m": float(metrics.tte(xy, path)),
                "vte_mps": float(metrics.vte(speed[settled], v_ref)),
                "max_cross_track_m": float(np.max(self.cross_track)),
                "distance_m": float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))}


def drive(name: str, step: Callable[[np.ndarray, np.ndarray], np.ndarray], x0: np.ndarray,
          observe: Callable[[np.ndarray], np.ndarray], path: ReferencePath, *, v_ref: float, seconds: float,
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
             amplitude: float | None = None) -> tuple[ReferencePath, list[DemoRun]]:
    world = plant.TerrainPlant(terrain=terrain, dt=DT)
    if amplitude is None:
        amplitude = figure8_amplitude(world.terrain.name)
    path = ReferencePath.figure8(amplitude=amplitude)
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
