"""What the benchmarks share about writing results: strict-JSON values and atomic files.

Every results file a bench writes goes through :func:`write_text` or :func:`write_json`: the file is
replaced atomically (``airloop_core.atomic``), so a run killed mid-write leaves the previous file, never
half of one; the folder is made when missing.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from airloop_core.atomic import atomic_write_text

__all__ = ["jsonable", "write_json", "write_text"]


def jsonable(x):
    """``x`` with NaN/inf floats as None and numpy scalars as Python ones (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def write_text(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` with ``text`` atomically (its folder made when missing)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)


def write_json(path: str | os.PathLike, doc, *, indent: int | None = 1, **dumps) -> str:
    """Write ``json.dumps(doc, indent=indent, **dumps)`` and a newline to ``path`` atomically; returns
    the JSON text (without the newline)."""
    text = json.dumps(doc, indent=indent, **dumps)
    write_text(path, text + "\n")
    return text
