"""The on-disk trajectory corpus: sharded ``.npy`` arrays and a JSON manifest, read memory-mapped.

Names used throughout (docs/data.md has the full format):

- ``n``: trajectories in a shard or a write; ``T`` (``steps``): states per trajectory, one ``T`` per
  corpus; ``dt``: the step period in seconds (0.02 unless the metadata says otherwise).
- ``states[n, T, 13]`` float32 in the ``optcar_core.state`` layout; ``actions[n, T, 2]`` float32,
  ``[v_cmd, steer]``, where ``actions[:, k]`` is applied between ``states[:, k]`` and
  ``states[:, k + 1]``. The last action of every trajectory is never applied: it is padding that
  keeps both arrays ``T`` long (write zeros or repeat the previous action).
- labels: one value per trajectory. A numeric column is stored as int64 (bool and integer input)
  or float64 (floating input); a string column is stored as int32 codes into a vocabulary that
  the manifest holds, in order of first appearance.
- ``L`` (``lengths``): the valid states of a trajectory, ``2 <= L <= T`` (``T`` unless the writer
  was told otherwise). Steps ``L .. T - 1`` are padding: the writer fills them with the last valid
  state and zero actions, and no window reaches them (``windows.WindowIndex``).
- a shard: the directory ``shard_NNNNN/`` with ``states.npy``, ``actions.npy``,
  ``labels/<name>.npy`` and, only when one of its trajectories is shorter than ``T``,
  ``lengths.npy`` (int64 ``(n,)``); all written with ``np.save`` so ``np.load(mmap_mode="r")``
  maps them. A shard without ``lengths.npy`` (every corpus written before lengths existed) has
  ``L = T`` for all its trajectories.
- the content hash ``manifest_hash``: sha256 of the canonical JSON (sorted keys, no spaces) of
  the format, version, ``T``, ``dt``, the label schema and vocabularies, and per shard its ``n``
  and the sha256 of each file. It identifies the data, so metadata and the creation time are not
  part of it: the same arrays written twice give the same hash.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, NamedTuple, Sequence, TypeVar, cast

import numpy as np
import torch

from ..defaults import DT
from ..state import FIELDS, STATE_DIM
from ..summary import JSONObject

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = [
    "FORMAT",
    "VERSION",
    "MANIFEST",
    "DEFAULT_DT",
    "ACTION_FIELDS",
    "ACTION_DIM",
    "CorpusError",
    "CorpusWriter",
    "Corpus",
    "Shard",
    "open_corpus",
    "content_hash",
    "file_sha256",
    "concat_corpora",
]

FORMAT = "optcar-trajectory-corpus"
VERSION = 1
MANIFEST = "manifest.json"
DEFAULT_DT = DT  # a corpus's step period unless its metadata says otherwise
ACTION_FIELDS: tuple[str, ...] = ("v_cmd", "steer")
ACTION_DIM = len(ACTION_FIELDS)

_LABEL_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_SHARD_DIR = re.compile(r"^shard_\d{5,}$")
_CHUNK = 1 << 22
_LENGTHS = "lengths.npy"


class CorpusError(ValueError):
    """A corpus on disk is missing, malformed or does not match its manifest."""


# --- hashing ------------------------------------------------------------------------------------


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _canonical(obj: object) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def content_hash(manifest: JSONObject) -> str:
    """``manifest_hash`` of a manifest dict: sha256 of the canonical JSON of its content fields."""
    content = {
        "format": manifest["format"],
        "version": manifest["version"],
        "steps": manifest["steps"],
        "dt": manifest["dt"],
        "labels": manifest["labels"],
        "shards": [
            {"n": s["n"], "files": {name: f["sha256"] for name, f in s["files"].items()}}
            for s in manifest["shards"]
        ],
    }
    return hashlib.sha256(_canonical(content).encode()).hexdigest()


class _HashingFile:
    """A write-only file that hashes what passes through it (so a shard is read back never)."""

    def __init__(self, f):
        self._f = f
        self.hash = hashlib.sha256()

    def write(self, data) -> int:
        self.hash.update(data)
        return self._f.write(data)


def _save(path: Path, array: np.ndarray) -> JSONObject:
    with open(path, "wb") as raw:
        f = _HashingFile(raw)
        np.save(f, array, allow_pickle=False)
    return {"sha256": f.hash.hexdigest(), "shape": list(array.shape), "dtype": array.dtype.str}


def _write_json_atomic(path: Path, obj: object) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True, default=_json_default)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON-serialisable")


# --- writing ------------------------------------------------------------------------------------


def _as_float32(x: object, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().to(device="cpu", dtype=torch.float32).numpy()
    try:
        return np.ascontiguousarray(x, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}: {e}") from None


def _label_column(name: str, value: object, n: int) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    # ``value`` is what the caller gave (the checks below refuse what is not numbers or strings); np.ndim
    # takes any object (0 for a non-array), hence the cast
    if isinstance(value, (str, bytes)) or np.ndim(cast("ArrayLike", value)) == 0:
        value = [value] * n  # a scalar label applies to every trajectory of the write
    arr = np.asarray(value)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise ValueError(f"label {name!r} must have shape ({n},) (one value per trajectory), got {arr.shape}")
    if arr.dtype.kind in "SO" and all(isinstance(v, (str, bytes)) for v in arr.tolist()):
        try:
            arr = np.array([v.decode() if isinstance(v, bytes) else v for v in arr.tolist()], dtype=str)
        except UnicodeDecodeError:
            raise ValueError(f"label {name!r} holds bytes that are not UTF-8") from None
    if arr.dtype.kind not in "biufU":
        raise ValueError(f"label {name!r} must hold numbers or strings, got dtype {arr.dtype}")
    return arr


def _pad(states: np.ndarray, actions: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Copies with steps ``k >= L_j`` of trajectory ``j`` set to its last valid state and zero actions."""
    k = np.arange(states.shape[1])
    pad = k[None, :] >= lengths[:, None]  # (n, T)
    last = np.minimum(k[None, :], lengths[:, None] - 1)  # (n, T): k, or L_j - 1 in the padding
    states = np.take_along_axis(states, last[:, :, None], axis=1)  # a copy: the caller's array is untouched
    actions = np.where(pad[:, :, None], np.float32(0.0), actions).astype(np.float32)
    return np.ascontiguousarray(states), np.ascontiguousarray(actions)


