"""``optcar eval open-loop``: prediction errors of trained models on corpus windows, side by side.

    optcar eval open-loop --model A.pt B.pt --data DIR [--split val] [--by-label model] [--plot OUT.png] [--json]

Names:

- ``M_k``, ``N_k``: history and horizon of checkpoint ``k``; ``M = max_k M_k`` and ``N = max_k N_k``
  cut the windows (``data.windows``). Model ``k`` reads the last ``M_k`` history steps and the
  first ``N_k`` future steps of each window, so every model predicts from the same current state
  ``s_t`` with the same actions: the comparison is on identical samples.
- The per-window errors are ``train.evaluate``'s (``ade_pos_h``, ``fde_pos_h``, ``ade_yaw_h``,
  ``fde_yaw_h`` for forward models, ``mae_v_h``, ``mae_steer_h`` for IKD) at each horizon
  ``h <= N_k`` (``N_k`` itself when no asked horizon fits).
- ``v = hypot(vx, vy)`` of ``s_t`` (body-frame planar speed); speed bin ``j`` holds the windows with
  ``edges[j] <= v < edges[j + 1]``. A window outside ``[edges[0], edges[-1])`` is in no bin, so the
  bin counts add up to the total when the edges run from 0 to infinity (the default).
- A group's value of an error is the mean over the group's windows; groups are all windows, each
  speed bin, and each value of a trajectory label (``Corpus.labels``) asked for.

Windows: every ``stride``-th window of the chosen trajectories, or ``max_windows`` of them drawn
without replacement by ``numpy.random.default_rng(seed)`` (``select_windows``). ``split="val"``
keeps the trajectories that every checkpoint's trainer held out: ``WindowIndex.split`` with the
``val_fraction`` and ``seed`` of its ``metadata["train_config"]``, which depends only on the
corpus's trajectory count, so it reproduces the trainer's validation trajectories.

Errors are summed on the device with ``index_add_`` and read back once per model at the end.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from ..data.store import Corpus, open_corpus
from ..data.windows import Window, WindowIndex, make_windows
from ..defaults import DT, resolve_device
from ..models.checkpoint import Metadata, load_checkpoint
from ..models.fkd import KinodynamicModel, parameter_count
from ..state import VX, VY
from ..summary import JSONObject, Summary, format_table, progress
from ..train import evaluate

__all__ = [
    "DEFAULT_HORIZONS",
    "DEFAULT_SPEED_BINS",
    "MAX_LABEL_VALUES",
    "select_windows",
    "evaluate_models",
    "evaluate_open_loop",
    "format_report",
    "speed_bin_name",
    "plot_open_loop",
]

DEFAULT_HORIZONS = (10, 25, 50)
DEFAULT_SPEED_BINS = (0.0, 2.0, 4.0, 6.0, math.inf)
MAX_LABEL_VALUES = 64  # --by-label is for categorical labels (model, terrain), not a float per trajectory
_UNITS = {"pos": "m", "yaw": "rad", "v": "m/s", "steer": "rad"}


def _check_options(horizons: Sequence[int], speed_bins: Sequence[float], *, batch_size: int,
                   max_windows: int | None) -> tuple[tuple[int, ...], tuple[float, ...]]:
    horizons = tuple(horizons)
    if not horizons or any(isinstance(h, bool) or int(h) != h or h < 1 for h in horizons):
        raise ValueError(f"horizons must be positive integers, got {list(horizons)}")
    edges = tuple(float(e) for e in speed_bins)
    if len(edges) < 2 or any(math.isnan(e) for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"speed_bins must be at least two strictly increasing edges in m/s, got {list(speed_bins)}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    if max_windows is not None and (int(max_windows) != max_windows or max_windows < 0):
        raise ValueError(f"max_windows must be an integer >= 0 (0: all windows), got {max_windows!r}")
    return tuple(sorted({int(h) for h in horizons})), edges


def select_windows(index: WindowIndex, *, max_windows: int | None, seed: int = 0) -> np.ndarray:
    """The flat window indices evaluated: all of ``index``, or ``max_windows`` drawn without replacement, sorted."""
    n = len(index)
    if not max_windows or n <= max_windows:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).choice(n, size=int(max_windows), replace=False)).astype(np.int64)


def _slice(w: Window, m: int, n: int) -> Window:
    """The last ``m`` history steps and the first ``n`` future steps of ``w`` (same current state)."""
    hist = w.history_states.shape[1]
    return w._replace(history_states=w.history_states[:, hist - m:], history_actions=w.history_actions[:, hist - m:],
                      future_actions=w.future_actions[:, :n], future_states=w.future_states[:, :n],
                      target_dp=w.target_dp[:, :n], target_dq=w.target_dq[:, :n])


def _label_groups(corpus: Corpus, names: Sequence[str]) -> list[tuple[str, list[str], np.ndarray]]:
    """``(name, values, code per trajectory)`` of each label to break the errors down by."""
    groups = []
    for name in names:
        if name not in corpus.label_names:
            raise ValueError(f"by_label {name!r}: corpus {corpus.path} has no such label; it has "
                             f"{list(corpus.label_names) or 'none'}")
        values, codes = np.unique(corpus.labels(name), return_inverse=True)
        if values.size > MAX_LABEL_VALUES:
            raise ValueError(f"by_label {name!r}: label has {values.size} distinct values in corpus {corpus.path}, "
                             f"more than {MAX_LABEL_VALUES}; break down by a categorical label")
        groups.append((name, [str(v) for v in values.tolist()], codes.reshape(-1).astype(np.int64)))
    return groups


def _means(sums: torch.Tensor, counts: torch.Tensor, keys: list[str], g: int) -> dict[str, float]:
    """One group's ``{"count": windows (an int), error name: mean}``."""
    count = int(counts[g])
    return {"count": count, **{k: (float(sums[g, i]) / count if count else math.nan) for i, k in enumerate(keys)}}


