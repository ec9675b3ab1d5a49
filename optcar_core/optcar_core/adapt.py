"""``optcar adapt``: the whole specialisation chain of the paper's section 4.3 in one command.

    optcar adapt --bags DIR --init CKPT --recipe ft-rs --out DIR [--vehicle target] [--epochs N]
                 [--synth-windows N] [--holdout 0.2] [--device D] [--json]

Stages, each recorded in ``OUT/adapt.json`` when it completes, so that running the same command
again after an interruption continues where it stopped (the fine-tuning itself resumes from its
last completed epoch):

1. ``datasets``: every bag under ``--bags`` (a rosbag2 directory or an ``.mcap`` file, searched
   recursively) is grouped by terrain: the ``optcar.terrain_name``/``optcar.terrain`` entry that
   ``optcar collect`` writes into the bag's metadata, else the name of the folder holding the bag
   below ``--bags``. Each terrain's bags become one corpus (``bags_to_dataset``, with the init
   model's M and N), split in time: the last ``holdout`` share of each terrain's trajectories is
   held out for the report, and the trajectories before them that share states with the first
   held-out one are dropped (``holdout_split``: pieces of T states cut every P = T - (M + N) states
   overlap their next ceil(T / P) - 1 pieces).
2. ``sysid``: per terrain, the DBM's terrain parameters and the command delay are fitted on the
   training part (``optcar sysid``), with a plot of the fit.
3. ``synth``: targeted rollouts of the identified DBMs (``optcar synth``), each under its terrain's
   identified command delay, when the recipe uses them.
   A terrain whose fit is worse than the vehicle prior in 1-s open loop uses the prior, with a warning.
4. ``finetune``: the recipe (``optcar finetune``) from ``--init`` on the training data.
5. ``report``: open-loop errors of the initial and the adapted model on the held-out real
   trajectories, per terrain; ``OUT/report.md`` with the sysid fits, the loss curve and the
   open-loop comparison as plots.

Bad input is reported, not fatal, where going on is sound: a terrain with less than
``warn_minutes`` of usable driving gets a warning; one whose bags give no usable segment, or too
little for system identification, is left out of that stage with a warning; only no usable data
at all, or a model that cannot be loaded, stops the chain.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import shutil
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .bags import BagError, is_bag, read_custom_data
from .config import is_positive_number
from .data.drivers import SpeedProfileConfig
from .data.from_bag import ToDatasetConfig, bags_to_dataset
from .data.store import Corpus, CorpusWriter, concat_corpora, open_corpus
from .dynamics import dbm
from .summary import Summary, format_number, markdown_table

__all__ = ["AdaptConfig", "STAGES", "AdaptError", "find_bags", "bag_terrain", "holdout_split", "adapt"]

STAGES = ("datasets", "sysid", "synth", "finetune", "report")
STATE_FILE = "adapt.json"
STATE_VERSION = 1


class AdaptError(ValueError):
    """The chain cannot go on; the message names the input at fault."""


@dataclass(frozen=True)
class AdaptConfig:
    recipe: str = "ft-rs"
    vehicle: str = "target"          # DBM YAML: the fixed parameters and the sysid prior
    holdout: float = 0.2             # share of each terrain's real trajectories held out for the report
    warn_minutes: float = 4.0        # less usable driving than this per terrain gets a warning
    synth_windows: int = 400_000     # over all terrains (the paper's 400K)
    # None: the synthetic speed profiles span the paper's [-2, 8] m/s. A speed v: they span [v, 8] m/s,
    # forward only, so that the synthetic data targets the fast regime that the real driving lacks and
    # leaves the slow one, where the real data is enough and the identified DBMs are least right, to it.
    synth_min_speed: float | None = None
    # None: up to the paper's 8 m/s. A speed v: up to v, so that the synthetic data stays below the
    # speeds where the DBM, whose tires have no friction limit, predicts more grip than a car has.
    synth_max_speed: float | None = None
    # None: the paper's synthetic steering. A factor F: the synthetic turns stay within F times the
    # lateral acceleration of each terrain's real driving (synth's module docstring), so that the DBM,
    # whose tires have no friction limit, is driven fast but not past the grip the data showed.
    synth_envelope_factor: float | None = None
    epochs: int | None = None        # None: the recipe's (200)
    windows_per_epoch: int | None = None
    batch_size: int | None = None
    eval_max_windows: int = 20_000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.holdout < 0.9:
            raise ValueError(f"AdaptConfig.holdout must be in (0, 0.9), got {self.holdout!r}")
        if self.synth_windows < 1:
            raise ValueError(f"AdaptConfig.synth_windows must be positive, got {self.synth_windows!r}")
        top = SpeedProfileConfig().v_max
        if self.synth_min_speed is not None and not (isinstance(self.synth_min_speed, (int, float))
                                                      and 0.0 <= self.synth_min_speed < top):
            raise ValueError(f"AdaptConfig.synth_min_speed must be None or in [0, {top:g}) m/s, "
                             f"got {self.synth_min_speed!r}")
        low = self.synth_min_speed if self.synth_min_speed is not None else 0.0
        if self.synth_max_speed is not None and not (isinstance(self.synth_max_speed, (int, float))
                                                      and low < self.synth_max_speed <= top):
            raise ValueError(f"AdaptConfig.synth_max_speed must be None or in ({low:g}, {top:g}] m/s "
                             f"(above synth_min_speed), got {self.synth_max_speed!r}")
        if self.synth_envelope_factor is not None and not is_positive_number(self.synth_envelope_factor):
            raise ValueError(f"AdaptConfig.synth_envelope_factor must be None or a positive number, "
                             f"got {self.synth_envelope_factor!r}")

    def synth_speed(self) -> SpeedProfileConfig:
        """The speed profiles of the synthetic rollouts (see ``synth_min_speed``, ``synth_max_speed``)."""
        speeds = SpeedProfileConfig()
        if self.synth_min_speed is not None:
            speeds = dataclasses.replace(speeds, v_min=float(self.synth_min_speed), reverse_prob=0.0)
        if self.synth_max_speed is not None:
            speeds = dataclasses.replace(speeds, v_max=float(self.synth_max_speed))
        return speeds


# --- inputs -------------------------------------------------------------------------------------------


def find_bags(root: str | os.PathLike) -> list[Path]:
    """Every bag below ``root`` (``root`` itself may be one), sorted: each directory with a rosbag2
    ``metadata.yaml``, and each other ``.mcap`` file on its own (a bare file, or a chunk of a recording
    that never closed)."""
    root = Path(root)
    if not root.exists():
        raise AdaptError(f"--bags {root}: no such directory")
    if root.is_file() and is_bag(root) or (root / "metadata.yaml").is_file():
        return [root]
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if (here / "metadata.yaml").is_file():
            found.append(here)
            dirnames.clear()
            continue
        found += [here / f for f in filenames if f.endswith(".mcap")]
        dirnames.sort()
    if not found:
        raise AdaptError(f"--bags {root}: no rosbag2 bag (a directory with metadata.yaml or an .mcap file) in it")
    return sorted(found)


def bag_terrain(bag: Path, root: Path) -> str:
    """The bag's terrain: its recorded ``optcar.terrain_name``/``optcar.terrain``, else its folder below ``root``."""
    try:
        data = read_custom_data(bag)
    except BagError:
        data = {}
    for key in ("optcar.terrain_name", "optcar.terrain"):
        if data.get(key):
            return Path(data[key]).stem if data[key].endswith((".yaml", ".yml")) else data[key]
    # the folders from root down to the bag's; a bag directory's own name is not a terrain
    try:
        folders = (bag.parent if bag.is_file() else bag).resolve().relative_to(root.resolve()).parts
    except ValueError:  # root is the bag file itself
        folders = ()
    folders = folders if bag.is_file() else folders[:-1]
    if folders:
        return folders[0]
    raise AdaptError(f"bag {bag}: its terrain is unknown: no optcar.terrain in its metadata (optcar collect writes "
                     f"it) and it is not in a per-terrain folder of {root} (put it in {root}/<terrain>/)")