class CorpusWriter:
    """Writes trajectories into shards of ``shard_trajectories`` and a manifest.

    Use it as a context manager (or call ``close``)::

        with CorpusWriter("corpus/", metadata={"seed": 0, "generator": {...}}) as w:
            w.add(states, actions, labels={"mass": m, "model": "dbm", "terrain": names})

    ``add`` takes numpy arrays or torch tensors (any device and float dtype; copied to CPU
    float32). Every write must have the same ``T`` and the same label names. Non-finite states or
    actions are refused, so that a diverged rollout cannot poison a corpus silently.

    The manifest is rewritten (atomically) after every shard with ``"complete": false``, so a
    killed writer leaves a readable prefix of the corpus. ``close`` writes the buffered remainder
    as a last, smaller shard and sets ``"complete": true``. If an exception leaves the with-block,
    what was added so far is still written, and the manifest stays ``"complete": false`` with the
    error recorded; ``open_corpus`` refuses such a corpus unless ``allow_incomplete=True``.
    ``metadata["dt"]``, if given, sets ``dt`` (default 0.02 s).

    ``lost`` (JSON-serialisable records) says what of the writer's source never reached it, e.g.
    the damaged chunks of a bag that ``optcar bag to-dataset`` read around. The final manifest then
    has ``"complete": false`` and ``"lost"``: such a corpus was written to its end and is missing
    only what its source lost, so ``open_corpus`` reads it (``Corpus.complete``, ``Corpus.lost``).
    Only ``close`` writes ``lost``, so a killed writer's manifest still reads as unfinished.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        shard_trajectories: int = 1024,
        metadata: Mapping[str, object] | None = None,
        overwrite: bool = False,
        lost: Sequence[Mapping[str, object]] = (),
    ):
        if int(shard_trajectories) != shard_trajectories or shard_trajectories < 1:
            raise ValueError(f"shard_trajectories must be a positive integer, got {shard_trajectories!r}")
        self.path = Path(out_dir)
        self.shard_trajectories = int(shard_trajectories)
        self.metadata = dict(metadata or {})
        try:
            json.dumps(self.metadata, default=_json_default)
        except (TypeError, ValueError) as e:
            raise ValueError(f"metadata must be JSON-serialisable: {e}") from None
        self.lost = [dict(entry) for entry in lost]
        try:
            json.dumps(self.lost, default=_json_default)
        except (TypeError, ValueError) as e:
            raise ValueError(f"lost must be JSON-serialisable records: {e}") from None
        dt = self.metadata.get("dt", DEFAULT_DT)
        if not isinstance(dt, (int, float, np.floating)) or not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"metadata['dt'] must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        self._prepare_dir(overwrite)
        self.created = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        self.steps: int | None = None
        self._shards: list[JSONObject] = []
        self._schema: dict[str, JSONObject] | None = None  # label name -> its manifest entry
        self._codes: dict[str, dict[str, int]] = {}
        self._buffer: list[tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]] = []
        self._buffered = 0
        self._closed = False
        self.manifest_hash: str | None = None

    def _prepare_dir(self, overwrite: bool) -> None:
        path = self.path
        if path.exists() and not path.is_dir():
            raise FileExistsError(f"corpus output {path} exists and is not a directory")
        entries = sorted(path.iterdir()) if path.exists() else []
        if entries and not overwrite:
            raise FileExistsError(
                f"corpus output directory {path} is not empty; pass overwrite=True (--overwrite) to replace it"
            )
        if entries:
            foreign = [e.name for e in entries
                       if not (e.name in (MANIFEST, MANIFEST + ".tmp") or (e.is_dir() and _SHARD_DIR.match(e.name)))]
            if foreign:
                raise FileExistsError(
                    f"refusing to overwrite {path}: it holds files that are not part of a corpus ({foreign[:5]})"
                )
            # Manifest first, so a half-removed directory is never read as a corpus.
            for name in (MANIFEST, MANIFEST + ".tmp"):
                (path / name).unlink(missing_ok=True)
            for e in entries:
                if e.is_dir():
                    shutil.rmtree(e)
        path.mkdir(parents=True, exist_ok=True)

    # -- context manager --

    def __enter__(self) -> CorpusWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(error=None if exc is None else f"{exc_type.__name__}: {exc}")

    # -- writing --

    @property
    def n_trajectories(self) -> int:
        """Trajectories added so far (written or buffered)."""
        return sum(s["n"] for s in self._shards) + self._buffered

    def add(self, states: object, actions: object, *, labels: Mapping[str, object] | None = None,
            lengths: object | None = None) -> None:
        """Append ``n`` trajectories: ``states[n, T, 13]``, ``actions[n, T, 2]`` (or one trajectory
        without the leading axis) and one label value per trajectory (a scalar applies to all).

        ``lengths`` (``(n,)`` integers in ``[2, T]``, or one for all; default ``T``) are the valid
        states of each trajectory. The writer overwrites the padding ``states[j, L_j:]`` with
        ``states[j, L_j - 1]`` and ``actions[j, L_j:]`` with zeros (so what the caller left there,
        even non-finite values, never reaches the corpus), and stores the lengths.
        """
        if self._closed:
            raise RuntimeError(f"CorpusWriter for {self.path} is closed; open a new one to write more")
        states = _as_float32(states, "states")
        actions = _as_float32(actions, "actions")
        if states.ndim == 2:
            states = states[None]
        if actions.ndim == 2:
            actions = actions[None]
        if states.ndim != 3 or states.shape[-1] != STATE_DIM:
            raise ValueError(f"states must have shape (n, T, {STATE_DIM}), got {states.shape}")
        if actions.shape != states.shape[:2] + (ACTION_DIM,):
            raise ValueError(
                f"actions must have shape (n, T, {ACTION_DIM}) = {states.shape[:2] + (ACTION_DIM,)} "
                f"to match states {states.shape}, got {actions.shape}"
            )
        n, steps = states.shape[:2]
        if steps < 2:
            raise ValueError(f"trajectories need T >= 2 states, got T = {steps}")
        if self.steps is None:
            self.steps = steps
        elif steps != self.steps:
            raise ValueError(
                f"every trajectory of a corpus has the same T: this corpus has T = {self.steps}, "
                f"the new states have T = {steps}"
            )
        lens = self._check_lengths(lengths, n, steps)
        if (lens < steps).any():
            states, actions = _pad(states, actions, lens)
        for name, arr in (("states", states), ("actions", actions)):
            bad = ~np.isfinite(arr).reshape(n, -1).all(axis=1)
            if bad.any():
                raise ValueError(f"{name} of {int(bad.sum())} of {n} trajectories are not finite "
                                 f"(first: {int(np.argmax(bad))})")
        columns = self._check_labels(dict(labels or {}), n)
        if n == 0:
            return
        self._buffer.append((states, actions, columns, lens))
        self._buffered += n
        while self._buffered >= self.shard_trajectories:
            self._write_shard(self.shard_trajectories)

    @staticmethod
    def _check_lengths(lengths: object, n: int, steps: int) -> np.ndarray:
        if lengths is None:
            return np.full(n, steps, dtype=np.int64)
        if isinstance(lengths, torch.Tensor):
            lengths = lengths.detach().cpu().numpy()
        arr = np.asarray(lengths)
        if arr.ndim == 0:
            arr = np.full(n, arr)
        if arr.shape != (n,):
            raise ValueError(f"lengths must have shape ({n},) (one per trajectory), got {arr.shape}")
        if arr.dtype.kind not in "iu":
            raise ValueError(f"lengths must be integers, got dtype {arr.dtype}")
        arr = arr.astype(np.int64)
        if n and (arr.min() < 2 or arr.max() > steps):
            raise ValueError(f"lengths must be in [2, T = {steps}], got values in [{arr.min()}, {arr.max()}]")
        return arr

    def _check_labels(self, labels: dict[str, object], n: int) -> dict[str, np.ndarray]:
        for name in labels:
            if not isinstance(name, str) or not _LABEL_NAME.match(name):
                raise ValueError(f"label name {name!r} must be an identifier ([A-Za-z_][A-Za-z0-9_]*)")
        columns = {name: _label_column(name, value, n) for name, value in labels.items()}
        if self._schema is None:
            self._schema = {}
            for name, arr in columns.items():
                if arr.dtype.kind == "U":
                    self._schema[name] = {"kind": "string", "dtype": np.dtype(np.int32).str, "vocabulary": []}
                    self._codes[name] = {}
                elif arr.dtype.kind == "f":
                    self._schema[name] = {"kind": "numeric", "dtype": np.dtype(np.float64).str}
                else:
                    self._schema[name] = {"kind": "numeric", "dtype": np.dtype(np.int64).str}
        if set(columns) != set(self._schema):
            raise ValueError(
                f"every write needs the same labels: expected {sorted(self._schema)}, got {sorted(columns)}"
            )
        out = {}
        for name, arr in columns.items():
            spec = self._schema[name]
            if spec["kind"] == "string":
                if arr.dtype.kind != "U":
                    raise ValueError(f"label {name!r} holds strings in this corpus, got dtype {arr.dtype}")
                out[name] = arr
            else:
                target = np.dtype(spec["dtype"])
                if arr.dtype.kind == "U" or not np.can_cast(arr.dtype, target, casting="same_kind"):
                    raise ValueError(f"label {name!r} holds {target.name} values in this corpus, got dtype {arr.dtype}")
                out[name] = arr.astype(target)
        return out

    def _encode(self, name: str, values: np.ndarray) -> np.ndarray:
        assert self._schema is not None  # set by the first write
        codes, vocab = self._codes[name], self._schema[name]["vocabulary"]
        uniq, first, inverse = np.unique(values, return_index=True, return_inverse=True)
        for j in np.argsort(first, kind="stable"):  # new strings get codes in order of appearance
            v = str(uniq[j])
            if v not in codes:
                codes[v] = len(vocab)
                vocab.append(v)
        lookup = np.array([codes[str(v)] for v in uniq], dtype=np.int32)
        return lookup[inverse.reshape(-1)]

    def _take(self, count: int) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
        parts, taken = [], 0
        while taken < count:
            s, a, lab, lens = self._buffer[0]
            k = min(count - taken, s.shape[0])
            parts.append((s[:k], a[:k], {name: v[:k] for name, v in lab.items()}, lens[:k]))
            if k == s.shape[0]:
                self._buffer.pop(0)
            else:
                self._buffer[0] = (s[k:], a[k:], {name: v[k:] for name, v in lab.items()}, lens[k:])
            taken += k
        self._buffered -= count
        states = np.concatenate([p[0] for p in parts]) if len(parts) > 1 else parts[0][0]
        actions = np.concatenate([p[1] for p in parts]) if len(parts) > 1 else parts[0][1]
        labels = {name: np.concatenate([p[2][name] for p in parts]) for name in parts[0][2]}
        lengths = np.concatenate([p[3] for p in parts])
        return states, actions, labels, lengths

    def _write_shard(self, count: int) -> None:
        states, actions, labels, lengths = self._take(count)
        name = f"shard_{len(self._shards):05d}"
        shard_dir = self.path / name
        shard_dir.mkdir()
        files = {"states.npy": _save(shard_dir / "states.npy", states),
                 "actions.npy": _save(shard_dir / "actions.npy", actions)}
        if labels:
            (shard_dir / "labels").mkdir()
        for col, values in sorted(labels.items()):
            assert self._schema is not None  # set by the first write
            if self._schema[col]["kind"] == "string":
                values = self._encode(col, values)
            files[f"labels/{col}.npy"] = _save(shard_dir / "labels" / f"{col}.npy", values)
        if (lengths < self.steps).any():  # absent when all are T: such a shard is byte-identical to before
            files[_LENGTHS] = _save(shard_dir / _LENGTHS, lengths)
        self._shards.append({"name": name, "n": int(states.shape[0]), "files": files})
        self._write_manifest(finished=False)

    def _manifest(self, *, finished: bool, error: str | None) -> JSONObject:
        n = sum(s["n"] for s in self._shards)
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created,
            "complete": finished and error is None and not self.lost,
            "metadata": self.metadata,
            "steps": self.steps,
            "dt": self.dt,
            "state_fields": list(FIELDS),
            "action_fields": list(ACTION_FIELDS),
            "n_trajectories": n,
            "n_states": n * (self.steps or 0),
            "labels": self._schema or {},
            "shards": self._shards,
        }
        if error is not None:
            manifest["error"] = error
        if finished and self.lost:
            manifest["lost"] = self.lost
        manifest["manifest_hash"] = content_hash(manifest)
        return manifest

    def _write_manifest(self, *, finished: bool, error: str | None = None) -> None:
        _write_json_atomic(self.path / MANIFEST, self._manifest(finished=finished, error=error))

    def close(self, *, error: str | None = None) -> str | None:
        """Write the buffered remainder and the final manifest; returns the ``manifest_hash``.

        ``error`` (set by ``__exit__`` when an exception escapes the with-block) leaves the
        manifest marked incomplete. Closing twice does nothing more.
        """
        if not self._closed:
            self._closed = True
            try:
                if self._buffered:
                    self._write_shard(self._buffered)
            except BaseException as e:
                self._write_manifest(finished=True, error=error or f"{type(e).__name__}: {e}")
                raise
            self._write_manifest(finished=True, error=error)
            self.manifest_hash = content_hash(self._manifest(finished=True, error=error))
        return self.manifest_hash

    @property
    def closed(self) -> bool:
        return self._closed


# --- reading ------------------------------------------------------------------------------------


class Shard(NamedTuple):
    """One shard of an open corpus: global trajectories ``offset .. offset + n - 1``."""

    name: str
    n: int
    offset: int
    states: np.memmap  # (n, T, 13) float32, read-only
    actions: np.memmap  # (n, T, 2) float32, read-only
    labels: dict[str, np.ndarray]  # name -> (n,) codes or values
    lengths: np.ndarray | None = None  # (n,) int64 valid states, or None: all T


V = TypeVar("V")  # a manifest field's type


def _need(manifest: JSONObject, key: str, kind: type[V] | tuple[type[V], ...], where: Path) -> V:
    if key not in manifest:
        raise CorpusError(f"{where}: manifest field {key!r} is missing")
    value = manifest[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise CorpusError(f"{where}: manifest field {key!r} has the wrong type ({type(value).__name__})")
    return value


class Corpus:
    """A corpus opened by ``open_corpus``: memory-mapped arrays plus the manifest.

    Trajectories are numbered ``0 .. n_trajectories - 1`` across shards in shard order. Returned
    arrays from ``trajectory`` are read-only views of the memory maps; ``gather`` copies.
    """

    def __init__(self, path: Path, manifest: JSONObject, shards: tuple[Shard, ...]):
        self.path = path
        self.manifest = manifest
        self.shards = shards
        self.manifest_hash: str = manifest["manifest_hash"]
        self.steps: int = manifest["steps"]
        self.dt: float = float(manifest["dt"])
        self.metadata: JSONObject = manifest.get("metadata", {})
        # False when the writer did not finish or its source lost data; ``lost`` says what (CorpusWriter).
        self.complete: bool = bool(manifest.get("complete", False))
        self.lost: list[JSONObject] = list(manifest.get("lost", []))
        self.n_trajectories: int = sum(s.n for s in shards)
        self._offsets = np.array([s.offset for s in shards] + [self.n_trajectories], dtype=np.int64)
        lengths = np.concatenate([np.full(s.n, self.steps, dtype=np.int64) if s.lengths is None
                                  else np.asarray(s.lengths, dtype=np.int64) for s in shards]) \
            if shards else np.zeros(0, dtype=np.int64)
        lengths.setflags(write=False)
        self._lengths = lengths

    def lengths(self) -> np.ndarray:
        """The valid states ``L`` of every trajectory, ``(n_trajectories,)`` int64 (read-only): ``T`` for
        all in a corpus written without lengths. Steps ``L .. T - 1`` of a trajectory are padding."""
        return self._lengths

    @property
    def variable_length(self) -> bool:
        """Whether some trajectory is shorter than ``T``."""
        return bool(self._lengths.size) and int(self._lengths.min()) < self.steps

    def __len__(self) -> int:
        return self.n_trajectories

    def __repr__(self) -> str:
        return (f"Corpus({str(self.path)!r}, n_trajectories={self.n_trajectories}, steps={self.steps}, "
                f"dt={self.dt}, shards={len(self.shards)}, manifest_hash={self.manifest_hash[:12]}...)")

    @property
    def label_names(self) -> tuple[str, ...]:
        return tuple(sorted(self.manifest["labels"]))

    def _label_spec(self, name: str) -> JSONObject:
        if name not in self.manifest["labels"]:
            raise KeyError(f"corpus {self.path} has no label {name!r}; it has {list(self.label_names)}")
        return self.manifest["labels"][name]

    def vocabulary(self, name: str) -> tuple[str, ...]:
        """The strings of a string label column; code ``k`` stands for ``vocabulary(name)[k]``."""
        spec = self._label_spec(name)
        if spec["kind"] != "string":
            raise ValueError(f"label {name!r} is numeric and has no vocabulary")
        return tuple(spec["vocabulary"])

    def label_codes(self, name: str) -> np.ndarray:
        """The stored values of a label for all trajectories: int32 codes for a string column."""
        self._label_spec(name)
        if not self.shards:
            return np.zeros(0, dtype=np.dtype(self.manifest["labels"][name]["dtype"]))
        return np.concatenate([np.asarray(s.labels[name]) for s in self.shards])

    def labels(self, name: str) -> np.ndarray:
        """A label for all trajectories: numbers, or the decoded strings of a string column."""
        codes = self.label_codes(name)
        if self._label_spec(name)["kind"] == "string":
            return np.array(self.vocabulary(name), dtype=str)[codes] if codes.size else np.zeros(0, dtype=str)
        return codes

    def segment_pieces(self, indices: np.ndarray | None = None) -> list[list[int]] | None:
        """The trajectories (all, or ``indices``) grouped into the overlapping pieces of one recorded
        segment, each group in order of ``start_s``: ``optcar bag to-dataset`` labels its pieces with
        ``segment`` and ``start_s``, and ``bag`` and ``source`` (after ``concat_corpora``) tell segments
        of different bags and corpora apart where present. A trajectory without a finite ``start_s`` (one
        of another kind of corpus, after ``concat_corpora``) is a group of its own. None without
        ``segment`` and ``start_s``."""
        names = self.label_names
        if "segment" not in names or "start_s" not in names:
            return None
        indices = np.arange(self.n_trajectories) if indices is None else np.asarray(indices, dtype=np.int64)
        keys = [self.label_codes(n)[indices].tolist() for n in ("source", "bag", "segment") if n in names]
        start = self.labels("start_s")[indices].tolist()
        groups: dict[tuple, list[tuple[float, int]]] = {}
        for i, key in enumerate(zip(*keys)):
            own = key if math.isfinite(start[i]) else ("alone", int(indices[i]))
            groups.setdefault(own, []).append((start[i], int(indices[i])))
        return [[i for _, i in sorted(members)] for members in groups.values()]

    def _locate(self, traj_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if traj_idx.size and (traj_idx.min() < 0 or traj_idx.max() >= self.n_trajectories):
            raise IndexError(f"trajectory index out of range [0, {self.n_trajectories}) in corpus {self.path}")
        shard = np.searchsorted(self._offsets, traj_idx, side="right") - 1
        return shard, traj_idx - self._offsets[shard]

    def trajectory(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(states[T, 13], actions[T, 2])`` of trajectory ``i`` (read-only memory-mapped views, padding
        included: ``lengths()[i]`` states are valid)."""
        i = int(i)
        shard, local = self._locate(np.array([i], dtype=np.int64))
        s = self.shards[int(shard[0])]
        return s.states[int(local[0])], s.actions[int(local[0])]

    def gather(self, traj_idx: object, start: object, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Segments ``states[traj, start : start + length]`` and the same of ``actions``, batched.

        ``traj_idx[B]`` and ``start[B]`` are integer arrays; returns float32
        ``(states[B, length, 13], actions[B, length, 2])``. One fancy-indexing read per shard.
        """
        traj_idx = np.asarray(traj_idx, dtype=np.int64).reshape(-1)
        start = np.asarray(start, dtype=np.int64).reshape(-1)
        length = int(length)
        if traj_idx.shape != start.shape:
            raise ValueError(f"traj_idx and start must have the same length, got {traj_idx.shape} and {start.shape}")
        if length < 1 or length > self.steps:
            raise ValueError(f"length must be in [1, {self.steps}], got {length}")
        if start.size and (start.min() < 0 or start.max() + length > self.steps):
            raise IndexError(f"segment [start, start + {length}) leaves the trajectory of T = {self.steps} states")
        shard, local = self._locate(traj_idx)
        b = traj_idx.shape[0]
        states = np.empty((b, length, STATE_DIM), dtype=np.float32)
        actions = np.empty((b, length, ACTION_DIM), dtype=np.float32)
        steps = np.arange(length, dtype=np.int64)
        order = np.argsort(shard, kind="stable")
        bounds = np.searchsorted(shard[order], np.arange(len(self.shards) + 1))
        for k in range(len(self.shards)):
            rows = order[bounds[k]:bounds[k + 1]]
            if rows.size == 0:
                continue
            s = self.shards[k]
            # Rows of the (n * T, dim) view: one index array, so numpy gathers whole rows.
            flat = (local[rows] * self.steps + start[rows])[:, None] + steps
            states[rows] = s.states.reshape(-1, STATE_DIM)[flat]
            actions[rows] = s.actions.reshape(-1, ACTION_DIM)[flat]
        return states, actions


def _check_file(path: Path, expect: JSONObject, where: Path, *, verify: bool) -> np.memmap:
    if not path.is_file():
        raise CorpusError(f"{where}: shard file {path} is missing")
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise CorpusError(f"{where}: cannot read shard file {path}: {e}") from None
    shape, dtype = tuple(expect.get("shape", ())), np.dtype(expect.get("dtype", "<f4"))
    if arr.shape != shape or arr.dtype != dtype:
        raise CorpusError(
            f"{where}: shard file {path} holds {arr.dtype.str} {arr.shape}, the manifest says {dtype.str} {shape}"
        )
    if verify and file_sha256(path) != expect.get("sha256"):
        raise CorpusError(f"{where}: shard file {path} does not match its sha256 in the manifest (corrupt or changed)")
    return arr


def open_corpus(path: str | os.PathLike, *, verify: bool = False, allow_incomplete: bool = False) -> Corpus:
    """Open the corpus in directory ``path`` (or the path of its ``manifest.json``).

    Checks the manifest (format, version, fields, the content hash) and the shape and dtype of
    every shard file, then memory-maps the arrays; ``verify=True`` also recomputes the sha256 of
    every file (reads the whole corpus). Raises ``CorpusError`` naming the file and field.
    """
    path = Path(path)
    if path.name == MANIFEST and path.is_file():
        path = path.parent
    where = path / MANIFEST
    if not where.is_file():
        raise CorpusError(f"{where}: no corpus manifest (is {path} a corpus directory written by CorpusWriter?)")
    try:
        manifest = json.loads(where.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CorpusError(f"{where}: manifest is not valid JSON: {e}") from None
    if not isinstance(manifest, dict):
        raise CorpusError(f"{where}: manifest must be a JSON object")
    if manifest.get("format") != FORMAT:
        raise CorpusError(f"{where}: manifest field 'format' is {manifest.get('format')!r}, expected {FORMAT!r}")
    if manifest.get("version") != VERSION:
        raise CorpusError(f"{where}: manifest field 'version' is {manifest.get('version')!r}; "
                          f"this reader reads version {VERSION}")
    shards_meta = _need(manifest, "shards", list, where)
    labels_meta = _need(manifest, "labels", dict, where)
    dt = _need(manifest, "dt", (int, float), where)
    if not dt > 0:
        raise CorpusError(f"{where}: manifest field 'dt' must be positive, got {dt}")
    steps = manifest.get("steps")
    if shards_meta and (not isinstance(steps, int) or steps < 2):
        raise CorpusError(f"{where}: manifest field 'steps' must be an integer >= 2, got {steps!r}")
    stored_hash = _need(manifest, "manifest_hash", str, where)
    complete = _need(manifest, "complete", bool, where)
    lost = manifest.get("lost")
    if lost is not None and not isinstance(lost, list):
        raise CorpusError(f"{where}: manifest field 'lost' has the wrong type ({type(lost).__name__})")
    unfinished = not complete and (lost is None or "error" in manifest)
    if unfinished and not allow_incomplete:
        raise CorpusError(
            f"{where}: manifest field 'complete' is false: the writer did not finish"
            f" ({manifest.get('error', 'it was interrupted')}); pass allow_incomplete=True to read the shards it wrote"
        )
    for name, spec in labels_meta.items():
        if not isinstance(spec, dict) or spec.get("kind") not in ("numeric", "string"):
            raise CorpusError(f"{where}: manifest field 'labels.{name}.kind' must be 'numeric' or 'string'")
        if spec["kind"] == "string" and not isinstance(spec.get("vocabulary"), list):
            raise CorpusError(f"{where}: manifest field 'labels.{name}.vocabulary' is missing")
    try:
        recomputed = content_hash(manifest)
    except (KeyError, TypeError, AttributeError) as e:
        raise CorpusError(f"{where}: manifest shard entries are malformed ({e!r})") from None
    if recomputed != stored_hash:
        raise CorpusError(f"{where}: manifest field 'manifest_hash' does not match the manifest's content (edited?)")

    shards, offset = [], 0
    for i, meta in enumerate(shards_meta):
        name, n, files = meta.get("name"), meta.get("n"), meta.get("files")
        if (not isinstance(name, str) or not _SHARD_DIR.match(name) or not isinstance(n, int)
                or not isinstance(files, dict)):
            raise CorpusError(f"{where}: manifest field 'shards[{i}]' needs a name 'shard_NNNNN', "
                              "an integer n and files")
        d = path / name
        expected = {"states.npy": [n, steps, STATE_DIM], "actions.npy": [n, steps, ACTION_DIM]}
        expected.update({f"labels/{col}.npy": [n] for col in labels_meta})
        if _LENGTHS in files:
            expected[_LENGTHS] = [n]
        if set(files) != set(expected):
            raise CorpusError(f"{where}: manifest field 'shards[{i}].files' lists {sorted(files)}, "
                              f"expected {sorted(expected)}")
        arrays = {}
        for fname, shape in expected.items():
            if list(files[fname].get("shape", [])) != shape:
                raise CorpusError(f"{where}: manifest field 'shards[{i}].files.{fname}.shape' is not {shape}")
            arrays[fname] = _check_file(d / fname, files[fname], where, verify=verify)
        for col, spec in labels_meta.items():
            codes = arrays[f"labels/{col}.npy"]
            if spec["kind"] == "string" and n and (codes.min() < 0 or codes.max() >= len(spec["vocabulary"])):
                raise CorpusError(f"{where}: codes of label {col!r} in {d} fall outside its vocabulary")
        lengths = arrays.get(_LENGTHS)
        if lengths is not None:
            if lengths.dtype.kind not in "iu":
                raise CorpusError(f"{where}: shard file {d / _LENGTHS} holds {lengths.dtype.str}, expected integers")
            if n and (lengths.min() < 2 or lengths.max() > steps):
                raise CorpusError(f"{where}: lengths in {d / _LENGTHS} fall outside [2, steps = {steps}]")
        shards.append(Shard(name, n, offset, arrays["states.npy"], arrays["actions.npy"],
                            {col: arrays[f"labels/{col}.npy"] for col in labels_meta}, lengths))
        offset += n
    if manifest.get("n_trajectories", offset) != offset:
        raise CorpusError(f"{where}: manifest field 'n_trajectories' is {manifest['n_trajectories']}, "
                          f"the shards hold {offset}")
    return Corpus(path, manifest, tuple(shards))


# --- concatenating corpora ----------------------------------------------------------------------

_CONCAT_GENERATOR = "concat_corpora"
_MISSING_STRING = "unknown"


def _concat_schema(corpora: list[Corpus]) -> dict[str, str]:
    """Label name -> ``"string"``, ``"int"`` or ``"float"`` of the concatenation (``source`` excluded).

    A label missing from some source is filled with ``"unknown"`` (strings) or NaN there, so a
    numeric label missing anywhere is float; a label that is a string in one source and numeric in
    another is an error naming both.
    """
    kinds: dict[str, tuple[str, Corpus]] = {}
    schema: dict[str, str] = {}
    for c in corpora:
        for name, spec in c.manifest["labels"].items():
            if name == "source":
                continue
            kind = "string" if spec["kind"] == "string" else ("float" if np.dtype(spec["dtype"]).kind == "f" else "int")
            if name in kinds and (kinds[name][0] == "string") != (kind == "string"):
                first, where = kinds[name]
                what = {True: "strings", False: "numbers"}
                raise ValueError(f"concat_corpora: label {name!r} holds {what[first == 'string']} in {where.path} "
                                 f"but {what[kind == 'string']} in {c.path}")
            kinds.setdefault(name, (kind, c))
            schema[name] = "float" if schema.get(name) == "float" else kind
    for name in schema:
        if schema[name] == "int" and any(name not in c.manifest["labels"] for c in corpora):
            schema[name] = "float"  # NaN where it is missing
    return schema


def concat_corpora(sources: Sequence[str | os.PathLike | Corpus],
                   out: str | os.PathLike, *,
                   overwrite: bool = False, shard_trajectories: int = 1024) -> Corpus:
    """Write one corpus at ``out`` holding every trajectory of ``sources``, source by source, in order.

    - ``T`` is the longest source's; a trajectory of a shorter source keeps its valid length ``L``
      and is padded past it (``CorpusWriter.add(lengths=...)``).
    - Labels are the union of the sources' labels; where a source lacks one, a string label is
      ``"unknown"`` and a numeric one NaN (a numeric label missing from some source is stored as
      float64 everywhere). The label ``source`` names each trajectory's source directory (as given;
      it replaces a ``source`` label of the sources).
    - The metadata records ``generator: "concat_corpora"``, ``dt`` and ``sources``: per source its
      ``path``, ``resolved`` path, ``manifest_hash``, ``n_trajectories``, ``steps`` and metadata.

    - What a source lost (``Corpus.lost``) goes into the output's ``lost``, each record with its
      ``corpus``; the output is then not ``complete`` either.

    Sources of different ``dt`` are an error naming both, and so is ``out`` being a source.
    Returns the written corpus, opened.
    """
    if isinstance(sources, (str, os.PathLike, Corpus)):
        sources = [sources]
    corpora = [s if isinstance(s, Corpus) else open_corpus(s) for s in sources]
    if not corpora:
        raise ValueError("concat_corpora: no source corpus given")
    out = Path(out)
    for c in corpora:
        if c.path.resolve() == out.resolve():
            raise ValueError(f"concat_corpora: the output {out} is also a source corpus")
        if not math.isclose(c.dt, corpora[0].dt, rel_tol=1e-9, abs_tol=0.0):
            raise ValueError(f"concat_corpora: corpus {corpora[0].path} has dt = {corpora[0].dt} s but corpus "
                             f"{c.path} has dt = {c.dt} s; resample one of them first")
    steps = max((c.steps for c in corpora if c.n_trajectories), default=None)
    schema = _concat_schema(corpora)
    metadata = {"generator": _CONCAT_GENERATOR, "dt": corpora[0].dt,
                "sources": [{"path": os.fspath(c.path), "resolved": str(c.path.resolve()),
                             "manifest_hash": c.manifest_hash, "n_trajectories": c.n_trajectories,
                             "steps": c.steps, "metadata": c.metadata} for c in corpora]}
    # What a source lost is lost from the concatenation too (an unfinished source opened with
    # allow_incomplete=True lost its unwritten rest).
    lost = [{"corpus": os.fspath(c.path), **entry} for c in corpora for entry in c.lost]
    lost += [{"corpus": os.fspath(c.path), "kind": "unfinished", "detail": c.manifest.get("error", "interrupted")}
             for c in corpora if not c.complete and not c.lost]
    with CorpusWriter(out, shard_trajectories=shard_trajectories, metadata=metadata, overwrite=overwrite,
                      lost=lost) as w:
        for c in corpora:
            vocab = {name: np.array(c.vocabulary(name), dtype=str) for name in c.label_names
                     if c.manifest["labels"][name]["kind"] == "string"}
            for shard in c.shards:
                for lo in range(0, shard.n, shard_trajectories):  # bounded memory for large shards
                    hi = min(shard.n, lo + shard_trajectories)
                    n = hi - lo
                    assert steps is not None  # a corpus with trajectories has steps
                    states = np.zeros((n, steps, STATE_DIM), dtype=np.float32)
                    actions = np.zeros((n, steps, ACTION_DIM), dtype=np.float32)
                    states[:, :c.steps] = shard.states[lo:hi]
                    actions[:, :c.steps] = shard.actions[lo:hi]
                    lengths = (np.full(n, c.steps, dtype=np.int64) if shard.lengths is None
                               else np.asarray(shard.lengths[lo:hi], dtype=np.int64))
                    labels: dict[str, object] = {"source": np.full(n, os.fspath(c.path))}
                    for name, kind in schema.items():
                        if name not in c.manifest["labels"]:
                            labels[name] = np.full(n, _MISSING_STRING) if kind == "string" else np.full(n, np.nan)
                            continue
                        values = np.asarray(shard.labels[name][lo:hi])
                        if kind == "string":
                            values = vocab[name][values] if n else np.zeros(0, dtype=str)
                        labels[name] = values.astype(np.float64) if kind == "float" else values
                    w.add(states, actions, labels=labels, lengths=lengths)
    return open_corpus(out)
