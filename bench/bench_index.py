"""Benchmark DescriptorIndex at scale: exact vs the approximate kinds.

For each data set and size n (dim 256 by default) this builds the index the
way the node would hold it and measures, for every mode side by side in one
run:

* build: seconds to add all n entries in one call (for an approximate kind
  this is the switch-over / rebuild: k-means training + adding), split into
  train and add; and the p50 / p99 of a single-entry ``add`` afterwards (the
  node's per-keyframe cost);
* query: p50 / p99 of a single query, top-10, with the temporal exclusion the
  node uses (``exclude_recent_s`` = 10 s at 10 Hz stamps, ``now_stamp`` = the
  newest stamp);
* recall@10 against the exact top-10 under the same exclusion, and the
  largest difference between a returned similarity and the exact float64
  cosine (the re-rank makes it float32 rounding);
* graph kinds, delta set (``--delta``): the same queries with that fraction
  of entries re-embedded since the build (scored exactly beside the graph
  until the next rebuild; here re-embedded to the same vectors so the exact
  top-10 is unchanged), rebuilds held off: what re-embedding costs a query;
* memory per keyframe: the index's own arrays plus the serialised faiss index
  (``faiss.serialize_index``), and the process RSS growth as a cross-check.

Data sets (both are reported; neither alone is the truth):

* ``gaussian``: i.i.d. Gaussian directions, queries likewise. The worst case
  for any approximate search: no structure to exploit, and the "nearest"
  neighbours are barely nearer than the rest.
* ``places``: n/10 places, centres i.i.d. on the unit sphere; the robot
  visits each place twice, 5 consecutive keyframes per visit, each keyframe a
  noisy view of its place (noise 0.75 of the centre's norm: cosine about 0.8
  to the centre, about 0.64 between two views). Queries are fresh views of
  random places (revisits). Loop-closure descriptors behave like this: a
  revisit is much closer to its place than to the rest of the map.

Background build (``--background``, graph kinds and IVF alike): the one
``add`` of all n entries returns at once and the structure is built by the
index's builder thread, as in the node. Reported: how long the ``add``
returned in (``add_return_s``), how long until the approximate path was live
(``live_s``), and the latency of queries issued at up to 2 Hz (one per keyframe) while it
was being built (they are answered exactly; ``during_p50_ms`` / ``during_p99_ms``).

The 1e7 row is ON PAPER: memory per keyframe measured at the largest n times
1e7, and the build time extrapolated from the measured train and add rates
(train cost grows with nlist^2, add cost with n * nlist; nlist at 1e7 as
DescriptorIndex would choose it). The graph kinds (``hnsw``, ``hnsw_sq``) are
built up to ``--hnsw-max`` entries only; their larger-n build time is
extrapolated from the measured insertion rate (n log n).

The data sets and the query setting are :mod:`bench.index_workload`'s, the 1e7 row and the files
(``results.json``, ``README.md``) :mod:`bench.index_report`'s.

Run single-threaded, as the node runs (the command of docs/results/index/):
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python -m bench.bench_index --sizes 1e5,1e6 \
        --data places --kinds ivf_fastscan,hnsw_sq --hnsw-max 1e5 --nprobe default,128,512 --ef 128,512 \
        --delta 0.01,0.05 --background --queries 300 --out docs/results/index
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import faiss
import numpy as np

from airloop_core.index import APPEND_ONLY_KINDS, GRAPH_KINDS, DescriptorIndex
from bench.index_report import on_paper, write_results
from bench.index_workload import DURING_HZ, EXCLUDE_S, HZ, UPDATE_REPS, UPDATE_SLICE, K, make_data
from bench.process_memory import rss_mib


def _query_args(stamps: np.ndarray) -> dict:
    return {"k": K, "exclude_recent_s": EXCLUDE_S, "now_stamp": float(stamps[-1])}


def _time_queries(index: DescriptorIndex, queries: np.ndarray, qargs: dict) -> tuple[np.ndarray, list]:
    for q in queries[:5]:  # warm caches / lazily built faiss tables
        index.query(q, **qargs)
    times, results = [], []
    for q in queries:
        t0 = time.perf_counter()
        r = index.query(q, **qargs)
        times.append(time.perf_counter() - t0)
        results.append(r)
    return 1e3 * np.asarray(times), results


def _pct(ms: np.ndarray) -> dict:
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def _recall(results: list, truth: list) -> float:
    per = [len({m.id for m in r} & {m.id for m in t}) / max(1, len(t)) for r, t in zip(results, truth)]
    return float(np.mean(per))


def _score_error(results: list, x: np.ndarray, queries: np.ndarray) -> float:
    worst = 0.0
    for r, q in zip(results, queries):
        for m in r:
            exact = float(x[m.id].astype(np.float64) @ q.astype(np.float64))
            worst = max(worst, abs(m.similarity - exact))
    return worst


def _index_bytes(index: DescriptorIndex) -> dict:
    n = len(index)
    own = n * (index.dim * 4 + 8 + 8 + 8)  # float vectors, ids, stamps, faiss slots
    faiss_bytes = 0 if index._approx is None else int(faiss.serialize_index(index._approx).nbytes)
    return {"own_bytes_per_kf": own / n, "faiss_bytes_per_kf": faiss_bytes / n,
            "bytes_per_kf": (own + faiss_bytes) / n}


def _build_in_background(index: DescriptorIndex, x, stamps, queries, qargs) -> dict:
    """One add of everything with the builder thread on; queries at DURING_HZ until the swap."""
    n = len(x)
    t0 = time.perf_counter()
    index.add(np.arange(n, dtype=np.uint64), x, stamps)
    returned = time.perf_counter() - t0
    during = []
    j = 0
    while index.building:
        t1 = time.perf_counter()
        index.query(queries[j % len(queries)], **qargs)
        during.append(1e3 * (time.perf_counter() - t1))
        j += 1
        time.sleep(max(0.0, 1.0 / DURING_HZ - (time.perf_counter() - t1)))
    index.wait_built()
    live = time.perf_counter() - t0
    ms = np.asarray(during) if during else np.full(1, np.nan)
    return {"add_return_s": returned, "live_s": live, "queries_during": len(during),
            "during_p50_ms": float(np.percentile(ms, 50)), "during_p99_ms": float(np.percentile(ms, 99))}


def bench_mode(label: str, make_index, x, queries, stamps, truth, sweep: list[tuple[str, int]],
               background: bool = False, deltas: tuple[float, ...] = ()) -> list[dict]:
    n = len(x)
    gc.collect()
    rss0, _ = rss_mib()
    index = make_index()
    qargs = _query_args(stamps)
    bg = {}
    t0 = time.perf_counter()
    if background and label != "exact":
        bg = _build_in_background(index, x, stamps, queries, qargs)
        build_s = bg["live_s"]
    else:
        index.add(np.arange(n, dtype=np.uint64), x, stamps)
        build_s = time.perf_counter() - t0
    rss1, peak = rss_mib()
    assert index.mode == label, (index.mode, label, index.build_error)
    base = {"label": label, "n": n, "dim": x.shape[1], "build_s": build_s, "background": bool(bg), **bg,
            "train_s": None if index.last_build is None else index.last_build["train_s"],
            "faiss_add_s": None if index.last_build is None else index.last_build["add_s"],
            "nlist": None if index.last_build is None else index.last_build["nlist"],
            "rss_growth_bytes_per_kf": (rss1 - rss0) * 2**20 / n, "rss_peak_mb": peak, **_index_bytes(index)}
    rows = []
    settings = list(sweep or [("", 0)])
    if label in APPEND_ONLY_KINDS and deltas:
        # then the delta set's cost: that fraction of entries re-embedded (to the same vectors, so the
        # exact top-10 is unchanged), at the index's default search setting, rebuilds held off
        settings += [("delta", f) for f in deltas]
    default_ef, default_nprobe = index.ef_search, index.nprobe
    order = np.random.default_rng(7).permutation(n)
    for name, value in settings:
        if name == "delta":
            index.ef_search, index.nprobe = default_ef, default_nprobe
            index.rebuild_fraction = 1.0
            have = index.delta_size
            more = order[have: int(value * n)]
            index.update_descriptors(more.astype(np.uint64), x[more])
            assert index.delta_size == int(value * n) and not index.building
        elif name:
            setattr(index, name, value)
        setting = f"{name}={value}" if name else ""
        if name == "nprobe" and value is None:
            setting = f"nprobe=default ({index.nprobe_for(base['nlist'])})"
        ms, res = _time_queries(index, queries, qargs)
        row = dict(base, setting=setting, **_pct(ms))
        row["recall_at_10"] = 1.0 if truth is None else _recall(res, truth)
        row["max_score_error"] = _score_error(res, x, queries)
        rows.append(row)
        if truth is None:
            truth = res
        print(f"  {label:<9} {row['setting']:<13} build {build_s:8.2f} s{' (bg)' if bg else ''}  "
              f"p50 {row['p50_ms']:7.3f}  "
              f"p99 {row['p99_ms']:7.3f} ms  recall@10 {row['recall_at_10']:.3f}  "
              f"{row['bytes_per_kf']:7.0f} B/kf  score err {row['max_score_error']:.1e}", flush=True)
    # the node's per-keyframe add after the build: single entries, stamped on
    add_ms = []
    last = float(stamps[-1])
    for j in range(200):
        v = x[j % n] + np.float32(1e-3)
        t0 = time.perf_counter()
        index.add([n + j], v, [last + (j + 1) / HZ])
        add_ms.append(1e3 * (time.perf_counter() - t0))
    add = np.asarray(add_ms)
    # a re-embedded slice (the re-embedder's unit of work) written back, to the same vectors
    upd_ms = []
    pick = np.random.default_rng(11)
    for _ in range(UPDATE_REPS):
        ids = pick.choice(n, UPDATE_SLICE, replace=False)
        t0 = time.perf_counter()
        index.update_descriptors(ids.astype(np.uint64), x[ids])
        upd_ms.append(1e3 * (time.perf_counter() - t0))
    upd = np.asarray(upd_ms)
    for row in rows:
        row["add_one_p50_ms"] = float(np.percentile(add, 50))
        row["add_one_p99_ms"] = float(np.percentile(add, 99))
        row["update_slice_p50_ms"] = float(np.percentile(upd, 50))
        row["update_slice_p99_ms"] = float(np.percentile(upd, 99))
    index.close()
    del index
    gc.collect()
    return rows, truth


def run(data: str, n: int, dim: int, kinds: list[str], n_queries: int, hnsw_max: int, seed: int,
        nprobes: list[int], efs: list[int], graph: dict, background: bool, deltas: list[float],
        flush=lambda rows: None) -> list[dict]:
    """Every mode at one (data, n); ``flush(rows so far at this size)`` after each mode."""
    print(f"# data={data} n={n} dim={dim}", flush=True)
    x, queries = make_data(data, n, dim, n_queries, seed)
    stamps = np.arange(n, dtype=np.float64) / HZ
    rows, truth = bench_mode("exact", lambda: DescriptorIndex(dim, exact=True), x, queries, stamps, None, [])
    for r in rows:
        r["data"] = data
    flush(rows)
    for kind in kinds:
        if kind in GRAPH_KINDS and n > hnsw_max:
            continue
        sweep = [("ef_search", v) for v in efs] if kind in GRAPH_KINDS else [("nprobe", v) for v in nprobes]
        extra = graph if kind in GRAPH_KINDS else {}
        r, _ = bench_mode(kind, lambda: DescriptorIndex(dim, exact=False, approx=kind, background=background,
                                                        **extra),
                          x, queries, stamps, truth, sweep, background, deltas)
        for row in r:
            row.update(extra, data=data)
        rows += r
        flush(rows)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_index",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1e5,1e6", help="comma list of n")
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--data", default="places,gaussian", help="comma list of: places, gaussian")
    ap.add_argument("--kinds", default="ivf_fastscan,hnsw_sq", help="approximate kinds to compare with exact "
                    "(hnsw_sq, hnsw, ivf_pq, ivf_flat)")
    ap.add_argument("--queries", type=int, default=300, help="single queries per row (p99 needs >= 100)")
    ap.add_argument("--hnsw-max", type=float, default=1e6, help="build the graph kinds only up to this n")
    ap.add_argument("--nprobe", default="default,64,128",
                    help="IVF nprobe values; 'default' = the index's own choice for the kind")
    ap.add_argument("--ef", default="128,256", help="HNSW efSearch values (128 = the default)")
    ap.add_argument("--hnsw-m", type=int, default=None, help="graph links per node (default: the index's)")
    ap.add_argument("--ef-construction", type=int, default=None, help="graph build beam (default: the index's)")
    ap.add_argument("--delta", default="0.01,0.05",
                    help="graph kinds: fractions of entries in the delta set (re-embedded since the build) to time")
    ap.add_argument("--background", action="store_true",
                    help="build with the index's background thread and time queries during the build")
    ap.add_argument("--paper-n", type=float, default=1e7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="write README.md + results.json here")
    args = ap.parse_args(argv)
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    kinds = [k for k in args.kinds.split(",") if k]
    nprobes = [None if v == "default" else int(v) for v in args.nprobe.split(",")]
    efs = [int(v) for v in args.ef.split(",")]
    try:
        git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    except OSError:
        git = "?"
    meta = {"command": "OMP_NUM_THREADS=" + str(os.environ.get("OMP_NUM_THREADS")) + " " + " ".join(
                [".venv/bin/python", "-m", "bench.bench_index", *(argv if argv is not None else sys.argv[1:])]),
            "machine": f"{platform.machine()} {os.cpu_count()} cores", "faiss": faiss.__version__,
            "numpy": np.__version__, "omp": os.environ.get("OMP_NUM_THREADS"),
            "faiss_threads": faiss.omp_get_max_threads(), "git": git, "queries": args.queries,
            "load": " ".join(f"{v:.2f}" for v in os.getloadavg())}
    print(f"# {meta}", flush=True)
    graph = {k: v for k, v in (("hnsw_m", args.hnsw_m), ("ef_construction", args.ef_construction)) if v}
    defaults = DescriptorIndex(args.dim, exact=False)
    meta["graph"] = {"hnsw_m": graph.get("hnsw_m", defaults.hnsw_m),
                     "ef_construction": graph.get("ef_construction", defaults.ef_construction),
                     "rerank": defaults.rerank}
    rows = []
    for data in args.data.split(","):
        for n in sizes:
            def flush(now, done=list(rows)):  # an increment per finished mode
                if args.out:
                    write_results(args.out, done + now, on_paper(done + now, int(args.paper_n)), meta)

            rows += run(data, n, args.dim, kinds, args.queries, int(args.hnsw_max), args.seed, nprobes, efs, graph,
                        args.background, [float(v) for v in args.delta.split(",") if v], flush)
    paper = on_paper(rows, int(args.paper_n))
    for p in paper:
        print(f"  on paper {p['n']:.0e} {p['data']:<8} {p['label']:<9} {p['ram_gb']:6.1f} GB (from {p['from_n']:.0e}), "
              f"build {p['build_s_extrapolated']:.0f} s (extrapolated)")
    _, peak = rss_mib()
    meta["rss_peak_mb"] = peak
    print(f"# peak RSS {peak:.0f} MiB")
    if args.out:
        write_results(args.out, rows, paper, meta)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
