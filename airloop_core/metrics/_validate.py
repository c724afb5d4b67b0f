"""Input checks shared by the retrieval metrics (one place, one set of messages).

Every metric takes a similarity matrix ``sim`` (Q x D: query rows, database
columns), a boolean ground truth ``gt`` of the same shape (True = the pair is a
true loop closure) and an optional ``exclude`` (which pairs to ignore). Excluded
pairs take no part at all: they are neither positives nor negatives and they
are not ranked.
"""

from __future__ import annotations

import numpy as np


def as_similarity(sim) -> np.ndarray:
    """Return ``sim`` as a finite float64 (Q, D) array or raise naming the problem."""
    arr = np.asarray(sim)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"sim must be a real numeric matrix, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(f"sim must be 2-D (Q x D), got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"sim is empty (shape {arr.shape})")
    arr = arr.astype(np.float64, copy=False)
    bad = ~np.isfinite(arr)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(
            f"sim contains {int(bad.sum())} non-finite value(s) (NaN/inf), first at ({i}, {j}): {arr[i, j]}"
        )
    return arr


def as_ground_truth(gt, shape: tuple[int, int]) -> np.ndarray:
    """Return ``gt`` as a bool array of ``shape``; integer/float 0/1 is accepted."""
    arr = np.asarray(gt)
    if arr.shape != tuple(shape):
        raise ValueError(f"gt shape {arr.shape} does not match sim shape {tuple(shape)}")
    if arr.dtype == bool:
        return arr
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"gt must be boolean (or 0/1), got dtype {arr.dtype}")
    # Relations use -1 for UNKNOWN; silently mapping that to True or False would
    # corrupt the metric, so only exact 0/1 is converted.
    values = np.unique(arr)
    if not np.isin(values, (0, 1)).all():
        raise ValueError(f"gt must contain only 0/1 (or be boolean), found values {values[:10].tolist()}")
    return arr.astype(bool)


def as_keep_mask(exclude, shape: tuple[int, int]) -> np.ndarray:
    """Turn ``exclude`` into the mask of pairs that ARE used (True = keep).

    ``exclude`` is None (keep all), ``'diagonal'`` (all-vs-all: drop (i, i),
    needs a square matrix) or a boolean (Q, D) array, True = drop that pair
    (build one with :func:`airloop_core.metrics.exclusion.exclusion_mask`).
    """
    q, d = shape
    if exclude is None:
        return np.ones(shape, dtype=bool)
    if isinstance(exclude, str):
        if exclude != "diagonal":
            raise ValueError(f"exclude must be None, 'diagonal' or a boolean mask, got {exclude!r}")
        if q != d:
            raise ValueError(f"exclude='diagonal' needs a square (all-vs-all) sim, got shape {shape}")
        return ~np.eye(q, dtype=bool)
    arr = np.asarray(exclude)
    if arr.dtype != bool:
        raise TypeError(f"exclude mask must be boolean (True = ignore the pair), got dtype {arr.dtype}")
    if arr.shape != tuple(shape):
        raise ValueError(f"exclude mask shape {arr.shape} does not match sim shape {tuple(shape)}")
    return ~arr


def check_inputs(sim, gt, exclude=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate the triple and return ``(sim float64, gt bool, keep bool)``."""
    s = as_similarity(sim)
    g = as_ground_truth(gt, s.shape)
    keep = as_keep_mask(exclude, s.shape)
    return s, g, keep


def check_empty_rows(empty_rows: str) -> str:
    if empty_rows not in ("zero", "skip"):
        raise ValueError(f"empty_rows must be 'zero' or 'skip', got {empty_rows!r}")
    return empty_rows


def average_rows(values: np.ndarray, has_positive: np.ndarray, empty_rows: str, what: str) -> float:
    """Mean over rows; rows without a positive count as 0 ('zero') or are left out ('skip')."""
    if empty_rows == "zero":
        return float(np.where(has_positive, values, 0.0).mean())
    if not has_positive.any():
        raise ValueError(f"{what}: no query row has a positive (after exclusion), empty_rows='skip' has nothing to average")
    return float(values[has_positive].mean())
