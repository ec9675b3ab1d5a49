"""Fine-tuning recipes (paper, section 4.3): ``optcar finetune --init CKPT --data DIR... --recipe R --out CKPT``.

The pretrained model is fine-tuned end to end on ``D_FT`` with the pretraining loss (``train.train``
with ``init=``): AdamW, lr ``1e-3``, weight decay ``1e-2``, 200 epochs, linear warm-up then cosine.

Data kinds, read from each corpus's manifest metadata ``generator`` (else its ``model`` label):

- ``real``: ``optcar bag to-dataset`` (label ``model = "real"``), recorded driving of the target car;
- ``synthetic``: ``optcar synth`` (label ``model = "synthetic"``), rollouts of identified DBMs;
- ``pretraining``: ``optcar generate``, simulated randomised vehicles. Every recipe refuses it.

A corpus written by ``data.store.concat_corpora`` has the kinds of its sources (from the metadata).

Recipes (``RECIPES``), named as in the paper's table 1:

============  ======  ====================  =====================================================
name          arch    data                  notes
============  ======  ====================  =====================================================
ft-r          optcar  real                  OptCar FT-R
ft-rs         optcar  real + synthetic      OptCar FT-RS, ``D_FT = D_real U D_synth`` (both needed)
specialist    optcar  real, terrain "road"  the 30-minute road specialist (warns under 25 min)
anycar-ft-r   anycar  real                  the AnyCar baseline fine-tuned on real data
ikd-ft-r      ikd     real                  the IKD baseline fine-tuned on real data
============  ======  ====================  =====================================================

The training configuration is, from lowest to highest precedence: ``TrainConfig``'s defaults, the
recipe's (epochs, lr, weight decay, warm-up), the keys written in ``--config train.yaml``, then the
flags (``overrides``). The model's sizes always come from ``--init``.

Several ``--data`` directories are concatenated (``concat_corpora``, with a ``source`` label) into
``CKPT.data/`` next to the checkpoint. It is kept, so that ``--resume`` trains on exactly the same
windows: a resumed run reuses it when the sources' manifest hashes still match, and stops otherwise.

Before training, the init model is validated on the trainer's held-out windows (the same split,
``WindowIndex.split(val_fraction, seed)``, and the same ``max_val_windows`` cut, with the trainer's
``validate``), so the summary shows the held-out errors before and after fine-tuning; with several
directories also per source (``eval.open_loop.evaluate_models`` by the ``source`` label).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence, TypedDict

import numpy as np
import torch

from .config import ConfigError, read_yaml, record_from_mapping
from .data.store import MANIFEST, Corpus, CorpusError, concat_corpora, open_corpus
from .data.windows import WindowIndex, WindowSampler
from .models.checkpoint import Metadata, load_checkpoint
from .models.fkd import FKDConfig, KinodynamicModel
from .summary import JSONObject, Summary
from .train import (
    VAL_HORIZONS,
    DistContext,
    TrainConfig,
    resolve_train_device,
    sidecar,
    train,
    validate,
    validation_split,
)

__all__ = ["FinetuneError", "Recipe", "RECIPES", "KINDS", "GENERATORS", "data_kind", "recipe_config", "finetune"]

KINDS: tuple[str, ...] = ("real", "synthetic", "pretraining")
GENERATORS: dict[str, str] = {"optcar bag to-dataset": "real", "optcar synth": "synthetic",
                              "optcar generate": "pretraining"}
CONCAT_GENERATOR = "concat_corpora"  # what data.store.concat_corpora writes
_MODEL_LABELS = {"real": "real", "synthetic": "synthetic"}  # label ``model`` value -> kind, when no generator says
_WAIT_S = 3600.0  # how long torchrun ranks > 0 wait for rank 0 to write CKPT.data/
_OVERRIDABLE = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name != "model")


class FinetuneError(ValueError):
    """Data or a checkpoint that the chosen recipe cannot fine-tune on."""


class RecipeDefaults(TypedDict):
    """The ``TrainConfig`` fields a recipe sets (``Recipe.defaults``)."""

    epochs: int
    lr: float
    weight_decay: float
    warmup_fraction: float
    min_lr_fraction: float


@dataclass(frozen=True)
class Recipe:
    """A named fine-tuning recipe: the arch it fine-tunes, the data it takes and its training defaults."""

    name: str
    arch: str
    kinds: tuple[str, ...]              # data kinds it accepts
    requires: tuple[str, ...]           # kinds that must all be present
    description: str = ""
    terrain: str | None = None          # every trajectory's ``terrain`` label must be this
    warn_real_minutes: float = 0.0      # warn when there is less real driving than this
    epochs: int = 200
    lr: float = 1e-3
    weight_decay: float = 1e-2
    warmup_fraction: float = 0.05
    min_lr_fraction: float = 0.0

    def __post_init__(self) -> None:
        bad = [k for k in (*self.kinds, *self.requires) if k not in KINDS or k == "pretraining"]
        if bad:
            raise ValueError(f"Recipe {self.name!r}: data kinds must be real or synthetic, got {bad}")
        if not set(self.requires) <= set(self.kinds):
            raise ValueError(f"Recipe {self.name!r}: requires {self.requires} are not all among kinds {self.kinds}")

    @property
    def uses_synthetic(self) -> bool:
        """Whether the recipe trains on synthetic data (``optcar synth``)."""
        return "synthetic" in self.kinds

    def defaults(self) -> RecipeDefaults:
        """The ``TrainConfig`` fields this recipe sets."""
        return {"epochs": self.epochs, "lr": self.lr, "weight_decay": self.weight_decay,
                "warmup_fraction": self.warmup_fraction, "min_lr_fraction": self.min_lr_fraction}


RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("ft-r", "optcar", ("real",), ("real",), "OptCar fine-tuned on real data only"),
    Recipe("ft-rs", "optcar", ("real", "synthetic"), ("real", "synthetic"),
           "OptCar fine-tuned on real plus targeted synthetic data (D_FT = D_real U D_synth)"),
    Recipe("specialist", "optcar", ("real",), ("real",), "OptCar road specialist: real road data only (30 min)",
           terrain="road", warn_real_minutes=25.0),
    Recipe("anycar-ft-r", "anycar", ("real",), ("real",), "the AnyCar baseline fine-tuned on real data"),
    Recipe("ikd-ft-r", "ikd", ("real",), ("real",), "the IKD baseline fine-tuned on real data"),
)}


# --- data kinds -----------------------------------------------------------------------------------


def _kind_of_metadata(metadata: Mapping[str, object]) -> str | None:
    gen = metadata.get("generator")
    return GENERATORS.get(gen) if isinstance(gen, str) else None


def _source_kinds(metadata: Mapping[str, object], where: str) -> dict[str, int]:
    """Trajectories of each kind in a ``concat_corpora`` corpus, from its metadata (nested ones too)."""
    counts: dict[str, int] = {}
    sources = metadata.get("sources")
    if not isinstance(sources, list) or not sources:
        raise FinetuneError(f"{where}: metadata field 'sources' of a concatenated corpus is missing or empty")
    for i, src in enumerate(sources):
        meta = src.get("metadata", {}) if isinstance(src, Mapping) else {}
        if isinstance(meta, Mapping) and meta.get("generator") == CONCAT_GENERATOR:
            inner = _source_kinds(meta, f"{where}: sources[{i}]")
        else:
            kind = _kind_of_metadata(meta) if isinstance(meta, Mapping) else None
            if kind is None:
                raise FinetuneError(f"{where}: metadata field 'sources[{i}].metadata.generator' is not one of "
                                    f"{', '.join(map(repr, GENERATORS))}; cannot tell the kind of its data")
            inner = {kind: int(src.get("n_trajectories", 0))}
        for kind, n in inner.items():
            counts[kind] = counts.get(kind, 0) + n
    return counts


def _kinds(corpus: Corpus) -> dict[str, int]:
    """Trajectories of each data kind in ``corpus``; ``FinetuneError`` when a kind cannot be told."""
    where = corpus.path / MANIFEST
    gen = corpus.metadata.get("generator")
    if gen == CONCAT_GENERATOR:
        return _source_kinds(corpus.metadata, str(where))
    kind = _kind_of_metadata(corpus.metadata)
    if kind is None and "model" in corpus.label_names:
        values = set(corpus.labels("model").tolist())
        kinds = {_MODEL_LABELS.get(v) for v in values}
        if len(kinds) == 1 and None not in kinds:
            kind = kinds.pop()
    if kind is None:
        models = sorted(set(corpus.labels("model").tolist())) if "model" in corpus.label_names else "absent"
        raise FinetuneError(f"{where}: cannot tell whether this is real, synthetic or pretraining data: metadata "
                            f"field 'generator' is {gen!r} (expected one of {', '.join(map(repr, GENERATORS))}) "
                            f"and label 'model' is {models} (expected all 'real' or all 'synthetic')")
    return {kind: corpus.n_trajectories}


def data_kind(corpus_dir: str | os.PathLike | Corpus) -> str:
    """``"real"``, ``"synthetic"`` or ``"pretraining"``: what the corpus at ``corpus_dir`` holds.

    From the manifest metadata's ``generator`` (``optcar bag to-dataset``, ``optcar synth``,
    ``optcar generate``), else from the ``model`` label (all ``"real"`` or all ``"synthetic"``).
    A concatenation of several kinds raises ``FinetuneError``, as does a corpus of unknown origin.
    """
    corpus = corpus_dir if isinstance(corpus_dir, Corpus) else open_corpus(corpus_dir)
    kinds = _kinds(corpus)
    if len(kinds) != 1:
        raise FinetuneError(f"{corpus.path}: a concatenation of several kinds of data "
                            f"({', '.join(f'{k}: {n} trajectories' for k, n in sorted(kinds.items()))})")
    return next(iter(kinds))


def _real_seconds(corpus: Corpus) -> float:
    """Seconds of distinct real driving in ``corpus``.

    ``optcar bag to-dataset`` cuts a long segment into overlapping pieces (labels ``segment`` and
    ``start_s``), so the pieces of one segment (per ``bag`` and ``source`` where present) are
    merged as the union of their intervals ``[start_s, start_s + (L - 1) dt]``. Without those
    labels every trajectory counts ``(L - 1) dt``.
    """
    lengths = corpus.lengths()
    span = (lengths - 1) * corpus.dt
    groups = corpus.segment_pieces()
    if groups is None:
        return float(span.sum())
    starts = np.asarray(corpus.labels("start_s"), dtype=np.float64)
    total = 0.0
    for members in groups:
        if len(members) == 1:  # nothing to overlap with (and maybe no start_s: not a bag piece)
            total += float(span[members[0]])
            continue
        intervals = [(starts[i], starts[i] + span[i]) for i in members]
        lo, hi = intervals[0]
        for a, b in intervals[1:]:
            if a > hi:
                total += hi - lo
                lo, hi = a, b
            else:
                hi = max(hi, b)
        total += hi - lo
    return total


# --- configuration ------------------------------------------------------------------------------


def recipe_config(recipe: Recipe, model: FKDConfig, *, config: str | os.PathLike | None = None,
                  overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """The ``TrainConfig`` of a run: defaults < the recipe's < keys of the ``config`` YAML < ``overrides``.

    ``model`` (the init checkpoint's) is the model config; a ``model`` section in the YAML must agree
    with it on every key it writes, and ``overrides`` cannot change it.
    """
    cfg = dataclasses.replace(TrainConfig(model=model), **recipe.defaults())
    if config is not None:
        given = read_yaml(config, "TrainConfig")
        loaded = record_from_mapping(TrainConfig, given, source=str(config))  # checks every key and type
        if "model" in given:
            for key in given["model"]:
                if getattr(loaded.model, key) != getattr(model, key):
                    raise ConfigError(f"{config}: field 'model.{key}' is {getattr(loaded.model, key)!r} but the "
                                      f"--init checkpoint has {getattr(model, key)!r}; the model's sizes come from "
                                      "--init (remove the 'model' section)")
        cfg = dataclasses.replace(cfg, **{k: getattr(loaded, k) for k in given if k != "model"})
    overrides = dict(overrides or {})
    if "model" in overrides:
        raise ConfigError("finetune overrides: field 'model' comes from the --init checkpoint and cannot be overridden")
    unknown = sorted(set(overrides) - set(_OVERRIDABLE))
    if unknown:
        raise ConfigError(f"finetune overrides: unknown TrainConfig field(s) {', '.join(unknown)}; "
                          f"expected some of: {', '.join(_OVERRIDABLE)}")
    try:
        return dataclasses.replace(cfg, **overrides)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"finetune overrides: {exc}") from exc


# --- checks -------------------------------------------------------------------------------------


def _recipe(name: str | Recipe) -> Recipe:
    if isinstance(name, Recipe):
        return name
    if name not in RECIPES:
        raise FinetuneError(f"unknown recipe {name!r}; recipes: {', '.join(RECIPES)}")
    return RECIPES[name]


def _load_init(init: Path, rec: Recipe) -> tuple[KinodynamicModel, Metadata]:
    model, meta = load_checkpoint(init)
    arch = model.config.arch
    if arch != rec.arch:
        fitting = [r.name for r in RECIPES.values() if r.arch == arch]
        hint = f" (recipes for {arch!r}: {', '.join(fitting)})" if fitting else ""
        raise FinetuneError(f"--init {init}: field 'config.arch' is {arch!r}, but recipe {rec.name!r} fine-tunes "
                            f"arch {rec.arch!r}{hint}")
    return model, meta


def _check_data(rec: Recipe, corpora: list[Corpus]) -> list[dict[str, int]]:
    """The kinds of each corpus, after checking them against the recipe."""
    all_kinds = []
    for c in corpora:
        kinds = _kinds(c)
        if "pretraining" in kinds:
            raise FinetuneError(f"--data {c.path}: this is pretraining data (metadata generator 'optcar generate'); "
                                f"recipe {rec.name!r} fine-tunes on {' and '.join(rec.kinds)} data "
                                "(optcar bag to-dataset for real, optcar synth for synthetic)")
        wrong = sorted(set(kinds) - set(rec.kinds))
        if wrong:
            raise FinetuneError(f"--data {c.path}: recipe {rec.name!r} takes {' and '.join(rec.kinds)} data only, "
                                f"but this corpus holds {' and '.join(wrong)} data")
        if rec.terrain is not None:
            if "terrain" not in c.label_names:
                raise FinetuneError(f"--data {c.path}: recipe {rec.name!r} takes {rec.terrain!r} data only, but the "
                                    "corpus has no 'terrain' label (optcar bag to-dataset --terrain NAME writes one)")
            values, counts = np.unique(c.labels("terrain"), return_counts=True)
            other = {str(v): int(n) for v, n in zip(values, counts) if v != rec.terrain}
            if other:
                raise FinetuneError(f"--data {c.path}: recipe {rec.name!r} takes {rec.terrain!r} data only, but label "
                                    f"'terrain' of {sum(other.values())} trajectories is not: {other}")
        all_kinds.append(kinds)
    present = {k for kinds in all_kinds for k in kinds}
    missing = [k for k in rec.requires if k not in present]
    if missing:
        listing = ", ".join(f"{c.path} ({'+'.join(sorted(k))})" for c, k in zip(corpora, all_kinds))
        raise FinetuneError(f"recipe {rec.name!r} needs {' and '.join(rec.requires)} data, but no --data corpus is "
                            f"{' or '.join(missing)}: {listing}")
    return all_kinds


def _training_corpus(corpora: list[Corpus], out: Path, *, resume: bool) -> tuple[Corpus, bool]:
    """The corpus to train on and whether it is the kept concatenation ``CKPT.data/``."""
    if len(corpora) == 1:
        return corpora[0], False
    path = sidecar(out, ".data")
    want = [c.manifest_hash for c in corpora]
    have = None
    if (path / MANIFEST).is_file():
        try:
            existing = open_corpus(path)
            have = [s.get("manifest_hash") for s in existing.metadata.get("sources", [])]
        except CorpusError:
            existing = None
        if have == want:
            assert existing is not None  # have is set only once it opened
            return existing, True
    if _world() > 1 and int(os.environ.get("RANK", 0)) != 0:
        # under torchrun rank 0 writes the concatenation; the others wait for it to appear, complete
        deadline = time.monotonic() + _WAIT_S
        while time.monotonic() < deadline:
            time.sleep(1.0)
            try:
                existing = open_corpus(path)
            except CorpusError:
                continue
            if [s.get("manifest_hash") for s in existing.metadata.get("sources", [])] == want:
                return existing, True
        raise FinetuneError(f"rank {os.environ.get('RANK')}: rank 0 did not write {path} within {_WAIT_S:.0f} s")
    if resume:
        reason = ("is missing or unreadable" if have is None else
                  f"was concatenated from sources of manifest hashes {[str(h)[:12] for h in have]}, not "
                  f"{[h[:12] for h in want]} (the --data given now)")
        raise FinetuneError(f"--resume: the kept training data {path} {reason}; a resumed run must train on the same "
                            "data: give the same --data directories in the same order, "
                            "or start afresh without --resume")
    return concat_corpora(corpora, path, overwrite=True), True


def _world() -> int:
    return int(os.environ.get("WORLD_SIZE", 1))


def _val_index(corpus: Corpus, cfg: TrainConfig) -> WindowIndex:
    """The trainer's validation windows (``train.validation_split``)."""
    index = WindowIndex(corpus, history=cfg.model.history, horizon=cfg.model.horizon, stride=cfg.stride)
    return validation_split(index, cfg)[1]


def _held_out(model: KinodynamicModel, corpus: Corpus, val: WindowIndex, cfg: TrainConfig,
              dev: torch.device) -> dict[str, float]:
    """``train.validate`` of ``model`` on the windows ``val`` (validation loss and errors)."""
    if len(val) == 0:
        return {}
    sampler = WindowSampler(corpus, val, batch_size=cfg.batch_size, shuffle=False, device=dev, prefetch=0,
                            rank=0, world_size=1)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=cfg.bf16 and dev.type == "cuda")
    return validate(model.to(dev), sampler, cfg, DistContext(), autocast)


