"""``make demo``: a drifting synthetic run replayed through two airloop nodes, each feeding its own backend.

    .venv/bin/python -m airloop_ros.demo [--envs meadow_summer,meadow_winter,city]
        [--frames-per-env 240] [--play-rate 1.0] [--odom-noise 1.0] [--out DIR] [--keep] [--together]

1. Renders the procedural world of ``bags_tools.synth`` into a bag (images,
   depth, camera info, drifting odometry with its covariance, ground truth,
   environment switches).
2. Starts two nodes (``python -m airloop_ros.main``) with the synthetic preset
   (``airloop_ros/config/synthetic.yaml``) and only what the demo must set:
   ``/airloop_learning`` (lifelong training on) and ``/airloop_frozen``
   (``training.enabled`` false), and one pose-graph backend per node
   (``python -m airloop_ros.pose_graph_node`` as ``/<node>_graph``, reading
   that node's ``keyframes`` and ``loop_candidates``).
3. Replays the bag with ``bags_tools.play`` (/clock included, 10 Hz stamps)
   once per node and its backend (``--together``: both in one replay, which
   overloads 2 cores), prints the candidates as they arrive, saves each node's state (to learn
   its keyframes) and asks each backend to write its graph and trajectories.
4. Prints, per environment and node: candidate precision / recall / R@100P
   (top-1 matches against ground truth from the poses), verified precision and
   relative pose error of verified candidates (median / p95, metres and
   degrees, against the ground-truth body ``T_match_query``), and the ATE
   (RMSE after a rigid alignment, :mod:`airloop_core.metrics.ate`) of the raw
   keyframe odometry and of the optimised keyframe path; writes a PNG plot
   (ground truth, odometry, optimised) and prints its path.

Everything happens in a ROS domain of its own (random unless ``--domain-id``);
every process started is stopped at the end (SIGINT, then kill). The replay
machinery (:class:`Replay`, :func:`run_replay`) is shared with
``bench/bench_slam.py``. ``bags_tools`` is used here only: the node itself
does not depend on it.
"""

from __future__ import annotations

import argparse
import io
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import yaml

from airloop_core.geometry import pose_error, relative_pose  # noqa: F401 (pose_error: the benches' import)
from airloop_core.groundtruth import pose_differences, same_place
from airloop_core.metrics import candidate_metrics
from airloop_core.metrics.ate import associate, ate
from airloop_core.similarity_gate import matched_threshold

NODES = ("airloop_learning", "airloop_frozen")
PRESET = Path(__file__).resolve().parent / "config" / "synthetic.yaml"
# The synthetic preset's retrieval exclusion (bench/bench_node.py scores with it too).
EXCLUDE_S = 10.0
EXCLUDE_N = 10
PLAY_TOPICS = ("/camera/image_raw", "/odom", "/airloop/environment", "/camera/depth/image_raw", "/camera/camera_info")


@dataclass(frozen=True)
class Match:
    """One published candidate: stamps, similarity and, when verified, ``pose`` = T_match_query (7,);
    ``source``: how it was proposed (LoopCandidate.source: "appearance" or "proximity"; "" when unset)."""

    query_stamp_ns: int
    match_stamp_ns: int
    similarity: float
    verified: bool = False
    pose: tuple | None = None
    source: str = ""


