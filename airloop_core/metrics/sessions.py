"""Scoring a session against older sessions of one site: appearance retrieval, verified loops, anchored ATE.

Ground truth is :func:`airloop_core.groundtruth.same_place` (two keyframes within a distance and a
heading); a *revisit* is one of today's keyframes with such a keyframe in an older session. Used by
``bench.sessions`` and ``make demo``'s second session. A candidate here is anything with
``query_stamp_ns``, ``match_stamp_ns``, ``verified``, ``pose`` (T_match_query (7,) or None) and
``source`` (``airloop_ros.replay.bag_replay.Match``).
"""

from __future__ import annotations

import numpy as np

from ..geometry import pose_error, relative_pose
from ..groundtruth import same_place
from .ate import umeyama_alignment

__all__ = ["POSE_OK_M", "POSE_OK_DEG", "SOURCES", "anchored_alignment", "anchored_ate", "cross_session_recall", "revisit_stamps",
           "verified_loops", "within_session_precision"]

# A verified loop's relative pose is right when within these of the ground truth's (inclusive).
POSE_OK_M, POSE_OK_DEG = 0.5, 5.0
SOURCES = ("appearance", "proximity")
NAN = float("nan")


def _unit(d) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def cross_session_recall(query_desc, query_poses, ref_desc, ref_poses, k: int, gt_dist: float,
                         gt_yaw: float) -> dict:
    """Appearance-only retrieval of ``query`` keyframes among ``ref`` ones (cosine of descriptors).

    Over the queries with a true revisit among the refs (``same_place``): ``recall_at_1`` (the most
    similar ref is a true one) and ``recall_at_k`` (a true one among the ``k`` most similar). A tie
    ranks the true ref last, so a constant descriptor scores nothing. NaN without revisits."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    q, r = _unit(np.reshape(query_desc, (len(query_poses), -1))), _unit(np.reshape(ref_desc, (len(ref_poses), -1)))
    qp = np.asarray(query_poses, dtype=np.float64).reshape(-1, 7)
    rp = np.asarray(ref_poses, dtype=np.float64).reshape(-1, 7)
    ranks = []
    for i in range(len(qp)):
        true = same_place(qp[i], rp, gt_dist, gt_yaw) if len(rp) else np.zeros(0, bool)
        if not true.any():
            continue
        sim = r @ q[i]
        best = sim[true].max()
        ranks.append(1 + int(np.count_nonzero(~true & (sim >= best))))
    ranks = np.asarray(ranks)
    share = (lambda hit: float(hit.mean())) if len(ranks) else (lambda hit: NAN)
    return {"revisits": int(len(ranks)), "recall_at_1": share(ranks == 1), "recall_at_k": share(ranks <= k)}


def revisit_stamps(today: dict[int, np.ndarray], older: dict[int, np.ndarray], gt_dist: float,
                   gt_yaw: float) -> set[int]:
    """Today's keyframe stamps (``today``: stamp -> ground-truth pose) with a true revisit among ``older``."""
    if not older:
        return set()
    ref = np.array(list(older.values()), dtype=np.float64).reshape(-1, 7)
    return {ns for ns, p in today.items() if same_place(p, ref, gt_dist, gt_yaw).any()}


def verified_loops(matches, gt: dict, today: set[int], older: set[int], revisits: set[int], gt_dist: float,
                   gt_yaw: float) -> dict[str, dict]:
    """Verified cross-session candidates (query in ``today``, match in ``older``), all together
    (``all``) and per ``source``: how many, how many of one place (``correct``), ``precision``,
    ``recall`` (revisits with a correct one over ``revisits``) and ``pose_ok`` (share whose
    T_match_query is within 0.5 m and 5 deg of the ground truth's). ``gt``: stamp -> (env, pose7)."""
    cross = [m for m in matches if m.verified and m.query_stamp_ns in today and m.match_stamp_ns in older]
    groups = {"all": cross, **{s: [] for s in SOURCES}}
    for m in cross:
        groups.setdefault(m.source or "unlabelled", []).append(m)
    out = {}
    for g, ms in groups.items():
        hit, correct, ok = set(), 0, []
        for m in ms:
            q, r = gt[m.query_stamp_ns][1], gt[m.match_stamp_ns][1]
            if same_place(q, r, gt_dist, gt_yaw):
                correct += 1
                hit.add(m.query_stamp_ns)
            if m.pose is not None:
                te, re = pose_error(np.asarray(m.pose, dtype=np.float64), relative_pose(r, q))
                ok.append(te <= POSE_OK_M and re <= POSE_OK_DEG)
        out[g] = {"verified": len(ms), "correct": correct, "precision": correct / len(ms) if ms else NAN,
                  "recall": len(hit & revisits) / len(revisits) if revisits else NAN,
                  "pose_ok": float(np.mean(ok)) if ok else NAN}
    return out


