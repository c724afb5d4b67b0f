"""What the trunk cache saves the learning node: per keyframe, and per re-embedding slice, side by side.

With the synthetic preset's model (``model.freeze_stages`` 8 of EfficientNet-Lite0's 9 stages,
``training.store`` 'features'), in-process and on one thread, the two ways of doing the node's
per-keyframe work are timed in alternating order, ``--repeats`` times each:

- keyframe, whole: the descriptor with the whole model (``embed_frames``) and the trainer's push,
  which runs the trunk again (``LifelongLearner.push``);
- keyframe, split: one trunk pass (``TrunkCache.describe``), its output handed to
  ``LifelongLearner.push_features`` and kept in the cache;
- re-embedding slice (``reembed.batch_size`` keyframes), thumbnails: read from the keyframe store,
  JPEG decode, whole model (the path without a cache);
- re-embedding slice, cached: the trained stages on the cached trunk outputs.

Reported: CPU seconds (process time) per keyframe and per slice, and split / whole per repeat
(median and range): ratios measured in one run, as this machine is noisy. Also the cache's bytes
per keyframe, which with ``reembed.trunk_cache_mb`` bounds how many keyframes it holds.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_trunk_cache [--repeats 5] [--keyframes 32] [--json out.json]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from airloop_core.memory import FrameMeta
from airloop_core.model.embed import embed_frames
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.trunk_cache import TrunkCache
from airloop_ros.replay.bag_replay import PRESET
from airloop_ros.settings import read_params_file, validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot
from bags_tools.synth import world
from bench.results import write_json


def cpu(fn) -> float:
    t = time.process_time()
    fn()
    return time.process_time() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_trunk_cache", description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--keyframes", type=int, default=32, help="keyframes per repeat (and cache size)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    params = read_params_file(PRESET)
    params.pop("use_sim_time", None)
    p = validate(params | {"training.enabled": True})
    # one learner per way, so that both memories fill alike (a push's cost grows with the memory)
    learner, learner_split = learner_from_params(p), learner_from_params(p)
    snap = make_snapshot(learner)
    batch = p["reembed.batch_size"]
    images = [r.image for r in world.generate(51, ["meadow_summer"], args.keyframes)]
    db = KeyframeDatabase(p["model.dim"], True, p["reembed.thumbnail_quality"], keep_thumbnails=True)
    cache = TrunkCache(p["reembed.trunk_cache_mb"] * 2**20, Stats())
    seen = []
    for i, img in enumerate(images):
        jpeg, s = db.make_thumbnail(img)
        feats, desc = cache.describe(snap, s[None])
        db.add(i, (i + 1) * 10**9, "meadow_summer", None, "camera", desc[0], 0, None, jpeg)
        cache.put(db, i, feats[0])
        seen.append(s)
    ids = db.ids()[:batch]
    refs = db.thumbnail_refs(ids)
    learner.begin_environment("meadow_summer")
    learner_split.begin_environment("meadow_summer")
    meta = [FrameMeta(id=i, stamp=float(i), env="meadow_summer") for i in range(len(images))]

    def keyframes_whole():
        for s, img, m in zip(seen, images, meta):
            embed_frames(snap.model, s[None])
            learner.push(img, m)

    def keyframes_split():
        for s, m in zip(seen, meta):
            feats, _ = cache.describe(snap, s[None])
            learner_split.push_features(feats[0], m)
            cache.put(db, m.id, feats[0])

    def slice_thumbnails():
        embed_frames(snap.model, db.read_thumbnails(refs))

    def slice_cached():
        got = cache.get(db, ids)
        cache.describe_features(snap, np.stack([got[k] for k in ids]))

    rows = {"keyframe_whole": [], "keyframe_split": [], "slice_thumbnails": [], "slice_cached": []}
    for rep in range(args.repeats):
        pairs = [("keyframe_whole", keyframes_whole), ("keyframe_split", keyframes_split),
                 ("slice_thumbnails", slice_thumbnails), ("slice_cached", slice_cached)]
        if rep % 2:  # alternate which of each pair goes first
            pairs = [pairs[1], pairs[0], pairs[3], pairs[2]]
        for name, fn in pairs:
            n = len(images) if name.startswith("keyframe") else 1
            rows[name].append(cpu(fn) / n)
    out = {"platform": platform.platform(), "torch_threads": 1, "repeats": args.repeats,
           "keyframes": len(images), "slice_keyframes": batch,
           "model": {k: p[k] for k in ("model.backbone", "model.input_height", "model.input_width",
                                       "model.freeze_stages", "training.store")},
           "cache_bytes_per_keyframe": cache.nbytes // max(len(cache), 1)}
    for what, split, whole in (("keyframe", "keyframe_split", "keyframe_whole"),
                               ("slice", "slice_cached", "slice_thumbnails")):
        ratio = np.array(rows[split]) / np.array(rows[whole])
        out[what] = {"whole_cpu_s": np.median(rows[whole]).round(4).item(),
                     "split_cpu_s": np.median(rows[split]).round(4).item(),
                     "split_over_whole_median": round(float(np.median(ratio)), 3),
                     "split_over_whole_range": [round(float(ratio.min()), 3), round(float(ratio.max()), 3)]}
        print(f"{what}: whole {out[what]['whole_cpu_s'] * 1e3:.1f} ms CPU, split {out[what]['split_cpu_s'] * 1e3:.1f} "
              f"ms CPU; split / whole median {out[what]['split_over_whole_median']:.3f} "
              f"(range {out[what]['split_over_whole_range'][0]:.3f}-{out[what]['split_over_whole_range'][1]:.3f}, "
              f"{args.repeats} repeats)")
    print(f"cache: {out['cache_bytes_per_keyframe']} bytes per keyframe; reembed.trunk_cache_mb "
          f"{p['reembed.trunk_cache_mb']} holds {p['reembed.trunk_cache_mb'] * 2**20 // out['cache_bytes_per_keyframe']} "
          "keyframes")
    if args.json:
        write_json(args.json, out, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
