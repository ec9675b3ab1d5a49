"""One-file model checkpoints that ``torch.load(path, weights_only=True)`` can read.

The file holds a plain dict::

    {"format": "optcar-checkpoint", "version": 1,
     "config": {...FKDConfig fields...},
     "state_dict": {name: tensor, ...},    # weights and the normalisation buffers
     "metadata": {...}}                    # data manifest hash, git commit, epochs, losses, created...

Only plain Python values (str, int, float, bool, None, lists, dicts with string keys) and tensors
go in, so loading runs no pickled code. Every problem on loading raises ``CheckpointError`` naming
the file and the field.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any, Mapping

import torch

from ..config import ConfigError, record_from_mapping, record_to_mapping
from .fkd import ARCHS, FKDConfig, KinodynamicModel, build_model

__all__ = ["FORMAT", "VERSION", "CheckpointError", "Metadata", "save_checkpoint", "load_checkpoint"]

FORMAT = "optcar-checkpoint"
VERSION = 1
_SHOWN = 5  # keys listed in a mismatch message

# A checkpoint's metadata: str-keyed and nested, of plain values (str, number, bool, None, lists and dicts)
# and tensors, what ``_plain`` lets through. Of every such kind, so its values stay the dynamic type.
Metadata = dict[str, Any]


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable or does not match the model it describes."""


def _plain(value: object, where: str) -> Any:
    """``value`` with numpy scalars/arrays as Python values; anything else not plain is an error."""
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return value
    if isinstance(value, Mapping):
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise CheckpointError(f"{where}: keys must be strings, got {bad[0]!r}")
        return {k: _plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "tolist"):  # numpy
        return _plain(value.tolist(), where)
    raise CheckpointError(f"{where}: {type(value).__name__} is not a plain value (str, number, bool, None, "
                          "list, dict or tensor)")


def save_checkpoint(path: str | Path, model: KinodynamicModel, *, metadata: Mapping[str, object] | None = None
                    ) -> Path:
    """Write ``model`` (config, weights, normalisation) and ``metadata`` to ``path`` atomically.

    ``metadata["created"]`` (UTC, ISO 8601) is filled in when absent. The file appears complete or
    not at all: it is written to a temporary file in the same directory, then renamed.
    """
    path = Path(path)
    meta = _plain(dict(metadata or {}), "metadata")
    meta.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": record_to_mapping(model.config),
        "state_dict": {name: t.detach().cpu() for name, t in model.state_dict().items()},
        "metadata": meta,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _listing(keys: list[str]) -> str:
    shown = ", ".join(keys[:_SHOWN])
    return shown + (f" and {len(keys) - _SHOWN} more" if len(keys) > _SHOWN else "")


def _check_state_dict(path: Path, model: KinodynamicModel, state: object) -> None:
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: field 'state_dict' must map names to tensors")
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [f"{k} {tuple(state[k].shape)} (config needs {tuple(v.shape)})"
              for k, v in expected.items() if k in state and state[k].shape != v.shape]
    problems = []
    if missing:
        problems.append(f"missing keys {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys {_listing(unexpected)}")
    if shapes:
        problems.append(f"shape mismatch in {_listing(shapes)}")
    if problems:
        raise CheckpointError(f"{path}: field 'state_dict' does not fit the config "
                              f"(arch {model.config.arch!r}): {'; '.join(problems)}")


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu",
                    expect_arch: str | None = None) -> tuple[KinodynamicModel, Metadata]:
    """The model (in eval mode, on ``map_location``) and metadata stored at ``path``.

    With ``expect_arch`` a checkpoint of another arch is refused. ``path`` may be the name of a
    shipped checkpoint (``models.shipped``: ``optcar-ft-rs``).
    """
    from .shipped import resolve

    path = resolve(path)
    if expect_arch is not None and expect_arch not in ARCHS:
        raise ValueError(f"expect_arch must be one of {', '.join(ARCHS)}, got {expect_arch!r}")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds (zip, pickle, EOF, runtime) for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint file (truncated or corrupt?): "
                              f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(payload, Mapping) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, Mapping) else type(payload).__name__
        raise CheckpointError(f"{path}: field 'format' must be {FORMAT!r}, got {found!r}")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: unsupported checkpoint version {payload.get('version')!r} "
                              f"(field 'version'); this code reads version {VERSION}")
    for field in ("config", "state_dict", "metadata"):
        if field not in payload:
            raise CheckpointError(f"{path}: field {field!r} is missing")
    if not isinstance(payload["metadata"], Mapping):
        raise CheckpointError(f"{path}: field 'metadata' must be a mapping")
    try:
        config = record_from_mapping(FKDConfig, payload["config"], source=f"{path}: field 'config'")
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from exc
    if expect_arch is not None and config.arch != expect_arch:
        raise CheckpointError(f"{path}: field 'config.arch' is {config.arch!r}, expected {expect_arch!r}")
    model = build_model(config)
    _check_state_dict(path, model, payload["state_dict"])
    model.load_state_dict(payload["state_dict"])
    return model.to(map_location).eval(), dict(payload["metadata"])
