"""The pure parts of ``python -m bench.sessions``: a session's tie-in (the node's figure or the bench's),
the revisits after it, the images a node dropped; the summary over seeds (means, paired intervals,
forgetting) and its table.

    .venv/bin/python -m bench.sessions_summary RUN.json

prints the summary of a saved run again, as this code computes it (figures added since the run
included), from the per-seed rows the run saved."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from airloop_core.metrics.paired import PairedDifference, paired_difference

KINDS = ("learning", "frozen")
# with --idle-steps: the learning node consolidated while parked between sessions (airloop-train)
IDLE = "learning_idle"
NAN = float("nan")


# ------------------------------------------------------------------------------------ pure scoring
def tie_in_index(today_stamps, matches, older: set[int]) -> int | None:
    """The bench's tie-in: the index, in today's keyframe order (by stamp), of the first of today's
    keyframes that is the query of a verified candidate to an older session's keyframe; None: none."""
    pos = {ns: i for i, ns in enumerate(sorted(today_stamps))}
    idx = [pos[m.query_stamp_ns] for m in matches
           if m.verified and m.query_stamp_ns in pos and m.match_stamp_ns in older]
    return min(idx) if idx else None


def revisits_after_tie_in(today_stamps, revisits: set[int], until: int | None) -> set[int]:
    """The revisits among today's keyframes from the tie-in on (``until``: keyframes before it, in
    stamp order); empty when the session never tied in."""
    if until is None:
        return set()
    return set(sorted(today_stamps)[until:]) & set(revisits)


def revisits_before(today_stamps, revisits: set[int], until: int | None) -> int:
    """How many of today's revisits come before keyframe ``until`` (stamp order): the revisits a session
    passed without a loop, the part of a wait that retrieval could have cut (keyframes with nothing
    older of the same place, e.g. a road driven the other way, count in the keyframes, not here);
    ``until`` None (never): all of them."""
    if until is None:
        return len(set(revisits))
    return len(set(sorted(today_stamps)[:until]) & set(revisits))


def node_tie_in(status: dict | None) -> tuple[bool, int | None] | None:
    """(tied, keyframes until the tie-in or None) from the node's ``proximity`` status; None when the
    node publishes no such status (or one without ``tied_in``)."""
    if not status or "tied_in" not in status:
        return None
    tied = str(status["tied_in"]).strip().lower() == "true"
    try:
        n = int(status.get("keyframes_until_tie_in", -1))
    except (TypeError, ValueError):
        n = -1
    return tied, (n if tied and n >= 0 else None)


def tie_in(status: dict | None, bench_index: int | None) -> dict:
    """The tie-in figure of a session: the node's when it reports one, else the bench's."""
    node = node_tie_in(status)
    if node is not None:
        return {"tied_in": node[0], "keyframes_until_tie_in": node[1], "tie_in_from": "node"}
    return {"tied_in": bench_index is not None, "keyframes_until_tie_in": bench_index, "tie_in_from": "bench"}


def images_dropped(inputs: dict) -> int:
    """Sum of the node's ``dropped.*`` input counters (its inputs diagnostics)."""
    total = 0
    for k, v in (inputs or {}).items():
        if k.startswith("dropped."):
            try:
                total += int(float(v))
            except ValueError:
                pass
    return total


