"""Which (query, database) pairs an evaluation ignores.

Self matches (all-vs-all: the diagonal) and temporal neighbours are trivially
similar and would inflate recall, so evaluations drop them. This module builds
the boolean mask the metrics take as ``exclude`` (True = ignore the pair).

Rules (combined with OR):

* ``diagonal``: (i, i); needs Q == D (the same set is query and database).
* ``window`` (frames): ``|qi - dj| <= window`` where ``qi``/``dj`` are the
  sequence indices of the query and database frames (default ``arange``).
  With default indices ``window=0`` equals ``diagonal``.
* ``window_s`` (seconds): ``|t_qi - t_dj| <= window_s`` on stamps.

Note: the reference evaluation drops only the diagonal (temporal neighbours
are NOT excluded); the windows are opt-in.
"""

from __future__ import annotations

import numpy as np


def _index_vector(values, n: int, name: str, *, integer: bool) -> np.ndarray:
    arr = np.asarray(values)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if integer and not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{name} must be integer frame indices, got dtype {arr.dtype}")
    if not integer:
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise TypeError(f"{name} must be numeric stamps, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} contains non-finite stamps")
    return arr


def exclusion_mask(
    n_query: int,
    n_db: int | None = None,
    *,
    diagonal: bool = False,
    window: int | None = None,
    query_index=None,
    db_index=None,
    window_s: float | None = None,
    query_stamps=None,
    db_stamps=None,
) -> np.ndarray:
    """Boolean (n_query, n_db) mask, True where the pair must be ignored.

    ``n_db=None`` means all-vs-all (``n_db = n_query``); then ``db_index``
    and ``db_stamps`` default to the query ones.
    """
    if int(n_query) != n_query or n_query < 1:
        raise ValueError(f"n_query must be a positive integer, got {n_query!r}")
    all_vs_all = n_db is None
    n_db = n_query if all_vs_all else n_db
    if int(n_db) != n_db or n_db < 1:
        raise ValueError(f"n_db must be a positive integer, got {n_db!r}")
    n_query, n_db = int(n_query), int(n_db)
    mask = np.zeros((n_query, n_db), dtype=bool)

    if diagonal:
        if n_query != n_db:
            raise ValueError(f"diagonal exclusion needs n_query == n_db, got {n_query} and {n_db}")
        np.fill_diagonal(mask, True)

    if window is not None:
        if int(window) != window or window < 0:
            raise ValueError(f"window must be a non-negative integer (frames), got {window!r}")
        qi = np.arange(n_query) if query_index is None else _index_vector(query_index, n_query, "query_index", integer=True)
        if db_index is None:
            dj = qi if all_vs_all else np.arange(n_db)
        else:
            dj = _index_vector(db_index, n_db, "db_index", integer=True)
        # int64 difference: uint inputs would wrap around on subtraction.
        diff = np.abs(qi.astype(np.int64)[:, None] - dj.astype(np.int64)[None, :])
        mask |= diff <= int(window)
    elif query_index is not None or db_index is not None:
        raise ValueError("query_index/db_index given without window")

    if window_s is not None:
        if not np.isfinite(window_s) or window_s < 0:
            raise ValueError(f"window_s must be a finite non-negative number of seconds, got {window_s!r}")
        if query_stamps is None:
            raise ValueError("window_s needs query_stamps")
        tq = _index_vector(query_stamps, n_query, "query_stamps", integer=False)
        if db_stamps is None:
            if not all_vs_all:
                raise ValueError("window_s needs db_stamps when n_db is given")
            td = tq
        else:
            td = _index_vector(db_stamps, n_db, "db_stamps", integer=False)
        mask |= np.abs(tq[:, None] - td[None, :]) <= float(window_s)
    elif query_stamps is not None or db_stamps is not None:
        raise ValueError("query_stamps/db_stamps given without window_s")

    return mask
