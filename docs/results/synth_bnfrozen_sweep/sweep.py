"""Settings sweep behind ../synth_tuned/: one run_cell per JSON spec of BenchConfig overrides.

Usage (repository root): .venv/bin/python docs/results/synth_bnfrozen_sweep/sweep.py ENV1,ENV2 SPEC...
Each SPEC is a JSON object of BenchConfig fields (plus "method"); seed 0; prints one JSON line per spec.
"""
import sys, json, time, dataclasses
import torch
sys.path.insert(0, ".")
torch.set_num_threads(1)
from airloop_bench.config import BenchConfig
from airloop_bench import streams
from airloop_bench.protocol import prepare, run_cell
envs = sys.argv[1].split(",")
base = BenchConfig(synth=0, input_size=(48, 64), split_mode="blocks", split_block=25, steps_per_frame=0.25)
src = streams.load_synth(0, frames_per_env=300, environments=envs, size=(48, 64))
splits = prepare(src, base)
for spec in sys.argv[2:]:
    kw = json.loads(spec)
    method = kw.pop("method", "finetune")
    cfg = dataclasses.replace(base, **kw)
    t = time.time()
    r = run_cell(splits, src.label_kind, method, 0, cfg)
    R = [[round(x, 3) for x in row] for row in r["R"]["per_query"]]
    print(json.dumps({"spec": spec, "method": method, "R": R, "Rg": [[round(x,3) for x in row] for row in r["R"]["global"]],
        "drift": [round(e["relative_weight_change"], 5) for e in r["per_env"]],
        "loss": [round(e["mean_total_loss"] or 0, 3) for e in r["per_env"]],
        "steps": r["counters"]["steps"], "s": round(time.time() - t)}), flush=True)