# ------------------------------------------------------------------------------------ aggregation
def _mean(values) -> float:
    v = np.array([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else NAN


def _median(values) -> float:
    v = np.array([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else NAN


def _interval(d) -> dict:
    return {"mean": d.mean, "low": d.low, "high": d.high, "n": d.n, "skipped": d.skipped}


def censored_until(row: dict) -> float:
    """Keyframes until the tie-in; a session that never tied counts all its keyframes (a lower bound)."""
    if row["tied_in"] and row["keyframes_until_tie_in"] is not None:
        return float(row["keyframes_until_tie_in"])
    return float(row["keyframes"])


def censored_first_loop(row: dict) -> float:
    """Keyframes before today's first verified loop to an older session (the bench's ``tie_in_bench``):
    the descriptor's and the verifier's part of the wait for the tie-in, without the backend's second
    loop and round trip; a session without one counts all its keyframes (a lower bound)."""
    n = row.get("tie_in_bench")
    return float(row["keyframes"]) if n is None else float(n)


def summarise(rows: list[dict]) -> dict:
    """The ``summary`` of per-seed ``rows`` (each ``{kind: {"sessions": [...], "forgetting": {...}}}``)."""
    if not rows:
        raise ValueError("no seeds to summarise")
    kinds = [k for k in (*KINDS, IDLE) if all(k in r for r in rows)]
    n_sessions = {len(r[k]["sessions"]) for r in rows for k in kinds}
    if len(n_sessions) != 1:
        raise ValueError(f"seeds disagree on the number of sessions: {sorted(n_sessions)}")
    out: dict = {}
    for kind in kinds:
        per = []
        for j in range(len(rows[0][kind]["sessions"])):
            ss = [r[kind]["sessions"][j] for r in rows]
            tied = [bool(s["tied_in"]) for s in ss]
            per.append({
                "session": ss[0]["session"], "environment": ss[0]["environment"],
                "appearance_r1": _mean(s["appearance_r1"] for s in ss),
                "appearance_rk": _mean(s["appearance_rk"] for s in ss),
                "tied_in": {"all": all(tied), "share": float(np.mean(tied))},
                "tie_in_from_node": float(np.mean([s["tie_in_from"] == "node" for s in ss])),
                "keyframes_until_tie_in": _mean(s["keyframes_until_tie_in"] for s in ss if s["tied_in"]),
                "keyframes_until_tie_in_censored": _mean(censored_until(s) for s in ss),
                "keyframes_until_first_loop": _mean(censored_first_loop(s) for s in ss),
                "revisits_before_first_loop": _mean(s.get("revisits_before_first_loop") for s in ss),
                "revisits_before_tie_in": _mean(s.get("revisits_before_tie_in") for s in ss),
                "verified_recall": _mean(s["verified_recall"] for s in ss),
                "verified_recall_after_tie_in": _mean(s.get("verified_recall_after_tie_in") for s in ss),
                "verified_precision": _mean(s["verified_precision"] for s in ss),
                "verified_pose_ok": _mean(s["verified_pose_ok"] for s in ss),
                "within_session_precision": _mean(s["within_session_precision"] for s in ss),
                "anchored_ate_opt": _mean(s["anchored_ate_opt"] for s in ss),
                "anchored_ate_odom": _mean(s["anchored_ate_odom"] for s in ss),
                # an untied session lies anywhere (hundreds of metres off): one seed can swamp the mean
                "anchored_ate_opt_median": _median(s["anchored_ate_opt"] for s in ss),
                "images_dropped": _mean(s["images_dropped"] for s in ss),
                "images_missing": _mean(s.get("images_missing") for s in ss),
                "keyframes": _mean(s["keyframes"] for s in ss),
                "revisits": _mean(s["revisits"] for s in ss),
            })
        out[kind] = per

    def last(kind, f):
        return [f(r[kind]["sessions"][-1]) for r in rows]
    out["paired_r1_last"] = _interval(paired_difference(last("learning", lambda s: s["appearance_r1"]),
                                                        last("frozen", lambda s: s["appearance_r1"])))
    out["paired_until_tie_in_last"] = _interval(paired_difference(last("learning", censored_until),
                                                                  last("frozen", censored_until)))
    out["paired_first_loop_last"] = _interval(paired_difference(last("learning", censored_first_loop),
                                                                last("frozen", censored_first_loop)))

    def before_tie(s):  # runs saved before the figure existed have no such key: NaN, counted as skipped
        return NAN if s.get("revisits_before_tie_in") is None else float(s["revisits_before_tie_in"])
    out["paired_revisits_before_tie_in_last"] = _interval(paired_difference(last("learning", before_tie),
                                                                            last("frozen", before_tie)))
    if IDLE in kinds:  # what the parked time adds: against the frozen node and against learning online only
        out["paired_r1_last_idle"] = _interval(paired_difference(last(IDLE, lambda s: s["appearance_r1"]),
                                                                 last("frozen", lambda s: s["appearance_r1"])))
        out["paired_r1_last_idle_minus_learning"] = _interval(paired_difference(
            last(IDLE, lambda s: s["appearance_r1"]), last("learning", lambda s: s["appearance_r1"])))
        out["paired_until_tie_in_last_idle"] = _interval(paired_difference(last(IDLE, censored_until),
                                                                           last("frozen", censored_until)))
    fl = [r["learning"]["forgetting"] for r in rows]
    ff = [r["frozen"]["forgetting"] for r in rows]
    out["forgetting"] = {
        "learning_r1_first_model": _mean(f["r1_first_model"] for f in fl),
        "learning_r1_final_model": _mean(f["r1_final_model"] for f in fl),
        "frozen_r1_final_model": _mean(f["r1_final_model"] for f in ff),
        # what the learning node keeps of the first session, against the never-changing frozen model
        "paired_learning_minus_frozen": _interval(paired_difference([f["r1_final_model"] for f in fl],
                                                                    [f["r1_final_model"] for f in ff])),
        # the learning node's own loss since the end of the first session
        "paired_learning_final_minus_first": _interval(paired_difference([f["r1_final_model"] for f in fl],
                                                                         [f["r1_first_model"] for f in fl])),
    }
    return out


def format_table(summary: dict, top_k: int) -> str:
    """The markdown table of the summary (means over seeds) and the paired lines."""
    def f(x):
        return "-" if x is None or x != x else f"{x:.2f}"
    lines = [f"| node | session | environment | kf | revisits | R@1 | R@{top_k} | tied (share) | kf until tie-in "
             "| kf before 1st loop | revisits before tie-in | v.recall | v.prec | pose ok | within v.prec | anchored ATE opt (median) | anchored ATE odom "
             "| dropped / missing |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind in (*KINDS, IDLE):
        for s in summary.get(kind, []):
            lines.append(f"| {kind} | {s['session']} | {s['environment']} | {f(s['keyframes'])} | {f(s['revisits'])} "
                         f"| {f(s['appearance_r1'])} | {f(s['appearance_rk'])} | {f(s['tied_in']['share'])} "
                         f"| {f(s['keyframes_until_tie_in'])} | {f(s['keyframes_until_first_loop'])} "
                         f"| {f(s['revisits_before_tie_in'])} "
                         f"| {f(s['verified_recall'])} "
                         f"| {f(s['verified_precision'])} | {f(s['verified_pose_ok'])} "
                         f"| {f(s['within_session_precision'])} | {f(s['anchored_ate_opt'])} "
                         f"({f(s['anchored_ate_opt_median'])}) | {f(s['anchored_ate_odom'])} "
                         f"| {f(s['images_dropped'])} / {f(s['images_missing'])} |")

    def iv(d):   # the one interval format (PairedDifference), from the summary's dict
        return str(PairedDifference(**{k: d[k] for k in PairedDifference._fields}))
    fg = summary["forgetting"]
    lines += ["", f"appearance R@1 at the last session, learning - frozen (95 % t): {iv(summary['paired_r1_last'])}",
              "keyframes until tie-in at the last session (untied = all of today's), learning - frozen: "
              f"{iv(summary['paired_until_tie_in_last'])}",
              "keyframes before the first verified loop to an older session at the last session, learning - "
              f"frozen: {iv(summary['paired_first_loop_last'])}",
              "revisits passed before the tie-in at the last session, learning - frozen: "
              f"{iv(summary['paired_revisits_before_tie_in_last'])}",
              f"forgetting, first session's R@1: learning {f(fg['learning_r1_first_model'])} at the end of it -> "
              f"{f(fg['learning_r1_final_model'])} with the final model; frozen {f(fg['frozen_r1_final_model'])}; "
              f"learning - frozen {iv(fg['paired_learning_minus_frozen'])}; learning final - first "
              f"{iv(fg['paired_learning_final_minus_first'])}"]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sessions_summary", description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a JSON that python -m bench.sessions wrote")
    args = ap.parse_args(argv)
    try:
        with open(args.run) as f:
            seeds = json.load(f)["seeds"]
        top_k = int(seeds[0]["learning"]["sessions"][0]["top_k"])
        summary = summarise(seeds)
    except (OSError, ValueError, KeyError, IndexError, TypeError) as e:
        print(f"{args.run}: not a run of python -m bench.sessions ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    print(format_table(summary, top_k))
    return 0


if __name__ == "__main__":
    sys.exit(main())
