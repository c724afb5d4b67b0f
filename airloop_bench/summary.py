"""AP / BWT / FWT of R matrices with N/A cells, and mean +- std over seeds.

Complete R (no N/A): ``airloop_core.metrics.lifelong_summary`` (paper eq. 14):

    AP  = mean_{j <= i} R_ij,   BWT = mean_{j < i} (R_ij - R_jj),   FWT = mean_{j > i} R_ij

N/A cells (an environment whose test split has no positive pair, ``None`` in
the JSON) are *excluded from the means*: each metric is the mean of its terms
that use no N/A cell (a BWT term needs R_ij and R_jj), and a note names the
excluded cells. A metric with no term left is None.

T = 1: BWT and FWT have no terms -> None ("N/A", with a note).

``joint`` has only the final row (one evaluation after the mixed pass):
AP = mean_j R_Tj over its valid cells (every environment has been seen);
BWT/FWT are undefined (paper Table I prints "-").

Seeds: mean and sample standard deviation (ddof = 1) of the per-seed values;
std is None with a single seed.
"""

from __future__ import annotations

import math

import numpy as np

from airloop_core.metrics import lifelong_summary


def _as_array(R) -> np.ndarray:
    return np.array([[np.nan if v is None else float(v) for v in row] for row in R], dtype=np.float64)


def summarize(R, joint: bool = False) -> dict:
    """``{'ap', 'bwt', 'fwt', 'notes'}`` of one R (list of rows, None = N/A)."""
    notes: list[str] = []
    arr = _as_array(R)
    if joint:
        if arr.shape[0] != 1:
            raise ValueError(f"joint R must have one row (the final evaluation), got {arr.shape[0]}")
        valid = ~np.isnan(arr[0])
        if not valid.all():
            notes.append(f"N/A environments excluded from AP: {np.flatnonzero(~valid).tolist()}")
        ap = float(arr[0][valid].mean()) if valid.any() else None
        return {"ap": ap, "bwt": None, "fwt": None, "notes": notes}
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] == 0:
        raise ValueError(f"R must be a non-empty square T x T matrix, got shape {arr.shape}")
    t = arr.shape[0]
    if t == 1:
        notes.append("one environment: BWT and FWT are N/A (no other environment to transfer to)")
    nan = np.isnan(arr)
    if not nan.any():
        s = lifelong_summary(arr)
        return {"ap": s["ap"], "bwt": s["bwt"], "fwt": s["fwt"], "notes": notes}

    notes.append(f"N/A cells (test split without positives, or a model that diverged to NaN descriptors) excluded from the means: "
                 f"{[tuple(int(x) for x in c) for c in np.argwhere(nan)]}")
    i, j = np.indices((t, t))

    def mean(values: np.ndarray, ok: np.ndarray):
        return float(values[ok].mean()) if ok.any() else None

    ap = mean(arr, (j <= i) & ~nan)
    diag = np.diag(arr)
    drop = arr - diag[None, :]
    bwt = mean(drop, (j < i) & ~nan & ~np.isnan(diag)[None, :]) if t > 1 else None
    fwt = mean(arr, (j > i) & ~nan) if t > 1 else None
    return {"ap": ap, "bwt": bwt, "fwt": fwt, "notes": notes}


def mean_std(values) -> dict:
    """``{'mean', 'std', 'n'}`` over the non-None values (sample std, ddof=1)."""
    v = [float(x) for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not v:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if len(v) > 1 else None, "n": len(v)}


def mean_matrix(Rs) -> list[list]:
    """Element-wise mean over seeds of R matrices (None where every seed is N/A)."""
    arrs = np.stack([_as_array(R) for R in Rs])
    out = []
    for row in range(arrs.shape[1]):
        vals = []
        for col in range(arrs.shape[2]):
            cell = arrs[:, row, col]
            cell = cell[~np.isnan(cell)]
            vals.append(float(cell.mean()) if cell.size else None)
        out.append(vals)
    return out