def _by_source(before: KinodynamicModel, after: KinodynamicModel, corpus: Corpus, val: WindowIndex,
               cfg: TrainConfig, dev: torch.device) -> dict[str, JSONObject]:
    from .eval.open_loop import evaluate_models

    res = evaluate_models({"before": before, "after": after}, corpus, horizons=VAL_HORIZONS,
                          trajectories=val.trajectories, max_windows=None, stride=cfg.stride,
                          batch_size=cfg.batch_size, device=dev, by_label=("source",))
    groups = {name: r["labels"]["source"] for name, r in zip(("before", "after"), res["checkpoints"])}
    out = {}
    for source, b in groups["before"].items():
        a = groups["after"][source]
        out[source] = {"windows": b["count"], "before": {k: v for k, v in b.items() if k != "count"},
                       "after": {k: v for k, v in a.items() if k != "count"}}
    return out


def _change(before: Mapping[str, float], after: Mapping[str, float]) -> dict[str, float]:
    """Relative change ``after / before - 1`` of each metric present in both (negative: better)."""
    return {k: after[k] / before[k] - 1.0 for k in before
            if k in after and before[k] and math.isfinite(before[k]) and math.isfinite(after[k])}


# --- the run ------------------------------------------------------------------------------------


def finetune(*, init: str | os.PathLike, data: str | os.PathLike | Sequence[str | os.PathLike],
             out: str | os.PathLike, recipe: str | Recipe = "ft-rs", overrides: Mapping[str, Any] | None = None,
             resume: bool = False, device: str = "auto", quiet: bool = False,
             config: str | os.PathLike | None = None, stop_after_epochs: int | None = None,
             stop_after_seconds: float | None = None) -> Summary:
    """Fine-tune the checkpoint ``init`` on the corpora ``data`` with ``recipe``; write ``out``; return the summary.

    ``overrides`` are ``TrainConfig`` fields (``epochs``, ``lr``, ``batch_size``, ...) over the
    recipe's defaults and the ``config`` YAML. ``resume`` continues an interrupted run of ``out``
    (``stop_after_epochs`` and ``stop_after_seconds`` interrupt one, as in ``train.train``). Raises ``FinetuneError``
    (a ``ValueError``) naming the directory or file and the recipe when the data or the init
    checkpoint do not fit the recipe.
    """
    rec = _recipe(recipe)
    init, out = Path(init), Path(out)
    dirs = [Path(data)] if isinstance(data, (str, os.PathLike)) else [Path(d) for d in data]
    if not dirs:
        raise FinetuneError(f"recipe {rec.name!r}: no --data corpus given")
    resolved = [d.resolve() for d in dirs]
    if len(set(resolved)) != len(resolved):
        raise FinetuneError(f"--data lists a corpus twice: {[str(d) for d in dirs]}")
    init_model, _ = _load_init(init, rec)
    corpora = [open_corpus(d) for d in dirs]
    kinds = _check_data(rec, corpora)
    cfg = recipe_config(rec, init_model.config, config=config, overrides=overrides)
    warnings = []

    sources = []
    for d, c, k in zip(dirs, corpora, kinds):
        windows = len(WindowIndex(c, history=cfg.model.history, horizon=cfg.model.horizon, stride=cfg.stride))
        entry: JSONObject = {"path": str(d), "kind": "+".join(sorted(k)), "trajectories": c.n_trajectories,
                             "windows": windows, "manifest_hash": c.manifest_hash}
        if set(k) == {"real"}:
            entry["real_minutes"] = _real_seconds(c) / 60.0
        if windows == 0:
            warnings.append(f"{d}: no windows of history {cfg.model.history} + horizon {cfg.model.horizon}")
        sources.append(entry)
    real_minutes = sum(s.get("real_minutes", 0.0) for s in sources)
    if rec.warn_real_minutes and real_minutes < rec.warn_real_minutes:
        warnings.append(f"recipe {rec.name!r} is the paper's 30-minute specialist, but the data holds "
                        f"{real_minutes:.1f} minutes of real driving (under {rec.warn_real_minutes:g})")

    corpus, concatenated = _training_corpus(corpora, out, resume=resume)
    if resume and out.is_file():
        _, meta = load_checkpoint(out, expect_arch=rec.arch)
        if meta.get("data_manifest_hash") not in (None, corpus.manifest_hash):
            raise FinetuneError(f"--resume: {out} was trained on data of manifest hash "
                                f"{str(meta['data_manifest_hash'])[:12]}, not {corpus.manifest_hash[:12]} "
                                f"({corpus.path}); give the same --data, or start afresh without --resume")

    dev = resolve_train_device(device, DistContext(world=_world(), local_rank=int(os.environ.get("LOCAL_RANK", 0))))
    val = _val_index(corpus, cfg)
    before = _held_out(init_model, corpus, val, cfg, dev)
    trained = train(cfg, data=corpus.path, out=out, device=device, init=init, resume=resume, quiet=quiet,
                    stop_after_epochs=stop_after_epochs, stop_after_seconds=stop_after_seconds)
    last = trained["last"] or {}
    after = {k: last[k] for k in before if k in last}
    if not before:
        warnings.append("no held-out validation windows (too few trajectories): no before/after comparison")

    summary: Summary = {
        "command": "finetune", "recipe": rec.name, "description": rec.description, "arch": rec.arch,
        "init": str(init), "out": str(out), "data": sources, "train_data": str(corpus.path),
        "concatenated": concatenated, "train_data_manifest_hash": corpus.manifest_hash,
        "real_minutes": real_minutes,
        "config": {k: getattr(cfg, k) for k in ("epochs", "lr", "weight_decay", "warmup_fraction", "batch_size",
                                                "windows_per_epoch", "val_fraction", "seed")},
        "validation": {"trajectories": int(val.trajectories.size), "windows": len(val), "before": before,
                       "after": after, "change": _change(before, after)},
        "train": trained, "warnings": warnings,
    }
    if concatenated and len(val) and out.is_file():
        final, _ = load_checkpoint(out, expect_arch=rec.arch)
        summary["validation"]["by_source"] = _by_source(init_model, final, corpus, val, cfg, dev)
    return summary
