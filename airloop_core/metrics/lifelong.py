"""Lifelong summary of a T x T performance matrix (paper eq. 14, Lopez-Paz 2017).

``R[i, j]`` is the performance on environment j after learning environment i
(0-based here; the formulas below are the paper's 1-based ones):

    AP  = sum_{i=1..T} sum_{j=1..i}   R_ij          / (T (T + 1) / 2)
    BWT = sum_{i=2..T} sum_{j=1..i-1} (R_ij - R_jj) / (T (T - 1) / 2)
    FWT = sum_{i=1..T} sum_{j=i+1..T} R_ij          / (T (T - 1) / 2)

Note: the paper's FWT is the plain mean of the strict upper triangle (no
random-init baseline is subtracted, unlike Lopez-Paz et al.).

T = 1: BWT and FWT have no terms (0 / 0); they are returned as ``None``
rather than NaN so that no undefined number slips into a table.

N/A cells (NaN, e.g. an environment that could not be evaluated):
``na='raise'`` (default) raises ValueError listing them; ``na='none'`` returns
``None`` for each metric whose formula uses an N/A cell and the value for the
others (AP uses the lower triangle with the diagonal, BWT the strict lower
triangle and the diagonal except R_TT, FWT the strict upper triangle).
"""

from __future__ import annotations

import numpy as np


def lifelong_summary(R, *, na: str = "raise") -> dict[str, float | None]:
    """Return ``{'ap': float, 'bwt': float|None, 'fwt': float|None}`` for ``R`` (T x T)."""
    if na not in ("raise", "none"):
        raise ValueError(f"na must be 'raise' or 'none', got {na!r}")
    arr = np.asarray(R)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"R must be a real numeric matrix, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] == 0:
        raise ValueError(f"R must be a non-empty square T x T matrix, got shape {arr.shape}")
    arr = arr.astype(np.float64)
    if np.isinf(arr).any():
        i, j = np.argwhere(np.isinf(arr))[0]
        raise ValueError(f"R contains an infinite value at ({i}, {j})")
    t = arr.shape[0]
    nan = np.isnan(arr)
    if nan.any() and na == "raise":
        cells = [tuple(int(v) for v in c) for c in np.argwhere(nan)]
        raise ValueError(f"R has N/A (NaN) cells {cells}; pass na='none' to get None for the metrics using them")

    lower = np.tril(np.ones((t, t), dtype=bool))          # j <= i
    strict_lower = np.tril(np.ones((t, t), dtype=bool), -1)  # j < i
    strict_upper = np.triu(np.ones((t, t), dtype=bool), 1)   # j > i
    diag = np.diag(arr)

    def mean_or_none(used: np.ndarray, total: float, denom: float) -> float | None:
        return None if used.any() else float(total / denom)

    ap = mean_or_none(nan & lower, arr[lower].sum(), t * (t + 1) / 2)
    if t == 1:
        return {"ap": ap, "bwt": None, "fwt": None}
    # R_ij - R_jj for j < i: the diagonal cell of column j is subtracted.
    drop = arr - diag[None, :]
    bwt_uses = (nan & strict_lower) | (strict_lower & np.isnan(diag)[None, :])
    bwt = mean_or_none(bwt_uses, drop[strict_lower].sum(), t * (t - 1) / 2)
    fwt = mean_or_none(nan & strict_upper, arr[strict_upper].sum(), t * (t - 1) / 2)
    return {"ap": ap, "bwt": bwt, "fwt": fwt}
