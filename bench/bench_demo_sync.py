"""``make demo``'s world through the engine in-process, one frame at a time: learning vs frozen without CPU contention.

Why: in ``bench.bench_demo`` (real time, real ROS processes) the learning node scores below
the frozen one. Its suspects are CPU contention (the learning node drops verification jobs),
queries and stored keyframes described by different model versions while re-embedding catches
up, and the training itself. This bench takes the first two away: the same world, the same
synthetic preset and engine, but before the next frame is submitted the worker has processed the
frame, verification has finished, the trainer has spent the steps the keyframe earned
(``training.steps_per_keyframe``) and, with ``--sync-reembed`` (default), the database has been
re-embedded with the query model. Nothing can be dropped for lack of CPU, and every query meets a
database of its own model version. If learning still scores below frozen here, the training
itself is what costs; if not, the real-time node's deficit is its scheduling.

Scored like ``bench.bench_demo`` (``airloop_ros.replay.scoring.evaluate`` / ``evaluate_verified``, the
preset's exclusion), paired over world seeds with a Student-t 95 % interval. Also reported: the
share of candidates whose match descriptor's model version differs from the query's.

``--oracle`` adds a third node per seed whose descriptors come from the ground-truth pose
(:class:`GroundTruthDescriptor`), everything else as the frozen node: retrieval that cannot miss a
loop, so its score is what verification and publication allow, the ceiling a better learned
descriptor could approach in this world (oracle minus frozen, paired, is reported).

Every run also probes a gate matched by share (:func:`gate_probe`): the learning node's final
descriptors gated at the threshold that passes the same share of candidate pairs as the frozen
node's ``retrieval.min_similarity`` does on its own descriptors
(:mod:`airloop_core.similarity_gate`), with the revisits it keeps and the verification work it hands
on, beside the fixed gate's.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_demo_sync [--seeds 51 52 53]
        [--no-sync-reembed] [--oracle] [--odom-noise 1.0] [--node-param KEY:=VALUE ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import yaml

from airloop_core.geometry import yaw_from_quat
from airloop_core.images import DepthImage
from airloop_core.metrics.paired import paired_difference
from airloop_ros.pipeline.engine import Engine
from airloop_ros.replay.bag_replay import PRESET, Match
from airloop_ros.replay.scoring import (
    EXCLUDE_N,
    EXCLUDE_S,
    GT_DIST_M,
    GT_YAW_DEG,
    evaluate,
    evaluate_verified,
    matched_gate,
    retrieval_recall,
)
from airloop_ros.settings import read_params_file
from airloop_ros.testing import wait_for, wait_settled
from bags_tools.synth import world
from bags_tools.synth.mounting import MOUNT
from bench.bench_demo import (
    FROZEN,
    LEARNING,
    METRICS,
    env_mean,
    env_scores,
    learning_minus_frozen,
    paired,
    tables,
    verdict,
)
from bench.results import write_json
from bench.seed_runs import node_params

ENVS = ["meadow_summer", "meadow_winter", "city"]
FRAMES = 240
TIMEOUT_S = 600.0
# (key, label): the final database's retrieval before verification (airloop_ros.replay.scoring.retrieval_recall)
RETRIEVAL = (("retrieval_recall_at_1", "retr. R@1"), ("retrieval_recall_at_k", "retr. R@top_k"),
             ("retrieval_retrievable", "retr. top_k >= min sim"))
# retrieval.min_similarity values the final database is also scored at (retrievable share)
THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(21))
ORACLE = "oracle"


class GroundTruthDescriptor:
    """Unit descriptors of ground-truth poses whose cosine similarity falls with pose distance.

    Random Fourier features (Rahimi & Recht 2007) of z = (x / s, y / s, rho cos(yaw), rho sin(yaw)):
    d = normalise(cos(W z + b)), W ~ N(0, 1), b ~ U(0, 2 pi), so d_a . d_b ~ exp(-|z_a - z_b|^2 / 2).
    s and rho put a pose ``boundary_m`` metres or ``boundary_deg`` degrees away (the demo's
    ground-truth rule) at similarity ``at_boundary`` (the node's retrieval.min_similarity), so the
    gate passes the true loops and the nearest poses rank first.
    """

    def __init__(self, dim: int, seed: int, boundary_m: float = GT_DIST_M, boundary_deg: float = GT_YAW_DEG,
                 at_boundary: float = 0.8):
        rng = np.random.default_rng([seed, 7])
        self.w = rng.standard_normal((dim, 4))
        self.b = rng.uniform(0.0, 2 * np.pi, dim)
        u = np.sqrt(-2.0 * np.log(at_boundary))
        self.s = boundary_m / u
        self.rho = u / (2.0 * np.sin(np.radians(boundary_deg) / 2.0))

    def __call__(self, pose7) -> np.ndarray:
        pose7 = np.asarray(pose7, dtype=np.float64)
        yaw = float(yaw_from_quat(pose7[3:7]))
        z = np.array([pose7[0] / self.s, pose7[1] / self.s, self.rho * np.cos(yaw), self.rho * np.sin(yaw)])
        d = np.cos(self.w @ z + self.b)
        return (d / np.linalg.norm(d)).astype(np.float32)


def _use_ground_truth(eng: Engine, gt: dict, seed: int) -> None:
    """Make the engine's worker describe each keyframe by its ground-truth pose (the oracle node)."""
    w = eng.worker
    describe = GroundTruthDescriptor(eng.db.dim, seed)
    current = {}
    process = w._process

    def _process(f):
        current["ns"] = f.stamp_ns
        return process(f)

    w._process = _process
    w.trunk = None   # describe through embed, below
    w.embed = lambda snap, images: describe(gt[current["ns"]][1])[None]


def _trainer_settled(eng: Engine) -> bool:
    """The keyframes pushed so far are in the memory and their steps spent (none in flight)."""
    tr = eng.trainer

    def owed() -> bool:
        return bool(len(eng._pushes)) or (eng.config.training.enabled and tr.training_error is None
                                          and tr.schedule.due)
    if owed():
        return False
    # a barrier through the trainer's command queue: any step begun before it has ended
    tr.submit(lambda: None).result(timeout=TIMEOUT_S)
    return not owed()


def _reembed_settled(eng: Engine) -> bool:
    r = eng.retrieval
    with r.lock:
        newest = r.query.version
        behind = r.db.lag(newest)
    return not eng.reembedder.due() and not behind.get("behind", 0)


def run_node(seed: int, learning: bool, params: dict, sync_reembed: bool, odom_noise: float = 1.0,
             oracle: bool = False) -> dict:
    p = dict(params)
    p["training.enabled"] = learning and not oracle
    # the world's camera mount: a node reads it from the bag's /tf_static, the engine alone from here
    p["verification.body_T_camera"] = MOUNT.body_T_camera_pose7
    eng = Engine(p)
    gt: dict[int, tuple[str, np.ndarray]] = {}
    if oracle:
        _use_ground_truth(eng, gt, seed)
    cands = []
    eng.on_candidate = cands.append
    t0, cpu0 = time.monotonic(), time.process_time()
    eng.start()
    env = None
    try:
        for r in world.generate(seed, ENVS, FRAMES, odom_noise=odom_noise):
            ns = int(round(r.stamp * 1e9))
            gt[ns] = (r.env, np.asarray(r.pose, dtype=np.float64))
            if r.env != env:
                env = r.env
                eng.begin_environment(env)
                h, w = r.image.shape[:2]
                assert eng.set_camera_info(r.K, w, h)
            eng.submit_pose(ns, r.extra["odom_pose"], r.extra["odom_pose_covariance"])
            eng.submit_depth(ns, DepthImage(r.depth, np.isfinite(r.depth) & (r.depth > 0)))
            eng.submit_image(ns, "camera", r.image)
            wait_settled(eng, TIMEOUT_S, "worker processed the frame")
            if eng.verifier is not None:
                wait_for(lambda: eng.verifier.pending() == 0, TIMEOUT_S, "verification finished")
            wait_for(lambda: _trainer_settled(eng), TIMEOUT_S, "trainer spent the keyframe's steps")
            if learning and sync_reembed:
                wait_for(lambda: _reembed_settled(eng), TIMEOUT_S, "database re-embedded")
        with eng.retrieval.lock:
            db = eng.db
            kfs = [(rec.stamp_ns, rec.env) for rec in (db.record(k) for k in db.ids())]
            arrays = db.state_arrays()
            desc_at = dict(zip(arrays["stamps_ns"].tolist(), arrays["descriptors"]))
            versions = set(arrays["model_versions"].tolist())
        counts = eng.stats.counts()
        version = eng.learner_version()
    finally:
        eng.stop(final_save=False)
    kf_gt = [(ns, e, gt[ns][1]) for ns, e in kfs if ns in gt]
    matches = [Match(c.query_stamp_ns, c.match_stamp_ns, c.similarity, c.verified,
                     None if c.relative_pose is None else tuple(c.relative_pose)) for c in cands]
    cand = evaluate(kf_gt, matches, -1.0, GT_DIST_M, GT_YAW_DEG, EXCLUDE_S, EXCLUDE_N)
    ver = evaluate_verified(matches, gt, GT_DIST_M, GT_YAW_DEG)
    per_env = env_scores(cand, ver, ENVS)
    # what the final model's retrieval offers verification over the same keyframes (one model
    # version for all with --sync-reembed; the learning node's is the model it ended with)
    retr = retrieval_recall(kf_gt, np.stack([desc_at[ns] for ns, _, _ in kf_gt]), p["verification.top_k"],
                            p["retrieval.min_similarity"], GT_DIST_M, GT_YAW_DEG, EXCLUDE_S, EXCLUDE_N, THRESHOLDS)
    for env in ENVS:
        per_env[env].update({f"retrieval_{k}": v for k, v in retr.get(env, {}).items() if k != "revisits"})
    mixed = sum(c.match_model_version != c.model_version for c in cands)
    return {"images": counts.get("images", 0), "frames": len(gt), "frames_missing": 0,
            "dropped": {k[len("dropped."):]: v for k, v in counts.items() if k.startswith("dropped.") and v},
            "keyframes": len(kf_gt), "model_version": version, "train_steps": counts.get("train_steps", 0),
            "candidates_mixed_versions": mixed, "candidates": len(cands),
            "cpu_s": round(time.process_time() - cpu0, 1), "wall_s": round(time.monotonic() - t0, 1),
            "database_versions": sorted(versions),
            "envs": per_env, "mean": {k: env_mean(per_env, k) for k, _ in METRICS + RETRIEVAL},
            # for gate_probe (not written to the JSON)
            "_keyframes": kf_gt, "_descriptors": np.stack([desc_at[ns] for ns, _, _ in kf_gt])}


def gate_probe(out: dict, params: dict) -> dict:
    """The learning node's final descriptors gated at the threshold matched by share to the frozen
    node's retrieval.min_similarity (:func:`airloop_ros.replay.scoring.matched_gate`): retrievable revisits and
    verification load, beside the fixed gate's. Both nodes select the same keyframes (by pose)."""
    learn, frozen = out["nodes"][LEARNING], out["nodes"][FROZEN]
    if [ns for ns, _, _ in learn["_keyframes"]] != [ns for ns, _, _ in frozen["_keyframes"]]:
        raise RuntimeError(f"seed {out['seed']}: the two nodes made different keyframes")
    kfs, k, gate = learn["_keyframes"], params["verification.top_k"], params["retrieval.min_similarity"]
    g = matched_gate(kfs, frozen["_descriptors"], learn["_descriptors"], k, gate, GT_DIST_M, GT_YAW_DEG, EXCLUDE_S, EXCLUDE_N)

    def retrievable(desc, t):
        r = retrieval_recall(kfs, desc, k, t, GT_DIST_M, GT_YAW_DEG, EXCLUDE_S, EXCLUDE_N)
        return float(np.nanmean([e["retrievable"] for e in r.values()]))
    g["retrievable"] = {"frozen": retrievable(frozen["_descriptors"], gate),
                        "learning_matched": retrievable(learn["_descriptors"], g["threshold"]),
                        "learning_fixed": retrievable(learn["_descriptors"], gate)}
    return g


def gate_table(results: list[dict]) -> str:
    lines = ["", "Gate matched by share (the learning node's final descriptors, the threshold passing the share "
             "of candidate pairs the frozen node's gate passes): retrievable revisits (mean over environments) "
             "and top_k matches per keyframe at the gate", "",
             "| seed | pairs | share at the gate | matched threshold | retrievable frozen / learning matched / "
             "learning fixed | load frozen / learning matched / learning fixed |", "|---|---|---|---|---|---|"]
    for r in results:
        g = r["gate_probe"]
        ret, load = g["retrievable"], g["load"]
        lines.append(f"| {r['seed']} | {g['pairs']} | {g['share']:.4f} | {g['threshold']:.3f} | "
                     f"{ret['frozen']:.3f} / {ret['learning_matched']:.3f} / {ret['learning_fixed']:.3f} | "
                     f"{load['reference']:.3f} / {load['matched']:.3f} / {load['unmatched']:.3f} |")
    if len(results) >= 2:
        for label, a, b in (("retrievable, learning matched minus frozen", "learning_matched", "frozen"),
                            ("retrievable, learning matched minus learning fixed", "learning_matched",
                             "learning_fixed")):
            d = paired_difference([r["gate_probe"]["retrievable"][a] for r in results],
                                  [r["gate_probe"]["retrievable"][b] for r in results])
            lines.append(f"\n{label}: {d.interval}")
        d = paired_difference([r["gate_probe"]["load"]["matched"] for r in results],
                              [r["gate_probe"]["load"]["reference"] for r in results])
        lines.append(f"\nload, learning matched minus frozen: {d.interval}")
    return "\n".join(lines)


def oracle_table(results: list[dict], envs: list[str]) -> str:
    """Oracle (ground-truth retrieval) against the frozen and learning nodes: the ceiling."""
    lines = ["", "Ceiling: the oracle node (descriptors from the ground-truth pose) per seed, and its paired "
             "difference to each node (Student-t 95 %)", "",
             "| quantity | " + " | ".join(f"seed {r['seed']}" for r in results) + " | oracle minus frozen "
             "| oracle minus learning |", "|---|" + "---|" * (len(results) + 2)]
    for key, label in METRICS + RETRIEVAL:
        rows = [r["nodes"][ORACLE]["mean"][key] for r in results]
        diffs = []
        for other in (FROZEN, LEARNING):
            d = paired_difference([r["nodes"][ORACLE]["mean"][key] for r in results],
                                  [r["nodes"][other]["mean"][key] for r in results])
            diffs.append(d.interval)
        lines.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in rows) + " | " + " | ".join(diffs) + " |")
    return "\n".join(lines)


