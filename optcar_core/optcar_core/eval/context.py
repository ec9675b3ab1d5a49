r"""What the context token encodes (the paper's appendix E): c_t in closed-loop runs, PCA and LDA.

``collect_contexts`` drives the figure-8 in closed loop on each terrain at each speed (the
controller is the model itself, FKD-MPPI, or DBM-MPPI where compute is short), then encodes every
``stride``-th state whose history is full: c_t = encode(s_{t-M..t-1}, a_{t-M..t-1}, s_t), the same
token that conditioned MPPI's rollouts at that step. ``project`` fits PCA (unsupervised: the
directions of largest variance) and LDA (supervised by terrain: the directions that best separate
the terrains) with scikit-learn, and reports how well a linear classifier on c_t tells the terrains
apart (5-fold cross-validated accuracy against chance). ``plot_projections`` colours both
projections by terrain and by speed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any, Callable

import numpy as np

from ..defaults import DT

__all__ = ["ContextConfig", "collect_contexts", "project", "plot_projections"]


@dataclass(frozen=True)
class ContextConfig:
    terrains: tuple[str, ...] = ("road", "gravel", "grass", "mulch", "wet_grass_slope", "vegetation_dirt",
                                 "cart_pulling")
    speeds: tuple[float, ...] = (2.0, 4.0, 6.0)
    seconds: float = 15.0
    samples: int = 600
    stride: int = 5                 # every stride-th step with a full history is encoded
    controller: str = "fkd"         # who drives: the model itself (fkd, as the paper) or DBM-MPPI (dbm, cheaper)

    def __post_init__(self) -> None:
        if len(self.terrains) < 2:
            raise ValueError("context.terrains: LDA needs at least two terrains")
        if self.samples < 1 or self.stride < 1 or not self.seconds > 0:
            raise ValueError("context: samples, stride and seconds must be positive")
        if self.controller not in ("fkd", "dbm"):
            raise ValueError(f"context.controller must be fkd or dbm, got {self.controller!r}")


def collect_contexts(model: str | FilePath, config: ContextConfig, *, device: str = "auto",
                     on_run: Callable[[str, float], None] | None = None) -> dict[str, np.ndarray]:
    """``contexts (n, d)`` with ``terrain (n,)``, ``speed (n,)`` and ``tte (n,)`` (of its run)."""
    import torch

    from ..control.mppi import MPPIConfig
    from ..models.checkpoint import load_checkpoint
    from .closed_loop import ClosedLoopConfig, run_closed_loop

    net, _ = load_checkpoint(model)
    if net.config.arch != "optcar":
        raise ValueError(f"{model}: context analysis is for the optcar arch (a (B, d) token), not {net.config.arch!r}")
    m = net.config.history
    out: dict[str, list] = {"contexts": [], "terrain": [], "speed": [], "tte": []}
    for terrain in config.terrains:
        for speed in config.speeds:
            cfg = ClosedLoopConfig(controller=config.controller, terrain=terrain, speed=float(speed),
                                   seconds=config.seconds,
                                   mppi=dataclasses.replace(MPPIConfig(), samples=config.samples))
            run = run_closed_loop(cfg, model=model if config.controller == "fkd" else None, device=device)
            steps = np.arange(m, len(run.t), config.stride)
            if steps.size:
                idx = steps[:, None] + np.arange(-m, 0)[None]
                with torch.no_grad():
                    c = net.encode(torch.as_tensor(run.states[idx], dtype=torch.float32),
                                   torch.as_tensor(run.actions[idx], dtype=torch.float32),
                                   torch.as_tensor(run.states[steps], dtype=torch.float32))
                assert c is not None  # the models collected here have a context token
                out["contexts"].append(c.numpy())
                out["terrain"] += [terrain] * steps.size
                out["speed"] += [float(speed)] * steps.size
                out["tte"] += [run.tte] * steps.size
            if on_run is not None:
                on_run(terrain, float(speed))
    if not out["contexts"]:
        raise ValueError(f"context: no step has a full history of {m} steps; run longer than {m * DT:g} s")
    return {"contexts": np.concatenate(out["contexts"]), "terrain": np.array(out["terrain"]),
            "speed": np.array(out["speed"]), "tte": np.array(out["tte"])}


def project(data: dict[str, np.ndarray], *, seed: int = 0) -> dict[str, Any]:
    """PCA and LDA (by terrain) of the contexts, and the cross-validated terrain accuracy of LDA."""
    from sklearn.decomposition import PCA
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
    from sklearn.model_selection import StratifiedKFold, cross_val_score

    x, y = data["contexts"], data["terrain"]
    pca = PCA(n_components=2, random_state=seed).fit(x)
    classes, counts = np.unique(y, return_counts=True)
    lda = LinearDiscriminantAnalysis(n_components=min(2, len(classes) - 1)).fit(x, y)
    folds = int(min(5, counts.min()))
    accuracy = (float(np.mean(cross_val_score(LinearDiscriminantAnalysis(), x, y,
                                              cv=StratifiedKFold(folds, shuffle=True, random_state=seed))))
                if folds >= 2 else float("nan"))
    return {"pca": pca.transform(x), "lda": lda.transform(x),
            "pca_explained_variance": pca.explained_variance_ratio_.tolist(),
            "terrain_accuracy": accuracy, "chance": float(counts.max() / counts.sum()), "folds": folds,
            "points": int(len(y)), "classes": classes.tolist()}


def plot_projections(data: dict[str, np.ndarray], proj: dict[str, Any], out: str | FilePath, *,
                     title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    for row, (name, label) in enumerate((("pca", "PCA"), ("lda", "LDA (by terrain)"))):
        z = proj[name]
        z2 = z if z.shape[1] > 1 else np.column_stack([z[:, 0], np.zeros(len(z))])
        ax = axes[row][0]
        for terrain in proj["classes"]:
            sel = data["terrain"] == terrain
            ax.scatter(z2[sel, 0], z2[sel, 1], s=5, alpha=0.6, label=terrain)
        ax.set_title(f"{label}: by terrain")
        ax.legend(fontsize=7, markerscale=3)
        ax = axes[row][1]
        sc = ax.scatter(z2[:, 0], z2[:, 1], s=5, alpha=0.6, c=data["speed"], cmap="viridis")
        fig.colorbar(sc, ax=ax, label="v_ref (m/s)")
        ax.set_title(f"{label}: by speed")
    fig.suptitle(title or (f"context c_t: terrain accuracy {proj['terrain_accuracy']:.2f} "
                           f"(chance {proj['chance']:.2f})"))
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
