"""AP / ACC / BWT / FWT of R matrices with N/A cells, and mean +- std over seeds.

Complete R (no N/A): AP, BWT, FWT from ``airloop_core.metrics.lifelong_summary``
(paper eq. 14), ACC from Lopez-Paz et al. 2017 (1-based, row T is the final evaluation):

    AP  = mean_{j <= i} R_ij,   BWT = mean_{j < i} (R_ij - R_jj),   FWT = mean_{j > i} R_ij
    ACC = mean_{j = 1..T} R_Tj  (after the last environment, every environment seen)

N/A cells (an environment whose test split has no positive pair, ``None`` in
the JSON) are *excluded from the means*: each metric is the mean of its terms
that use no N/A cell (a BWT term needs R_ij and R_jj), and a note names the
excluded cells. A metric with no term left is None.

T = 1: BWT and FWT have no terms -> None ("N/A", with a note).

``joint`` has only the final row (one evaluation after the mixed pass over all
T environments). To put it on the sequential methods' footing, its AP is eq. 14
with that one evaluation standing for every row (R_ij := R_Tj for all i):

    AP_joint = sum_{i=1..T} sum_{j=1..i} R_Tj / (T (T + 1) / 2)
             = sum_{j=1..T} (T - j + 1) R_Tj / (T (T + 1) / 2)

(environment j is counted in the T - j + 1 rows i >= j, so early environments
weigh more, as they do in a sequential method's AP; an N/A environment drops
out with all its terms, as an N/A cell does above). Its ACC is the plain mean
of the row. BWT/FWT are undefined (paper Table I prints "-").

Seeds: mean and sample standard deviation (ddof = 1) of the per-seed values;
std is None with a single seed.
"""

from __future__ import annotations

import math

import numpy as np

from airloop_core.metrics import lifelong_summary

METRICS = ("ap", "acc", "bwt", "fwt")
JOINT_METRICS = ("ap", "acc")   # BWT/FWT undefined for joint training


def _as_array(R) -> np.ndarray:
    return np.array([[np.nan if v is None else float(v) for v in row] for row in R], dtype=np.float64)


def _mean(values: np.ndarray, ok: np.ndarray):
    return float(values[ok].mean()) if ok.any() else None


def _eq14_excluding_na(arr: np.ndarray) -> dict:
    """AP/BWT/FWT of a square matrix, N/A (NaN) terms left out of each mean."""
    t = arr.shape[0]
    nan = np.isnan(arr)
    if not nan.any():
        s = lifelong_summary(arr)
        return {"ap": s["ap"], "bwt": s["bwt"], "fwt": s["fwt"]}
    i, j = np.indices((t, t))
    diag = np.diag(arr)
    drop = arr - diag[None, :]
    return {"ap": _mean(arr, (j <= i) & ~nan),
            "bwt": _mean(drop, (j < i) & ~nan & ~np.isnan(diag)[None, :]) if t > 1 else None,
            "fwt": _mean(arr, (j > i) & ~nan) if t > 1 else None}


def summarize(R, joint: bool = False) -> dict:
    """``{'ap', 'acc', 'bwt', 'fwt', 'notes'}`` of one R (list of rows, None = N/A)."""
    notes: list[str] = []
    arr = _as_array(R)
    if joint:
        if arr.ndim != 2 or arr.shape[0] != 1 or arr.shape[1] == 0:
            raise ValueError(f"joint R must have one non-empty row (the final evaluation), got shape {arr.shape}")
        final = arr[0]
        if np.isnan(final).any():
            notes.append(f"N/A environments excluded from AP and ACC: {np.flatnonzero(np.isnan(final)).tolist()}")
        # the one evaluation as every row of a T x T matrix, then the same eq. 14 as everyone else
        ap = _eq14_excluding_na(np.tile(final, (final.size, 1)))["ap"]
        return {"ap": ap, "acc": _mean(final, ~np.isnan(final)), "bwt": None, "fwt": None, "notes": notes}
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] == 0:
        raise ValueError(f"R must be a non-empty square T x T matrix, got shape {arr.shape}")
    if arr.shape[0] == 1:
        notes.append("one environment: BWT and FWT are N/A (no other environment to transfer to)")
    nan = np.isnan(arr)
    if nan.any():
        notes.append("N/A cells (test split without positives, or a model that diverged to NaN descriptors) "
                     f"excluded from the means: {[tuple(int(x) for x in c) for c in np.argwhere(nan)]}")
    s = _eq14_excluding_na(arr)
    return {"ap": s["ap"], "acc": _mean(arr[-1], ~nan[-1]), "bwt": s["bwt"], "fwt": s["fwt"], "notes": notes}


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