# --- state ------------------------------------------------------------------------------------------------


class _State:
    """``OUT/adapt.json``: the inputs and each completed stage's outputs, rewritten atomically."""

    def __init__(self, out: Path, inputs: Summary):
        self.path = out / STATE_FILE
        self.data: Summary = {"version": STATE_VERSION, "inputs": inputs, "stages": {}, "warnings": []}
        if self.path.is_file():
            old = json.loads(self.path.read_text())
            if old.get("version") != STATE_VERSION or old.get("inputs") != inputs:
                raise AdaptError(f"{self.path}: an earlier adapt run with other inputs ({old.get('inputs')}) is in "
                                 f"{out}; use another --out, or remove it to start over")
            self.data = old

    def done(self, stage: str) -> Summary | None:
        return self.data["stages"].get(stage)

    def complete(self, stage: str, result: Summary, warnings: list[str]) -> None:
        self.data["stages"][stage] = result
        self.data["warnings"] += [f"{stage}: {w}" for w in warnings]
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=str))
        tmp.replace(self.path)


def _say(message: str, quiet: bool) -> None:
    if not quiet:
        print(f"optcar adapt: {message}", flush=True, file=sys.stderr)


# --- stages ---------------------------------------------------------------------------------------------------


def holdout_split(order: np.ndarray, *, holdout: float, steps: int, span: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The training and held-out trajectories of ``order`` (time order): the last ``holdout`` share held
    out, and before it a gap of the ``ceil(T / P) - 1`` pieces that share states with the first held-out
    one (``T = steps`` states a piece, cut every ``P = T - span`` with ``span = M + N``). None when there
    are too few trajectories to hold any out with that gap."""
    n = len(order)
    stride = steps - span
    gap = -(-steps // stride) - 1
    n_held = int(round(holdout * n))
    if n_held == 0 or n - n_held - gap < 1:
        return None
    return order[:n - n_held - gap], order[n - n_held:]


def _copy_trajectories(corpus: Corpus, indices: np.ndarray, out: Path, metadata: Summary) -> None:
    """The trajectories ``indices`` of ``corpus``, with their valid lengths and labels, as a new corpus."""
    pairs = [corpus.trajectory(int(i)) for i in indices]
    with CorpusWriter(out, metadata=metadata, overwrite=True) as writer:
        writer.add(np.stack([s for s, _ in pairs]), np.stack([a for _, a in pairs]), lengths=corpus.lengths()[indices],
                   labels={name: corpus.labels(name)[indices] for name in corpus.label_names})


def _stage_datasets(bags_root: Path, out: Path, cfg: AdaptConfig, history: int, horizon: int, quiet: bool
                    ) -> tuple[Summary, list[str]]:
    warnings: list[str] = []
    groups: dict[str, list[Path]] = defaultdict(list)
    for bag in find_bags(bags_root):
        groups[bag_terrain(bag, bags_root)].append(bag)
    to_dataset = ToDatasetConfig(history=history, horizon=horizon, steps=max(500, history + horizon + 1))
    terrains: Summary = {}
    for terrain, bags in sorted(groups.items()):
        _say(f"datasets: {terrain}: {len(bags)} bag(s)", quiet)
        whole = out / "real" / f"{terrain}.all"
        try:
            summary = bags_to_dataset(bags, whole, terrain=terrain, config=to_dataset, overwrite=True,
                                      show_progress=not quiet)
        except BagError as exc:
            warnings.append(f"{terrain}: no usable driving, left out: {exc}")
            continue
        minutes = summary["kept_seconds"] / 60.0
        if minutes < cfg.warn_minutes:
            warnings.append(f"{terrain}: only {minutes:.1f} min of usable driving (the paper uses 5 min per "
                            f"terrain; at least {cfg.warn_minutes:g} min is advised)")
        corpus = open_corpus(whole)
        n = corpus.n_trajectories
        order = np.lexsort((corpus.labels("start_s"), corpus.labels("segment")))  # time order
        split = holdout_split(order, holdout=cfg.holdout, steps=to_dataset.steps, span=history + horizon)
        if split is None:
            warnings.append(f"{terrain}: {n} trajectories, too few to hold any out; all are used for training "
                            f"and none for this terrain's report")
            train_idx, held_idx = order, order[:0]
        else:
            train_idx, held_idx = split
        meta = dict(corpus.manifest["metadata"])
        _copy_trajectories(corpus, np.sort(train_idx), out / "real" / terrain, {**meta, "split": "train"})
        if held_idx.size:
            _copy_trajectories(corpus, np.sort(held_idx), out / "heldout" / terrain, {**meta, "split": "heldout"})
        terrains[terrain] = {"bags": [str(b) for b in bags], "minutes": minutes, "trajectories": n,
                             "train": str(out / "real" / terrain), "train_trajectories": int(train_idx.size),
                             "heldout": str(out / "heldout" / terrain) if held_idx.size else None,
                             "heldout_trajectories": int(held_idx.size), "windows": summary["stored_windows"]}
    if not terrains:
        raise AdaptError(f"--bags {bags_root}: no terrain gave usable driving:\n  " + "\n  ".join(warnings))
    return {"terrains": terrains}, warnings


def _data_hash(corpus: Path) -> str:
    """A dataset's identity: its corpus's ``manifest_hash`` (the arrays, not their metadata or date)."""
    return open_corpus(corpus).manifest_hash


def _earlier_sysid(earlier: Path | None, cfg: AdaptConfig, prior: dbm.DBMParams) -> dict[str, tuple[Summary, str]]:
    """terrain -> (its sysid result, its training data's hash) of the finished sysid stage of the adapt
    run in ``earlier`` (``sysid_from``), where that run identified from the same prior; {} if none."""
    from . import sysid

    if earlier is None or not (earlier / STATE_FILE).is_file():
        return {}
    state = json.loads((earlier / STATE_FILE).read_text())
    stages = state.get("stages", {})
    if state.get("version") != STATE_VERSION or "sysid" not in stages or "datasets" not in stages \
            or state.get("inputs", {}).get("vehicle") != cfg.vehicle:
        return {}
    found = {}
    for terrain, result in stages["sysid"]["terrains"].items():
        train = Path(stages["datasets"]["terrains"][terrain]["train"])
        # a fit from before sysid identified the command delay and the data's envelope is not reused
        if result.get("prior") == {k: getattr(prior, k) for k in sysid.IDENTIFIED_PARAMS} and train.is_dir() \
                and "delay_steps" in result and "lateral_envelope" in result:
            found[terrain] = (result, _data_hash(train))
    return found


def _reuse_sysid(terrain: str, earlier: Summary, out: Path) -> tuple[Summary, list[str]]:
    """``earlier``'s sysid result of ``terrain``, its files copied into ``out/sysid``; and its warnings."""
    result = dict(earlier, reused_from=earlier["params"])
    for key in ("params", "plot", "used_for_synth"):
        source = Path(earlier[key])
        shutil.copy2(source, out / "sysid" / source.name)
        result[key] = str(out / "sysid" / source.name)
    warnings = [f"{terrain}: {w}" for w in earlier["warnings"]]
    if result["used_for_synth"] != result["params"]:
        warnings.append(_worse_than_prior(terrain, earlier["open_loop_rmse_before"], earlier["open_loop_rmse_after"]))
    return result, warnings


def _worse_than_prior(terrain: str, before: Summary, after: Summary) -> str:
    """The warning for a fit whose 1-s open-loop positions are worse than the prior's."""
    return (f"{terrain}: the fit predicts 1-s positions worse than the prior "
            f"({before['position']:.3f} -> {after['position']:.3f} m); synth uses the prior")


def _stage_sysid(datasets: Summary, out: Path, cfg: AdaptConfig, quiet: bool,
                 sysid_from: Path | None = None) -> tuple[Summary, list[str]]:
    from . import sysid

    warnings: list[str] = []
    prior = dbm.load_params(cfg.vehicle)
    (out / "sysid").mkdir(parents=True, exist_ok=True)
    earlier = _earlier_sysid(sysid_from, cfg, prior)
    results: Summary = {}
    for terrain, info in datasets["terrains"].items():
        if terrain in earlier and earlier[terrain][1] == _data_hash(Path(info["train"])):
            _say(f"sysid: {terrain}: the same data as {sysid_from}'s, its fit reused", quiet)
            results[terrain], reused_warnings = _reuse_sysid(terrain, earlier[terrain][0], out)
            warnings += reused_warnings
            continue
        _say(f"sysid: {terrain}", quiet)
        try:
            segments = sysid.load_segments([info["train"]], show_progress=not quiet)
            result = sysid.identify(segments, prior, source=f"{terrain} ({info['train']})", show_progress=not quiet)
        except ValueError as exc:
            warnings.append(f"{terrain}: system identification impossible, no synthetic data for it: {exc}")
            continue
        warnings += [f"{terrain}: {w}" for w in result.warnings]
        params_path = out / "sysid" / f"{terrain}.yaml"
        dbm.save_params(result.params, params_path,
                        header=sysid.params_header(result, data=info["train"], vehicle=cfg.vehicle),
                        delay_steps=result.delay_steps, lateral_envelope=result.lateral_envelope or None)
        plot = sysid.plot_fit(result, segments, out / "sysid" / f"{terrain}.png")
        before, after = result.open_loop_rmse_before, result.open_loop_rmse_after
        use_fit = after["position"] <= before["position"]
        if not use_fit:
            warnings.append(_worse_than_prior(terrain, before, after))
            dbm.save_params(prior, out / "sysid" / f"{terrain}.synth.yaml",
                            header=f"the prior ({cfg.vehicle}): the fit of {terrain} was worse in open loop",
                            delay_steps=result.delay_steps, lateral_envelope=result.lateral_envelope or None)
        results[terrain] = {"params": str(params_path), "plot": str(plot), "converged": result.converged,
                            "used_for_synth": str(params_path if use_fit else out / "sysid" / f"{terrain}.synth.yaml"),
                            "one_step_rmse_before": result.one_step_rmse_before,
                            "one_step_rmse_after": result.one_step_rmse_after,
                            "open_loop_rmse_before": before, "open_loop_rmse_after": after,
                            "identified": {k: getattr(result.params, k) for k in sysid.IDENTIFIED_PARAMS},
                            "delay_steps": result.delay_steps,
                            "lateral_envelope": result.lateral_envelope,
                            "prior": {k: getattr(prior, k) for k in sysid.IDENTIFIED_PARAMS},
                            "warnings": result.warnings}
    return {"terrains": results}, warnings


def _stage_synth(sysid_out: Summary, out: Path, cfg: AdaptConfig, history: int, horizon: int, quiet: bool
                 ) -> tuple[Summary, list[str]]:
    from . import synth

    if not sysid_out["terrains"]:
        return {"corpus": None}, ["no terrain was identified: fine-tuning goes on without synthetic data"]
    items = [f"{t}={r['used_for_synth']}" for t, r in sysid_out["terrains"].items()]
    _say(f"synth: {len(items)} terrain(s), {cfg.synth_windows:,} windows", quiet)
    config = synth.SynthConfig(windows=cfg.synth_windows, history=history, horizon=horizon, speed=cfg.synth_speed(),
                               envelope_factor=cfg.synth_envelope_factor)
    # each terrain rolled out under the command delay that sysid identified there, and within the
    # envelope of its data when asked: both are in the file beside the parameters
    terrains = synth.parse_params(items)
    summary = synth.synthesise(out / "synth", terrains, config=config, seed=cfg.seed, overwrite=True,
                               show_progress=not quiet)
    return {"corpus": str(out / "synth"), "windows": summary["windows"], "coverage": summary["coverage"]}, []


class _Unfinished(Exception):
    """The fine-tuning stopped at its time budget; run the chain again to continue it."""


def _stage_finetune(datasets: Summary, synth_out: Summary | None, init: Path, out: Path,
                    cfg: AdaptConfig, device: str, quiet: bool,
                    stop_after_seconds: float | None = None) -> tuple[Summary, list[str]]:
    from .finetune import RECIPES, finetune

    recipe = RECIPES[cfg.recipe]
    warnings: list[str] = []
    terrains = datasets["terrains"]
    if recipe.name == "specialist":
        if "road" not in terrains:
            raise AdaptError(f"recipe specialist trains on road data only, and --bags has none "
                             f"(terrains: {', '.join(terrains)})")
        real = [terrains["road"]["train"]]
    else:
        real = [t["train"] for t in terrains.values()]
    data = real + ([synth_out["corpus"]] if synth_out and synth_out.get("corpus") and recipe.uses_synthetic else [])
    if recipe.uses_synthetic and len(data) == len(real):
        warnings.append(f"recipe {recipe.name}: no synthetic data could be made; it trains on real data only")
        recipe_name = "ft-r" if recipe.name == "ft-rs" else recipe.name
    else:
        recipe_name = recipe.name
    overrides = {k: v for k, v in (("epochs", cfg.epochs), ("windows_per_epoch", cfg.windows_per_epoch),
                                   ("batch_size", cfg.batch_size), ("seed", cfg.seed)) if v is not None}
    model = out / "model.pt"
    resume = model.is_file() and model.with_name(model.name + ".train-state.pt").is_file()
    _say(f"finetune: recipe {recipe_name} on {len(data)} corpus(es){' (resuming)' if resume else ''}", quiet)
    summary = finetune(init=init, data=data, out=model, recipe=recipe_name, overrides=overrides, resume=resume,
                       device=device, quiet=quiet, stop_after_seconds=stop_after_seconds)
    if summary["train"]["epochs_done"] < summary["config"]["epochs"]:
        raise _Unfinished(f"finetune: {summary['train']['epochs_done']} of {summary['config']['epochs']} epochs")
    return {"model": str(model), "recipe": recipe_name, "data": data, "summary": summary}, warnings


def _stage_report(datasets: Summary, sysid_out: Summary, synth_out: Summary | None,
                  ft: Summary, init: Path, out: Path, cfg: AdaptConfig, device: str, quiet: bool,
                  warnings_so_far: list[str]) -> tuple[Summary, list[str]]:
    from .eval.open_loop import evaluate_models, plot_open_loop
    from .models.checkpoint import load_checkpoint

    warnings: list[str] = []
    held = [t["heldout"] for t in datasets["terrains"].values() if t["heldout"]]
    evaluation = None
    if not held:
        warnings.append("no held-out real trajectories: the report has no open-loop comparison")
    else:
        data = Path(held[0]) if len(held) == 1 else out / "heldout" / "all"
        if len(held) > 1:
            concat_corpora([Path(h) for h in held], data, overwrite=True)
        models = {"initial": load_checkpoint(init)[0], "adapted": load_checkpoint(ft["model"])[0]}
        _say("report: open-loop errors on the held-out real trajectories", quiet)
        evaluation = evaluate_models(models, open_corpus(data), by_label=("terrain",), device=device,
                                     max_windows=cfg.eval_max_windows, seed=cfg.seed, show_progress=not quiet)
        plot_open_loop(evaluation, out / "open_loop.png")
    report = out / "report.md"
    report.write_text(_markdown(datasets, sysid_out, synth_out, ft, init, evaluation, cfg,
                                warnings_so_far + warnings))
    return {"report": str(report), "open_loop": _headline(evaluation) if evaluation else None}, warnings


# --- report ---------------------------------------------------------------------------------------------------


def _headline(evaluation: Summary) -> Summary:
    """Per model: the overall errors and the per-terrain ones."""
    out: Summary = {}
    for entry in evaluation["checkpoints"]:
        out[entry["name"]] = {"overall": entry["overall"],
                              "terrain": {k: v for k, v in entry.get("labels", {}).get("terrain", {}).items()}}
    return out


def _markdown(datasets, sysid_out, synth_out, ft, init, evaluation, cfg: AdaptConfig, warnings: list[str]) -> str:
    rel = lambda p: os.path.basename(str(p))  # noqa: E731 - the plots sit next to the report
    parts = [f"# optcar adapt: recipe {ft['recipe']}", "",
             f"{_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC, optcar {__version__}. Initial model: "
             f"`{init}`. Adapted model: `{ft['model']}`.", ""]
    if warnings:
        parts += ["## Warnings", ""] + [f"- {w}" for w in warnings] + [""]
    rows = [{"terrain": t, "minutes": i["minutes"], "train trajectories": i["train_trajectories"],
             "held-out trajectories": i["heldout_trajectories"], "bags": len(i["bags"])}
            for t, i in datasets["terrains"].items()]
    parts += ["## Data", "", markdown_table(rows, ["terrain", "minutes", "train trajectories",
                                                   "held-out trajectories", "bags"]), ""]
    parts += ["## System identification", "",
              "One-step and 1-second open-loop RMSE on the sysid's own held-out blocks, prior → fit.", ""]
    rows = []
    for t, r in sysid_out["terrains"].items():
        rows.append({"terrain": t, "converged": r["converged"],
                     "1-step v_lat": f"{r['one_step_rmse_before']['v_lat']:.4f} → "
                                     f"{r['one_step_rmse_after']['v_lat']:.4f}",
                     "1-s position [m]": f"{r['open_loop_rmse_before']['position']:.3f} → "
                                         f"{r['open_loop_rmse_after']['position']:.3f}",
                     "delay [steps]": r.get("delay_steps", 0),
                     **{k: f"{v:.4g}" for k, v in r["identified"].items()}})
    if rows:
        parts += [markdown_table(rows, list(rows[0])), ""]
        parts += [f"![sysid {t}](sysid/{rel(r['plot'])})" for t, r in sysid_out["terrains"].items()] + [""]
    if synth_out and synth_out.get("corpus"):
        sp = cfg.synth_speed()
        parts += ["## Synthetic data", "", f"{synth_out['windows']:,} windows in `{synth_out['corpus']}`, speed "
                  f"profiles in [{sp.v_min:g}, {sp.v_max:g}] m/s" + (", forward only" if sp.reverse_prob == 0 else "")
                  + ".", "",
                  markdown_table([{"terrain": t, **c} for t, c in synth_out["coverage"].items()],
                                 ["terrain", "trajectories", "speed_p50", "speed_max", "above_6_m_s", "slip_p95_rad"]),
                  ""]
    s = ft["summary"]
    trainer = s["train"]
    first, last = trainer.get("first") or {}, trainer.get("last") or {}
    parts += ["## Fine-tuning", "", f"Recipe `{ft['recipe']}` on {len(ft['data'])} corpus(es); "
              f"train loss {format_number(first.get('train_loss'))} (epoch 1) → "
              f"{format_number(last.get('train_loss'))} (epoch {last.get('epoch')}).", ""]
    loss_png = Path(trainer["plot"])
    if loss_png.is_file():
        parts += [f"![loss curve]({rel(loss_png)})", ""]
    if evaluation:
        parts += ["## Open-loop error on held-out real trajectories", "",
                  f"{evaluation['windows']:,} windows; initial vs adapted model, all terrains and per terrain.", ""]
        # a forward model's position and yaw errors, or an IKD's command errors
        keys = [k for k in ("ade_pos_10", "ade_pos_25", "ade_pos_50", "fde_pos_50", "fde_yaw_50",
                            "mae_v_10", "mae_v_50", "mae_steer_10", "mae_steer_50")
                if k in evaluation["checkpoints"][0]["overall"]]
        rows = []
        for entry in evaluation["checkpoints"]:
            rows.append({"model": entry["name"], "terrain": "all", **{k: entry["overall"][k] for k in keys}})
            for t, g in entry.get("labels", {}).get("terrain", {}).items():
                rows.append({"model": entry["name"], "terrain": t, **{k: g.get(k) for k in keys}})
        parts += [markdown_table(rows, ["model", "terrain", *keys]), "", "![open-loop](open_loop.png)", ""]
    return "\n".join(parts)


# --- the chain ------------------------------------------------------------------------------------------------


def adapt(*, bags: str | os.PathLike, init: str | os.PathLike, out: str | os.PathLike,
          config: AdaptConfig = AdaptConfig(), device: str = "auto", quiet: bool = False,
          stop_after_seconds: float | None = None, sysid_from: str | os.PathLike | None = None) -> Summary:
    """Run (or continue) the chain; returns the summary with each stage's result and all warnings.

    ``sysid_from``: the ``--out`` of an earlier adapt run. Each terrain whose training data has the same
    manifest hash as that run's (the same arrays: the same bags, holdout and seed), and that it
    identified from the same prior with a command delay, takes that run's fit instead of identifying it
    again: recipes on the same bags share one system identification. It is not an input of the run:
    the fit is the same either way.

    ``stop_after_seconds`` bounds the fine-tuning (whole epochs, as in ``train.train``). When it ends
    the fine-tuning early, the summary has ``finished: False`` and no report; run again to continue.
    """
    from .finetune import RECIPES
    from .models.checkpoint import load_checkpoint

    if config.recipe not in RECIPES:
        raise AdaptError(f"--recipe {config.recipe!r}: one of {', '.join(RECIPES)}")
    started = time.perf_counter()
    bags, init, out = Path(bags), Path(init), Path(out)
    model, _ = load_checkpoint(init, expect_arch=RECIPES[config.recipe].arch)
    history, horizon = model.config.history, model.config.horizon
    out.mkdir(parents=True, exist_ok=True)
    inputs = {"bags": str(bags.resolve()), "init": str(init.resolve()), **dataclasses.asdict(config)}
    state = _State(out, inputs)

    def stage(name: str, fn, *args):
        done = state.done(name)
        if done is not None:
            _say(f"{name}: done earlier, skipped", quiet)
            return done
        result, warnings = fn(*args)
        for w in warnings:
            _say(f"warning: {name}: {w}", quiet)
        state.complete(name, result, warnings)
        return result

    datasets = stage("datasets", _stage_datasets, bags, out, config, history, horizon, quiet)
    sysid_out = stage("sysid", _stage_sysid, datasets, out, config, quiet,
                      None if sysid_from is None else Path(sysid_from))
    synth_out = None
    if RECIPES[config.recipe].uses_synthetic:
        synth_out = stage("synth", _stage_synth, sysid_out, out, config, history, horizon, quiet)
    try:
        ft = stage("finetune", _stage_finetune, datasets, synth_out, init, out, config, device, quiet,
                   None if stop_after_seconds is None else stop_after_seconds - (time.perf_counter() - started))
    except _Unfinished as exc:
        _say(f"{exc}: stopped at the time budget; run again to continue", quiet)
        return {"command": "adapt", "out": str(out), "finished": False, "model": str(out / "model.pt"),
                "warnings": state.data["warnings"], "elapsed_s": time.perf_counter() - started,
                "stages": {k: k in state.data["stages"] for k in STAGES}}
    report = stage("report", lambda: _stage_report(datasets, sysid_out, synth_out, ft, init, out, config, device,
                                                   quiet, list(state.data["warnings"])))
    return {"command": "adapt", "out": str(out), "finished": True, "recipe": ft["recipe"], "model": ft["model"],
            "report": report["report"], "terrains": sorted(datasets["terrains"]), "open_loop": report["open_loop"],
            "warnings": state.data["warnings"], "elapsed_s": time.perf_counter() - started,
            "stages": {k: k in state.data["stages"] for k in STAGES}}
