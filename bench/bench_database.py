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
descriptors themselves take (N x dim x 4 bytes) and the rest (per-keyframe
columns, indexes' id/stamp arrays, allocator slack), and of that rest what the
database's own columns hold (``KeyframeDatabase.bookkeeping_bytes``, allocated
capacity); the bytes that went to the
store instead of RAM; the time of a node-state save (``trainer.write_state``:
the database's arrays + a tiny learner, the store fsynced, no copy), of the
same save once more, and of loading the database part back in a fresh store
handle (checkpoint read + every keyframe checked and re-added to its index;
queries are answered from then on, exactly until the index's background build
of its approximate structure ends: ``approximate_index_ready_s``),
each also split into its parts (``save_parts_s``: arrays taken, store
fsynced, state file written; ``load_parts_s``: checkpoint read and digest,
database built from the arrays).

Each dim's state file and store (gigabytes) are deleted as soon as that dim
is measured, and the folder the bench made at the end (also on Ctrl-C or
SIGTERM); with ``--dir`` the folder itself is kept.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_database [--keyframes 100000] [--dims 64,1024]
        [--features 500] [--dir /tmp/x] [--json out.json]
"""

from __future__ import annotations

import argparse
import gc
import platform
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from airloop_core.checkpoint import load_checkpoint
from airloop_core.verification import LocalFeatures
from airloop_ros.settings import validate
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.storage.keyframe_store import KeyframeStore, remove_unreferenced
from airloop_ros.pipeline.training.state_file import write_state
from airloop_ros.testing import TINY
from airloop_ros.testing.synthetic import place_image
from airloop_ros.pipeline.training.learner_setup import learner_from_params
from bench.process_memory import rss_mib
from bench.results import write_json

SIZES = {64: (60, 80), 1024: (120, 160)}




def orb(n: int, rng) -> LocalFeatures:
    return LocalFeatures("orb", (rng.random((n, 2), np.float32) * 100).astype(np.float32),
                         rng.integers(0, 256, (n, 32), np.uint8), (120, 160),
                         depth=rng.random(n, np.float32), colours=rng.integers(0, 256, (n, 3), np.uint8),
                         white=np.ones(3, np.float32))


def one(dim: int, args, folder: Path) -> dict:
    rng = np.random.default_rng(dim)
    state = folder / f"state_{dim}.ckpt"
    gc.collect()
    base = rss_mib()[0]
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
    t = time.perf_counter()
    if args.wait_built:
        db.wait_built()  # the approximate index built in the background: part of the RAM a node holds
    build_wait_s = time.perf_counter() - t
    del jpegs, feats
    gc.collect()
    grown = rss_mib()[0] - base
    n = args.keyframes
    columns = db.bookkeeping_bytes()
    desc_mib = n * dim * 4 / 2**20
    p = validate(TINY)
    learner_state = learner_from_params(p).state_dict(include_memory=False)
    saves, save_parts = [], []
    for _ in range(2):  # the trainer's save order (Trainer.save)
        t = time.perf_counter()
        arrays = db.state_arrays(extra={"next_keyframe_id": n, "environment": "default"})
        t1 = time.perf_counter()
        length = int(arrays["store_length"])
        store = db.persist_store(state, length)
        arrays["store_id"] = np.array(store.id)
        t2 = time.perf_counter()
        write_state(str(state), learner_state, arrays)
        db.continue_in(store, length)
        remove_unreferenced(state, store.id)
        saves.append(time.perf_counter() - t)
        save_parts.append({"arrays": round(t1 - t, 2), "store_fsync": round(t2 - t1, 2),
                           "state_file": round(saves[-1] - (t2 - t), 2)})
        del arrays
    store_bytes = db.store.length
    state_bytes = state.stat().st_size
    db.close_store()
    del db
    gc.collect()
    t = time.perf_counter()  # KeyframeDatabase.load of a node state, in its two parts
    arrays = load_checkpoint(state)["database"]
    t1 = time.perf_counter()
    back, _ = KeyframeDatabase.from_arrays(arrays, str(state), state_path=state)
    load_s = time.perf_counter() - t  # from here queries are answered (exactly, until an approximate index is built)
    ready_s = None
    if args.wait_built:
        back.wait_built()
        ready_s = round(time.perf_counter() - t, 2)
    del arrays
    ok = len(back) == n and back.features(n - 1) is not None if args.features else len(back) == n
    back.thumbnails([0, n - 1])
    back.close_store()
    del back
    remove_unreferenced(state, None)  # gigabytes: gone before the next dim
    state.unlink()
    return {"dim": dim, "keyframes": n, "features_per_keyframe": args.features, "build_s": round(build_s, 1),
            "build_background_wait_s": round(build_wait_s, 2),
            "rss_growth_mib": round(grown, 1), "descriptor_mib": round(desc_mib, 1),
            "rest_mib": round(grown - desc_mib, 1), "rss_bytes_per_keyframe": round(grown * 2**20 / n),
            "database_columns_bytes_per_keyframe": round(columns / n),
            "store_mib_on_disk": round(store_bytes / 2**20, 1), "state_file_mib": round(state_bytes / 2**20, 1),
            "save_s": [round(s, 2) for s in saves], "save_parts_s": save_parts, "load_s": round(load_s, 2),
            "load_parts_s": {"checkpoint_read": round(t1 - t, 2), "from_arrays": round(load_s - (t1 - t), 2)},
            "approximate_index_ready_s": ready_s, "loaded_ok": bool(ok)}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_database", description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=100_000)
    ap.add_argument("--dims", default="64,1024")
    ap.add_argument("--features", type=int, default=500)
    ap.add_argument("--distinct", type=int, default=256)
    ap.add_argument("--dir", type=Path, default=None, help="where the states go (default: a temporary folder)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-wait-built", dest="wait_built", action="store_false",
                    help="do not wait for the indexes' background builds (RSS then holds what was built so far)")
    args = ap.parse_args()
    folder = args.dir or Path(tempfile.mkdtemp(prefix="bench_database_"))
    folder.mkdir(parents=True, exist_ok=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # SIGTERM unwinds too: the cleanup below runs
    rows = []
    try:
        for dim in (int(d) for d in args.dims.split(",")):
            r = one(dim, args, folder)
            rows.append(r)
            print(f"dim {dim}, {r['keyframes']} keyframes, {r['features_per_keyframe']} features each: RSS +"
                  f"{r['rss_growth_mib']} MiB (descriptors {r['descriptor_mib']}, rest {r['rest_mib']}; "
                  f"{r['rss_bytes_per_keyframe']} B/keyframe, database columns "
                  f"{r['database_columns_bytes_per_keyframe']} B/keyframe); store on disk {r['store_mib_on_disk']} MiB, "
                  f"state file {r['state_file_mib']} MiB; save {r['save_s']} s {r['save_parts_s']}, load {r['load_s']} s "
                  f"{r['load_parts_s']}, approximate index ready at {r['approximate_index_ready_s']} s", flush=True)
    finally:
        for dim in (int(d) for d in args.dims.split(",")):  # an interrupted dim's state and store
            state = folder / f"state_{dim}.ckpt"
            remove_unreferenced(state, None)
            state.unlink(missing_ok=True)
        if args.dir is None:
            shutil.rmtree(folder, ignore_errors=True)
    if args.json:
        write_json(args.json, {"platform": platform.platform(), "rows": rows})


if __name__ == "__main__":
    main()
