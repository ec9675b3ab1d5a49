"""How long-running commands end: a readable summary, or one JSON object on stdout with ``--json``.

Progress bars go to stderr, so that ``optcar ... --json | jq`` always sees exactly one JSON line.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any, Iterable, Mapping, Sequence, TextIO

__all__ = ["JSONObject", "Summary", "emit", "format_table", "format_number", "markdown_table", "progress"]

# A JSON object: what ``json.dump`` writes and ``json.load`` reads back (a command's summary, a corpus
# manifest and its entries). Its values are of every JSON kind and nested, so they stay the dynamic type.
JSONObject = dict[str, Any]
# What a command returns and ``emit`` prints: a JSON object.
Summary = JSONObject


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A fixed-width text table of ``rows`` restricted to ``columns``."""

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:,.4g}" if abs(v) < 1e4 else f"{v:,.0f}"
        return str(v)

    cells = [[cell(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def format_number(v: Any) -> str:
    """A report cell: floats to 4 significant digits, "n/a" for NaN or infinity, anything else as ``str``."""
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "n/a"
    return str(v)


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A Markdown table of ``rows`` restricted to ``columns`` (cells by ``format_number``)."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(format_number(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def emit(summary: Mapping[str, Any], *, as_json: bool, text: str = "", stream: TextIO | None = None) -> None:
    """Print ``text`` (for people) or ``summary`` as one JSON line (for machines)."""
    stream = stream or sys.stdout
    if as_json:
        stream.write(json.dumps(_plain(summary), sort_keys=False) + "\n")
    else:
        stream.write((text or json.dumps(_plain(summary), indent=2)) + "\n")
    stream.flush()


def progress(iterable: Iterable | None = None, **kwargs: Any):
    """A tqdm progress bar on stderr."""
    from tqdm.auto import tqdm

    kwargs.setdefault("file", sys.stderr)
    kwargs.setdefault("dynamic_ncols", True)
    kwargs.setdefault("mininterval", 0.5)
    return tqdm(iterable, **kwargs)
