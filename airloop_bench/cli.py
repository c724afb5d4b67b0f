"""``airloop-bench``: the paper's lifelong experiments on bags, data-set folders or the synthetic world.

Subcommands (all share the options below):

- ``run``: Table I (+ Table II timings, Table III when kd/mas are among the methods);
- ``ablate-memory``: AP vs memory size M (``--memory-sizes``, default 100 300 1000 3000);
- ``ablate-relational``: Table III (finetune, kd, rkd, mas, rmas);
- ``report``: rebuild results.json / results.md / plots from the cell files of ``--out``.

Options are read as defaults < ``--preset`` < ``--quick`` < ``--config`` YAML < command line.
Presets are YAML files of ``airloop_bench/presets/`` (``--preset forgetting``: the
lifelong benchmark with forgetting to prevent, see its header).
YAML keys are the option names with '_' (e.g. ``memory_size: 300``,
``lambdas: {rmas: 100, airloop.rkd: 1}``, ``test_pos_offset: 2``).

Exit status: 0 ok; 1 missing input (one line on stderr); 2 bad arguments
(unknown method, bad option value).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .config import (CONFIG_FIELDS, EVALUATE_SPLITS, LABEL_FIELDS, RELATIONAL_METHODS, BenchConfig,
                     parse_lambda, quick_overrides)

PRESET_DIR = Path(__file__).resolve().parent / "presets"


def presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))

SUBCOMMANDS = ("run", "ablate-memory", "ablate-relational", "report")
DEFAULT_METHODS = {"run": BenchConfig().methods, "ablate-memory": ("airloop",),
                   "ablate-relational": RELATIONAL_METHODS}


class _Exit(Exception):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    S = argparse.SUPPRESS
    p = argparse.ArgumentParser(prog="airloop-bench", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("command", choices=SUBCOMMANDS)
    p.add_argument("--out", required=True, help="run folder (created; reruns resume from its cell files)")
    p.add_argument("--config", help="YAML file with option values")
    p.add_argument("--preset", choices=presets(), help="a packaged YAML configuration (airloop_bench/presets/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    g = p.add_argument_group("input (exactly one)")
    g.add_argument("--bag", default=S, help="bags_tools bag folder (environments from its env topic)")
    g.add_argument("--dataset", default=S, help="NAME:PATH through bags_tools.converters.NAME "
                   "(e.g. nordland:../shared/data/nordland64, corridor:../shared/data/corridor)")
    g.add_argument("--synth", type=int, default=S, metavar="SEED", help="synthetic world of bags_tools.synth")
    g.add_argument("--synth-arg", action="append", default=S, metavar="KEY=VALUE",
                   help="keyword for bags_tools.synth.world.generate (int/float/str), repeatable")
    g.add_argument("--labels", choices=("auto", "pose", "offset"), default=S, help="bag ground truth (auto: pose if every frame has one)")
    g.add_argument("--route-step", type=int, default=S, help="data sets: keep every k-th frame along the route")
    g.add_argument("--max-frames-per-env", type=int, default=S, help="truncate every environment to N frames")
    g = p.add_argument_group("train/test split")
    g.add_argument("--test-fraction", type=float, default=S, help="held-out fraction per environment (0.3)")
    g.add_argument("--split-mode", choices=("tail", "blocks"), default=S)
    g.add_argument("--split-block", type=int, default=S, help="block length (frames) for --split-mode blocks")
    g.add_argument("--validation", action="store_true", default=S,
                   help="also hold out a validation part (as large as the test part) from training")
    g.add_argument("--evaluate", choices=EVALUATE_SPLITS, default=S,
                   help="measure R on the validation or the test part (test; val needs --validation)")
    g = p.add_argument_group("labels")
    for name in sorted(LABEL_FIELDS):
        g.add_argument("--" + name.replace("_", "-"), type=float if ("dist" in name or "yaw" in name) else int, default=S)
    g = p.add_argument_group("model")
    g.add_argument("--backbone", default=S)
    g.add_argument("--dim", type=int, default=S)
    g.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"), default=S)
    g.add_argument("--freeze-stages", type=int, default=S)
    g.add_argument("--store", choices=("frames", "features"), default=S)
    g.add_argument("--bn-mode", choices=("train", "frozen"), default=S,
                   help="BatchNorm during training steps: batch stats + running-stat updates (train), or eval mode (frozen)")
    g.add_argument("--no-imagenet-norm", dest="imagenet_norm", action="store_false", default=S)
    g = p.add_argument_group("learner / schedule")
    g.add_argument("--memory-size", type=int, default=S, help="memory capacity M (1000)")
    g.add_argument("--frames-per-step", type=int, default=S, help="push K frames, then one step (8)")
    g.add_argument("--steps-per-frame", type=float, default=S, help="overrides --frames-per-step (e.g. 0.5, 2)")
    g.add_argument("--epochs", type=int, default=S, help="training passes per environment (1; paper 3)")
    g.add_argument("--triplets-per-step", type=int, default=S, help="triplets per step (4 = 12 images)")
    g.add_argument("--min-frames", type=int, default=S, help="no step before N frames are stored (32)")
    g.add_argument("--lr", type=float, default=S)
    g.add_argument("--momentum", type=float, default=S)
    g.add_argument("--margin", type=float, default=S, help="triplet margin on cosine similarity (1.0, reference)")
    g.add_argument("--variant", choices=("paper", "reference"), default=S, help="loss forms (methods.VARIANTS)")
    g.add_argument("--cross-env", choices=("unknown", "negative", "label"), default=S)
    g.add_argument("--lambda", dest="lambda_", action="append", default=S, metavar="TERM=V",
                   help="regularizer weight, e.g. rmas=100 or airloop.rkd=1 (repeatable)")
    g = p.add_argument_group("evaluation / run")
    g.add_argument("--empty-rows", choices=("zero", "skip"), default=S,
                   help="per-query recall: queries without positives count 0 (reference) or are skipped")
    g.add_argument("--no-cross-eval", dest="cross_eval", action="store_false", default=S,
                   help="frame-aligned data (Nordland): skip the extra cross-environment R")
    g.add_argument("--headline", choices=("per_query", "global"), default=S)
    g.add_argument("--methods", nargs="+", default=S)
    g.add_argument("--seeds", type=int, nargs="+", default=S)
    g.add_argument("--memory-sizes", type=int, nargs="+", default=S)
    g.add_argument("--threads", type=int, default=S, help="torch threads per cell (1)")
    g.add_argument("--jobs", type=int, default=S, help="cells computed at once, in separate processes (1)")
    g.add_argument("--quick", action="store_true", default=S, help="tiny backbone, few frames (tests)")
    return p


def _yaml_values(path: str) -> dict:
    import yaml

    p = Path(path)
    if not p.is_file():
        raise _Exit(1, f"config file not found: {p}")
    data = yaml.safe_load(p.read_text()) or {}
    if not isinstance(data, dict):
        raise _Exit(2, f"config file {p} must hold a mapping of option: value")
    known = CONFIG_FIELDS | LABEL_FIELDS | {"synth_args"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise _Exit(2, f"config file {p}: unknown keys {unknown}")
    return data


def build_config(args: argparse.Namespace) -> tuple[BenchConfig, dict]:
    """(config, synth kwargs) from defaults < --quick < YAML < command line."""
    cli = {k: v for k, v in vars(args).items() if k not in ("command", "out", "config", "preset", "no_progress")}
    preset_vals = _yaml_values(str(PRESET_DIR / f"{args.preset}.yaml")) if args.preset else {}
    yaml_vals = _yaml_values(args.config) if args.config else {}
    values: dict = {}
    lambdas = dict(preset_vals.pop("lambdas", {}) or {})
    synth_args = dict(preset_vals.pop("synth_args", {}) or {})
    values.update(preset_vals)
    if cli.get("quick") or yaml_vals.get("quick") or preset_vals.get("quick"):
        values.update(quick_overrides(), quick=True)
    lambdas.update(yaml_vals.pop("lambdas", {}) or {})
    synth_args.update(yaml_vals.pop("synth_args", {}) or {})
    values.update(yaml_vals)
    for text in cli.pop("lambda_", []):
        k, v = parse_lambda(text)
        lambdas[k] = v
    for text in cli.pop("synth_arg", []):
        k, sep, v = text.partition("=")
        if not sep:
            raise ValueError(f"--synth-arg wants KEY=VALUE, got {text!r}")
        synth_args[k] = v.split(",") if k == "environments" else _number(v)
    values.update(cli)
    label_vals = {k: values.pop(k) for k in list(values) if k in LABEL_FIELDS}
    if "methods" not in values:
        values["methods"] = DEFAULT_METHODS.get(args.command, BenchConfig().methods)
    cfg = BenchConfig(**values)
    cfg.lambdas = lambdas
    from dataclasses import replace

    cfg.label_cfg = replace(cfg.label_cfg, **label_vals)
    cfg.input_size = tuple(int(v) for v in cfg.input_size)
    cfg.methods, cfg.seeds = tuple(cfg.methods), tuple(int(s) for s in cfg.seeds)
    cfg.memory_sizes = tuple(int(m) for m in cfg.memory_sizes)
    cfg.validate()
    return cfg, synth_args


def _number(v: str):
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def _load_source(cfg: BenchConfig, synth_args: dict):
    from . import streams

    if cfg.bag is not None:
        return streams.load_bag(cfg.bag, labels=cfg.labels), f"bag {cfg.bag}"
    if cfg.dataset is not None:
        return (streams.load_dataset(cfg.dataset, step=cfg.route_step),
                f"data set {cfg.dataset}" + (f" (every {cfg.route_step}th frame)" if cfg.route_step != 1 else ""))
    kw = dict(synth_args)
    # Render at the model's input size (no resampling) and, in quick mode, few frames.
    kw.setdefault("size", tuple(cfg.input_size))
    if cfg.quick:
        kw.setdefault("frames_per_env", 48)
        kw.setdefault("environments", ["meadow_summer", "meadow_winter"])
    return streams.load_synth(cfg.synth, **kw), f"synthetic world seed {cfg.synth} {kw}"


def _plan(command: str, cfg: BenchConfig) -> list[tuple[str, int, str, int]]:
    """(ablation, memory size, method, seed) cells of a command."""
    if command == "ablate-memory":
        groups = [(f"mem{m}", m) for m in cfg.memory_sizes]
    else:
        groups = [("main", cfg.memory_size)]
    # seed-major: an interrupted run already holds every method for its first seeds
    return [(abl, m, method, seed) for abl, m in groups for seed in cfg.seeds for method in cfg.methods]


def execute(command: str, cfg: BenchConfig, out: Path, synth_args: dict, progress: bool = True) -> dict:
    import torch
    from tqdm import tqdm

    from .cells import CellStore, cell_key
    from .plots import write_plots
    from .protocol import prepare, run_cell
    from .provenance import provenance
    from .report import build_results, write_report

    torch.set_num_threads(max(1, cfg.threads))
    source, desc = _load_source(cfg, synth_args)
    splits = prepare(source, cfg)
    notes = list(source.notes)
    if len(splits) == 1 and not any("BWT/FWT" in n for n in notes):
        notes.append("single environment: BWT and FWT are N/A (R is 1 x 1)")
    for s in splits:
        if not s.has_positive:
            notes.append(f"environment {s.name!r}: its test split has no positive pair -> its R column is N/A")
    out.mkdir(parents=True, exist_ok=True)
    store = CellStore(out)
    plan = _plan(command, cfg)
    computed, reused, todo = [], [], []
    for abl, mem, method, seed in plan:
        key = cell_key(abl, method, seed)
        if store.get(key, cfg.fingerprint(method, mem), desc) is not None:
            reused.append(key)
        else:
            todo.append((abl, mem, method, seed))
    n_frames = sum(len(s.train) for s in splits) * cfg.epochs
    outer = tqdm(total=len(plan), initial=len(reused), desc="cells", file=sys.stderr, disable=not progress,
                 position=0)

    def done(abl, mem, method, seed, result):
        key = cell_key(abl, method, seed)
        store.put(key, cfg.fingerprint(method, mem), abl, result, desc)
        computed.append(key)
        outer.update(1)

    if cfg.jobs > 1 and len(todo) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from .parallel import init_worker, worker_cell

        # spawn: a fork of a process holding torch threads is not safe
        with ProcessPoolExecutor(max_workers=min(cfg.jobs, len(todo)), mp_context=multiprocessing.get_context("spawn"),
                                 initializer=init_worker, initargs=(splits, source.label_kind, cfg, os.getpid())) as pool:
            futures = {pool.submit(worker_cell, method, seed, mem): (abl, mem, method, seed)
                       for abl, mem, method, seed in todo}
            for f in as_completed(futures):
                done(*futures[f], f.result())
    else:
        for abl, mem, method, seed in todo:
            outer.set_postfix_str(cell_key(abl, method, seed))
            with tqdm(total=n_frames, desc=cell_key(abl, method, seed), file=sys.stderr, disable=not progress,
                      leave=False, position=1) as bar:
                done(abl, mem, method, seed, run_cell(splits, source.label_kind, method, seed, cfg, mem,
                                                      progress=bar.update))
    outer.close()
    results = build_results(out, cfg.to_dict(), provenance(), desc, [s.name for s in splits], notes, computed, reused)
    write_report(out, results)
    write_plots(out, results, store.all())
    return results


def report_only(out: Path) -> dict:
    from .cells import CellStore
    from .plots import write_plots
    from .report import build_results, write_report

    prev = out / "results.json"
    if not prev.is_file():
        raise _Exit(1, f"no results.json in {out} (run a benchmark there first)")
    old = json.loads(prev.read_text())
    results = build_results(out, old["config"], old["provenance"], old["input"], old["envs"],
                            old["notes"], [], sorted(old["cells"]))
    write_report(out, results)
    write_plots(out, results, CellStore(out).all())
    return results


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        if args.command == "report":
            report_only(out)
            return 0
        try:
            cfg, synth_args = build_config(args)
        except (KeyError, ValueError, TypeError) as e:
            raise _Exit(2, str(e.args[0]) if isinstance(e, KeyError) else str(e)) from None
        try:
            results = execute(args.command, cfg, out, synth_args, progress=not args.no_progress)
        except FileNotFoundError as e:
            raise _Exit(1, str(e)) from None
        except (KeyError, ValueError) as e:
            # bad data or a run folder of another configuration: one clear line
            raise _Exit(2, str(e.args[0]) if isinstance(e, KeyError) else str(e)) from None
    except _Exit as e:
        print(f"airloop-bench: error: {e}", file=sys.stderr)
        return e.code
    inv = results["this_invocation"]
    print(f"airloop-bench: {len(inv['computed_cells'])} cells computed, {len(inv['reused_cells'])} reused; "
          f"results in {out / 'results.md'}", file=sys.stderr)
    return 0
