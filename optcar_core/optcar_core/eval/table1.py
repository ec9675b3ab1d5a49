r"""The paper's Table 1 on the terrain plant: closed-loop figure-8 tracking of six methods.

Conditions: every test terrain (``road`` with A = 8.3 m; ``wet_grass_slope``, ``vegetation_dirt`` and
``cart_pulling`` with A = 15 m, the figure-8 rule of ``eval.closed_loop``) at each speed, each
repeated with its own MPPI seed, on the target car's plant. Methods, the paper's six:

- ``DBM``: DBM-MPPI with the DBM identified from the collected bags (never the plant's own);
- ``IKD FT-R``: DBM-MPPI planning with that DBM, the IKD model inverting the plan into commands;
- ``AnyCar FT-R``, ``OptCar Specialist``, ``OptCar FT-R``, ``OptCar FT-RS``: FKD-MPPI with the
  fine-tuned checkpoints.

Every method runs the same MPPI (samples, horizon, lambda, noise, selection) and the same cost; only
the rollout model differs. Each test terrain uses the identified DBM of the fine-tuning terrain
that a team would pick for it (``IDENTIFIED_FOR``, docs/experiments.md).

Every episode is one row of ``results.csv``, written as soon as it ends, so an interrupted table
continues where it stopped (``run_table1`` skips the rows present). ``write_outputs`` then makes
``table1.md`` (the paper's layout, the best per column in bold, the paper's figures beside ours),
bird's-eye plots per condition and a bar chart.
"""

from __future__ import annotations

import csv
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Callable, Mapping, Sequence, TypedDict, cast

import numpy as np

from ..summary import Summary

__all__ = ["METHODS", "IDENTIFIED_FOR", "PAPER", "Method", "Table1Config", "deployed_sysid", "methods_from_work",
           "run_table1", "read_results", "repeats_driven", "write_outputs"]

TERRAINS = ("road", "wet_grass_slope", "vegetation_dirt", "cart_pulling")
# test terrain -> the fine-tuning terrain whose identified DBM the baselines use (chosen a priori)
IDENTIFIED_FOR = {"road": "road", "wet_grass_slope": "grass", "vegetation_dirt": "mulch", "cart_pulling": "road"}
METHODS = ("DBM", "IKD FT-R", "AnyCar FT-R", "OptCar Specialist", "OptCar FT-R", "OptCar FT-RS")
FIELDS = ("method", "terrain", "speed", "repeat", "tte", "vte", "steps", "solve_ms_p50", "seconds", "model",
          "dbm_params")

# The paper's Table 1 (real car): (method, terrain) -> {speed: (TTE m, VTE m/s)}; absent: not reported.
PAPER: dict[tuple[str, str], dict[float, tuple[float, float]]] = {
    ("DBM", "road"): {2: (0.011, 0.004), 4: (0.034, 0.019), 6: (0.562, 1.234)},
    ("IKD FT-R", "road"): {2: (0.016, 0.032), 4: (0.067, 0.189), 6: (0.412, 1.849)},
    ("AnyCar FT-R", "road"): {2: (0.013, 0.009), 4: (0.025, 0.025), 6: (0.248, 0.912)},
    ("OptCar Specialist", "road"): {2: (0.012, 0.007), 4: (0.020, 0.020), 6: (0.093, 0.711)},
    ("OptCar FT-R", "road"): {2: (0.018, 0.004), 4: (0.034, 0.027), 6: (0.196, 0.911)},
    ("OptCar FT-RS", "road"): {2: (0.016, 0.013), 4: (0.026, 0.023), 6: (0.106, 0.901)},
    ("DBM", "wet_grass_slope"): {2: (0.012, 0.017), 4: (0.156, 0.044), 6: (1.356, 1.456)},
    ("IKD FT-R", "wet_grass_slope"): {2: (0.013, 0.029), 4: (0.062, 0.255), 6: (2.371, 1.004)},
    ("AnyCar FT-R", "wet_grass_slope"): {2: (0.011, 0.025), 4: (0.100, 0.083), 6: (1.082, 0.892)},
    ("OptCar Specialist", "wet_grass_slope"): {2: (0.013, 0.016), 4: (0.146, 0.051), 6: (1.149, 1.056)},
    ("OptCar FT-R", "wet_grass_slope"): {2: (0.013, 0.027), 4: (0.031, 0.078), 6: (0.751, 0.933)},
    ("OptCar FT-RS", "wet_grass_slope"): {2: (0.012, 0.025), 4: (0.044, 0.011), 6: (0.625, 0.940)},
    ("DBM", "vegetation_dirt"): {2: (0.061, 0.041), 4: (0.276, 0.312), 6: (0.824, 1.118)},
    ("IKD FT-R", "vegetation_dirt"): {2: (0.055, 0.033), 4: (0.232, 0.452), 6: (0.669, 1.452)},
    ("AnyCar FT-R", "vegetation_dirt"): {2: (0.054, 0.019), 4: (0.207, 0.199), 6: (0.776, 0.991)},
    ("OptCar FT-R", "vegetation_dirt"): {2: (0.055, 0.020), 4: (0.171, 0.172), 6: (0.519, 0.981)},
    ("OptCar FT-RS", "vegetation_dirt"): {2: (0.059, 0.023), 4: (0.157, 0.072), 6: (0.348, 0.937)},
    ("DBM", "cart_pulling"): {2: (0.129, 0.014), 4: (0.212, 0.197), 6: (1.012, 1.881)},
    ("IKD FT-R", "cart_pulling"): {2: (0.067, 0.086), 4: (0.244, 0.102), 6: (0.711, 1.782)},
    ("AnyCar FT-R", "cart_pulling"): {2: (0.042, 0.031), 4: (0.182, 0.049), 6: (0.489, 1.338)},
    ("OptCar FT-RS", "cart_pulling"): {2: (0.011, 0.004), 4: (0.085, 0.044), 6: (0.229, 1.023)},
}