def _metric_order(key: str) -> tuple[str, int]:
    family, h = key.rsplit("_", 1)
    return family, int(h)


@torch.no_grad()
def evaluate_models(
    models: Mapping[str, KinodynamicModel],
    corpus: Corpus,
    *,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    speed_bins: Sequence[float] = DEFAULT_SPEED_BINS,
    trajectories: object | None = None,
    max_windows: int | None = 50_000,
    stride: int = 5,
    batch_size: int = 2048,
    device: str | torch.device = "auto",
    seed: int = 0,
    by_label: Sequence[str] = (),
    show_progress: bool = False,
) -> Summary:
    """Open-loop errors of ``models`` (name -> model) on the same windows of ``corpus``.

    ``trajectories`` restricts the windows to those corpus trajectories (default: all). The models
    are moved to ``device`` and put in eval mode. Returns the summary (see ``evaluate_open_loop``)
    without the checkpoint file fields.
    """
    if not models:
        raise ValueError("evaluate_models: no models to evaluate")
    horizons, edges = _check_options(horizons, speed_bins, batch_size=batch_size, max_windows=max_windows)
    dev = resolve_device(device, label="device")
    started = time.perf_counter()
    m_max = max(model.config.history for model in models.values())
    n_max = max(model.config.horizon for model in models.values())
    index = WindowIndex(corpus, history=m_max, horizon=n_max, stride=stride, trajectories=trajectories)
    flat = select_windows(index, max_windows=max_windows, seed=seed)
    if flat.size == 0:
        raise ValueError(f"corpus {corpus.path}: no windows to evaluate ({index.trajectories.size} trajectories, "
                         f"{index.windows_per_trajectory} windows each with history {m_max}, horizon {n_max}, "
                         f"stride {stride})")
    labels = _label_groups(corpus, by_label)

    # Group layout: 0 all windows, 1..B speed bins, B + 1 windows in no bin (dropped), then each label's values.
    n_bins = len(edges) - 1
    offsets, g = [], n_bins + 2
    for _, values, _ in labels:
        offsets.append(g)
        g += len(values)
    n_groups = g
    edges_t = torch.tensor(edges, dtype=torch.float32, device=dev)
    label_codes = [torch.as_tensor(codes + off, device=dev) for (_, _, codes), off in zip(labels, offsets)]
    for model in models.values():
        model.to(dev).eval()

    counts = torch.zeros(n_groups, dtype=torch.float64, device=dev)
    sums: dict[str, torch.Tensor] = {}
    keys: dict[str, list[str]] = {}
    batches = [flat[i:i + batch_size] for i in range(0, flat.size, batch_size)]
    bar = progress(total=flat.size, desc="open-loop", unit="window", disable=not show_progress)
    # The next batch is gathered from the memory maps while the models run on this one.
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(make_windows, corpus, index, batches[0], device=dev)
        for b in range(len(batches)):
            w = pending.result()
            if b + 1 < len(batches):
                pending = pool.submit(make_windows, corpus, index, batches[b + 1], device=dev)
            speed = torch.hypot(w.current_state[:, VX], w.current_state[:, VY])
            bucket = torch.bucketize(speed, edges_t, right=True)  # edges[i - 1] <= v < edges[i] -> i
            bucket = torch.where((bucket >= 1) & (bucket <= n_bins), bucket, torch.full_like(bucket, n_bins + 1))
            groups = torch.cat([torch.zeros_like(bucket), bucket, *(codes[w.trajectory] for codes in label_codes)])
            repeats = 2 + len(label_codes)
            counts.index_add_(0, groups, torch.ones_like(groups, dtype=torch.float64))
            for name, model in models.items():
                errors = evaluate(model, _slice(w, model.config.history, model.config.horizon), horizons=horizons)
                if name not in sums:  # by family in evaluate's order (ade_pos, fde_pos, ...), then horizon
                    families = list(dict.fromkeys(_metric_order(key)[0] for key in errors))
                    keys[name] = sorted(errors, key=lambda key: (families.index(_metric_order(key)[0]),
                                                                 _metric_order(key)[1]))
                    sums[name] = torch.zeros(n_groups, len(keys[name]), dtype=torch.float64, device=dev)
                err = torch.stack([errors[k] for k in keys[name]], -1).double()
                sums[name].index_add_(0, groups, err.repeat(repeats, 1))
            bar.update(len(batches[b]))
    bar.close()

    counts_h = counts.cpu()
    results = []
    for name, model in models.items():
        s = sums[name].cpu()
        k = keys[name]
        result: JSONObject = {
            "name": name, "arch": model.config.arch, "parameters": parameter_count(model),
            "history": model.config.history, "horizon": model.config.horizon,
            "horizons": sorted({_metric_order(key)[1] for key in k}),
            "overall": _means(s, counts_h, k, 0),
            "speed_bins": [{"low": edges[j], "high": edges[j + 1], **_means(s, counts_h, k, j + 1)}
                           for j in range(n_bins)],
            "labels": {label: {value: _means(s, counts_h, k, off + i) for i, value in enumerate(values)}
                       for (label, values, _), off in zip(labels, offsets)},
        }
        results.append(result)
    seconds = time.perf_counter() - started
    return {
        "trajectories": int(index.trajectories.size), "windows": int(flat.size), "windows_available": len(index),
        "history": m_max, "horizon": n_max, "stride": int(stride), "horizons": list(horizons),
        "speed_bins": list(edges), "labels": list(by_label), "seed": int(seed), "device": str(dev),
        "seconds": seconds, "windows_per_s": flat.size * len(models) / max(seconds, 1e-9), "checkpoints": results,
    }


