"""Rebuild results.json and the Markdown tables of a run folder from its cell files.

Everything here is recomputed from ``cells/*.json`` (never carried over from a
previous summary), so an interrupted and resumed run reports exactly what its
cells hold. Tables follow the paper: Table I (methods x AP/ACC/BWT/FWT, mean
+- std over seeds; formulas in ``summary``), the same table for recall@1 where
the cells hold it, Table II (per-step timings), Table III (relational vs
non-relational), AP vs memory size, and every method's difference to Finetune
paired by seed with its 95 % interval (``paired``).

Joint training is evaluated once; its AP is eq. 14 with that evaluation as
every row (``summary``), and its table rows say so (``JOINT_LABEL``).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from airloop_core.atomic import atomic_write_text

from .cells import CellStore
from .config import DISPLAY, METHOD_ORDER, RECALL_FORMS, RELATIONAL_METHODS
from .paired import REFERENCE, paired_to_reference
from .summary import METRICS, mean_matrix, mean_std, summarize

FORM_NAMES = {
    "per_query": "per-query recall@100%precision (reference/paper form: each query ranked on its own)",
    "global": "global recall@100%precision (classic: one threshold over all pairs)",
    "cross_per_query": "cross-environment per-query recall@100%precision (queries of env j vs the "
                       "other environments' test frames; frame-aligned data only)",
    "cross_global": "cross-environment global recall@100%precision",
}
ALL_FORMS = tuple(FORM_NAMES)
RECALL_AT_1 = "recall_at_1"
RECALL_AT_1_NAME = "recall@1 (top-ranked database frame is a true loop, over queries with a positive)"
MEASURES = ALL_FORMS + (RECALL_AT_1,)   # everything summarized per cell
JOINT_LABEL = "Joint (AP: eq. 14 with its one evaluation as every row)"


def _forms(cells: list[dict]) -> list[str]:
    """Recall forms every one of ``cells`` holds, in ALL_FORMS order."""
    return [f for f in ALL_FORMS if all(f in c["R"] for c in cells)]


def _measures(cells: list[dict]) -> list[str]:
    """``_forms`` plus recall@1 when every one of ``cells`` holds it (older cells lack it)."""
    extra = [RECALL_AT_1] if all(c.get(RECALL_AT_1) is not None for c in cells) else []
    return _forms(cells) + extra


def _matrix(cell: dict, measure: str):
    return cell[RECALL_AT_1] if measure == RECALL_AT_1 else cell["R"][measure]


def _label(method: str, joint: bool) -> str:
    return JOINT_LABEL if joint else DISPLAY.get(method, method)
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
    """Per-cell summaries, per-(ablation, method) aggregates of every measure, paired differences."""
    per_cell, groups = {}, defaultdict(list)
    for c in cells:
        sums = {m: summarize(_matrix(c, m), joint=c.get("joint", False)) for m in _measures([c])}
        per_cell[c["key"]] = sums
        groups[(c["ablation"], c["method"])].append((c, sums))
    tables: dict = defaultdict(dict)
    timings: dict = defaultdict(dict)
    mean_R: dict = defaultdict(dict)
    for (abl, method), items in groups.items():
        entry = {}
        measures = _measures([c for c, _ in items])
        for form in measures:
            entry[form] = {m: mean_std([s[form][m] for _, s in items]) for m in METRICS}
            entry[form]["notes"] = sorted({n for _, s in items for n in s[form]["notes"]})
        entry["seeds"] = sorted(c["seed"] for c, _ in items)
        entry["memory_size"] = items[0][0]["memory_size"]
        entry["joint"] = items[0][0].get("joint", False)
        tables[abl][method] = entry
        keys = set().union(*(c["timings_ms"] for c, _ in items))
        timings[abl][method] = {k: mean_std([c["timings_ms"].get(k) for c, _ in items]) for k in sorted(keys)}
        mean_R[abl][method] = {m: mean_matrix([_matrix(c, m) for c, _ in items]) for m in measures}
    return {"per_cell": per_cell, "tables": dict(tables), "timings": dict(timings), "mean_R": dict(mean_R),
            "paired": paired_to_reference(groups, MEASURES)}


def _table1(entries: dict, form: str, methods: list[str]) -> list[str]:
    lines = ["| method | AP | ACC | BWT | FWT | seeds |", "|---|---|---|---|---|---|"]
    for m in methods:
        e = entries[m]
        j = e["joint"]
        lines.append(f"| {_label(m, j)} | {fmt(e[form]['ap'])} | {fmt(e[form]['acc'])} | "
                     f"{fmt(e[form]['bwt'], dash=j)} | {fmt(e[form]['fwt'], dash=j)} | {len(e['seeds'])} |")
    return lines


def fmt_diff(d: dict | None, n_common: int, digits: int = 3) -> str:
    """'+0.011 [+0.002, +0.020] *' (* = interval excludes 0) / '+0.011 [N/A]' / 'N/A' / '-'."""
    if d is None:
        return "-"
    if d["mean"] is None:
        return "N/A"

    def num(x: float) -> str:
        return f"{x:+.{digits}f}"   # keeps '-0.000': the sign says on which side of 0 a bound lies

    s = num(d["mean"]) + (f" [{num(d['low'])}, {num(d['high'])}]" if d["low"] is not None else " [N/A]")
    if d["excludes_zero"]:
        s += " *"
    if d["n"] != n_common:
        s += f" (n={d['n']})"
    return s


def _paired_table(paired: dict, entries: dict, measure: str, methods: list[str]) -> list[str]:
    lines = ["| method | AP | ACC | BWT | FWT | common seeds |", "|---|---|---|---|---|---|"]
    for m in methods:
        p = paired.get(m)
        if p is None:
            continue
        if not p["seeds"]:
            lines.append(f"| {_label(m, entries[m]['joint'])} | N/A (no seed in common with "
                         f"{DISPLAY.get(REFERENCE, REFERENCE)}) | | | | 0 |")
            continue
        diffs = p.get(measure, {})
        cols = [fmt_diff(diffs.get(k), len(p["seeds"])) if measure in p else "N/A" for k in METRICS]
        lines.append(f"| {_label(m, entries[m]['joint'])} | " + " | ".join(cols) + f" | {len(p['seeds'])} |")
    return lines


def _paired_notes(paired: dict) -> list[str]:
    notes = []
    ref = DISPLAY.get(REFERENCE, REFERENCE)
    for m, p in paired.items():
        if p["only_method"]:
            notes.append(f"{DISPLAY.get(m, m)}: seeds {p['only_method']} have no {ref} cell; left out of the pairing")
        if p["only_reference"]:
            notes.append(f"{DISPLAY.get(m, m)}: {ref} seeds {p['only_reference']} have no {DISPLAY.get(m, m)} "
                         "cell; left out of the pairing")
        if 0 < len(p["seeds"]) < 2:
            notes.append(f"{DISPLAY.get(m, m)}: only {len(p['seeds'])} seed in common with {ref}: "
                         "no interval (N/A), the mean is that seed's difference")
    return notes


def markdown(results: dict) -> str:
    cfg, s = results["config"], results["summary"]
    head = results["headline"]
    other = [f for f in RECALL_FORMS if f != head][0]
    out = [f"# AirLoop lifelong benchmark: {results['input']}", ""]
    out += [f"Headline metric: **{FORM_NAMES[head]}**. The other form ({FORM_NAMES[other]}) is "
            "reported below it. Values: mean ± sample std over seeds; N/A = not computable "
            "(see notes); '-' = undefined for joint training (paper Table I).", ""]
    out += ["AP = paper eq. 14 (mean of R_ij over j <= i); ACC = mean of the final row R_Tj "
            "(Lopez-Paz et al. 2017); BWT/FWT = paper eq. 14. Joint training is evaluated once, after "
            "its mixed pass: its AP is eq. 14 with that one evaluation as every row (R_ij := R_Tj), "
            "so each environment j weighs T - j + 1 as in a sequential method's AP; its ACC is the "
            "plain mean of that evaluation.", ""]
    out += [f"Environments (in order): {', '.join(results['envs'])}. "
            f"Backbone {cfg['backbone']} at {cfg['input_size'][0]}x{cfg['input_size'][1]} (HxW), "
            f"freeze_stages={cfg['freeze_stages']}, store={cfg['store']}, memory M={cfg['memory_size']}, "
            f"{cfg['rate_steps_per_frame']} training steps per frame, {cfg['triplets_per_step']} triplets/step, "
            f"lr={cfg['lr']}, momentum={cfg['momentum']}, variant={cfg['variant']}, "
            f"bn_mode={cfg.get('bn_mode', 'train')}, epochs={cfg.get('epochs', 1)}, "
            f"evaluated on the {'validation' if cfg.get('evaluate') == 'val' else 'test'} split.", ""]
    for m, own in sorted((cfg.get("method_settings") or {}).items()):
        out += [f"- {DISPLAY.get(m, m)} runs with its own settings: "
                + ", ".join(f"{k}={v}" for k, v in sorted(own.items())) + "."]
    if cfg.get("method_settings"):
        out.append("")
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
        r1 = all(RECALL_AT_1 in main[m] for m in methods)
        if r1:
            out += ["## Table I, recall@1", "", RECALL_AT_1_NAME + ".", ""]
            out += _table1(main, RECALL_AT_1, methods) + [""]
        else:
            lacking = [m for m in methods if RECALL_AT_1 not in main[m]]
            out += ["## Table I, recall@1", "", "Not shown: the cells of "
                    f"{', '.join(DISPLAY.get(m, m) for m in lacking)} hold no recall@1 (cell files "
                    "made before it was recorded); rerun those cells to get it.", ""]
        paired = s.get("paired", {}).get("main", {})
        if paired:
            ref = DISPLAY.get(REFERENCE, REFERENCE)
            for measure in [head, other] + ([RECALL_AT_1] if r1 else []):
                out += [f"## Difference to {ref}, paired by seed: mean [95% interval] ({measure})", ""]
                out += [f"Per seed, method minus {ref} on the same seed (seeds both ran); mean and "
                        "Student-t 95% interval of those differences. * = the interval excludes 0. "
                        "[N/A] = fewer than 2 common seeds (no interval). (n=k) = only k seeds had "
                        "the value on both sides.", ""]
                out += _paired_table(paired, main, measure, [m for m in methods if m in paired]) + [""]
            out += [f"- {n}" for n in _paired_notes(paired)] + ([""] if _paired_notes(paired) else [])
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
    others = sorted(a for a in s.get("paired", {}) if a != "main")
    if others:
        out += [f"Differences to {DISPLAY.get(REFERENCE, REFERENCE)} paired by seed, for the ablations "
                f"{', '.join(others)}: results.json, summary.paired.", ""]
    notes = list(results["notes"])
    where: dict[str, list[str]] = defaultdict(list)  # one line per distinct note, naming its cells
    for abl, entries in s["tables"].items():
        for m, e in entries.items():
            for form in [f for f in MEASURES if f in e]:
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
                                                  "timings_ms", "counters", "wall_s", "per_env", "test_sizes",
                                                  "lambdas")},
                             RECALL_AT_1: c.get(RECALL_AT_1),  # None: a cell made before it was recorded
                             "summary": s["per_cell"][c["key"]]} for c in cells},
        "summary": {"tables": s["tables"], "timings": s["timings"], "mean_R": s["mean_R"],
                    "paired": s["paired"]},
        "memory_ablation": dict(mem),
        "this_invocation": {"computed_cells": computed, "reused_cells": reused},
    }


def write_report(out_dir, results: dict) -> None:
    out = Path(out_dir)
    atomic_write_text(out / "results.json", json.dumps(results, indent=1, allow_nan=False))
    atomic_write_text(out / "results.md", markdown(results))
