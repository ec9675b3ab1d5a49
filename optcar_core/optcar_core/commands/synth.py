"""``optcar synth``: targeted synthetic rollouts of identified DBMs -> a corpus (``synth``), with a coverage plot."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from ..config import ConfigError, load_record
from ..data.store import open_corpus
from ..defaults import HISTORY, HORIZON
from ..summary import emit, format_table
from ..synth import SynthConfig, parse_params, synthesise

__all__ = ["plot_coverage", "add_arguments", "run"]


def plot_coverage(out_dir: str | Path, path: str | Path) -> Path:
    """Histograms of speed and body slip angle per terrain of the synthetic corpus at ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    corpus = open_corpus(out_dir)
    terrains = corpus.labels("terrain")
    fig, (ax_v, ax_b) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name in sorted(set(terrains)):
        idx = np.flatnonzero(terrains == name)[:200]
        states = np.stack([corpus.trajectory(int(i))[0] for i in idx])
        vx, vy = states[..., 7].ravel(), states[..., 8].ravel()
        ax_v.hist(vx, bins=60, histtype="step", density=True, label=name)
        moving = np.abs(vx) > 0.5
        ax_b.hist(np.degrees(np.arctan2(vy[moving], np.abs(vx[moving]))), bins=60, histtype="step", density=True,
                  label=name)
    ax_v.set_xlabel("longitudinal speed [m/s]")
    ax_b.set_xlabel("body slip angle [deg] (|v| > 0.5 m/s)")
    for ax in (ax_v, ax_b):
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    fig.suptitle("optcar synth: coverage of the synthetic rollouts")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path



def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", nargs="+", required=True, metavar="[TERRAIN=]PARAMS.yaml",
                        help="identified DBM parameters, one file per terrain (optcar sysid)")
    parser.add_argument("--out", required=True, type=Path, help="output corpus directory")
    parser.add_argument("--config", type=Path, default=None, help="SynthConfig YAML; flags below override it")
    parser.add_argument("--windows", type=int, default=None, help="windows over all terrains (default 400000)")
    parser.add_argument("--seconds", type=float, default=None, help="length of each rollout (default 10 s)")
    parser.add_argument("--history", type=int, default=None, help=f"M for the window count (default {HISTORY})")
    parser.add_argument("--horizon", type=int, default=None, help=f"N for the window count (default {HORIZON})")
    parser.add_argument("--delay-steps", type=int, default=None, metavar="D",
                        help="steps from a command to the state it first acts on (default: each file's, as "
                             "identified by optcar sysid, or 0 where it names none)")
    parser.add_argument("--envelope-factor", type=float, default=None, metavar="F",
                        help="turn within F times each file's lateral-acceleration envelope (optcar sysid "
                             "writes it; default: the paper's steering, with no such limit)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing corpus in --out")
    parser.add_argument("--plot", type=Path, default=None, help="write the coverage histograms (PNG) here")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    cfg = load_record(SynthConfig, args.config) if args.config else SynthConfig()
    changes = {k: getattr(args, k) for k in ("windows", "seconds", "history", "horizon", "envelope_factor")
               if getattr(args, k) is not None}
    try:
        cfg = dataclasses.replace(cfg, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"optcar synth: {exc}") from exc
    terrains = parse_params(args.params)
    if args.delay_steps is not None:
        terrains = [t._replace(delay_steps=args.delay_steps) for t in terrains]
    for t in terrains:
        if not 0 <= t.delay_steps < cfg.steps:
            raise ConfigError(f"optcar synth: the command delay of {t.path} must be in [0, {cfg.steps}) steps, "
                              f"got {t.delay_steps}")
    summary = synthesise(args.out, terrains, config=cfg, seed=args.seed, overwrite=args.overwrite,
                         show_progress=not args.no_progress)
    if args.plot:
        summary["plot"] = str(plot_coverage(args.out, args.plot))
    rows = [{"terrain": name, **{k: (f"{v:.3g}" if isinstance(v, float) else v) for k, v in c.items()}}
            for name, c in summary["coverage"].items()]
    text = (f"wrote {summary['trajectories']:,} rollouts of {summary['seconds']:g} s ({summary['windows']:,} windows) "
            f"to {summary['out']} in {summary['elapsed_s']:.1f} s\n"
            + format_table(rows, ["terrain", "trajectories", "speed_p50", "speed_max", "above_6_m_s", "slip_p95_rad",
                                  "lateral_accel_p95"]))
    emit(summary, as_json=args.json, text=text)
    return 0
