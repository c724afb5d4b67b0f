"""Resumable run folder: one atomically written JSON file per finished cell.

A cell is one (ablation, method, seed) run; its file is
``OUT/cells/<ablation>__<method>__s<seed>.json`` holding the cell's result and
the config fingerprint and input description it was computed with. A rerun skips every cell whose
file exists with the same fingerprint; a file with another fingerprint is an
error (the folder belongs to another configuration), a half-written file
cannot exist (``airloop_core.atomic``).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from airloop_core.atomic import atomic_write_text

_SAFE = re.compile(r"^[A-Za-z0-9_.=-]+$")


def _finite_or_none(x):
    """NaN/inf (a diverged run's losses) -> None: JSON has no NaN, and None reads as N/A."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    return x


def cell_key(ablation: str, method: str, seed: int) -> str:
    for what, v in (("ablation", ablation), ("method", method)):
        if not _SAFE.match(v) or "__" in v:
            raise ValueError(f"{what} name {v!r} is not usable in a file name")
    return f"{ablation}__{method}__s{int(seed)}"


class CellStore:
    def __init__(self, out_dir) -> None:
        self.root = Path(out_dir)
        self.dir = self.root / "cells"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.json"

    def get(self, key: str, fingerprint: str, input_desc: str | None = None) -> dict | None:
        """The stored cell, None when absent; ValueError when made with another config or input."""
        p = self.path(key)
        if not p.is_file():
            return None
        try:
            cell = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"cell file {p} is not valid JSON ({e}); delete it to recompute") from None
        if cell.get("fingerprint") != fingerprint:
            raise ValueError(f"cell file {p} was computed with another configuration "
                             f"(fingerprint {cell.get('fingerprint')} != {fingerprint}); use a new --out")
        if input_desc is not None and "input" in cell and cell["input"] != input_desc:
            raise ValueError(f"cell file {p} was computed on another input ({cell['input']!r}, "
                             f"now {input_desc!r}); use a new --out")
        return cell

    def put(self, key: str, fingerprint: str, ablation: str, result: dict, input_desc: str | None = None) -> dict:
        cell = {"key": key, "fingerprint": fingerprint, "ablation": ablation, **result}
        if input_desc is not None:
            cell["input"] = input_desc
        atomic_write_text(self.path(key), json.dumps(_finite_or_none(cell), indent=1, allow_nan=False))
        return cell

    def all(self) -> list[dict]:
        """Every stored cell, sorted by key."""
        cells = []
        for p in sorted(self.dir.glob("*.json")):
            try:
                cells.append(json.loads(p.read_text()))
            except json.JSONDecodeError as e:
                raise ValueError(f"cell file {p} is not valid JSON ({e}); delete it to recompute") from None
        return cells
