"""Benchmark DescriptorIndex (faiss IndexFlatIP) against numpy brute force.

For each (n, dim): time to add n random descriptors, then single-query latency
(one query vector, top-k, what the live loop-closure node does per frame),
plain and with temporal exclusion, for the index and for numpy
(``X @ q`` + ``argpartition``). Also checks that both return the same ids.

Default sizes: 1e4 and 1e5 at dim 1024 (the paper's descriptor size) and 1e6
at dim 256 (1e6 x 1024 float32 is 4 GB per copy; index + numpy copy + batch
would need ~12 GB). ``--approx`` adds the HNSW mode for n <= 1e5.

Run single-threaded for a like-for-like comparison:
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_index.py
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from airloop_core.index import DescriptorIndex  # noqa: E402


def _parse_sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(","):
        n, dim = item.split(":")
        out.append((int(float(n)), int(dim)))
    return out


def _median_ms(fn, queries) -> tuple[float, list]:
    times, results = [], []
    for q in queries:
        t0 = time.perf_counter()
        results.append(fn(q))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), results


def _numpy_topk(x: np.ndarray, q: np.ndarray, k: int, limit: int | None = None) -> np.ndarray:
    """Top-k rows of x by inner product; rows >= limit are excluded."""
    s = x[:limit] @ q if limit is not None else x @ q
    top = np.argpartition(-s, k - 1)[:k]
    return top[np.argsort(-s[top])]


def _make_data(rng, n: int, dim: int, n_queries: int, data: str) -> tuple[np.ndarray, np.ndarray]:
    """Database and queries. 'gaussian': i.i.d. directions (worst case for
    approximate search: no structure). 'walk': a random walk, like a video
    stream's descriptors (neighbours in time are similar); queries are noisy
    copies of stored frames (revisits)."""
    if data == "gaussian":
        x = rng.standard_normal((n, dim), dtype=np.float32)
        queries = rng.standard_normal((n_queries, dim), dtype=np.float32)
    else:
        x = rng.standard_normal((n, dim), dtype=np.float32)
        np.cumsum(x, axis=0, out=x)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        picks = rng.integers(0, n, n_queries)
        queries = x[picks] + 0.02 * rng.standard_normal((n_queries, dim), dtype=np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    return x, queries


def bench_one(n: int, dim: int, k: int, n_queries: int, approx: bool, seed: int, data: str) -> list[dict]:
    rng = np.random.default_rng(seed)
    x, queries = _make_data(rng, n, dim, n_queries, data)
    ids = np.arange(n, dtype=np.uint64)
    stamps = np.arange(n, dtype=np.float64) * 0.1  # 10 Hz stream
    excl_n = 100  # roughly 10 s of frames at 10 Hz
    rows = []

    # numpy brute force: "add" = normalise and keep the matrix
    t0 = time.perf_counter()
    xn = x / np.linalg.norm(x, axis=1, keepdims=True)
    np_add = time.perf_counter() - t0
    np_q, np_res = _median_ms(lambda q: _numpy_topk(xn, q, k), queries)
    np_qx, np_resx = _median_ms(lambda q: _numpy_topk(xn, q, k, n - excl_n), queries)
    rows.append(dict(n=n, dim=dim, data=data, method="numpy brute force", add_s=np_add, query_ms=np_q,
                     query_excl_ms=np_qx, agree_top_k=1.0))

    modes = [("faiss IndexFlatIP (exact)", True)]
    if approx and n <= 100_000:
        modes.append(("faiss HNSW32 (approx)", False))
    for name, exact in modes:
        index = DescriptorIndex(dim, exact=exact)
        t0 = time.perf_counter()
        index.add(ids, x, stamps)
        add_s = time.perf_counter() - t0
        q_ms, res = _median_ms(lambda q: index.query(q, k=k), queries)
        qx_ms, resx = _median_ms(lambda q: index.query(q, k=k, exclude_recent_n=excl_n), queries)
        qs_ms, _ = _median_ms(lambda q: index.query(q, k=k, exclude_recent_s=10.0), queries)
        agree = np.mean([len(set(m.id for m in r) & set(e.tolist())) / k for r, e in zip(res, np_res)])
        agree_x = np.mean([len(set(m.id for m in r) & set(e.tolist())) / k for r, e in zip(resx, np_resx)])
        rows.append(dict(n=n, dim=dim, data=data, method=name, add_s=add_s, query_ms=q_ms, query_excl_ms=qx_ms,
                         query_excl_time_ms=qs_ms, agree_top_k=float(min(agree, agree_x))))
        index = None
    x = xn = None
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1e4:1024,1e5:1024,1e6:256", help="comma list of n:dim")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--queries", type=int, default=30, help="queries per measurement (median reported)")
    ap.add_argument("--approx", action="store_true", help="also time the HNSW mode (n <= 1e5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", choices=("gaussian", "walk"), default="gaussian",
                    help="gaussian: i.i.d. random (worst case for HNSW); walk: video-like random walk")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = ap.parse_args(argv)

    print(f"# {platform.processor() or platform.machine()}, faiss {faiss.__version__}, numpy {np.__version__}, "
          f"faiss threads {faiss.omp_get_max_threads()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print(f"# data={args.data}, k={args.k}, median of {args.queries} single queries; excl = exclude_recent_n=100 / exclude_recent_s=10")
    header = f"{'n':>9} {'dim':>5}  {'method':<27} {'add s':>8} {'query ms':>9} {'excl_n ms':>9} {'excl_s ms':>9} {'top-k agree':>11}"
    print(header)
    rows = []
    for n, dim in _parse_sizes(args.sizes):
        for r in bench_one(n, dim, args.k, args.queries, args.approx, args.seed, args.data):
            rows.append(r)
            qs = r.get("query_excl_time_ms")
            print(f"{r['n']:>9} {r['dim']:>5}  {r['method']:<27} {r['add_s']:>8.3f} {r['query_ms']:>9.3f} "
                  f"{r['query_excl_ms']:>9.3f} {'-' if qs is None else f'{qs:.3f}':>9} {r['agree_top_k']:>11.3f}",
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
