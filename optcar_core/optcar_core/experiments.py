r"""``optcar experiments``: the paper's experiments on the terrain plant, at a named scale.

    optcar experiments train --scale gpu --work DIR [--corpus DIR] [--stages ...] [--deadline S] [--json]
    optcar experiments table1 --scale gpu --work DIR --out DIR [--models work|shipped] [--deadline S] [--json]
    optcar experiments context --scale gpu --model CKPT --out DIR [--json]
    optcar experiments ship --scale gpu --work DIR

The same stages run at every scale; a scale (``experiments/<name>.yaml`` at the repository root, or
any YAML path) only sets how much: ``paper`` (the paper's numbers), ``gpu`` (about 40 minutes of one
H100), ``cpu`` (a few hours of a 2-core CPU, labelled as such wherever it is used) and ``ci`` (a
smoke run of the whole chain in minutes, which checks that every stage runs and writes its outputs,
not the result).

``train`` runs these stages in order, each skipped when its outputs are complete, so that running it
again continues where it stopped:

1. ``corpus``: the pretraining corpus (``optcar generate``), regenerated from its seed wherever it is
   missing: the default pretraining world (procedural terrains, vehicles drawn around the
   simulators' nominal car), never a test terrain or a cart;
2. ``pretrain-optcar``, ``pretrain-anycar``, ``pretrain-ikd``: the three pretrained models;
3. ``collect``: the "real" driving, ``optcar collect`` on the target car's plant: ``collect.minutes``
   per fine-tuning terrain (road, gravel, grass, mulch) and ``collect.specialist_minutes`` of road for
   the Specialist (in drives of ``collect.minutes``), each bag from its own seed, in parallel;
4. ``ft-r``, ``ft-rs``, ``specialist``, ``anycar-ft-r``, ``ikd-ft-r``: the five recipes through
   ``optcar adapt`` (datasets, sysid per terrain, synthetic rollouts, fine-tuning, report).

``--deadline S`` bounds the whole call: training ends on a whole epoch before it (``--resume``
continues it), and a stage that cannot start in time is left for the next call. This is how the
stages fit machines lent for minutes at a time (``scripts/gpu_experiments.sh``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .config import ConfigError, load_record, record_to_mapping
from .eval.context import ContextConfig
from .eval.table1 import Table1Config
from .summary import Summary

if TYPE_CHECKING:
    from .models.fkd import FKDConfig

__all__ = ["SCALES_DIR", "CorpusScale", "PretrainScale", "CollectScale", "FinetuneScale", "Scale", "load_scale",
           "TRAIN_STAGES", "FT_TERRAINS", "EVAL_TERRAINS", "train_stages", "collect_plan", "SHIPPED", "ship",
           "table1", "context"]

SCALES_DIR = Path(__file__).resolve().parents[2] / "experiments"
ARCHS = ("optcar", "anycar", "ikd")
RECIPE_INIT = {"ft-r": "optcar", "ft-rs": "optcar", "specialist": "optcar", "anycar-ft-r": "anycar",
               "ikd-ft-r": "ikd"}
TRAIN_STAGES = ("corpus", *(f"pretrain-{a}" for a in ARCHS), "collect", *RECIPE_INIT)
FT_TERRAINS = ("road", "gravel", "grass", "mulch")          # the "real" fine-tuning data (paper section 4.3)
EVAL_TERRAINS = ("road", "wet_grass_slope", "vegetation_dirt", "cart_pulling")  # the test world only


def _positive(owner: str, record: object, *names: str) -> None:
    for name in names:
        value = getattr(record, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ValueError(f"{owner}.{name} must be positive, got {value!r}")


@dataclass(frozen=True)
class CorpusScale:
    vehicles: int = 2000
    seconds: float = 20.0
    seed: int = 0

    def __post_init__(self) -> None:
        _positive("corpus", self, "vehicles", "seconds")


@dataclass(frozen=True)
class PretrainScale:
    optcar_epochs: int = 10
    anycar_epochs: int = 10
    ikd_epochs: int = 10
    windows_per_epoch: int = 0        # 0: every training window once per epoch
    batch_size: int = 4096
    lr: float = 1e-3
    compile: bool = False             # torch.compile the model (worth it on CUDA only)

    def __post_init__(self) -> None:
        _positive("pretrain", self, "optcar_epochs", "anycar_epochs", "ikd_epochs", "batch_size", "lr")

    def epochs(self, arch: str) -> int:
        return int(getattr(self, f"{arch}_epochs"))


@dataclass(frozen=True)
class CollectScale:
    minutes: float = 5.0              # per fine-tuning terrain
    specialist_minutes: float = 30.0  # of road, for the Specialist
    seed: int = 1

    def __post_init__(self) -> None:
        _positive("collect", self, "minutes", "specialist_minutes")


@dataclass(frozen=True)
class FinetuneScale:
    epochs: int = 200
    windows_per_epoch: int = 0
    batch_size: int = 4096
    synth_windows: int = 400_000
    synth_min_speed: float | None = None  # None: the paper's synthetic speeds (adapt.AdaptConfig)
    synth_max_speed: float | None = None
    synth_envelope_factor: float | None = None  # None: the paper's synthetic steering (adapt.AdaptConfig)

    def __post_init__(self) -> None:
        _positive("finetune", self, "epochs", "batch_size", "synth_windows")


@dataclass(frozen=True)
class Scale:
    """How much of each stage: one YAML per named scale, the same commands at every scale."""

    name: str
    description: str = ""
    corpus: CorpusScale = CorpusScale()
    pretrain: PretrainScale = PretrainScale()
    collect: CollectScale = CollectScale()
    finetune: FinetuneScale = FinetuneScale()
    table1: Table1Config = Table1Config()
    context: ContextConfig = ContextConfig()


def load_scale(name_or_path: str | Path) -> Scale:
    """A named scale (``experiments/<name>.yaml``) or a YAML path; errors name the file and the field."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = SCALES_DIR / f"{name_or_path}.yaml"
        if not path.is_file():
            names = sorted(p.stem for p in SCALES_DIR.glob("*.yaml"))
            raise ConfigError(f"--scale {name_or_path!r}: no {path}; the named scales are {', '.join(names)}")
    return load_record(Scale, path)


