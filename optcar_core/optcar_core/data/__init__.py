"""Trajectory data: the on-disk corpus (``store``) and the training windows cut from it
(``windows``). Corpus generation lives in ``generate`` and is imported from there."""

from .store import (
    ACTION_DIM,
    ACTION_FIELDS,
    DEFAULT_DT,
    FORMAT,
    MANIFEST,
    VERSION,
    Corpus,
    CorpusError,
    CorpusWriter,
    Shard,
    content_hash,
    file_sha256,
    open_corpus,
)
from .windows import HISTORY, HORIZON, Window, WindowIndex, WindowSampler, make_windows, window_targets

__all__ = [
    "ACTION_DIM",
    "ACTION_FIELDS",
    "DEFAULT_DT",
    "FORMAT",
    "MANIFEST",
    "VERSION",
    "Corpus",
    "CorpusError",
    "CorpusWriter",
    "Shard",
    "content_hash",
    "file_sha256",
    "open_corpus",
    "HISTORY",
    "HORIZON",
    "Window",
    "WindowIndex",
    "WindowSampler",
    "make_windows",
    "window_targets",
]
