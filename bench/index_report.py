"""What ``python -m bench.bench_index`` reports: the 1e7 row on paper, ``results.json`` and ``README.md``."""

from __future__ import annotations

import math
from pathlib import Path

from airloop_core.index import GRAPH_KINDS, DescriptorIndex
from bench.index_workload import DURING_HZ, EXCLUDE_S, HZ, UPDATE_REPS, UPDATE_SLICE, K
from bench.results import write_json, write_text


def on_paper(rows: list[dict], target_n: int) -> list[dict]:
    """1e7 (or target_n) extrapolated from the largest measured n per (data, label)."""
    out = []
    best = {}
    for r in rows:
        key = (r["data"], r["label"])
        if key not in best or r["n"] > best[key]["n"]:
            best[key] = r
    for (data, label), r in sorted(best.items()):
        scale = target_n / r["n"]
        if label == "exact":
            build = r["build_s"] * scale
        elif label in GRAPH_KINDS:
            build = r["build_s"] * scale * math.log(target_n) / math.log(r["n"])
        else:
            nl_then = r["nlist"]
            nl_now = DescriptorIndex(r["dim"], exact=False, approx=label)._nlist_for(target_n)
            build = r["train_s"] * (nl_now / nl_then) ** 2 + r["faiss_add_s"] * scale * (nl_now / nl_then)
        out.append({"data": data, "label": label, "n": target_n, "from_n": r["n"],
                    "bytes_per_kf": r["bytes_per_kf"], "ram_gb": r["bytes_per_kf"] * target_n / 1e9,
                    "build_s_extrapolated": build})
    return out


def write_results(out: Path, rows: list[dict], paper: list[dict], meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: (r["data"], r["n"]))  # stable: modes keep their order
    write_json(out / "results.json", {"meta": meta, "rows": rows, "on_paper": paper})
    lines = [
        "# DescriptorIndex at scale (`python -m bench.bench_index`)",
        "",
        f"Command: `{meta['command']}`  ",
        f"Machine: {meta['machine']}; faiss {meta['faiss']}, numpy {meta['numpy']}; "
        f"OMP_NUM_THREADS={meta['omp']} (faiss threads {meta['faiss_threads']}), the node's setting; "
        f"git {meta['git']}. Graph kinds: hnsw_m {meta['graph']['hnsw_m']}, ef_construction "
        f"{meta['graph']['ef_construction']}; re-rank shortlist {meta['graph']['rerank']}. "
        f"Load average at the start: {meta['load']}.",
        "",
        f"Query: one descriptor, top-{K}, `exclude_recent_s={EXCLUDE_S:g}` at {HZ:g} Hz stamps (what the node asks); "
        f"{meta['queries']} queries per row, after 5 warm-up queries. recall@10 = overlap with the exact top-10 "
        "under the same exclusion. score err = largest |returned similarity - float64 cosine|. "
        "B/kf = the index's arrays (float32 vectors, ids, stamps, slots) + the serialised faiss index, per "
        "keyframe; RSS B/kf = process RSS growth during the build per keyframe (allocator effects included). "
        "build = one `add` of all n entries (for IVF: train + add = the switch-over / rebuild cost); "
        "add1 = a single-entry `add` afterwards (p50 / p99); "
        f"upd{UPDATE_SLICE} = `update_descriptors` of {UPDATE_SLICE} random entries (a re-embedded slice; "
        "in place for IVF, the delta set for graphs), p50 / p99 of "
        f"{UPDATE_REPS}.",
        "",
        f"| data | n | mode | setting | build s (train) | add1 p50/p99 ms | upd{UPDATE_SLICE} p50/p99 ms | p50 ms | "
        "p99 ms | recall@10 | score err | B/kf | RSS B/kf |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        train = "" if r["train_s"] is None else f" ({r['train_s']:.1f})"
        upd = (f"{r['update_slice_p50_ms']:.2f} / {r['update_slice_p99_ms']:.2f}" if "update_slice_p50_ms" in r
               else "")
        lines.append(
            f"| {r['data']} | {r['n']:.0e} | {r['label']} | {r['setting']} | {r['build_s']:.1f}{train} | "
            f"{r['add_one_p50_ms']:.2f} / {r['add_one_p99_ms']:.2f} | {upd} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | "
            f"{r['recall_at_10']:.3f} | {r['max_score_error']:.1e} | {r['bytes_per_kf']:.0f} | "
            f"{r['rss_growth_bytes_per_kf']:.0f} |")
    bg_rows = {(r["data"], r["n"], r["label"]): r for r in rows if r.get("background")}
    if bg_rows:
        lines += [
            "",
            "## Background build",
            "",
            "One `add` of all n entries with the builder thread on (the node's setting): the `add` returns at "
            f"once; queries issued at up to {DURING_HZ:g} Hz meanwhile are answered by the exact scan until the structure is "
            "swapped in.",
            "",
            "| data | n | mode | add returned s | approximate path live s | queries during | during p50 ms | "
            "during p99 ms |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for (data, n, label), r in bg_rows.items():
            lines.append(f"| {data} | {n:.0e} | {label} | {r['add_return_s']:.3f} | {r['live_s']:.1f} | "
                         f"{r['queries_during']} | {r['during_p50_ms']:.1f} | {r['during_p99_ms']:.1f} |")
    lines += [
        "",
        f"## {paper[0]['n']:.0e} keyframes ON PAPER (extrapolated, not measured)" if paper else "",
        "",
        "RAM = measured B/kf at the largest measured n times the target n. Build time extrapolated from the "
        "measured rates at that n: IVF train x (nlist ratio)^2 + add x (n ratio) x (nlist ratio); HNSW "
        "x n log n; exact x n.",
        "",
        "| data | mode | from n | B/kf | RAM GB (extrapolated) | build s (extrapolated) |",
        "|---|---|---|---|---|---|",
    ]
    for p in paper:
        lines.append(f"| {p['data']} | {p['label']} | {p['from_n']:.0e} | {p['bytes_per_kf']:.0f} | "
                     f"{p['ram_gb']:.1f} | {p['build_s_extrapolated']:.0f} |")
    if meta.get("notes"):
        lines += ["", "## Notes", "", *meta["notes"]]
    write_text(out / "README.md", "\n".join(lines) + "\n")