# --- the stages ---------------------------------------------------------------------------------------


class _Run:
    """One call of ``train``: the scale, the folders, the deadline and what each stage did."""

    def __init__(self, scale: Scale, work: Path, corpus: Path, deadline: float | None, device: str, quiet: bool):
        self.scale, self.work, self.corpus, self.device, self.quiet = scale, work, corpus, device, quiet
        self.started = time.monotonic()
        self.deadline = deadline
        self.results: Summary = {}

    def left(self) -> float | None:
        return None if self.deadline is None else self.deadline - (time.monotonic() - self.started)

    def say(self, text: str) -> None:
        if not self.quiet:
            print(f"experiments: {text}", flush=True)


def _corpus(r: _Run) -> Summary:
    from .data.generate import generate_corpus

    if (r.corpus / "manifest.json").is_file():
        return {"status": "present", "path": str(r.corpus)}
    c = r.scale.corpus
    s = generate_corpus(r.corpus, vehicles=c.vehicles, seconds=c.seconds, seed=c.seed, device=r.device,
                        progress_bar=not r.quiet)
    return {"status": "made", "path": str(r.corpus), "trajectories": s["trajectories"],
            "manifest_hash": s["manifest_hash"]}


def _epochs_done(ckpt: Path) -> int:
    """Epochs that ``ckpt`` has: from its training log, or, for a checkpoint placed there without one
    (a shipped model put back in a fresh work folder), from its metadata. Only the first can resume."""
    if not ckpt.is_file():
        return 0
    if _resumable(ckpt):
        lines = Path(f"{ckpt}.log.jsonl").read_text().splitlines()
        return int(json.loads(lines[-1])["epoch"]) if lines else 0
    from .models.checkpoint import CheckpointError, load_checkpoint

    try:
        return int(load_checkpoint(ckpt)[1].get("epochs", 0))
    except (CheckpointError, TypeError, ValueError):
        return 0


def _resumable(ckpt: Path) -> bool:
    return Path(f"{ckpt}.log.jsonl").is_file() and Path(f"{ckpt}.train-state.pt").is_file()