def print_wrong(seed: int, name: str, row: dict) -> None:
    """One line per verified loop outside the ground-truth rule: how far off, and its pose error."""
    for env, e in row["envs"].items():
        for w in e["wrong_verified"]:
            print(f"[seed {seed}] {name}: wrong verified loop in {env}: ground truth "
                  f"{'' if w['same_environment'] else 'another environment, '}{w['distance_m']:.2f} m / "
                  f"{w['yaw_deg']:.1f} deg apart, pose error {w['t_err']:.2f} m / {w['r_err']:.1f} deg", flush=True)


def retrieval_pairs(results: list[dict]) -> dict:
    """Learning minus frozen over seeds of the mean-over-environments :data:`RETRIEVAL` values."""
    return {f"mean.{key}": learning_minus_frozen(results, lambda row, k=key: row["mean"][k]) for key, _ in RETRIEVAL}


def retrieval_table(results: list[dict], pairs: dict) -> str:
    lines = ["", "Retrieval before verification with the final database (mean over environments; "
             "learning / frozen per seed, then learning minus frozen, Student-t 95 % interval)", "",
             "| quantity | " + " | ".join(f"seed {r['seed']}" for r in results) + " | mean diff | 95 % interval "
             "| verdict |", "|---|" + "---|" * (len(results) + 3)]
    for key, label in RETRIEVAL:
        p = pairs[f"mean.{key}"]
        cells = [f"{a:.3f} / {b:.3f}" for a, b in zip(p["learning"], p["frozen"])]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {p['mean']:+.3f} | [{p['low']:+.3f}, "
                     f"{p['high']:+.3f}] | {verdict(p)} |")
    lines += ["", "Share of revisits retrievable (a true loop among the top_k, at the threshold or more) "
              "per retrieval.min_similarity, mean over environments and seeds", "",
              "| min_similarity | learning | frozen |", "|---|---|---|"]
    for t in THRESHOLDS:
        cells = [np.nanmean([np.nanmean([e["retrieval_retrievable_at"][t] for e in r["nodes"][n]["envs"].values()
                                         if "retrieval_retrievable_at" in e]) for r in results])
                 for n in (LEARNING, FROZEN)]
        lines.append(f"| {t:.2f} | {cells[0]:.3f} | {cells[1]:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_demo_sync", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[51, 52, 53])
    ap.add_argument("--no-sync-reembed", dest="sync_reembed", action="store_false",
                    help="let re-embedding lag as it does in the node (queries may meet older descriptors)")
    ap.add_argument("--oracle", action="store_true",
                    help="also run a node that retrieves by ground truth (the ceiling of retrieval)")
    ap.add_argument("--odom-noise", type=float, default=1.0,
                    help="odometry drift scale of the world (0: perfect odometry, so pose labels are right)")
    ap.add_argument("--node-param", action="append", default=[], metavar="KEY:=VALUE",
                    help="a node parameter for both nodes (as ros2 run's -p)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    params = read_params_file(PRESET)
    params.pop("use_sim_time", None)
    params["training.mode"] = "thread"   # the synchronous protocol waits on the trainer thread's own schedule
    params.update(node_params(ap, args.node_param, yaml.safe_load))  # typed as a ROS parameter file types it
    results = []
    for i, seed in enumerate(args.seeds):
        out = {"seed": seed, "order": [[LEARNING], [FROZEN]], "nodes": {}}
        for name in ((LEARNING, FROZEN) if i % 2 == 0 else (FROZEN, LEARNING)):
            row = out["nodes"][name] = run_node(seed, name == LEARNING, params, args.sync_reembed, args.odom_noise)
            print(f"[seed {seed}] {name}: {row['wall_s']} s, keyframes {row['keyframes']}, model v"
                  f"{row['model_version']} ({row['train_steps']} steps), candidates {row['candidates']} "
                  f"({row['candidates_mixed_versions']} mixed versions), dropped {row['dropped'] or 'none'}, "
                  f"mean R@100P {row['mean']['r_at_100p']:.3f}", flush=True)
            print_wrong(seed, name, row)
        if args.oracle:
            row = out["nodes"][ORACLE] = run_node(seed, False, params, args.sync_reembed, args.odom_noise, oracle=True)
            print(f"[seed {seed}] {ORACLE}: {row['wall_s']} s, keyframes {row['keyframes']}, candidates "
                  f"{row['candidates']}, dropped {row['dropped'] or 'none'}, mean R@100P "
                  f"{row['mean']['r_at_100p']:.3f}", flush=True)
            print_wrong(seed, ORACLE, row)
        out["frames"] = out["nodes"][LEARNING]["frames"]
        out["gate_probe"] = gate_probe(out, params)
        for row in out["nodes"].values():
            row.pop("_keyframes")
            row.pop("_descriptors")
        results.append(out)
    pairs = paired(results, ENVS)
    print(tables(results, pairs, ENVS))
    pairs.update(retrieval_pairs(results))
    print(retrieval_table(results, pairs))
    print(gate_table(results))
    if args.oracle:
        print(oracle_table(results, ENVS))
    if args.json:
        write_json(args.json, {"config": {"seeds": args.seeds, "sync_reembed": args.sync_reembed,
                                          "odom_noise": args.odom_noise, "oracle": args.oracle,
                                          "node_params": args.node_param},
                               "seeds": results, "paired_learning_minus_frozen": pairs}, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
