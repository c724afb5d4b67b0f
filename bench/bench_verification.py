"""Benchmark the geometric verifier on retrieval-like pairs of the synthetic world.

Per seed, the procedural world is rendered (``bags_tools.synth.world``); local
features are extracted once per frame (as the node does per keyframe). Pairs
(query = newer frame, match = older frame, at least ``--min-gap-s`` apart, as
the node's temporal exclusion) are drawn as a retriever would surface them:

- for every ``--query-stride``-th frame, its ``--top-k`` most similar older
  frames by a thumbnail descriptor (16x12 grey, zero-mean cosine) over the
  whole run (any environment: hard negatives are look-alike places), plus
- the frame at the nearest ground-truth pose if it is a true revisit (what a
  good retriever should return).

A pair is a TRUE REVISIT when both frames are of the same place (the meadow
environments share one layout, so cross-condition pairs count; city and
forest are places of their own) and the body positions are within
``--revisit-m`` and the headings within ``--revisit-deg``. An accepted pair
is CORRECT when it is of one place and its pose is within 0.5 m and 5 degrees
of the ground truth ``relative_pose(pose_match, pose_query)`` (body frames).
Recall is also given per kind of revisit: same environment, and across
conditions (another meadow environment).

Reported, RGB-D (depth at the match) and monocular (the same pairs with depth
dropped): acceptance precision (correct / accepted) and recall (correct true
revisits / true revisits), pose error median / p95 of accepted pairs
(monocular: rotation, and the angle of the translation direction when the
true baseline exceeds 0.5 m), the normalised estimation error squared
(NEES, the Mahalanobis error under the reported covariance; chi-square with 6
dof has median 5.35) for RGB-D, time per verification (wall and CPU, median /
p99) on one thread, feature extraction time and feature record size.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_verification [--seeds 10,11,12] [--json out.json]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from airloop_core.geometry import (  # noqa: E402
    matrix_rotation_angle_deg,
    pose_to_matrix,
    relative_pose,
    wrap_angle_deg,
    yaw_from_quat,
)
from airloop_core.verification import FeatureConfig, FeatureExtractor, Verifier, VerifierConfig  # noqa: E402
from bags_tools.synth import world  # noqa: E402
from bags_tools.synth.mounting import MOUNT  # noqa: E402
from bench.results import write_json  # noqa: E402

POS_TOL_M, ROT_TOL_DEG = 0.5, 5.0


def thumbnail(image: np.ndarray) -> np.ndarray:
    g = cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), (16, 12), interpolation=cv2.INTER_AREA).astype(np.float32)
    g = g.ravel() - g.mean()
    return g / max(float(np.linalg.norm(g)), 1e-6)




def draw_pairs(poses, stamps, thumbs, args, rng):
    yaw = np.degrees(yaw_from_quat(poses[:, 3:]))
    n = len(poses)
    pairs = set()
    for q in range(0, n, args.query_stride):
        older = np.flatnonzero(stamps <= stamps[q] - args.min_gap_s)
        if older.size == 0:
            continue
        sim = thumbs[older] @ thumbs[q]
        for m in older[np.argsort(-sim)[: args.top_k]]:
            pairs.add((q, int(m)))
        d = np.linalg.norm(poses[older, :2] - poses[q, :2], axis=1)
        dy = np.abs(wrap_angle_deg(yaw[older] - yaw[q]))
        ok = (d <= args.revisit_m) & (dy <= args.revisit_deg)
        if ok.any():
            pairs.add((q, int(older[ok][np.argmin(d[ok])])))
    pairs = sorted(pairs)
    if args.max_pairs_per_seed and len(pairs) > args.max_pairs_per_seed:
        pick = rng.choice(len(pairs), args.max_pairs_per_seed, replace=False)
        pairs = [pairs[i] for i in sorted(pick)]
    return pairs


def is_revisit(pose_q, pose_m, args) -> bool:
    """Same-place pairs only: callers check the place."""
    d = np.linalg.norm(pose_q[:2] - pose_m[:2])
    dy = abs(wrap_angle_deg(np.degrees(yaw_from_quat(pose_q[3:]) - yaw_from_quat(pose_m[3:]))))
    return bool(d <= args.revisit_m and dy <= args.revisit_deg)


def timed_verify(verifier, fq, fm, K):
    c0 = time.process_time()
    r = verifier.verify(fq, fm, K)
    return r, time.process_time() - c0


def evaluate_pair(res, pose_q, pose_m):
    gt = pose_to_matrix(relative_pose(pose_m, pose_q))
    E = np.linalg.inv(gt) @ res.T_match_query
    row = {"t_err_m": float(np.linalg.norm(E[:3, 3])), "r_err_deg": matrix_rotation_angle_deg(E[:3, :3])}
    baseline = float(np.linalg.norm(gt[:3, 3]))
    row["baseline_m"] = baseline
    if res.mode == "mono":
        t = res.T_match_query[:3, 3]
        row["dir_err_deg"] = float("nan") if not np.any(t) else float(np.degrees(np.arccos(np.clip(t @ gt[:3, 3] / max(baseline, 1e-9)
                                                                / max(np.linalg.norm(t), 1e-9), -1, 1))))
    else:
        delta = np.r_[E[:3, 3], cv2.Rodrigues(E[:3, :3])[0].ravel()]
        row["nees"] = float(delta @ np.linalg.solve(res.covariance, delta))
    return row


def stats(values, q=(50, 95)):
    v = np.asarray(values, float)
    if v.size == 0:
        return None
    return [round(float(np.percentile(v, p)), 4) for p in q]


def summarise(rows, mode):
    acc = [r for r in rows if r["accepted"]]
    rev = [r for r in rows if r["revisit"]]
    out = {"pairs": len(rows), "true_revisits": len(rev), "accepted": len(acc),
           "rejected_by_reason": dict(Counter(r["reason"] for r in rows if not r["accepted"]))}
    if mode == "rgbd":
        correct = [r for r in acc if r["t_err_m"] <= POS_TOL_M and r["r_err_deg"] <= ROT_TOL_DEG]
        out["accepted_mono_fallback"] = sum(r["mode"] == "mono" for r in acc)
        acc_rgbd = [r for r in acc if r["mode"] == "rgbd" and r["same_place"]]
        out["t_err_m_median_p95"] = stats([r["t_err_m"] for r in acc_rgbd])
        out["r_err_deg_median_p95"] = stats([r["r_err_deg"] for r in acc_rgbd])
        out["nees_median"] = stats([r["nees"] for r in acc_rgbd], (50,))
        # a mono fallback is correct when its rotation is (no metric translation to check)
        correct += [r for r in acc if r["mode"] == "mono" and r["r_err_deg"] <= ROT_TOL_DEG]
    else:
        correct = [r for r in acc if r["r_err_deg"] <= ROT_TOL_DEG]
        out["r_err_deg_median_p95"] = stats([r["r_err_deg"] for r in acc if r["same_place"]])
        out["dir_err_deg_median_p95 (baseline > 0.5 m, translation given)"] = stats(
            [r["dir_err_deg"] for r in acc if r["same_place"] and r["baseline_m"] > 0.5
             and np.isfinite(r["dir_err_deg"])])
    ids = {id(r) for r in correct}
    out["correct"] = len(correct)
    out["precision"] = round(len(correct) / len(acc), 4) if acc else None
    out["recall"] = round(sum(id(r) in ids for r in rev) / len(rev), 4) if rev else None
    out["accepted_non_revisits"] = sum(not r["revisit"] for r in acc)
    out["accepted_other_place"] = sum(not r["same_place"] for r in acc)
    for kind, pick in (("same_env", lambda r: not r["cross_condition"]), ("cross_condition", lambda r: r["cross_condition"])):
        sub = [r for r in rev if pick(r)]
        out[f"recall_{kind}"] = [sum(id(r) in ids for r in sub), len(sub)]
    times = [r["cpu_s"] for r in rows]
    out["cpu_ms_median_p99"] = [round(1e3 * x, 2) for x in stats(times, (50, 99))]
    out["wall_ms_median_p99"] = [round(1e3 * x, 2) for x in stats([r["wall_s"] for r in rows], (50, 99))]
    return out


def run_seed(seed, args, extractor, verifier, rng):
    recs = list(world.generate(seed, environments=args.envs, frames_per_env=args.frames_per_env))
    # the camera's own poses: the verifier's default mounting (a monocular translation stays a direction)
    poses = np.array([MOUNT.camera_pose(r.pose) for r in recs])
    places = [r.extra["place"] for r in recs]
    envs = [r.env for r in recs]
    stamps = np.array([r.stamp for r in recs])
    K = recs[0].K
    feats, ext_cpu = [], []
    for r in recs:
        c0 = time.process_time()
        feats.append(extractor.extract(r.image, r.depth))
        ext_cpu.append(time.process_time() - c0)
    thumbs = np.stack([thumbnail(r.image) for r in recs])
    pairs = draw_pairs(poses, stamps, thumbs, args, rng)
    rows = {"rgbd": [], "mono": []}
    for q, m in pairs:
        same_place = places[q] == places[m]
        revisit = same_place and is_revisit(poses[q], poses[m], args)
        for mode in ("rgbd", "mono"):
            fq, fm = feats[q], feats[m]
            if mode == "mono":
                fq = dataclasses.replace(fq, depth=None)  # colour kept: a monocular camera has it
                fm = dataclasses.replace(fm, depth=None)
            res, cpu = timed_verify(verifier, fq, fm, K)
            row = {"seed": seed, "q": q, "m": m, "revisit": revisit, "same_place": same_place,
                   "cross_condition": envs[q] != envs[m], "accepted": res.accepted, "reason": res.reason,
                   "mode": res.mode, "inliers": res.inliers, "inlier_ratio": res.inlier_ratio,
                   "rmse_px": res.reprojection_rmse_px, "coverage": res.coverage,
                   "depth_consistency": res.depth_consistency, "colour_consistency": res.colour_consistency,
                   "wall_s": res.time_s, "cpu_s": cpu}
            if res.T_match_query is not None and same_place:
                row.update(evaluate_pair(res, poses[q], poses[m]))
            elif res.T_match_query is not None:  # no common frame: wrong by definition
                row.update({"t_err_m": float("inf"), "r_err_deg": float("inf"), "baseline_m": float("inf"),
                            "dir_err_deg": float("inf"), "nees": float("inf")})
            if res.T_match_query is not None:
                sd = np.sqrt(np.diag(res.covariance))
                row["sd_t_max"] = float(sd[:3].max())
                row["sd_r_max_deg"] = float(np.degrees(sd[3:].max()))
            rows[mode].append(row)
    sizes = [f.nbytes for f in feats]
    return rows, ext_cpu, sizes, len(recs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_verification",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="10,11,12", help="world seeds (the tests use 0 and 1)")
    ap.add_argument("--envs", default=",".join(world.DEFAULT_ENVIRONMENTS))
    ap.add_argument("--frames-per-env", type=int, default=500)
    ap.add_argument("--query-stride", type=int, default=4)
    ap.add_argument("--top-k", type=int, default=3)
    ap.add_argument("--min-gap-s", type=float, default=10.0)
    ap.add_argument("--revisit-m", type=float, default=2.5)
    ap.add_argument("--revisit-deg", type=float, default=25.0)
    ap.add_argument("--max-pairs-per-seed", type=int, default=600)
    ap.add_argument("--kind", default=None, help="feature kind (default: FeatureConfig's)")
    ap.add_argument("--n-features", type=int, default=None)
    ap.add_argument("--detect-width", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a VerifierConfig field (repeatable), e.g. --set min_inliers=30")
    ap.add_argument("--json", default=None, help="write the summary here")
    ap.add_argument("--dump", default=None, help="write every pair's row here (JSON)")
    args = ap.parse_args(argv)
    args.envs = [e for e in args.envs.split(",") if e]
    cv2.setNumThreads(1)
    fc = {k: v for k, v in (("kind", args.kind), ("n_features", args.n_features),
                            ("detect_width", args.detect_width)) if v is not None}
    feature_cfg = FeatureConfig(**fc)
    overrides = {}
    for item in args.set:
        key, _, val = item.partition("=")
        if key not in {f.name for f in dataclasses.fields(VerifierConfig)}:
            raise SystemExit(f"unknown VerifierConfig field {key!r}")
        overrides[key] = json.loads(val)
    vcfg = VerifierConfig(**overrides)
    extractor, verifier = FeatureExtractor(feature_cfg), Verifier(vcfg)
    rng = np.random.default_rng(0)
    all_rows = {"rgbd": [], "mono": []}
    ext_cpu, sizes, frames = [], [], 0
    t0 = time.perf_counter()
    for seed in (int(s) for s in args.seeds.split(",")):
        rows, e, s, n = run_seed(seed, args, extractor, verifier, rng)
        for k in all_rows:
            all_rows[k] += rows[k]
        ext_cpu += e
        sizes += s
        frames += n
    summary = {
        "machine": f"{platform.processor() or platform.machine()}, opencv {cv2.__version__}, 1 thread",
        "seeds": args.seeds, "envs": args.envs, "frames": frames, "image_size": list(world.DEFAULT_SIZE),
        "features": dataclasses.asdict(feature_cfg),
        "verifier_overrides": overrides,
        "extract_cpu_ms_median_p99": [round(1e3 * x, 2) for x in stats(ext_cpu, (50, 99))],
        "feature_record_bytes_median_max (with depth)": [int(np.median(sizes)), int(np.max(sizes))],
        "rgbd": summarise(all_rows["rgbd"], "rgbd"),
        "mono": summarise(all_rows["mono"], "mono"),
        "bench_wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary, indent=1))
    if args.json:
        write_json(args.json, summary)
    if args.dump:
        write_json(args.dump, all_rows, indent=None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