def _pretrain(r: _Run, arch: str) -> Summary:
    from .models.fkd import FKDConfig
    from .train import TrainConfig, train

    p = r.scale.pretrain
    ckpt = r.work / "pretrain" / f"{arch}.pt"
    base = TrainConfig()
    model = dataclasses.replace(base.model, arch=arch, history_actions=FKDConfig.for_arch(arch).history_actions)
    superseded = _supersede(ckpt, model)
    done = _epochs_done(ckpt)
    if done >= p.epochs(arch):
        return {"status": "present", "checkpoint": str(ckpt), "epochs": done}
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(base, model=model, epochs=p.epochs(arch),
                              windows_per_epoch=p.windows_per_epoch, batch_size=p.batch_size, lr=p.lr,
                              compile=p.compile)
    s = train(cfg, data=r.corpus, out=ckpt, device=r.device, resume=done > 0 and _resumable(ckpt), quiet=r.quiet,
              stop_after_seconds=r.left())
    status = "done" if s["epochs_done"] >= cfg.epochs else "unfinished"
    return {"status": status, "checkpoint": str(ckpt), "epochs": s["epochs_done"], "of": cfg.epochs,
            "windows_per_s": s["windows_per_s"], "last": s["last"],
            **({"superseded": superseded} if superseded else {})}


def _supersede(ckpt: Path, wanted: FKDConfig) -> str | None:
    """A checkpoint whose model reads the history's commands where ``wanted`` does not, or the other way
    round (an IKD made before ``FKDConfig.for_arch`` turned them off), is moved aside with its log and
    train state, under ``<name>.superseded``, so that pretraining starts over; returns what was moved,
    or None. Other differences are left to ``train``'s own checks."""
    from .models.checkpoint import CheckpointError, load_checkpoint

    if not ckpt.is_file():
        return None
    try:
        have = load_checkpoint(ckpt)[0].config
    except (CheckpointError, TypeError, ValueError):
        return None
    if have.history_actions == wanted.history_actions:
        return None
    moved = ckpt.with_name(ckpt.name + ".superseded")
    for suffix in ("", ".log.jsonl", ".train-state.pt", ".loss.png"):
        source = Path(f"{ckpt}{suffix}")
        if source.is_file():
            source.replace(Path(f"{moved}{suffix}"))
    return str(moved)


def _collect_one(out: Path, terrain: str, minutes: float, seed: int) -> Summary:
    from .collect import collect

    if out.exists():  # a bag cut short by an earlier call: make it again from its seed
        import shutil
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    s = collect(out, terrain=terrain, minutes=minutes, seed=seed, show_progress=False)
    return {"terrain": terrain, "minutes": minutes, "seed": seed, "odom_messages": s["odom_messages"]}


def collect_plan(scale: CollectScale, work: Path) -> dict[str, tuple[Path, str, float, int]]:
    """Every bag of the "real" driving: name -> (bag, terrain, minutes, seed). The Specialist's road
    driving is recorded in drives of at most ``minutes`` each (its own seeds), as a team would."""
    plan = {t: (work / "bags" / t / "bag", t, scale.minutes, scale.seed + i) for i, t in enumerate(FT_TERRAINS)}
    drives = max(1, round(scale.specialist_minutes / scale.minutes))
    for k in range(drives):
        plan[f"specialist-{k}"] = (work / "bags_specialist" / "road" / f"bag{k}", "road",
                                   scale.specialist_minutes / drives, scale.seed + 100 + k)
    return plan


def _collect(r: _Run) -> Summary:
    """The bags not yet complete, driven in parallel processes (each bag is one seeded simulation)."""
    from concurrent.futures import ProcessPoolExecutor

    todo = {name: job for name, job in collect_plan(r.scale.collect, r.work).items()
            if not (job[0] / "metadata.yaml").is_file()}
    if not todo:
        return {"status": "present", "made": {}}
    with ProcessPoolExecutor(max_workers=min(len(todo), os.cpu_count() or 1)) as pool:
        futures = {name: pool.submit(_collect_one, *job) for name, job in todo.items()}
        made = {name: f.result() for name, f in futures.items()}
    return {"status": "made", "made": made}


