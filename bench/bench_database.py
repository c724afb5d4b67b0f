"""RAM per keyframe of the keyframe database, and saving / loading a 1e5-keyframe node state.

Builds a :class:`KeyframeDatabase` of ``--keyframes`` keyframes in this
process, as a node with ``state_path`` holds it (a named
:class:`KeyframeStore` beside the state file from the start), for the
descriptor dims in ``--dims`` (64: the tiny backbone the tests use; 1024: the
node's default). Per keyframe: a pose, a synthetic JPEG thumbnail at the
dim's model input size (``--distinct`` different images reused round-robin),
and ``--features`` ORB features (keypoints, descriptors, depth, colours; 0 for
none; the node's default is up to 500) for every keyframe.

Reported per dim: RSS growth (VmRSS) over the build, divided into what the
descriptors themselves take (N x dim x 4 bytes) and the rest (records,
offsets, indexes' id/stamp arrays); the bytes that went to the store instead
of RAM; the time of a node-state save (``trainer.write_state``: the
database's arrays + a tiny learner, the store fsynced, no copy), of the same
save once more, and of loading the database part back in a fresh store handle
(checkpoint read + every keyframe re-added to its index).

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_database.py [--keyframes 100000] [--dims 64,1024]
        [--features 500] [--dir /tmp/x] [--json out.json]
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from airloop_core.verification import LocalFeatures  # noqa: E402
from airloop_ros.database import KeyframeDatabase  # noqa: E402
from airloop_ros.keyframe_store import KeyframeStore, remove_unreferenced  # noqa: E402
from airloop_ros.params import validate  # noqa: E402
from airloop_ros.testing import TINY  # noqa: E402
from airloop_ros.testing.synthetic import place_image  # noqa: E402
from airloop_ros.trainer import learner_from_params, write_state  # noqa: E402

SIZES = {64: (60, 80), 1024: (120, 160)}


def rss_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def orb(n: int, rng) -> LocalFeatures:
    return LocalFeatures("orb", (rng.random((n, 2), np.float32) * 100).astype(np.float32),
                         rng.integers(0, 256, (n, 32), np.uint8), (120, 160),
                         depth=rng.random(n, np.float32), colours=rng.integers(0, 256, (n, 3), np.uint8),
                         white=np.ones(3, np.float32))


def one(dim: int, args, folder: Path) -> dict:
    rng = np.random.default_rng(dim)
    state = folder / f"state_{dim}.ckpt"
    gc.collect()
    base = rss_mib()
    db = KeyframeDatabase(dim, True, 90, True, store=KeyframeStore.create(state))
    jpegs = [db.make_thumbnail(place_image(i, i % 3, SIZES.get(dim, (120, 160))))[0] for i in range(args.distinct)]
    feats = [orb(args.features, rng) for _ in range(8)] if args.features else []
    t0 = time.perf_counter()
    chunk = 4096
    for start in range(0, args.keyframes, chunk):
        vecs = rng.standard_normal((min(chunk, args.keyframes - start), dim)).astype(np.float32)
        for j, v in enumerate(vecs):
            i = start + j
            db.add(i, (i + 1) * 10**8, "default", np.array([i * 0.5, 0, 0, 0, 0, 0, 1.0]), "camera", v, 0, None,
                   jpegs[i % len(jpegs)])
            if feats:
                db.set_features(i, feats[i % len(feats)])
    build_s = time.perf_counter() - t0
    del jpegs, feats
    gc.collect()
    grown = rss_mib() - base
    n = args.keyframes
    desc_mib = n * dim * 4 / 2**20
    p = validate(TINY)
    learner_state = learner_from_params(p).state_dict(include_memory=False)
    saves = []
    for _ in range(2):
        t = time.perf_counter()
        arrays = db.state_arrays(extra={"next_keyframe_id": n, "environment": "default"})
        length = int(arrays["store_length"])
        store = db.persist_store(state, length)
        arrays["store_id"] = np.array(store.id)
        write_state(str(state), learner_state, arrays)
        db.continue_in(store, length)
        remove_unreferenced(state, store.id)
        saves.append(time.perf_counter() - t)
        del arrays
    store_bytes = db.store.length
    state_bytes = state.stat().st_size
    db.close_store()
    del db
    gc.collect()
    t = time.perf_counter()
    back, _ = KeyframeDatabase.load(state)
    load_s = time.perf_counter() - t
    ok = len(back) == n and back.features(n - 1) is not None if args.features else len(back) == n
    back.thumbnails([0, n - 1])
    back.close_store()
    return {"dim": dim, "keyframes": n, "features_per_keyframe": args.features, "build_s": round(build_s, 1),
            "rss_growth_mib": round(grown, 1), "descriptor_mib": round(desc_mib, 1),
            "rest_mib": round(grown - desc_mib, 1), "rss_bytes_per_keyframe": round(grown * 2**20 / n),
            "store_mib_on_disk": round(store_bytes / 2**20, 1), "state_file_mib": round(state_bytes / 2**20, 1),
            "save_s": [round(s, 2) for s in saves], "load_s": round(load_s, 2), "loaded_ok": bool(ok)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=100_000)
    ap.add_argument("--dims", default="64,1024")
    ap.add_argument("--features", type=int, default=500)
    ap.add_argument("--distinct", type=int, default=256)
    ap.add_argument("--dir", type=Path, default=None, help="where the states go (default: a temporary folder)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    folder = args.dir or Path(tempfile.mkdtemp(prefix="bench_database_"))
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for dim in (int(d) for d in args.dims.split(",")):
            r = one(dim, args, folder)
            rows.append(r)
            print(f"dim {dim}, {r['keyframes']} keyframes, {r['features_per_keyframe']} features each: RSS +"
                  f"{r['rss_growth_mib']} MiB (descriptors {r['descriptor_mib']}, rest {r['rest_mib']}; "
                  f"{r['rss_bytes_per_keyframe']} B/keyframe); store on disk {r['store_mib_on_disk']} MiB, "
                  f"state file {r['state_file_mib']} MiB; save {r['save_s']} s, load {r['load_s']} s", flush=True)
    finally:
        if args.dir is None:
            shutil.rmtree(folder, ignore_errors=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"platform": platform.platform(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
