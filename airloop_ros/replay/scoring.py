"""Scoring a replay against the synthetic world's ground truth: candidate precision / recall / R@100P,
retrieval recall, the matched similarity gate, verified precision and pose error, and ATE.

Ground truth is :func:`airloop_core.groundtruth.same_place` on the bag's poses (``gt_dist`` m,
``gt_yaw`` deg). Used by ``make demo`` and the benches that replay the synthetic world.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from airloop_core.geometry import pose_error, relative_pose
from airloop_core.groundtruth import pose_differences, same_place
from airloop_core.metrics import candidate_metrics
from airloop_core.metrics.ate import associate, ate
from airloop_core.similarity_gate import matched_threshold
from airloop_ros.replay.bag_replay import Match, ReplayResult, backend_name

# The synthetic preset's retrieval exclusion (bench/bench_node.py scores with it too).
EXCLUDE_S = 10.0
EXCLUDE_N = 10
# The demo's ground-truth rule for the synthetic world: two keyframes show one place when within
# this distance and yaw (the demo, its benches and the sessions benchmark score with it).
GT_DIST_M = 3.0
GT_YAW_DEG = 30.0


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