def _recipe(r: _Run, recipe: str) -> Summary:
    from .adapt import AdaptConfig, adapt

    init = r.work / "pretrain" / f"{RECIPE_INIT[recipe]}.pt"
    if _epochs_done(init) < r.scale.pretrain.epochs(RECIPE_INIT[recipe]):
        return {"status": "waiting", "for": f"pretrain-{RECIPE_INIT[recipe]}"}
    out = r.work / "adapt" / recipe
    if (out / "report.md").is_file():
        return {"status": "present", "model": str(out / "model.pt")}
    f = r.scale.finetune
    bags = r.work / ("bags_specialist" if recipe == "specialist" else "bags")
    config = AdaptConfig(recipe=recipe, epochs=f.epochs, windows_per_epoch=f.windows_per_epoch,
                         batch_size=f.batch_size, synth_windows=f.synth_windows, synth_min_speed=f.synth_min_speed,
                         synth_max_speed=f.synth_max_speed, synth_envelope_factor=f.synth_envelope_factor)
    # The recipes on the shared bags (all but the Specialist) share one system identification: the
    # first finished one's (adapt takes it per terrain only where the training data are the same).
    shared = None if recipe == "specialist" else next(
        (d for d in (r.work / "adapt" / o for o in RECIPE_INIT if o not in (recipe, "specialist"))
         if (d / "adapt.json").is_file() and "sysid" in json.loads((d / "adapt.json").read_text())["stages"]), None)
    s = adapt(bags=bags, init=init, out=out, config=config, device=r.device, quiet=r.quiet,
              stop_after_seconds=r.left(), sysid_from=shared)
    return {"status": "done" if s["finished"] else "unfinished", "model": s["model"],
            "open_loop": s.get("open_loop"), "warnings": s["warnings"]}


def train_stages(scale: Scale, *, work: str | Path, corpus: str | Path | None = None,
                 stages: tuple[str, ...] = TRAIN_STAGES, deadline: float | None = None, device: str = "auto",
                 quiet: bool = False, min_stage_seconds: float = 60.0) -> Summary:
    """Run (or continue) the training stages of ``scale`` under ``work``; returns what each stage did.

    ``deadline``: seconds for the whole call; a stage is not started with less than
    ``min_stage_seconds`` left. ``corpus``: where the pretraining corpus lives (default ``work/corpus``;
    put it outside a folder that travels between machines).
    """
    bad = [s for s in stages if s not in TRAIN_STAGES]
    if bad:
        raise ValueError(f"--stages: unknown {', '.join(bad)}; the stages are {', '.join(TRAIN_STAGES)}")
    work = Path(work)
    r = _Run(scale, work, Path(corpus) if corpus is not None else work / "corpus", deadline, device, quiet)
    work.mkdir(parents=True, exist_ok=True)
    for name in (s for s in TRAIN_STAGES if s in stages):
        left = r.left()
        if left is not None and left < min_stage_seconds:
            r.results[name] = {"status": "skipped", "why": f"{left:.0f} s left before the deadline"}
            continue
        needs_corpus = name.startswith("pretrain-") and _epochs_done(work / "pretrain" / f"{name[9:]}.pt") < \
            scale.pretrain.epochs(name[9:])
        if needs_corpus and not (r.corpus / "manifest.json").is_file():
            r.results.setdefault("corpus", _corpus(r))
        r.say(f"{name} ...")
        t0 = time.monotonic()
        if name == "corpus":
            result = _corpus(r)
        elif name.startswith("pretrain-"):
            result = _pretrain(r, name[len("pretrain-"):])
        elif name == "collect":
            result = _collect(r)
        else:
            result = _recipe(r, name)
        result["seconds"] = time.monotonic() - t0
        r.results[name] = result
        r.say(f"{name}: {result['status']} ({result['seconds']:.0f} s)")
    summary = {"command": "experiments train", "scale": scale.name, "work": str(work), "corpus": str(r.corpus),
               "stages": r.results, "elapsed_s": time.monotonic() - r.started,
               "finished": all(v["status"] in ("present", "done", "made") for v in r.results.values())}
    (work / "experiments.json").write_text(json.dumps({"scale": record_to_mapping(scale), **summary}, indent=1))
    return summary


# --- shipping -----------------------------------------------------------------------------------------

# shipped name -> (file under the work folder, what it is, the stage that makes it)
SHIPPED: dict[str, tuple[str, str, str]] = {
    "optcar-pretrained": ("pretrain/optcar.pt", "OptCar pretrained generalist (history-conditioned FKD, FiLM)",
                          "pretrain-optcar"),
    "anycar-pretrained": ("pretrain/anycar.pt", "AnyCar-style pretrained generalist (history tokens, no FiLM)",
                          "pretrain-anycar"),
    "ikd-pretrained": ("pretrain/ikd.pt", "IKD baseline, pretrained", "pretrain-ikd"),
    "optcar-ft-r": ("adapt/ft-r/model.pt", "OptCar fine-tuned on the real driving only (FT-R)", "ft-r"),
    "optcar-ft-rs": ("adapt/ft-rs/model.pt", "OptCar fine-tuned on real plus targeted synthetic data (FT-RS); "
                     "the default controller model", "ft-rs"),
    "optcar-specialist": ("adapt/specialist/model.pt", "OptCar road specialist (30 min of road only)", "specialist"),
    "anycar-ft-r": ("adapt/anycar-ft-r/model.pt", "AnyCar-style fine-tuned on the real driving (FT-R)", "anycar-ft-r"),
    "ikd-ft-r": ("adapt/ikd-ft-r/model.pt", "IKD fine-tuned on the real driving (FT-R)", "ikd-ft-r"),
}


