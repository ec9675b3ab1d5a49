"""The checkpoints shipped in the package, each with a model card, and the default controller model.

A shipped checkpoint is ``optcar_core/checkpoints/<name>.pt`` beside its card ``<name>.md``. Wherever a
checkpoint path is taken (``load_checkpoint``, the ``mppi_controller`` node's ``model``, ``--model``),
a shipped name (``optcar-ft-rs``) stands for its file. ``default_model`` is what the demo, the launch
scripts and the vehicle config drive with: OptCar FT-RS when it is shipped, else DBM-MPPI.

The card is written from the checkpoint itself (``model_card``): arch and size, the data and scale it
was trained at, epochs, the validation ADE/FDE of its last epoch, the sha256 of the file and the
command that made it, so that nothing on the card can disagree with the weights.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Mapping

__all__ = ["SHIPPED_DIR", "DEFAULT_MODEL", "shipped_names", "shipped_path", "resolve", "default_model", "sha256",
           "model_card"]

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"
DEFAULT_MODEL = "optcar-ft-rs"


def shipped_names() -> list[str]:
    """Names of the checkpoints shipped in the package (those with a card)."""
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.pt") if p.with_suffix(".md").is_file())


def shipped_path(name: str) -> Path:
    """The file of the shipped checkpoint ``name``; ``ValueError`` listing the shipped ones otherwise."""
    path = SHIPPED_DIR / f"{name}.pt"
    if name not in shipped_names():
        raise ValueError(f"no shipped checkpoint {name!r}; shipped: {', '.join(shipped_names()) or 'none'}")
    return path


def resolve(name_or_path: str | Path) -> Path:
    """A checkpoint path: a shipped name becomes its file; anything else is taken as a path."""
    text = str(name_or_path)
    if "/" not in text and not text.endswith(".pt") and text in shipped_names():
        return SHIPPED_DIR / f"{text}.pt"
    return Path(name_or_path)


def default_model() -> str:
    """The controller's default model: ``DEFAULT_MODEL`` when it is shipped, else ``dbm``."""
    return DEFAULT_MODEL if DEFAULT_MODEL in shipped_names() else "dbm"


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fmt(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def model_card(path: str | Path, *, name: str, scale: str, description: str, command: str,
               data: str, validation: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None) -> str:
    """The Markdown model card of the checkpoint at ``path``, read from the file itself.

    ``validation``: the held-out metrics of its last epoch (the trainer's ``CKPT.log.jsonl`` line).
    """
    from .checkpoint import load_checkpoint
    from .fkd import parameter_count

    model, meta = load_checkpoint(path)
    cfg = meta.get("train_config") or {}
    losses = meta.get("losses") or []
    last = losses[-1] if losses else {}
    val = dict(validation or {})
    lines = [
        f"# Model card: {name}",
        "",
        description,
        "",
        f"- **scale: {scale}**" + (" (a reduced CPU run, not the paper's scale)" if scale == "cpu" else ""),
        f"- arch: `{model.config.arch}`, {parameter_count(model):,} parameters, d_model {model.config.d_model}, "
        f"history M = {model.config.history}, horizon N = {model.config.horizon}",
        f"- data: {data}",
        f"- data manifest hash: `{meta.get('data_manifest_hash', '?')}`",
        f"- epochs: {meta.get('epochs', '?')} (batch {cfg.get('batch_size', '?')}, "
        f"windows per epoch {cfg.get('windows_per_epoch', '?') or 'all'}, lr {cfg.get('lr', '?')})",
        f"- init: {meta.get('init') or 'none (pretrained from scratch)'}",
        f"- git commit: `{meta.get('git_commit', '?')}`; created {meta.get('created', '?')}",
        f"- sha256: `{sha256(path)}`",
        "",
        "Validation of the last epoch (held-out windows of the training data): ADE/FDE of position (m) and yaw "
        "(rad) over the first 10, 25 and 50 steps; for IKD, the mean absolute command errors (m/s, rad):",
        "",
        "| metric | value |",
        "|---|---|",
    ]
    for k, v in sorted({**val, **{k: v for k, v in last.items() if k != "epoch"}}.items()):
        lines.append(f"| {k} | {_fmt(v)} |")
    for k, v in (extra or {}).items():
        lines += ["", f"{k}: {_fmt(v)}"]
    lines += ["", "Made with:", "", "```bash", command, "```", ""]
    return "\n".join(lines)