def preset_params(path=PRESET) -> dict:
    """The node's parameters with ``path``'s ``/**`` values over the defaults (flat dotted names)."""
    from airloop_ros.params import defaults

    doc = yaml.safe_load(Path(path).read_text()) or {}
    out = dict(defaults())

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                flat(v, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = v
    flat(((doc.get("/**") or {}).get("ros__parameters")) or {})
    return out


# ------------------------------------------------------------------------------------ scoring
def _revisits(keyframes: list[tuple[int, str, np.ndarray]], gt_dist: float, gt_yaw_deg: float,
              exclude_s: float, exclude_n: int):
    """Yield ``(env, i, older, true)`` per keyframe ``i``: the earlier keyframes of its environment it may
    match (older than ``exclude_s``, not among its ``exclude_n`` predecessors) and which of those are
    true loops with it (same environment, :func:`airloop_core.groundtruth.same_place`)."""
    per_env: dict[str, list[int]] = {}
    for i, (_, env, _) in enumerate(keyframes):
        per_env.setdefault(env, []).append(i)
    poses = np.array([pose for _, _, pose in keyframes], dtype=np.float64).reshape(-1, 7)
    for env, idx in per_env.items():
        for pos, i in enumerate(idx):
            t = keyframes[i][0]
            older = [j for j in idx[:max(0, pos - exclude_n)] if (t - keyframes[j][0]) * 1e-9 > exclude_s]
            ok = same_place(poses[i], poses[older], gt_dist, gt_yaw_deg) if older else []
            yield env, i, older, [j for j, o in zip(older, ok) if o]


def evaluate(keyframes: list[tuple[int, str, np.ndarray]], matches: list[Match], threshold: float,
             gt_dist: float, gt_yaw_deg: float, exclude_s: float, exclude_n: int) -> dict[str, dict]:
    """Per-environment precision/recall of top-1 matches.

    ``keyframes``: (stamp_ns, env, pose7) of every keyframe the node made, in
    order. A pair is a true loop when both keyframes are in one environment
    and :func:`airloop_core.groundtruth.same_place` within ``gt_dist`` metres
    and ``gt_yaw_deg`` degrees. A keyframe is a *revisit* when an earlier
    keyframe of its environment, older than ``exclude_s`` and not among its
    ``exclude_n`` predecessors, forms a true loop with it. Precision, recall
    (over revisits) and ``r_at_100p`` are
    :func:`airloop_core.metrics.candidate_metrics` of the matches.
    """
    by_stamp = {ns: (i, env, pose) for i, (ns, env, pose) in enumerate(keyframes)}
    counts = Counter(env for _, env, _ in keyframes)
    revisits: dict[str, int] = {}
    for env, _, _, true in _revisits(keyframes, gt_dist, gt_yaw_deg, exclude_s, exclude_n):
        revisits[env] = revisits.get(env, 0) + bool(true)

    def true_loop(a, b):
        (_, ea, pa), (_, eb, pb) = keyframes[a], keyframes[b]
        return ea == eb and bool(same_place(pa, pb, gt_dist, gt_yaw_deg))

    scored: dict[str, list[tuple[float, bool]]] = {env: [] for env in revisits}
    for m in matches:
        q, r = by_stamp.get(m.query_stamp_ns), by_stamp.get(m.match_stamp_ns)
        if q is None or r is None:
            continue  # not a keyframe of this node's saved database (should not happen)
        scored[q[1]].append((m.similarity, true_loop(q[0], r[0])))
    out = {}
    for env in revisits:
        sims = [sim for sim, _ in scored[env]]
        oks = np.array([ok for _, ok in scored[env]], dtype=bool)
        out[env] = {"keyframes": counts[env], "revisits": revisits[env],
                    **candidate_metrics(sims, oks, revisits[env], threshold)}
    return out


def _unit_rows(d: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (cosine similarity by dot product); a zero row stays zero."""
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def retrieval_recall(keyframes: list[tuple[int, str, np.ndarray]], descriptors: np.ndarray, k: int,
                     min_similarity: float, gt_dist: float, gt_yaw_deg: float, exclude_s: float,
                     exclude_n: int, thresholds=()) -> dict[str, dict]:
    """Per environment, what retrieval with these descriptors offers verification, before any fit.

    ``descriptors[i]`` describes ``keyframes[i]`` (one model for all). Over the revisits of
    :func:`evaluate` (same rule, same exclusion), each matched causally against the keyframes it may
    match: ``recall_at_1`` (its most similar one is a true loop), ``recall_at_k`` (a true loop among the
    ``k`` most similar) and ``retrievable`` (one among the ``k`` most similar at ``min_similarity`` or
    more: what the node's retrieval hands verification). Cosine similarity; ties rank the true loop last.
    ``thresholds``: also ``retrievable_at`` = ``{t: retrievable with min_similarity t}``.
    """
    d = np.asarray(descriptors, dtype=np.float64)
    if d.shape[0] != len(keyframes):
        raise ValueError(f"retrieval_recall: {d.shape[0]} descriptors for {len(keyframes)} keyframes")
    if k < 1:
        raise ValueError(f"retrieval_recall: k must be >= 1, got {k}")
    d = _unit_rows(d)
    ranked: dict[str, list[tuple[int, float]]] = {}   # per revisit: rank and similarity of its best true loop
    for env, i, older, true in _revisits(keyframes, gt_dist, gt_yaw_deg, exclude_s, exclude_n):
        row = ranked.setdefault(env, [])
        if not true:
            continue
        sim = d[older] @ d[i]
        is_true = np.isin(older, true)
        best = float(sim[is_true].max())
        row.append((1 + int(np.sum(~is_true & (sim >= best))), best))
    out = {}
    for env, row in ranked.items():
        rank = np.array([r for r, _ in row], dtype=np.int64)
        best = np.array([b for _, b in row], dtype=np.float64)

        def share(hit):
            return float(hit.mean()) if len(row) else float("nan")
        out[env] = {"revisits": len(row), "recall_at_1": share(rank == 1), "recall_at_k": share(rank <= k),
                    "retrievable": share((rank <= k) & (best >= min_similarity))}
        if len(thresholds):
            out[env]["retrievable_at"] = {float(t): share((rank <= k) & (best >= t)) for t in thresholds}
    return out


def matched_gate(keyframes: list[tuple[int, str, np.ndarray]], reference: np.ndarray, descriptors: np.ndarray,
                 k: int, reference_threshold: float, gt_dist: float, gt_yaw_deg: float, exclude_s: float,
                 exclude_n: int) -> dict:
    """The gate for ``descriptors`` matched by share to ``reference_threshold`` on ``reference``.

    Both describe the same ``keyframes`` (two models). Over every pair retrieval may return (a
    keyframe and an older one of its environment, :func:`evaluate`'s exclusion), the threshold
    passing the same share of pairs (:func:`airloop_core.similarity_gate.matched_threshold`), and
    the work each gate hands verification: ``load`` = mean over keyframes of how many of their ``k``
    most similar eligible keyframes are at the gate or above, for the reference at its threshold,
    ``descriptors`` at the matched one and ``descriptors`` at ``reference_threshold`` unchanged.
    """
    if k < 1:
        raise ValueError(f"matched_gate: k must be >= 1, got {k}")

    def unit(d, name):
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 2 or d.shape[0] != len(keyframes):
            raise ValueError(f"matched_gate: {name} must be ({len(keyframes)}, dim), got {d.shape}")
        return _unit_rows(d)
    ref, new = unit(reference, "reference"), unit(descriptors, "descriptors")
    pair_ref, pair_new, top_ref, top_new = [], [], [], []
    for _, i, older, _ in _revisits(keyframes, gt_dist, gt_yaw_deg, exclude_s, exclude_n):
        idx = np.asarray(older, dtype=np.int64)
        a, b = ref[idx] @ ref[i], new[idx] @ new[i]
        pair_ref.append(a)
        pair_new.append(b)
        top_ref.append(np.sort(a)[::-1][:k])
        top_new.append(np.sort(b)[::-1][:k])
    all_ref = np.concatenate(pair_ref)
    t = matched_threshold(all_ref, np.concatenate(pair_new), reference_threshold)

    def load(tops, gate):
        return float(np.mean([np.count_nonzero(x >= gate) for x in tops]))
    return {"share": float(np.mean(all_ref >= reference_threshold)), "threshold": t, "pairs": int(all_ref.size),
            "load": {"reference": load(top_ref, reference_threshold), "matched": load(top_new, t),
                     "unmatched": load(top_new, reference_threshold)}}


def evaluate_verified(matches: list[Match], gt: dict[int, tuple[str, np.ndarray]], gt_dist: float,
                      gt_yaw_deg: float) -> dict[str, dict]:
    """Per environment (of the query): verified candidates, the share that are true loops
    (``precision``, the rule of :func:`evaluate`) and their pose error against the ground-truth
    body ``T_match_query`` (``t_median``/``t_p95`` metres, ``r_median``/``r_p95`` degrees).
    Candidates whose stamps have no ground truth are counted in ``unknown``. ``wrong`` lists each
    verified candidate outside the rule: its ground-truth ``distance_m`` and ``yaw_deg`` and its
    pose error ``t_err`` / ``r_err``, so a geometrically right loop just outside the rule can be told
    from a wrong place."""
    per: dict[str, dict] = {}
    for m in matches:
        if not m.verified:
            continue
        q, r = gt.get(m.query_stamp_ns), gt.get(m.match_stamp_ns)
        env = q[0] if q is not None else "?"
        d = per.setdefault(env, {"verified": 0, "correct": 0, "unknown": 0, "t": [], "r": [], "wrong": []})
        d["verified"] += 1
        if q is None or r is None or m.pose is None:
            d["unknown"] += 1
            continue
        right = q[0] == r[0] and bool(same_place(q[1], r[1], gt_dist, gt_yaw_deg))
        d["correct"] += int(right)
        t_err, r_err = pose_error(np.asarray(m.pose, dtype=np.float64), relative_pose(r[1], q[1]))
        d["t"].append(t_err)
        d["r"].append(r_err)
        if not right:
            dist, dyaw = pose_differences(q[1], r[1])
            d["wrong"].append({"same_environment": q[0] == r[0], "distance_m": float(dist), "yaw_deg": float(dyaw),
                               "t_err": t_err, "r_err": r_err})
    out = {}
    for env, d in per.items():
        t, rr = np.asarray(d["t"]), np.asarray(d["r"])
        known = d["verified"] - d["unknown"]
        nan = float("nan")
        out[env] = {"verified": d["verified"], "correct": d["correct"], "unknown": d["unknown"],
                    "precision": d["correct"] / known if known else nan,
                    "t_median": float(np.median(t)) if t.size else nan,
                    "t_p95": float(np.percentile(t, 95)) if t.size else nan,
                    "r_median": float(np.median(rr)) if rr.size else nan,
                    "r_p95": float(np.percentile(rr, 95)) if rr.size else nan, "wrong": d["wrong"]}
    return out


def trajectory_ate(stamps, optimised, odometry, gt_stamps, gt_envs, gt_poses,
                   max_diff: float = 1e-3) -> dict[str, dict]:
    """Per environment: ATE (RMSE after a rigid alignment) of the raw keyframe ``odometry`` and the
    ``optimised`` keyframe path (both (n, 7) at ``stamps`` seconds; ``optimised`` may be None)
    against the ground truth (``gt_stamps`` s, ``gt_envs``, ``gt_poses`` (m, 7)), each aligned
    on its own. Keyframes are associated to ground truth by stamp (within ``max_diff`` s); an
    environment is each its own run (the synthetic odometry restarts there), so each is aligned
    alone. Returns ``{env: {'n', 'ate_odom', 'ate_opt', 'gt', 'odom', 'opt'}}`` with the aligned
    positions (n, 3) for plotting; environments with fewer than 3 keyframes are left out."""
    st = np.asarray(stamps, dtype=np.float64).ravel()
    odo = np.asarray(odometry, dtype=np.float64).reshape(-1, 7)
    opt = None if optimised is None else np.asarray(optimised, dtype=np.float64).reshape(-1, 7)
    if len(odo) != len(st) or (opt is not None and len(opt) != len(st)):
        raise ValueError(f"{len(st)} stamps but {len(odo)} odometry and "
                         f"{'no' if opt is None else len(opt)} optimised poses")
    gpos = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 7)
    genv = np.asarray(gt_envs)
    ia, ib = associate(st, gt_stamps, max_diff)
    out = {}
    for env in dict.fromkeys(genv[ib].tolist()):
        sel = genv[ib] == env
        a, b = ia[sel], ib[sel]
        if len(a) < 3:
            continue
        g = gpos[b, :3]
        row = {"n": int(len(a)), "gt": g}
        for key, traj in (("odom", odo), ("opt", opt)):
            if traj is None:
                row[f"ate_{key}"], row[key] = float("nan"), None
                continue
            try:
                res = ate(traj[a], gpos[b])
            except ValueError:  # collinear keyframes: no alignment defined
                row[f"ate_{key}"], row[key] = float("nan"), None
                continue
            row[f"ate_{key}"] = res.rmse
            row[key] = traj[a, :3] @ res.rotation.T + res.translation
        out[env] = row
    return out


def write_plot(path, trajectories: dict[str, dict[str, dict]]) -> Path:
    """PNG of ground truth, odometry and optimised x-y paths: one row per node, one column per
    environment (``trajectories[node][env]`` as returned by :func:`trajectory_ate`); atomic."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from airloop_core.atomic import atomic_write_bytes

    nodes = list(trajectories)
    envs = list(dict.fromkeys(e for n in nodes for e in trajectories[n]))
    if not nodes or not envs:
        raise ValueError("nothing to plot: no node has a trajectory")
    fig, axes = plt.subplots(len(nodes), len(envs), figsize=(4.2 * len(envs), 4.0 * len(nodes)), squeeze=False)
    for i, node in enumerate(nodes):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            row = trajectories[node].get(env)
            ax.set_title(f"{node}: {env}", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            if row is None:
                ax.text(0.5, 0.5, "no keyframes", ha="center", transform=ax.transAxes)
                continue
            ax.plot(row["gt"][:, 0], row["gt"][:, 1], "k-", lw=1.5, label="ground truth")
            if row.get("odom") is not None:
                ax.plot(row["odom"][:, 0], row["odom"][:, 1], "r--", lw=1,
                        label=f"odometry (ATE {row['ate_odom']:.2f} m)")
            if row.get("opt") is not None:
                ax.plot(row["opt"][:, 0], row["opt"][:, 1], "b-", lw=1,
                        label=f"optimised (ATE {row['ate_opt']:.2f} m)")
            ax.legend(fontsize=7, loc="best")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


# ------------------------------------------------------------------------------------ processes
def node_cmd(name: str, state: Path, learning: bool, params_file=PRESET, extra: dict | None = None) -> list[str]:
    """The node under ``name`` with the preset and only what a replay must set."""
    # its backend's map poses (proximity loops): the backend of a replay is /<name>_graph
    p = {"state_path": str(state), "load_on_start": "false", "autosave_period_s": "0.0",
         "training.enabled": "true" if learning else "false", "diagnostics.period_s": "0.5",
         "proximity.poses_topic": f"/{backend_name(name)}/keyframe_poses"}
    p.update({k: str(v) for k, v in (extra or {}).items()})
    # The params file first: a later one would override the -p flags.
    cmd = [sys.executable, "-m", "airloop_ros.main", "--ros-args", "-r", f"__node:={name}",
           "--params-file", str(params_file)]
    for k, v in p.items():
        cmd += ["-p", f"{k}:={v}"]
    return cmd


def backend_name(node: str) -> str:
    return f"{node}_graph"


def backend_cmd(node: str, out_dir: Path, candidates_topic: str | None = None,
                extra: dict | None = None, name: str | None = None) -> list[str]:
    """A pose-graph backend ``/<name>`` (default ``<node>_graph``) reading ``/<node>/keyframes``
    and ``candidates_topic`` (default the node's own candidates)."""
    # Wall time, not use_sim_time: the backend takes its stamps from the messages, and its
    # diagnostics timer (what the replay waits on) would stand still between /clock ticks.
    p = {"keyframes.topic": f"/{node}/keyframes",
         "candidates.topic": candidates_topic or f"/{node}/loop_candidates", "odom.topic": "/odom",
         "output.dir": str(out_dir), "diagnostics.period_s": "0.5"}
    p.update({k: str(v) for k, v in (extra or {}).items()})
    cmd = [sys.executable, "-m", "airloop_ros.pose_graph_node", "--ros-args", "-r",
           f"__node:={name or backend_name(node)}"]
    for k, v in p.items():
        cmd += ["-p", f"{k}:={v}"]
    return cmd


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


class Replay:
    """The processes of one replay (each logging to ``work/<name>.log``); all stopped by :meth:`close`."""

    def __init__(self, work: Path):
        self.work = Path(work)
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        fh = open(self.work / f"{name}.log", "w")
        self._logs.append(fh)
        p = subprocess.Popen(cmd, env=self.env, stdout=fh, stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None and name != "play":
                raise RuntimeError(f"{name} exited early (code {p.returncode}); see {self.work / (name + '.log')}")

    def close(self) -> None:
        for p in reversed(list(self.procs.values())):
            _stop(p)
        for fh in self._logs:
            fh.close()


def diag_status(probe, hardware_id: str, part: str) -> dict | None:
    """key -> value of the newest diagnostics status of ``hardware_id`` whose name ends with ``part``."""
    for arr in reversed(probe.got(probe.diagnostics)):
        for st in arr.status:
            if st.hardware_id == hardware_id and st.name.endswith(part):
                return {kv.key: kv.value for kv in st.values}
    return None


@dataclass
class ReplayResult:
    """What one replay gave, per node: candidates, keyframes (stamp_ns, env), model version, inputs
    and proximity diagnostics ({} when the node has no such status); per backend name: its
    trajectories (stamps s, optimised, odometry; None when it had no keyframes) and its counters."""

    matches: dict[str, list[Match]] = field(default_factory=dict)
    keyframes: dict[str, list[tuple[int, str]]] = field(default_factory=dict)
    model_version: dict[str, int] = field(default_factory=dict)
    inputs: dict[str, dict] = field(default_factory=dict)
    proximity: dict[str, dict] = field(default_factory=dict)
    backend: dict[str, tuple | None] = field(default_factory=dict)
    backend_status: dict[str, dict] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)  # node process CPU (user + system) at the end


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_replay(work: Path, bag: Path, nodes: dict[str, bool], *, play_rate: float = 1.0,
               n_images: int, node_extra: dict | None = None, backend_extra: dict | None = None,
               extra_backends: dict[str, tuple[str, str]] | None = None, relay=None, on_candidate=None,
               include_memory: bool = False, node_argv=None, params_file=PRESET, log=print) -> ReplayResult:
    """Start ``nodes`` (name -> learning on) and one backend each (:func:`backend_name`), replay
    ``bag``, settle, collect.

    ``node_extra``: more -p values for every node, or a function node name -> such a dict;
    ``include_memory``: the saved states (``work/<node>.ckpt``) keep the training memory;
    ``params_file``: the nodes' parameter file (default the synthetic preset).
    ``extra_backends``: more backends, name -> (node, candidates topic); ``relay(probe)`` is called
    before the replay (e.g. to republish a node's candidates on such a topic);
    ``on_candidate(node, msg)`` sees every candidate of a node; ``node_argv(cmd)`` rewrites each
    node's command line (a benchmark starting the node another way).
    """
    from airloop_msgs.msg import LoopCandidate
    from airloop_msgs.srv import SaveState

    from airloop_ros.database import KeyframeDatabase
    from airloop_ros.node import CANDIDATE_QOS
    from airloop_ros.testing import RosHarness, wait_for

    rp = Replay(work)
    h = None
    res = ReplayResult()
    states = {n: work / f"{n}.ckpt" for n in nodes}
    try:
        backends = {backend_name(n): (n, None) for n in nodes}
        backends.update(extra_backends or {})
        for name, learning in nodes.items():
            extra = node_extra(name) if callable(node_extra) else node_extra
            cmd = node_cmd(name, states[name], learning, params_file=params_file, extra=extra)
            rp.start(name, node_argv(cmd) if node_argv else cmd)
        for bname, (node, topic) in backends.items():
            rp.start(bname, backend_cmd(node, work / bname, topic, backend_extra, name=bname))
        h = RosHarness()
        probe = h.probe("airloop_replay")
        lock = threading.Lock()
        for name in nodes:
            res.matches[name] = []

            def cb(msg, name=name):
                pose = (msg.relative_pose_match_query.position, msg.relative_pose_match_query.orientation)
                m = Match(msg.query_stamp.sec * 10**9 + msg.query_stamp.nanosec,
                          msg.match_stamp.sec * 10**9 + msg.match_stamp.nanosec, float(msg.similarity),
                          bool(msg.verified),
                          (pose[0].x, pose[0].y, pose[0].z, pose[1].x, pose[1].y, pose[1].z, pose[1].w)
                          if msg.verified else None, str(msg.source))
                with lock:
                    res.matches[name].append(m)
                if on_candidate:
                    on_candidate(name, msg)
            probe.create_subscription(LoopCandidate, f"/{name}/loop_candidates", cb, CANDIDATE_QOS)
        if relay:
            relay(probe)
        ids = [f"/{n}" for n in nodes] + [f"/{b}" for b in backends]

        def up():
            rp.check_alive()
            seen = {st.hardware_id for arr in probe.got(probe.diagnostics) for st in arr.status}
            return all(i in seen for i in ids)
        wait_for(up, 180, "nodes and backends up")
        topics = [t for t in PLAY_TOPICS if probe.count_subscribers(t) >= len(nodes)]
        log(f"[replay] nodes and backends up; replaying {n_images} frames at {play_rate}x on {' '.join(topics)}")
        play = rp.start("play", [sys.executable, "-m", "bags_tools.play", str(bag), "--rate", str(play_rate),
                                 "--topics", *topics, "--wait-for-subscribers", str(len(nodes)),
                                 "--wait-timeout", "60", "--quiet"])
        deadline = time.monotonic() + max(600.0, 3 * n_images / 10.0 / play_rate)
        wait_for(lambda: (rp.check_alive(), play.poll() is not None)[1], deadline - time.monotonic(), "the replay")
        if play.returncode != 0:
            raise RuntimeError(f"bag player failed (code {play.returncode}); see {work / 'play.log'}")

        # Settled: for every node nothing queued and its counts unchanged for 2 s; then the same
        # for every backend (images the DDS layer dropped never arrive; counted as missing).
        history: dict = {}

        def steady(key, value):
            if history.get(key, (None,))[0] != value:
                history[key] = (value, time.monotonic())
            return time.monotonic() - history[key][1] > 2.0

        def settled():
            rp.check_alive()
            ok = True
            for n in nodes:
                s, r = diag_status(probe, f"/{n}", "inputs"), diag_status(probe, f"/{n}", "retrieval")
                if not s or not r:
                    return False
                ok &= s.get("image_queue") == "0" and steady(n, (s.get("images"), r.get("keyframes")))
            for bname in backends:
                b = diag_status(probe, f"/{bname}", "pose_graph")
                if not b:
                    return False
                ok &= steady(bname, (b.get("keyframes"), b.get("candidates")))
            return ok
        wait_for(settled, 300, "nodes and backends finished the replay")
        for name in nodes:
            res.cpu_s[name] = process_cpu_s(rp.procs[name].pid)
        for name in nodes:
            probe.target = f"/{name}"
            r = probe.call(SaveState, "save_state", timeout=120, path="", include_memory=include_memory)
            if not r.success:
                raise RuntimeError(f"{name}: save_state failed: {r.message}")
            db, _ = KeyframeDatabase.load(states[name])
            res.keyframes[name] = [(db.record(i).stamp_ns, db.record(i).env) for i in db.ids()]
            res.model_version[name] = int(r.model_version)
            res.inputs[name] = diag_status(probe, f"/{name}", "inputs") or {}
            # {} while the node publishes no '<node>: proximity' status (nodes before it)
            res.proximity[name] = diag_status(probe, f"/{name}", "proximity") or {}
        for bname in backends:
            res.backend_status[bname] = diag_status(probe, f"/{bname}", "pose_graph") or {}
            probe.target = f"/{bname}"
            out = work / bname
            w = probe.call(SaveState, "write", timeout=60, path=str(out), include_memory=False)
            res.backend[bname] = _read_backend(out) if w.success else None
        return res
    finally:
        if h is not None:
            h.close()
        rp.close()


def _read_backend(folder: Path):
    from airloop_core.posegraph.io import read_tum

    st, opt = read_tum(folder / "trajectory.tum")
    st2, odo = read_tum(folder / "odometry.tum")
    if not len(st):
        return None
    if not np.array_equal(st, st2):
        raise RuntimeError(f"{folder}: trajectory.tum and odometry.tum name different keyframes")
    return st, opt, odo


def render_bag(bag: Path, seed: int, envs: list[str], frames_per_env: int, odom_noise: float = 1.0,
               start_stamp: float | None = None):
    """Write the synthetic world's bag (first frame at ``start_stamp``, default the world's);
    returns (gt {stamp_ns: (env, pose7)}, odometry {stamp_ns: pose7})."""
    from bags_tools import frames as bag_frames
    from bags_tools.synth import world

    gt: dict[int, tuple[str, np.ndarray]] = {}
    odom: dict[int, np.ndarray] = {}

    def recorded(records):
        for r in records:
            ns = int(round(r.stamp * 1e9))
            gt[ns] = (r.env, np.asarray(r.pose, dtype=np.float64))
            odom[ns] = np.asarray(r.extra.get("odom_pose", r.pose), dtype=np.float64)
            yield r
    start = world.DEFAULT_START_STAMP if start_stamp is None else start_stamp
    bag_frames.write_bag(recorded(world.generate(seed, envs, frames_per_env, odom_noise=odom_noise,
                                                 start_stamp=start)), bag,
                         overwrite=True, quiet=True, total=len(envs) * frames_per_env)
    return gt, odom


def odometry_mismatch(stamps, odometry, odom: dict, tol_m: float = 0.01) -> np.ndarray:
    """(n,) bool: keyframes whose odometry pose (as the backend got it) is more than ``tol_m`` from
    the bag's /odom at the nearest stamp (``odom``: stamp_ns -> pose7), i.e. a wrong keyframe pose."""
    keys = np.array(sorted(odom), dtype=np.int64)
    ns = np.rint(np.asarray(stamps, dtype=np.float64) * 1e9).astype(np.int64)
    hi = np.clip(np.searchsorted(keys, ns), 1, len(keys) - 1)
    near = np.where(np.abs(keys[hi] - ns) < np.abs(keys[hi - 1] - ns), keys[hi], keys[hi - 1])
    ref = np.array([odom[int(k)][:3] for k in near]).reshape(-1, 3)
    return np.linalg.norm(np.asarray(odometry, dtype=np.float64).reshape(-1, 7)[:, :3] - ref, axis=1) > tol_m


def node_trajectories(res: ReplayResult, name: str, gt: dict, odom: dict, backend: str | None = None,
                      skip_mismatch: bool = False) -> dict[str, dict]:
    """:func:`trajectory_ate` of a node's backend (``backend``, default :func:`backend_name`); when
    the backend got no keyframes, of the node's own keyframes with the bag's odometry (optimised None).
    ``skip_mismatch``: leave out the keyframes of :func:`odometry_mismatch`."""
    ns_sorted = sorted(gt)
    g_st = np.array(ns_sorted, dtype=np.float64) * 1e-9
    g_env = [gt[n][0] for n in ns_sorted]
    g_pose = np.array([gt[n][1] for n in ns_sorted])
    b = res.backend.get(backend or backend_name(name))
    if b is not None:
        st, opt, odo = b
        if skip_mismatch:
            keep = ~odometry_mismatch(st, odo, odom)
            st, opt, odo = st[keep], opt[keep], odo[keep]
        return trajectory_ate(st, opt, odo, g_st, g_env, g_pose)
    kfs = [ns for ns, _ in res.keyframes.get(name, []) if ns in odom]
    return trajectory_ate(np.array(kfs, dtype=np.float64) * 1e-9, None, np.array([odom[n] for n in kfs]),
                          g_st, g_env, g_pose)


# ------------------------------------------------------------------------------------ driver
def add_world_arguments(ap: argparse.ArgumentParser) -> None:
    """The demo world's and scoring's options (shared with bench/bench_demo.py)."""
    ap.add_argument("--envs", default="meadow_summer,meadow_winter,city")
    ap.add_argument("--frames-per-env", type=int, default=240)
    ap.add_argument("--play-rate", type=float, default=1.0, help="replay speed factor (the bag is 10 Hz)")
    ap.add_argument("--odom-noise", type=float, default=1.0, help="odometry drift scale (0: perfect odometry)")
    ap.add_argument("--threshold", type=float, default=-1.0,
                    help="similarity a published candidate needs to count (default: every published one)")
    ap.add_argument("--gt-dist", type=float, default=3.0)
    ap.add_argument("--gt-yaw", type=float, default=30.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Replay a drifting synthetic bag through two nodes and their "
                                             "pose-graph backends, with and without learning.")
    add_world_arguments(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for the plot (default: a new temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (bag, states, logs, graphs)")
    ap.add_argument("--together", action="store_true",
                    help="replay both nodes at once (default: one replay per node, so neither is short of CPU)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="ROS_DOMAIN_ID for the demo (default: a random one in 1..200, away from real robots)")
    ap.add_argument("--next-day", default="meadow_winter",
                    help="the second session: this condition of the first environment's place, a day later, from "
                         "the first day's states and graphs ('' for none)")
    # the first day: the meadow the next day revisits, and the city (another place)
    ap.set_defaults(envs="meadow_summer,city")
    args = ap.parse_args(argv)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id if args.domain_id is not None
                                      else random.SystemRandom().randint(1, 200))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = Path(tempfile.mkdtemp(prefix="airloop_demo_"))
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="airloop_demo_out_"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    try:
        return _run(args, work, out, t0)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"[demo] work folder kept: {work}")


def _run(args, work: Path, out: Path, t0: float) -> int:
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    bag = work / "synth_bag"
    print(f"[demo] rendering {len(envs)} environments x {args.frames_per_env} frames "
          f"(odometry drift x{args.odom_noise}) ...", flush=True)
    gt, odom = render_bag(bag, args.seed, envs, args.frames_per_env, args.odom_noise)

    seen = dict(gt)  # what show() can look stamps up in: the next day's bag joins it

    def show(name, msg):
        if msg.similarity < args.threshold:
            return
        e, pq = seen.get(msg.query_stamp.sec * 10**9 + msg.query_stamp.nanosec, ("?", None))
        em, pm = seen.get(msg.match_stamp.sec * 10**9 + msg.match_stamp.nanosec, ("?", None))
        d = float(np.linalg.norm(pq[:3] - pm[:3])) if pq is not None and pm is not None else float("nan")
        other = f" to {em}" if em != e else ""
        print(f"[{name}] {e}: keyframe {msg.query_keyframe_id} -> {msg.match_keyframe_id}{other} "
              f"sim {msg.similarity:.3f}{' verified' if msg.verified else ''} ({msg.source or 'appearance'}) "
              f"model v{msg.model_version} (poses {d:.1f} m apart)", flush=True)
    # One replay per node by default: two nodes and two backends together overload 2 cores (each drops
    # images), and a demo should show what one robot's node does. --together: both at once (faster).
    groups = [NODES] if args.together else [(n,) for n in NODES]
    res = ReplayResult()
    day1_dirs = {}
    for group in groups:
        sub = work / "_".join(group)
        sub.mkdir()
        day1_dirs.update({n: sub for n in group})
        one = run_replay(sub, bag, {n: n == NODES[0] for n in group}, play_rate=args.play_rate, n_images=len(gt),
                         on_candidate=show, log=lambda s: print(s, flush=True))
        for f in fields(ReplayResult):
            getattr(res, f.name).update(getattr(one, f.name))
    p = preset_params()
    excl_s, excl_n = float(p["retrieval.exclude_recent_s"]), int(p["retrieval.exclude_recent_keyframes"])
    summaries, trajs = {}, {}
    for name in NODES:
        kfs = [(ns, env, gt[ns][1]) for ns, env in res.keyframes[name] if ns in gt]
        summaries[name] = (evaluate(kfs, res.matches[name], args.threshold, args.gt_dist, args.gt_yaw,
                                    excl_s, excl_n),
                           evaluate_verified(res.matches[name], gt, args.gt_dist, args.gt_yaw))
        trajs[name] = node_trajectories(res, name, gt, odom)
    print(format_summary(summaries, trajs, res, envs, args, excl_s, excl_n, len(gt), odom))
    if any(trajs[n] for n in NODES):
        plot = write_plot(out / "trajectories.png", trajs)
        print(f"[demo] trajectory plot: {plot}")
    if args.next_day:
        _next_day(args, work, out, gt, day1_dirs, envs, show, seen)
    print(f"[demo] done in {time.monotonic() - t0:.0f} s")
    return 0


def _next_day(args, work: Path, out: Path, gt1: dict, day1_dirs: dict, envs: list[str], show, seen: dict) -> None:
    """The second session (:mod:`airloop_ros.demo_next_day`): run, print, plot."""
    from bags_tools.synth.world import DEFAULT_START_STAMP, ENVIRONMENTS

    from . import demo_next_day as nd
    place = ENVIRONMENTS[args.next_day].place
    same = [e for e in envs if ENVIRONMENTS[e].place == place]
    if not same:
        raise SystemExit(f"--next-day {args.next_day} is the {place}, which the first day ({','.join(envs)}) never "
                         "visited: nothing to find again")
    res, gt2 = nd.run_next_day(args, work, day1_dirs, DEFAULT_START_STAMP + nd.DAY_S, show, seen)
    scores = {n: nd.score_next_day(n, res, gt1, gt2, same[0], args.gt_dist, args.gt_yaw) for n in NODES}
    print(nd.format_next_day(scores, args.next_day))
    plot = nd.write_map_plot(out / "next_day_map.png", res, gt1, gt2, same[0], args.gt_dist, args.gt_yaw)
    print(f"[demo] next-day map (both days in one frame, the verified loops between them): {plot}")


def format_summary(summaries, trajs, res: ReplayResult, envs, args, excl_s, excl_n, n_images, odom=None) -> str:
    """The demo's closing table (text)."""
    def f(x, w=6):
        return f"{'-':>{w}}" if x != x else f"{x:{w}.2f}"
    lines = ["", f"Summary (top-1 candidates with similarity >= {args.threshold}; ground truth: within "
                 f"{args.gt_dist} m and {args.gt_yaw} deg, exclusion {excl_s} s / {excl_n} keyframes; "
                 "ATE: RMSE after rigid alignment, per environment)",
             f"{'environment':<15}{'node':<17}{'kf':>4}{'revis':>6}{'cand':>5}{'prec':>6}{'rec':>6}{'R@100P':>7}"
             f"{'verif':>6}{'v.prec':>7}{'m med':>6}{'m p95':>6}{'deg med':>8}{'deg p95':>8}"
             f"{'ATE odom':>9}{'ATE opt':>8}"]
    for env in envs:
        for name in summaries:
            c = summaries[name][0].get(env)
            if c is None:
                continue
            v = summaries[name][1].get(env, {})
            t = trajs[name].get(env, {})
            nan = float("nan")
            lines.append(f"{env:<15}{name:<17}{c['keyframes']:>4}{c['revisits']:>6}{c['predicted']:>5}"
                         f"{f(c['precision'])}{f(c['recall'])}{f(c['r_at_100p'], 7)}{v.get('verified', 0):>6}"
                         f"{f(v.get('precision', nan), 7)}{f(v.get('t_median', nan))}{f(v.get('t_p95', nan))}"
                         f"{f(v.get('r_median', nan), 8)}{f(v.get('r_p95', nan), 8)}"
                         f"{f(t.get('ate_odom', nan), 9)}{f(t.get('ate_opt', nan), 8)}")
    for name in summaries:
        inputs = res.inputs.get(name) or {}
        drops = {k[len('dropped.'):]: v for k, v in inputs.items() if k.startswith("dropped.")}
        b = res.backend_status.get(backend_name(name)) or {}
        lines.append(f"{name}: final model version {res.model_version.get(name)}; images received "
                     f"{inputs.get('images', '?')} of {n_images}; dropped inputs {drops or 'none'}; backend "
                     f"{b.get('graph_keyframes', '?')} keyframes, {b.get('loops_added', '?')} loops added "
                     f"of {b.get('candidates', '?')} candidates ({b.get('loop_unverified', 0)} unverified)")
        b = res.backend.get(backend_name(name))
        if b is not None and odom is not None:
            bad = odometry_mismatch(b[0], b[2], odom)
            if bad.any():
                lines.append(f"{name}: WARNING {int(bad.sum())} keyframe(s) published with a pose more than 1 cm "
                             f"from the bag's /odom at their stamp (first at {b[0][np.argmax(bad)]:.3f} s: "
                             f"{np.round(b[2][np.argmax(bad), :3], 2).tolist()}); included in the ATE above")
        if b is None:
            lines.append(f"{name}: its backend received no keyframes (the node publishes none on "
                         f"/{name}/keyframes): ATE opt is '-', ATE odom is of the node's keyframes")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