def _last_validation(ckpt: Path) -> Summary:
    log = Path(f"{ckpt}.log.jsonl")
    lines = log.read_text().splitlines() if log.is_file() else []
    last = json.loads(lines[-1]) if lines else {}
    return {k: v for k, v in last.items() if k.startswith(("ade_", "fde_", "mae_", "val_"))}  # mae_: IKD's


def ship(work: str | Path, scale: Scale, *, into: str | Path | None = None) -> Summary:
    """Copy every finished model of ``work`` into the package's checkpoints, each with its model card."""
    import shutil

    from .models import shipped

    work, into = Path(work), Path(into) if into is not None else shipped.SHIPPED_DIR
    into.mkdir(parents=True, exist_ok=True)
    done = {}
    for name, (rel, description, stage) in SHIPPED.items():
        src = work / rel
        recipe = not stage.startswith("pretrain-")
        # a recipe ships once adapt reported
        if not src.is_file() or recipe and not (src.parent / "report.md").is_file():
            continue
        dst = into / f"{name}.pt"
        digest = shipped.sha256(src)
        if dst.is_file() and dst.with_suffix(".md").is_file() and shipped.sha256(dst) == digest:
            done[name] = {"file": str(dst), "sha256": digest, "bytes": dst.stat().st_size,
                          "status": "unchanged"}  # its card was written by the run that trained it
            continue
        shutil.copyfile(src, dst)
        c = scale.corpus
        data = (f"pretraining corpus of {c.vehicles:,} randomised vehicles x {c.seconds:g} s (seed {c.seed}; "
                "procedural terrains, simulator car)")
        if recipe:
            f = scale.collect
            data = (f"{f.minutes:g} min of collected driving per terrain ({', '.join(FT_TERRAINS)})"
                    if stage != "specialist" else f"{f.specialist_minutes:g} min of collected road driving")
            if stage == "ft-rs":
                from .adapt import AdaptConfig

                speeds = AdaptConfig(synth_min_speed=scale.finetune.synth_min_speed,
                                     synth_max_speed=scale.finetune.synth_max_speed).synth_speed()
                narrowed = (scale.finetune.synth_min_speed, scale.finetune.synth_max_speed) != (None, None)
                data += (f" plus {scale.finetune.synth_windows:,} synthetic windows of the identified DBMs"
                         + (f" at {speeds.v_min:g} to {speeds.v_max:g} m/s" if narrowed else "")
                         + (f", turning within {scale.finetune.synth_envelope_factor:g}x the lateral acceleration "
                            "of the real driving" if scale.finetune.synth_envelope_factor is not None else ""))
            data += "; init: the pretrained checkpoint of this scale"
        card = shipped.model_card(dst, name=name, scale=scale.name, description=description, data=data,
                                  validation=_last_validation(src),
                                  command=f"optcar experiments train --scale {scale.name} --work WORK"
                                          f"  # stage {stage}\n"
                                          f"optcar experiments ship --scale {scale.name} --work WORK")
        dst.with_suffix(".md").write_text(card)
        done[name] = {"file": str(dst), "sha256": shipped.sha256(dst), "bytes": dst.stat().st_size}
    # The identified DBMs of the fine-tuning terrains: what the DBM and IKD baselines drive with.
    sysid = next((d for d in (work / "adapt" / r / "sysid" for r in ("ft-rs", "ft-r")) if d.is_dir()), None)
    if sysid is not None:
        (into / "sysid").mkdir(exist_ok=True)
        from .eval.table1 import deployed_sysid

        for terrain in FT_TERRAINS:  # what a team deploys: the fit, or the prior where the fit was worse
            deployed = deployed_sysid(sysid, terrain)
            if deployed.is_file():
                shutil.copyfile(deployed, into / "sysid" / f"{terrain}.yaml")
                done[f"sysid/{terrain}.yaml"] = {"file": str(into / "sysid" / f"{terrain}.yaml"),
                                                 "sha256": shipped.sha256(deployed),
                                                 "bytes": deployed.stat().st_size, "from": deployed.name}
    return {"command": "experiments ship", "scale": scale.name, "into": str(into), "shipped": done}


