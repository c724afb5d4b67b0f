"""What the benchmarks share about writing results."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["jsonable"]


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
