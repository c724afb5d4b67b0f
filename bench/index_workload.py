"""What ``python -m bench.bench_index`` measures on: the node's query setting and the two data sets."""

from __future__ import annotations

import math

import numpy as np

K = 10
EXCLUDE_S = 10.0
HZ = 10.0
DURING_HZ = 2.0
UPDATE_SLICE, UPDATE_REPS = 64, 30  # queries while a background build runs: one per keyframe, not per frame


def _unit_rows(x: np.ndarray) -> np.ndarray:
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def make_data(kind: str, n: int, dim: int, n_queries: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(database (n, dim), queries (q, dim)), float32 unit rows, built in chunks
    so that no float64 or second full-size temporary is made."""
    rng = np.random.default_rng(seed)
    x = np.empty((n, dim), dtype=np.float32)
    chunk = 65536
    if kind == "gaussian":
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            x[a:b] = rng.standard_normal((b - a, dim), dtype=np.float32)
            _unit_rows(x[a:b])
        q = _unit_rows(rng.standard_normal((n_queries, dim), dtype=np.float32))
        return x, q
    if kind != "places":
        raise ValueError(f"unknown data set {kind!r}")
    views, visits = 5, 2
    n_places = max(1, n // (views * visits))
    centres = _unit_rows(rng.standard_normal((n_places, dim), dtype=np.float32))
    order = np.concatenate([rng.permutation(n_places) for _ in range(visits)])
    place_of = np.repeat(order, views)
    place_of = np.concatenate([place_of, rng.integers(0, n_places, n - len(place_of))])[:n]
    sigma = np.float32(0.75 / math.sqrt(dim))
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        x[a:b] = centres[place_of[a:b]] + sigma * rng.standard_normal((b - a, dim), dtype=np.float32)
        _unit_rows(x[a:b])
    picks = rng.integers(0, n_places, n_queries)
    q = _unit_rows(centres[picks] + sigma * rng.standard_normal((n_queries, dim), dtype=np.float32))
    return x, q