# --- table 1 and the context study --------------------------------------------------------------------


def table1(scale: Scale, *, work: str | Path | None, out: str | Path, models: str = "work", device: str = "auto",
           deadline: float | None = None, quiet: bool = False,
           methods: tuple[str, ...] | None = None) -> Summary:
    """Table 1 of ``scale`` into ``out``: the six methods (or those named in ``methods``) from ``work``
    (``models="work"``) or the shipped checkpoints (``models="shipped"``); resumable, then ``table1.md``
    and the plots."""
    from .eval import table1 as t1
    from .models import shipped

    if models == "work":
        if work is None:
            raise ValueError("experiments table1: --work is needed with --models work")
        all_methods = t1.methods_from_work(work)
    elif models == "shipped":
        sysid = {t: str(shipped.SHIPPED_DIR / "sysid" / f"{t}.yaml") for t in set(t1.IDENTIFIED_FOR.values())}
        names = {"IKD FT-R": "ikd-ft-r", "AnyCar FT-R": "anycar-ft-r", "OptCar Specialist": "optcar-specialist",
                 "OptCar FT-R": "optcar-ft-r", "OptCar FT-RS": "optcar-ft-rs"}
        all_methods = [t1.Method("DBM", "dbm", dbm_params=sysid)] + [
            t1.Method(m, "ikd" if m.startswith("IKD") else "fkd", names[m], sysid if m.startswith("IKD") else None)
            for m in t1.METHODS[1:]]
    else:
        raise ValueError(f"experiments table1: --models must be work or shipped, got {models!r}")
    if methods is not None:
        unknown = sorted(set(methods) - set(t1.METHODS))
        if unknown:
            raise ValueError(f"experiments table1: --methods {unknown}: the methods are {', '.join(t1.METHODS)}")
    chosen = [m for m in all_methods if methods is None or m.name in methods]
    missing = [m.model for m in chosen if m.model and not shipped.resolve(m.model).is_file()]
    missing += sorted({p for m in chosen for p in (m.dbm_params or {}).values() if not Path(p).is_file()})
    if missing:
        raise ValueError(f"experiments table1: missing {', '.join(map(str, missing))}; run experiments train first")
    bar = None
    if not quiet:
        from .summary import progress
        c = scale.table1
        bar = progress(total=len(c.terrains) * len(c.speeds) * c.repeats * len(chosen), desc="table1", unit="episode")
    summary = t1.run_table1(chosen, scale.table1, out, device=device, deadline=deadline,
                            on_episode=(lambda row: bar.update(1)) if bar is not None else None)
    if bar is not None:
        bar.close()
    summary.update(t1.write_outputs(out, scale=scale.name, config=scale.table1))
    summary.update(command="experiments table1", scale=scale.name, models=models,
                   finished=summary["episodes_left"] == 0)
    return summary


def context(scale: Scale, *, model: str | Path, out: str | Path, device: str = "auto",
            quiet: bool = False) -> Summary:
    """Appendix E: c_t of ``model`` in closed-loop runs of ``scale.context``, PCA and LDA, plots."""
    import numpy as np

    from .eval import context as ctx

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    c = scale.context
    bar = None
    if not quiet:
        from .summary import progress
        bar = progress(total=len(c.terrains) * len(c.speeds), desc="context runs", unit="run")
    data = ctx.collect_contexts(model, c, device=device, on_run=(lambda t, v: bar.update(1)) if bar else None)
    if bar is not None:
        bar.close()
    proj = ctx.project(data)
    # the arrays by name (none named allow_pickle)
    np.savez_compressed(out / "contexts.npz", **data, pca=proj["pca"], lda=proj["lda"])  # type: ignore[arg-type]
    ctx.plot_projections(data, proj, out / "context_projections.png",
                         title=f"context c_t of {Path(str(model)).name} (scale {scale.name}): LDA terrain accuracy "
                               f"{proj['terrain_accuracy']:.2f}, chance {proj['chance']:.2f}")
    summary = {"command": "experiments context", "scale": scale.name, "model": str(model), "out": str(out),
               **{k: v for k, v in proj.items() if k not in ("pca", "lda")},
               "plot": str(out / "context_projections.png"), "data": str(out / "contexts.npz")}
    (out / "context.json").write_text(json.dumps(summary, indent=1))
    return summary
