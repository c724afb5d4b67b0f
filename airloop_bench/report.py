"""Rebuild results.json and the Markdown tables of a run folder from its cell files.

Everything here is recomputed from ``cells/*.json`` (never carried over from a
previous summary), so an interrupted and resumed run reports exactly what its
cells hold. Tables follow the paper: Table I (methods x AP/BWT/FWT, mean +-
std over seeds), Table II (per-step timings), Table III (relational vs
non-relational), plus AP vs memory size.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from airloop_core.atomic import atomic_write_text

from .cells import CellStore
from .config import DISPLAY, METHOD_ORDER, RECALL_FORMS, RELATIONAL_METHODS
from .summary import mean_matrix, mean_std, summarize

FORM_NAMES = {
    "per_query": "per-query recall@100%precision (reference/paper form: each query ranked on its own)",
    "global": "global recall@100%precision (classic: one threshold over all pairs)",
    "cross_per_query": "cross-environment per-query recall@100%precision (queries of env j vs the "
                       "other environments' test frames; frame-aligned data only)",
    "cross_global": "cross-environment global recall@100%precision",
}
ALL_FORMS = tuple(FORM_NAMES)


def _forms(cells: list[dict]) -> list[str]:
    """Recall forms every one of ``cells`` holds, in ALL_FORMS order."""
    return [f for f in ALL_FORMS if all(f in c["R"] for c in cells)]
TIMING_COLUMNS = (("store", "memory store"), ("sample", "memory sample"),
                  ("forward", "forward + L_triplet"), ("penalty", "method terms"),
                  ("backward", "back-propagation"), ("importance", "importance hooks"),
                  ("update", "SGD update"), ("whole", "whole step"))


def _order(methods) -> list[str]:
    rank = {m: k for k, m in enumerate(METHOD_ORDER)}
    return sorted(set(methods), key=lambda m: (rank.get(m, len(rank)), m))


def fmt(stat: dict | None, dash: bool = False, digits: int = 3) -> str:
    """'0.615 ± 0.014' / '0.615' (one seed) / 'N/A' / '-' (undefined by design)."""
    if dash:
        return "-"
    if stat is None or stat.get("mean") is None:
        return "N/A"
    # "+ 0.0" turns a rounded -0.000 into 0.000
    s = f"{round(stat['mean'], digits) + 0.0:.{digits}f}"
    if stat.get("std") is not None:
        s += f" ± {round(stat['std'], digits) + 0.0:.{digits}f}"
    return s


def summarize_cells(cells: list[dict]) -> dict:
    """Per-cell summaries and per-(ablation, method) aggregates for both recall forms."""
    per_cell, groups = {}, defaultdict(list)
    for c in cells:
        sums = {form: summarize(c["R"][form], joint=c.get("joint", False)) for form in _forms([c])}
        per_cell[c["key"]] = sums
        groups[(c["ablation"], c["method"])].append((c, sums))
    tables: dict = defaultdict(dict)
    timings: dict = defaultdict(dict)
    mean_R: dict = defaultdict(dict)
    for (abl, method), items in groups.items():
        entry = {}
        forms = _forms([c for c, _ in items])
        for form in forms:
            entry[form] = {m: mean_std([s[form][m] for _, s in items]) for m in ("ap", "bwt", "fwt")}
            entry[form]["notes"] = sorted({n for _, s in items for n in s[form]["notes"]})
        entry["seeds"] = sorted(c["seed"] for c, _ in items)
        entry["memory_size"] = items[0][0]["memory_size"]
        entry["joint"] = items[0][0].get("joint", False)
        tables[abl][method] = entry
        keys = set().union(*(c["timings_ms"] for c, _ in items))
        timings[abl][method] = {k: mean_std([c["timings_ms"].get(k) for c, _ in items]) for k in sorted(keys)}
        mean_R[abl][method] = {form: mean_matrix([c["R"][form] for c, _ in items]) for form in forms}
    return {"per_cell": per_cell, "tables": dict(tables), "timings": dict(timings), "mean_R": dict(mean_R)}


def _table1(entries: dict, form: str, methods: list[str]) -> list[str]:
    lines = ["| method | AP | BWT | FWT | seeds |", "|---|---|---|---|---|"]
    for m in methods:
        e = entries[m]
        j = e["joint"]
        lines.append(f"| {DISPLAY.get(m, m)} | {fmt(e[form]['ap'])} | {fmt(e[form]['bwt'], dash=j)} | "
                     f"{fmt(e[form]['fwt'], dash=j)} | {len(e['seeds'])} |")
    return lines


def markdown(results: dict) -> str:
    cfg, s = results["config"], results["summary"]
    head = results["headline"]
    other = [f for f in RECALL_FORMS if f != head][0]
    out = [f"# AirLoop lifelong benchmark: {results['input']}", ""]
    out += [f"Headline metric: **{FORM_NAMES[head]}**. The other form ({FORM_NAMES[other]}) is "
            "reported below it. Values: mean ± sample std over seeds; N/A = not computable "
            "(see notes); '-' = undefined for joint training (paper Table I).", ""]
    out += [f"Environments (in order): {', '.join(results['envs'])}. "
            f"Backbone {cfg['backbone']} at {cfg['input_size'][0]}x{cfg['input_size'][1]} (HxW), "
            f"freeze_stages={cfg['freeze_stages']}, store={cfg['store']}, memory M={cfg['memory_size']}, "
            f"{cfg['rate_steps_per_frame']} training steps per frame, {cfg['triplets_per_step']} triplets/step, "
            f"lr={cfg['lr']}, momentum={cfg['momentum']}, variant={cfg['variant']}.", ""]
    main = s["tables"].get("main", {})
    if main:
        methods = _order(main)
        for form in (head, other):
            out += [f"## Table I ({'headline: ' if form == head else ''}{form})", ""]
            out += _table1(main, form, methods) + [""]
        for form in ("cross_per_query", "cross_global"):
            if all(form in main[m] for m in methods):
                out += [f"## Table I, cross-environment evaluation ({form})", "", FORM_NAMES[form] + ".", ""]
                out += _table1(main, form, methods) + [""]
        rel = [m for m in RELATIONAL_METHODS if m in main]
        if {"kd", "mas"} & set(rel):
            out += [f"## Table III: relational vs non-relational ({head})", ""]
            out += _table1(main, head, rel) + [""]
        out += ["## Table II: time per training step (ms, mean over steps, mean ± std over seeds)", ""]
        out += ["| method | " + " | ".join(name for _, name in TIMING_COLUMNS) + " |",
                "|---" * (len(TIMING_COLUMNS) + 1) + "|"]
        for m in methods:
            t = s["timings"]["main"][m]
            out.append(f"| {DISPLAY.get(m, m)} | " + " | ".join(fmt(t.get(k), digits=1) for k, _ in TIMING_COLUMNS) + " |")
        out += ["", "memory store = mean `learner.push` time x frames per step; whole step = store + "
                "learner step (sample .. update). CPU timings, not comparable to the paper's GPU ones.", ""]
        out += [f"## Mean R matrices ({head}; row i = after learning environment i, column j = environment j)", ""]
        for m in methods:
            R = s["mean_R"]["main"][m][head]
            out.append(f"- {DISPLAY.get(m, m)}: " + "; ".join(
                "[" + ", ".join("N/A" if v is None else f"{v:.3f}" for v in row) + "]" for row in R))
        out.append("")
    mem = results.get("memory_ablation") or {}
    if mem:
        out += [f"## AP vs memory size M ({head})", "", "| method | " + " | ".join(f"M={m}" for m in
                sorted({int(k) for d in mem.values() for k in d})) + " |"]
        sizes = sorted({int(k) for d in mem.values() for k in d})
        out.append("|---" * (len(sizes) + 1) + "|")
        for m in _order(mem):
            out.append(f"| {DISPLAY.get(m, m)} | " + " | ".join(fmt(mem[m].get(str(k), {}).get(head)) for k in sizes) + " |")
        out.append("")
    notes = list(results["notes"])
    where: dict[str, list[str]] = defaultdict(list)  # one line per distinct note, naming its cells
    for abl, entries in s["tables"].items():
        for m, e in entries.items():
            for form in [f for f in ALL_FORMS if f in e]:
                for n in e[form]["notes"]:
                    if f"{abl}/{m}" not in where[n]:
                        where[n].append(f"{abl}/{m}")
    notes += [f"{n} ({', '.join(cells)})" for n, cells in where.items()]
    if notes:
        out += ["## Notes", ""] + [f"- {n}" for n in dict.fromkeys(notes)] + [""]
    return "\n".join(out)


def build_results(out_dir, config: dict, provenance: dict, input_desc: str, envs: list[str],
                  notes: list[str], computed: list[str], reused: list[str]) -> dict:
    cells = CellStore(out_dir).all()
    s = summarize_cells(cells)
    mem: dict = defaultdict(dict)
    for abl, entries in s["tables"].items():
        if abl.startswith("mem"):
            for m, e in entries.items():
                mem[m][str(e["memory_size"])] = {form: e[form]["ap"] for form in ALL_FORMS if form in e}
    return {
        "input": input_desc, "envs": envs, "config": config, "provenance": provenance,
        "headline": config["headline"], "recall_forms": FORM_NAMES, "notes": notes,
        "cells": {c["key"]: {**{k: c[k] for k in ("ablation", "method", "seed", "memory_size", "envs", "R",
                                                  "recall_at_1", "timings_ms", "counters", "wall_s",
                                                  "per_env", "test_sizes", "lambdas")},
                             "summary": s["per_cell"][c["key"]]} for c in cells},
        "summary": {"tables": s["tables"], "timings": s["timings"], "mean_R": s["mean_R"]},
        "memory_ablation": dict(mem),
        "this_invocation": {"computed_cells": computed, "reused_cells": reused},
    }


def write_report(out_dir, results: dict) -> None:
    out = Path(out_dir)
    atomic_write_text(out / "results.json", json.dumps(results, indent=1, allow_nan=False))
    atomic_write_text(out / "results.md", markdown(results))