@dataclass(frozen=True)
class Method:
    """One row group of the table: the closed-loop controller, its checkpoint and its DBM parameters."""

    name: str
    controller: str                 # dbm, fkd or ikd (eval.closed_loop)
    model: str | None = None        # checkpoint path or shipped name (fkd, ikd)
    dbm_params: Mapping[str, str] | None = None  # identified terrain -> sysid YAML (dbm, ikd)


@dataclass(frozen=True)
class Table1Config:
    terrains: tuple[str, ...] = TERRAINS
    speeds: tuple[float, ...] = (2.0, 4.0, 6.0)
    repeats: int = 3
    seconds: float = 15.0
    samples: int = 600
    selection: str = "weighted"     # MPPI's executed action, the same for every method

    def __post_init__(self) -> None:
        bad = [t for t in self.terrains if t not in TERRAINS]
        if bad:
            raise ValueError(f"table1.terrains: {bad} are not test terrains ({', '.join(TERRAINS)})")
        if self.repeats < 1 or self.samples < 1 or not self.seconds > 0:
            raise ValueError("table1: repeats, samples and seconds must be positive")


def deployed_sysid(sysid_dir: str | FilePath, terrain: str) -> FilePath:
    """The DBM parameters a team deploys for ``terrain`` from ``optcar adapt``'s sysid folder: the fit,
    or the prior where ``adapt`` found the fit worse in 1-s open loop (``<terrain>.synth.yaml``)."""
    d = FilePath(sysid_dir)
    return d / f"{terrain}.synth.yaml" if (d / f"{terrain}.synth.yaml").is_file() else d / f"{terrain}.yaml"


def methods_from_work(work: str | FilePath) -> list[Method]:
    """The six methods from an experiments work folder (``optcar experiments train``)."""
    work = FilePath(work)
    sysid = {t: str(deployed_sysid(work / "adapt" / "ft-r" / "sysid", t)) for t in set(IDENTIFIED_FOR.values())}
    model = {recipe: str(work / "adapt" / recipe / "model.pt")
             for recipe in ("ikd-ft-r", "anycar-ft-r", "specialist", "ft-r", "ft-rs")}
    return [Method("DBM", "dbm", dbm_params=sysid), Method("IKD FT-R", "ikd", model["ikd-ft-r"], sysid),
            Method("AnyCar FT-R", "fkd", model["anycar-ft-r"]), Method("OptCar Specialist", "fkd", model["specialist"]),
            Method("OptCar FT-R", "fkd", model["ft-r"]), Method("OptCar FT-RS", "fkd", model["ft-rs"])]


def _traj_name(method: str, terrain: str, speed: float) -> str:
    return f"{method.replace(' ', '_')}__{terrain}__{speed:g}.npy"


def _trajectories(out: FilePath) -> dict[tuple[str, str, float], np.ndarray]:
    """The repeat-0 trajectories (x, y) saved under ``out/traj``, by (method, terrain, speed)."""
    runs = {}
    for p in sorted((out / "traj").glob("*.npy")):
        method, terrain, speed = p.stem.split("__")
        runs[(method.replace("_", " "), terrain, float(speed))] = np.load(p)
    return runs