def _names(paths: Sequence[Path]) -> list[str]:
    """File stems, or the paths as given where two stems collide."""
    stems = [p.stem for p in paths]
    return [s if stems.count(s) == 1 else str(p) for s, p in zip(stems, paths)]


def _val_trajectories(index: WindowIndex, corpus: Corpus, loaded: list[tuple[Path, Metadata]]) -> np.ndarray:
    """The trajectories that the trainer of every checkpoint held out for validation."""
    keep: np.ndarray | None = None
    for path, meta in loaded:
        cfg = meta.get("train_config")
        if not isinstance(cfg, Mapping) or "val_fraction" not in cfg or "seed" not in cfg:
            raise ValueError(f"{path}: split 'val' needs metadata 'train_config' with 'val_fraction' and 'seed' "
                             "(as optcar pretrain writes); use split 'all'")
        if meta.get("data_manifest_hash") != corpus.manifest_hash:
            raise ValueError(f"{path}: split 'val' needs the corpus the model was trained on, but its metadata "
                             f"'data_manifest_hash' is {meta.get('data_manifest_hash')!r} and corpus {corpus.path} "
                             f"has {corpus.manifest_hash!r}")
        val = index.split(float(cfg["val_fraction"]), seed=int(cfg["seed"]))[1].trajectories
        keep = val if keep is None else np.intersect1d(keep, val)
    assert keep is not None
    if keep.size == 0:
        raise ValueError(f"corpus {corpus.path}: no trajectory is held out for validation by every checkpoint; "
                         "use split 'all'")
    return keep


