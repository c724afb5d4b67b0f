"""Checks of what callers hand the index: ids, descriptors, positive integer settings.

Input descriptors are normalised by default (``normalize=True``; the
reference network's descriptors are not unit length and every comparison is
a cosine). With ``normalize=False`` vectors whose norm differs from 1 by more
than ``1e-3`` are refused. Zero, NaN or inf vectors are always refused.
"""

from __future__ import annotations

import numbers

import numpy as np

_NORM_TOL = 1e-3


def positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def prepare(descriptors, n_expected: int | None, name: str, dim: int, normalize: bool) -> np.ndarray:
    """``descriptors`` as a checked (n, dim) float32 copy, normalised when ``normalize``."""
    arr = np.asarray(descriptors)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be real numbers, got dtype {arr.dtype}")
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape (n, {dim}) or ({dim},), got {np.shape(descriptors)}")
    if n_expected is not None and arr.shape[0] != n_expected:
        raise ValueError(f"{name} has {arr.shape[0]} rows, expected {n_expected}")
    vec = np.array(arr, dtype=np.float32, order="C", copy=True)
    finite = np.isfinite(vec).all(axis=1)
    if not finite.all():
        raise ValueError(f"{name} row {int(np.flatnonzero(~finite)[0])} contains NaN or inf")
    # float64 accumulation without a float64 copy of the whole batch
    norms = np.sqrt(np.einsum("ij,ij->i", vec, vec, dtype=np.float64))
    if (norms == 0).any():
        raise ValueError(f"{name} row {int(np.flatnonzero(norms == 0)[0])} is a zero vector (no direction)")
    if normalize:
        vec /= norms[:, None].astype(np.float32)
    else:
        off = np.abs(norms - 1.0) > _NORM_TOL
        if off.any():
            r = int(np.flatnonzero(off)[0])
            raise ValueError(
                f"{name} row {r} has L2 norm {norms[r]:.6g}, not 1 (normalize=False refuses unnormalised input)"
            )
    return vec


def as_ids(ids) -> np.ndarray:
    """``ids`` as a 1-D uint64 array (non-negative integers only)."""
    arr = np.atleast_1d(np.asarray(ids))
    if arr.ndim != 1:
        raise ValueError(f"ids must be 1-D, got shape {np.shape(ids)}")
    if arr.size == 0:
        return arr.astype(np.uint64)
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"ids must be integers (uint64), got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.signedinteger) and (arr < 0).any():
        raise ValueError(f"ids must be non-negative (uint64), got {int(arr[arr < 0][0])}")
    return arr.astype(np.uint64)