class ResultRow(TypedDict):
    """One episode's line of ``results.csv`` (the columns ``FIELDS``), as ``read_results`` reads it back."""

    method: str
    terrain: str
    speed: float
    repeat: int
    tte: float
    vte: float
    steps: int
    solve_ms_p50: float
    seconds: float
    model: str       # the checkpoint, or "" for the DBM
    dbm_params: str  # the identified DBM parameters file, or ""


def _key(row: ResultRow) -> tuple[str, str, float, int]:
    return str(row["method"]), str(row["terrain"]), float(row["speed"]), int(row["repeat"])


def read_results(path: str | FilePath) -> list[ResultRow]:
    path = FilePath(path)
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ("speed", "tte", "vte", "solve_ms_p50", "seconds"):
            r[k] = float(r[k])
        r["repeat"], r["steps"] = int(r["repeat"]), int(r["steps"])
    return cast("list[ResultRow]", rows)  # the number columns converted above, the others strings


def run_table1(methods: Sequence[Method], config: Table1Config, out: str | FilePath, *, device: str = "auto",
               deadline: float | None = None, on_episode: Callable[[ResultRow], None] | None = None,
               keep_runs: bool = True) -> Summary:
    """Run every episode not yet in ``out/results.csv`` (repeat 0's path saved under ``out/traj``
    for the plots when ``keep_runs``); returns the counts. With ``deadline`` (seconds), episodes
    that would start after it are left for the next call."""
    from ..control.mppi import MPPIConfig
    from .closed_loop import ClosedLoopConfig, run_closed_loop

    out = FilePath(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "results.csv"
    done = {_key(r) for r in read_results(csv_path)}
    started = time.monotonic()
    ran, skipped = 0, 0
    todo = [(m, t, v, k) for t in config.terrains for v in config.speeds for m in methods
            for k in range(config.repeats)]
    new_file = not csv_path.is_file()
    with open(csv_path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        if new_file:
            writer.writeheader()
        for method, terrain, speed, repeat in todo:
            if (method.name, terrain, float(speed), repeat) in done:
                continue
            if deadline is not None and time.monotonic() - started >= deadline:
                skipped += 1
                continue
            params = (method.dbm_params or {}).get(IDENTIFIED_FOR[terrain])
            cfg = ClosedLoopConfig(controller=method.controller, terrain=terrain, speed=float(speed),
                                   seconds=config.seconds, dbm_params=params,
                                   mppi=dataclasses.replace(MPPIConfig(), samples=config.samples,
                                                            selection=config.selection, seed=repeat))
            t0 = time.monotonic()
            run = run_closed_loop(cfg, model=method.model, device=device)
            row: ResultRow = {"method": method.name, "terrain": terrain, "speed": float(speed), "repeat": repeat,
                   "tte": run.tte, "vte": run.vte, "steps": len(run.t),
                   "solve_ms_p50": float(np.median(run.solve_ms)), "seconds": time.monotonic() - t0,
                   "model": method.model or "", "dbm_params": params or ""}
            writer.writerow(row)
            f.flush()
            ran += 1
            if keep_runs and repeat == 0:
                (out / "traj").mkdir(exist_ok=True)
                np.save(out / "traj" / _traj_name(method.name, terrain, float(speed)), run.states[:, :2])
            if on_episode is not None:
                on_episode(row)
    return {"episodes_run": ran, "episodes_left": skipped, "episodes_total": len(todo), "results": str(csv_path)}


# --- outputs -------------------------------------------------------------------------------------------


def _means(rows: Sequence[ResultRow]) -> dict[tuple[str, str, float], tuple[float, float, int]]:
    groups: dict[tuple[str, str, float], list[ResultRow]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["terrain"], float(r["speed"])), []).append(r)
    return {k: (float(np.mean([r["tte"] for r in g])), float(np.mean([r["vte"] for r in g])), len(g))
            for k, g in groups.items()}


def table_markdown(rows: Sequence[ResultRow], *, title: str = "") -> str:
    """The paper's layout: per terrain and method, TTE and VTE at each speed (ours, then the paper's);
    the best of ours per terrain and column in bold."""
    means = _means(rows)
    speeds = sorted({k[2] for k in means})
    terrains = [t for t in TERRAINS if any(k[1] == t for k in means)]
    head = "| terrain | method | " + " | ".join(f"TTE {v:g} | VTE {v:g}" for v in speeds) + " | paper: " + \
        " | ".join(f"TTE {v:g} | VTE {v:g}" for v in speeds) + " |"
    rule = "|" + "---|" * (2 + 4 * len(speeds))
    lines = [title, "", head, rule] if title else [head, rule]
    for t in terrains:
        present = [m for m in METHODS if any(k[0] == m and k[1] == t for k in means)]
        best = {(v, i): min(means[(m, t, v)][i] for m in present if (m, t, v) in means) for v in speeds for i in (0, 1)
                if any((m, t, v) in means for m in present)}
        for m in present:
            cells = []
            for v in speeds:
                for i in (0, 1):
                    if (m, t, v) not in means:
                        cells.append("")
                        continue
                    text = f"{means[(m, t, v)][i]:.3f}"
                    cells.append(f"**{text}**" if means[(m, t, v)][i] == best[(v, i)] else text)
            paper = PAPER.get((m, t), {})
            cells += [f"{paper[v][i]:.3f}" if v in paper else "—" for v in speeds for i in (0, 1)]
            lines.append(f"| {t} | {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _birdseye(runs: Mapping[tuple[str, str, float], np.ndarray], terrain: str, speed: float, out: FilePath,
              methods: Sequence[str] = METHODS) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..reference import ReferencePath, figure8_amplitude

    ref = ReferencePath.figure8(amplitude=figure8_amplitude(terrain))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(ref.xy[:, 0], ref.xy[:, 1], "k--", lw=1, label="reference")
    for m in methods:
        xy = runs.get((m, terrain, speed))
        if xy is not None:
            ax.plot(xy[:, 0], xy[:, 1], lw=1.2, label=m)
    ax.set_aspect("equal")
    ax.set_title(f"{terrain}, {speed:g} m/s (repeat 0)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _bars(rows: Sequence[ResultRow], out: FilePath) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    means = _means(rows)
    terrains = [t for t in TERRAINS if any(k[1] == t for k in means)]
    speeds = sorted({k[2] for k in means})
    fig, axes = plt.subplots(1, len(speeds), figsize=(4.5 * len(speeds), 3.8), squeeze=False)
    width = 0.8 / len(METHODS)
    for ax, v in zip(axes[0], speeds):
        for j, m in enumerate(METHODS):
            vals = [means.get((m, t, v), (np.nan,))[0] for t in terrains]
            ax.bar(np.arange(len(terrains)) + j * width, vals, width, label=m)
        ax.set_xticks(np.arange(len(terrains)) + 0.4 - width / 2, [t.replace("_", "\n") for t in terrains], fontsize=7)
        ax.set_title(f"{v:g} m/s")
        ax.set_ylabel("TTE (m)")
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def repeats_driven(rows: Sequence[ResultRow], asked: int) -> str:
    """How many repeats the conditions in ``rows`` have, against the ``asked`` ones: "3 repeats",
    "1 of 3 repeats", "1-3 of 3 repeats" (a table merged while a run goes on says what it holds)."""
    counts: dict[tuple[str, str, float], int] = {}
    for r in rows:
        key = (r["method"], r["terrain"], float(r["speed"]))
        counts[key] = counts.get(key, 0) + 1
    lo, hi = (min(counts.values()), max(counts.values())) if counts else (0, 0)
    held = f"{lo}" if lo == hi else f"{lo}-{hi}"
    return f"{asked} repeats" if lo == hi == asked else f"{held} of {asked} repeats"


def write_outputs(out: str | FilePath, *, scale: str, config: Table1Config) -> Summary:
    """``table1.md``, ``tte_bars.png`` and ``birdseye_<terrain>_<speed>.png`` from ``out/results.csv``
    and the saved trajectories."""
    out = FilePath(out)
    rows = read_results(out / "results.csv")
    runs = _trajectories(out)
    title = (f"# Table 1 on the terrain plant (scale: {scale}; {repeats_driven(rows, config.repeats)} of "
             f"{config.seconds:g} s per condition, K = {config.samples}, MPPI selection {config.selection})\n\n"
             "Ours: mean TTE (m) and VTE (m/s) over the repeats driven; the best of ours per terrain and column in "
             "bold. Paper: the real car (its Table 1).")
    (out / "table1.md").write_text(table_markdown(rows, title=title))
    plots = []
    if rows:
        _bars(rows, out / "tte_bars.png")
        plots.append("tte_bars.png")
    for (_, terrain, speed) in sorted({(None, k[1], k[2]) for k in runs}, key=lambda k: (k[1], k[2])):
        name = f"birdseye_{terrain}_{speed:g}.png"
        _birdseye(runs, terrain, speed, out / name)
        plots.append(name)
    return {"table": str(out / "table1.md"), "plots": plots, "rows": len(rows)}