def evaluate_open_loop(
    checkpoints: Sequence[str | Path],
    data: str | Path,
    *,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    speed_bins: Sequence[float] = DEFAULT_SPEED_BINS,
    split: str = "all",
    max_windows: int | None = 50_000,
    stride: int = 5,
    batch_size: int = 2048,
    device: str | torch.device = "auto",
    seed: int = 0,
    by_label: Sequence[str] = (),
    show_progress: bool = False,
) -> Summary:
    """Open-loop errors of each checkpoint file on the same windows of the corpus at ``data``.

    The summary has the window selection (``windows``, ``trajectories``, ``history``/``horizon``
    ``M``/``N``, ``stride``, ``speed_bins`` edges, ...) and ``checkpoints``: one entry per file, in
    order, with ``name`` (file stem), ``path``, ``arch``, ``parameters``, ``history``, ``horizon``,
    ``data_manifest_hash`` (from its metadata), ``data_match`` (whether it equals the corpus's;
    None when the metadata has none), and the groups ``overall``, ``speed_bins`` (list with
    ``low``/``high``) and ``labels`` (label -> value -> group), each ``{"count": windows,
    error name: mean}``. Raises ``CheckpointError``/``CorpusError`` (both ``ValueError``) naming
    the file, and ``ValueError`` for bad options or no windows.
    """
    if split not in ("all", "val"):
        raise ValueError(f"split must be 'all' or 'val', got {split!r}")
    paths = [Path(p) for p in checkpoints]
    if not paths:
        raise ValueError("evaluate_open_loop: no checkpoints given")
    _check_options(horizons, speed_bins, batch_size=batch_size, max_windows=max_windows)
    dev = resolve_device(device, label="device")
    loaded = [load_checkpoint(p, map_location=dev) for p in paths]
    corpus = open_corpus(data)
    trajectories = None
    if split == "val":
        index = WindowIndex(corpus, history=max(m.config.history for m, _ in loaded),
                            horizon=max(m.config.horizon for m, _ in loaded), stride=stride)
        trajectories = _val_trajectories(index, corpus, [(p, meta) for p, (_, meta) in zip(paths, loaded)])
    names = _names(paths)
    summary = evaluate_models(dict(zip(names, (m for m, _ in loaded))), corpus, horizons=horizons,
                              speed_bins=speed_bins, trajectories=trajectories, max_windows=max_windows,
                              stride=stride, batch_size=batch_size, device=dev, seed=seed, by_label=by_label,
                              show_progress=show_progress)
    for result, path, (_, meta) in zip(summary["checkpoints"], paths, loaded):
        stored = meta.get("data_manifest_hash")
        result.update(path=str(path), data_manifest_hash=stored,
                      data_match=None if stored is None else stored == corpus.manifest_hash,
                      epochs=meta.get("epochs"))
    return {"command": "eval open-loop", "data": str(data), "data_manifest_hash": corpus.manifest_hash,
            "split": split, **summary}


# --- report -------------------------------------------------------------------------------------------


def _families(result: JSONObject) -> list[str]:
    keys = [k for k in result["overall"] if k != "count"]
    return list(dict.fromkeys(_metric_order(k)[0] for k in keys))


