"""Tune the lifelong schedule on the VALIDATION split, for Finetune and AirLoop alike.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.tune_lifelong --out DIR [--preset forgetting]
        [--seeds 100 101] [--jobs 2]

Every configuration is one ``airloop_bench run --preset P --evaluate val`` folder
(``DIR/<method>/<config>/``; a rerun reuses finished cells), trained on the
training part of each environment and scored on its validation part, which the
test part never influences. The tuning seeds differ from the preset's test
seeds, so no test-seed model is ever looked at while choosing.

Search (coordinate descent, the same stages for both methods; each stage keeps
the best configuration so far and varies one group of settings):

1. lr x triplet margin, momentum 0, BatchNorm frozen, 1 step per frame;
2. momentum 0.9 against 0;
3. BatchNorm mode: ``train`` (batch statistics) against ``frozen``;
4. loss form (methods with terms only): variant paper | reference x a common
   scale of the method's default lambdas;
5. the triplet margin again, with the settings of stages 2-4;
6. steps per frame: 0.5 against 1 (2 was left out for CPU time).

``--skip`` leaves stage 2 or 3 out (for CPU time, where an earlier search
settled it; say so in the results), ``--lambda-scales`` narrows stage 4.

When the best lr is the smallest of the grid, lr / 3 is tried too (down to
``MIN_LR``); when it is the largest, lr x 3 (up to ``MAX_LR``). A reference
row, the untrained start (lr 1e-9, BatchNorm frozen: nothing moves), shows
whether training helps at all.

Criterion: mean over the tuning seeds of ACC, the final-row mean of the
per-query recall@100%precision R matrix (what a user has at the end of the
sequence). Writes ``DIR/tuning.md`` (every configuration's validation ACC, AP,
BWT), ``DIR/tuning.json``, ``DIR/chosen.yaml`` (``method_settings`` for
``airloop_bench run --config``) and ``DIR/table1.yaml`` (the same for every row
of Table I: EWC, SI and Joint with Finetune's settings, RKD, RMAS and IFGIR*
with AirLoop's; their own lambdas are not tuned).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import yaml

from airloop_bench.cli import main as bench_main
from airloop_core.methods import build_regularizers, scaled_lambdas
from bench.results import write_json, write_text

METHODS = ("finetune", "airloop")
# Table I rows -> the tuned method whose settings they run with (the baselines without terms take
# finetune's; AirLoop's ablations and IFGIR* take AirLoop's, the lambda scale applied to their own terms)
FAMILIES = {"finetune": ("finetune", "ewc", "si", "joint"), "airloop": ("airloop", "rkd", "rmas", "ifgir")}
LRS = (0.001, 0.003, 0.01)
MARGINS = (0.1, 0.3)
VARIANTS = ("paper", "reference")
LAMBDA_SCALES = (0.1, 1, 10)
STEPS_PER_FRAME = (0.5,)
MIN_LR = 1e-4
SKIPPABLE = ("momentum", "batchnorm") + tuple(f"{m}:{st}" for m in METHODS for st in ("momentum", "batchnorm"))
MAX_LR = 0.1
UNTRAINED_LR = 1e-9   # the reference row: nothing moves (BatchNorm frozen), the pretrained start


def _f(x, spec: str = ".4f") -> str:
    return "N/A" if x is None else format(x, spec)


def name(c: dict) -> str:
    tail = "" if c["margin"] == 1 else f"_mg{c['margin']}"
    return f"lr{c['lr']}_m{c['momentum']}_bn{c['bn_mode']}_spf{c['spf']}_v{c['variant']}_ls{c['ls']}{tail}"


def bench_args(method: str, c: dict) -> list[str]:
    # the preset's own values (1 step per frame, paper variant) are not repeated: a YAML int 1 and a
    # command-line 1.0 are different configurations to the cell fingerprint
    args = ["--lr", str(c["lr"]), "--momentum", str(c["momentum"]), "--bn-mode", c["bn_mode"]]
    if c["margin"] != 1:
        args += ["--margin", str(c["margin"])]
    if c["spf"] != 1:
        args += ["--steps-per-frame", str(c["spf"])]
    if c["variant"] != "paper":
        args += ["--variant", c["variant"]]
    if c["ls"] != 1:
        for term, weight in scaled_lambdas(method, c["ls"], c["variant"]).items():
            args += ["--lambda", f"{method}.{term}={weight:g}"]
    return args


def settings(method: str, c: dict) -> dict:
    """``method_settings`` entry of configuration ``c``."""
    out = {"lr": c["lr"], "momentum": c["momentum"], "margin": c["margin"], "bn_mode": c["bn_mode"],
           "steps_per_frame": c["spf"], "variant": c["variant"]}
    if c["ls"] != 1:
        out["lambdas"] = scaled_lambdas(method, c["ls"], c["variant"])
    return out


def evaluate(out: Path, preset: str, method: str, c: dict, seeds, jobs: int) -> dict:
    folder = out / method / name(c)
    argv = ["run", "--preset", preset, "--evaluate", "val", "--methods", method, "--seeds", *map(str, seeds),
            "--jobs", str(jobs), "--no-progress", "--out", str(folder), *bench_args(method, c)]
    if bench_main(argv) != 0:
        raise SystemExit(f"tune_lifelong: airloop_bench failed for {method} {name(c)}")
    res = json.loads((folder / "results.json").read_text())
    table = res["summary"]["tables"]["main"][method]["per_query"]
    return {"method": method, "config": name(c), **c,
            **{k: table[k]["mean"] for k in ("acc", "ap", "bwt", "fwt")},
            "acc_per_seed": [res["cells"][f"main__{method}__s{s}"]["summary"]["per_query"]["acc"] for s in seeds]}


def search(out: Path, preset: str, method: str, seeds, jobs: int, log, skip=(),
           lambda_scales=LAMBDA_SCALES) -> tuple[dict, list[dict]]:
    rows: dict[str, dict] = {}

    def score(c: dict, stage: str) -> dict:
        if name(c) not in rows:
            rows[name(c)] = {**evaluate(out, preset, method, c, seeds, jobs), "stage": stage}
            r = rows[name(c)]
            log(f"{method} {stage:<10} {name(c):<48} val ACC {_f(r['acc'])} AP {_f(r['ap'])} BWT {_f(r['bwt'], '+.4f')}")
        return rows[name(c)]

    def best(cands: list[dict], stage: str) -> dict:
        # a diverged configuration (NaN descriptors: N/A cells, ACC None) is never chosen
        return max(cands, key=lambda c: -math.inf if score(c, stage)["acc"] is None else score(c, stage)["acc"])

    base = {"bn_mode": "frozen", "spf": 1, "variant": "paper", "ls": 1, "momentum": 0}
    grid = [{**base, "lr": lr, "margin": mg} for lr in LRS for mg in MARGINS]
    c = best(grid, "lr, margin")
    while True:   # best at an edge of the grid: extend it that way
        if c["lr"] == min(g["lr"] for g in grid) and c["lr"] / 3 >= MIN_LR:
            lr = float(f"{c['lr'] / 3:.2g}")
        elif c["lr"] == max(g["lr"] for g in grid) and c["lr"] * 3 <= MAX_LR:
            lr = float(f"{c['lr'] * 3:.2g}")
        else:
            break
        grid += [{**base, "lr": lr, "margin": mg} for mg in MARGINS]
        c = best(grid, "lr, margin")
    if "momentum" not in skip:
        c = best([c, {**c, "momentum": 0.9}], "momentum")
    if "batchnorm" not in skip:
        c = best([c, {**c, "bn_mode": "train"}], "batchnorm")
    if build_regularizers(method):
        c = best([{**c, "variant": v, "ls": s} for v in VARIANTS for s in lambda_scales], "loss form")
    # stage 1 chose the margin with the paper's forms and no momentum change; what suits it may
    # differ once the others are chosen (a configuration already scored is not run again)
    c = best([{**c, "margin": mg} for mg in MARGINS], "margin")
    c = best([c] + [{**c, "spf": s} for s in STEPS_PER_FRAME], "steps/frame")
    return c, list(rows.values())


def markdown(chosen: dict, rows: list[dict], preset: str, seeds) -> str:
    lines = [f"# Validation search (preset {preset}, tuning seeds {', '.join(map(str, seeds))})", "",
             "Every configuration trained on the training part and scored on the validation part; "
             "criterion: mean validation ACC (per-query recall@100%P, final-row mean). Chosen:", ""]
    for m, c in chosen.items():
        lines.append(f"- **{m}**: `{name(c)}`")
    lines += ["", "| method | stage | configuration | ACC | AP | BWT | FWT | ACC per seed |", "|---" * 8 + "|"]
    for r in rows:
        mark = " **(chosen)**" if r["method"] in chosen and name(chosen[r["method"]]) == r["config"] else ""
        lines.append(f"| {r['method']} | {r['stage']} | `{r['config']}`{mark} | {_f(r['acc'], '.3f')} | "
                     f"{_f(r['ap'], '.3f')} | {_f(r['bwt'], '+.3f')} | {_f(r['fwt'], '.3f')} | "
                     f"{', '.join(_f(v, '.3f') for v in r['acc_per_seed'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.tune_lifelong", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--preset", default="forgetting")
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101])
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--skip", nargs="+", default=[], choices=SKIPPABLE, metavar="STAGE",
                    help=f"stages left out for CPU time ({', '.join(SKIPPABLE)}), for every method or "
                         "METHOD:STAGE for one")
    ap.add_argument("--lambda-scales", type=float, nargs="+", default=list(LAMBDA_SCALES))
    args = ap.parse_args(argv)
    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    chosen, rows = {}, []
    untrained = {"bn_mode": "frozen", "spf": 1, "variant": "paper", "ls": 1, "lr": UNTRAINED_LR, "momentum": 0,
                 "margin": 1}
    rows.append({**evaluate(args.out, args.preset, "finetune", untrained, args.seeds, args.jobs),
                 "stage": "reference", "method": "untrained"})
    for method in args.methods:
        skip = {k.rpartition(":")[2] for k in args.skip if k.rpartition(":")[0] in ("", method)}
        c, r = search(args.out, args.preset, method, args.seeds, args.jobs, log, skip,
                      [s if s != int(s) else int(s) for s in args.lambda_scales])
        chosen[method], rows = c, rows + r
    write_json(args.out / "tuning.json", {"preset": args.preset, "seeds": args.seeds, "chosen": chosen, "rows": rows})
    write_text(args.out / "tuning.md", markdown(chosen, rows, args.preset, args.seeds))
    write_text(args.out / "chosen.yaml", yaml.safe_dump(
        {"method_settings": {m: settings(m, c) for m, c in chosen.items()}}, sort_keys=True))
    # Table I's other rows take the tuned settings of the method they are a variant of
    table = {m: settings(m, chosen[tuned]) for tuned, family in FAMILIES.items() if tuned in chosen for m in family}
    write_text(args.out / "table1.yaml", yaml.safe_dump({"method_settings": table}, sort_keys=True))
    log(f"tune_lifelong: chosen {', '.join(f'{m} {name(c)}' for m, c in chosen.items())}; see {args.out / 'tuning.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