def within_session_precision(matches, gt: dict, today: set[int], gt_dist: float, gt_yaw: float) -> dict:
    """Verified candidates with both keyframes in today's session and the share of one place."""
    ms = [m for m in matches if m.verified and m.query_stamp_ns in today and m.match_stamp_ns in today]
    good = sum(bool(same_place(gt[m.query_stamp_ns][1], gt[m.match_stamp_ns][1], gt_dist, gt_yaw)) for m in ms)
    return {"verified": len(ms), "precision": good / len(ms) if ms else NAN}


def anchored_alignment(stamps_s, optimised, gt: dict, first: set[int], tol_s: float = 5e-3):
    """The first session's rigid alignment onto the ground truth, for the backend's keyframes.

    Backend keyframes (``stamps_s``, ``optimised`` (n, 7) in its map frame) are matched to ground-truth
    stamps (``gt``: stamp_ns -> (env, pose7)) within ``tol_s``. Returns ``(near, close, R, t)``: each
    keyframe's ground-truth stamp, whether it matched, and ``R`` (3, 3), ``t`` (3,) with
    ``R p + t`` ~ ground truth, fitted on the matched keyframes of ``first`` (stamps); R is None when
    fewer than 3 of them matched or the fit is degenerate."""
    keys = np.array(sorted(gt), dtype=np.int64)
    st = np.rint(np.asarray(stamps_s, dtype=np.float64) * 1e9).astype(np.int64)
    if not len(keys) or not len(st):
        return np.zeros(len(st), np.int64), np.zeros(len(st), bool), None, None
    hi = np.clip(np.searchsorted(keys, st), 0, len(keys) - 1)
    lo = np.maximum(hi - 1, 0)
    near = np.where(np.abs(keys[hi] - st) < np.abs(keys[lo] - st), keys[hi], keys[lo])
    close = np.abs(near - st) <= tol_s * 1e9
    old = close & np.isin(near, list(first))
    if old.sum() < 3:
        return near, close, None, None
    g = np.array([gt[int(n)][1][:3] for n in near[old]])
    try:
        R, t, _ = umeyama_alignment(np.asarray(optimised, dtype=np.float64)[old, :3], g)
    except ValueError:
        return near, close, None, None
    return near, close, R, t


def anchored_ate(stamps_s, optimised, odometry, gt: dict, first: set[int], today: set[int],
                 tol_s: float = 5e-3) -> tuple[float, float]:
    """(ATE of today's optimised keyframes, of today's odometry) under ONE rigid alignment of the
    optimised keyframes of the ``first`` session onto the ground truth (RMSE, metres;
    :func:`anchored_alignment`). NaN when either side has fewer than 3 keyframes or the alignment
    is degenerate."""
    near, close, R, t = anchored_alignment(stamps_s, optimised, gt, first, tol_s)
    new = close & np.isin(near, list(today))
    if R is None or new.sum() < 3:
        return NAN, NAN
    g = np.array([gt[int(n)][1][:3] for n in near[new]])

    def rmse(est):
        est = np.asarray(est, dtype=np.float64)[new, :3]
        return float(np.sqrt(np.mean(np.sum((est @ R.T + t - g) ** 2, axis=1))))
    return rmse(optimised), rmse(odometry)