def _label(family: str, horizon: int | None = None) -> str:
    """``ade_pos [m]``, or ``ade_pos_50 [m]`` with a horizon."""
    name = family if horizon is None else f"{family}_{horizon}"
    return f"{name} [{_UNITS.get(family.split('_', 1)[1], '?')}]"


def speed_bin_name(low: float, high: float) -> str:
    """A speed bin's label in reports: ``2-4 m/s``, or ``>=6 m/s`` for the open-ended last bin."""
    return f"{low:g}-{high:g} m/s" if math.isfinite(high) else f">={low:g} m/s"


def format_report(summary: Summary) -> str:
    """Text tables for people: errors by horizon, then by speed bin and label at each model's last horizon."""
    results = summary["checkpoints"]
    horizons = sorted({h for r in results for h in r["horizons"]})
    lines = [f"{summary['windows']:,} windows of {summary['trajectories']:,} trajectories "
             f"({summary.get('split', 'all')}) of {summary.get('data', 'the corpus')}, "
             f"history {summary['history']}, horizon {summary['horizon']}, stride "
             f"{summary['stride']}, on {summary['device']}"]
    for r in results:
        if r.get("data_match") is False:
            lines.append(f"note: {r['name']} was trained on another corpus (manifest hash differs)")
    rows = [{"checkpoint": r["name"], "metric": _label(f),
             **{f"h={h}": r["overall"].get(f"{f}_{h}", "") for h in horizons}}
            for r in results for f in _families(r)]
    lines += ["", f"by horizon (steps of {DT:g} s)",
              format_table(rows, ["checkpoint", "metric", *(f"h={h}" for h in horizons)])]

    bins = [speed_bin_name(b["low"], b["high"]) for b in results[0]["speed_bins"]]
    rows = [{"checkpoint": "", "metric": "windows", **{n: b["count"] for n, b in zip(bins, results[0]["speed_bins"])}}]
    rows += [{"checkpoint": r["name"], "metric": _label(f, r["horizons"][-1]),
              **{n: b[f"{f}_{r['horizons'][-1]}"] for n, b in zip(bins, r["speed_bins"])}}
             for r in results for f in _families(r)]
    lines += ["", "by speed of the current state (at each model's last horizon)",
              format_table(rows, ["checkpoint", "metric", *bins])]
    for label in summary["labels"]:
        values = list(results[0]["labels"][label])
        rows = [{"checkpoint": "", "metric": "windows", **{v: results[0]["labels"][label][v]["count"] for v in values}}]
        rows += [{"checkpoint": r["name"], "metric": _label(f, r["horizons"][-1]),
                  **{v: r["labels"][label][v][f"{f}_{r['horizons'][-1]}"] for v in values}}
                 for r in results for f in _families(r)]
        lines += ["", f"by label {label!r}", format_table(rows, ["checkpoint", "metric", *values])]
    return "\n".join(lines)


def plot_open_loop(summary: Summary, path: str | Path) -> Path:
    """One panel per error family (ADE/FDE of position and yaw, or IKD's MAE): mean error vs horizon per checkpoint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    results = summary["checkpoints"]
    families = list(dict.fromkeys(f for r in results for f in _families(r)))
    cols = min(2, len(families))
    rows_ = math.ceil(len(families) / cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(5.5 * cols, 3.8 * rows_), squeeze=False)
    for ax, family in zip(axes.flat, families):
        for r in results:
            hs = [h for h in r["horizons"] if f"{family}_{h}" in r["overall"]]
            if hs:
                ax.plot(hs, [r["overall"][f"{family}_{h}"] for h in hs], "o-", label=r["name"])
        ax.set_xlabel(f"horizon (steps of {DT:g} s)")
        ax.set_ylabel(_label(family))
        ax.set_title(family)
        ax.grid(alpha=0.3)
        ax.legend()
    for ax in list(axes.flat)[len(families):]:
        ax.set_visible(False)
    fig.suptitle(f"open-loop errors, {summary['windows']:,} windows ({summary.get('split', 'all')})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
