"""The tables of ``python -m bench.training_rate``: one line per replay, the modes over seeds and per seed."""

from __future__ import annotations

import math

from bench.training_rate_counts import MODES


def _f(x, d=1):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{d}f}"


def _i(x):
    return "-" if x is None else str(x)


def line(r: dict) -> str:
    """One replay's row in a line (the progress the bench prints)."""
    return (f"owed {_i(r['owed_steps'])} done {_i(r['done_steps'])} (share {_f(r['owed_share'], 2)}), "
            f"{_f(r['steps_per_s'], 2)} steps/s; images dropped {r['images_dropped']} "
            f"(queue {r['image_queue_full']}, missing {r['images_missing']}), verification jobs dropped "
            f"{r['verification_jobs_dropped']}; latency p50/p99 {_f(r['latency_p50_ms'])}/{_f(r['latency_p99_ms'])} ms "
            f"({r['candidates']} candidates); lag>0 {_f(r['reembed_lag']['share'], 2)}; CPU node/learner "
            f"{_f(r['cpu_s']['node'])}/{_f(r['cpu_s']['learner'])} s; peak RSS {_f(r['peak_rss_mib']['node'], 0)}"
            f"/{_f(r['peak_rss_mib']['learner'], 0)} MiB; {r['wall_s']} s")


HEAD = ("| {first} | owed | done | share | paid share | steps/s | img dropped | verif dropped | lat p50 ms | lat p99 ms "
        "| lag>0 | lag max | CPU node s | CPU learner s | RSS node MiB | RSS learner MiB | wall s |")


def _cells(r: dict) -> str:
    lag = r["reembed_lag"]
    return (f"| {_i(r['owed_steps'])} | {_i(r['done_steps'])} | {_f(r['owed_share'], 2)} | {_f(r['paid_share'], 2)} "
            f"| {_f(r['steps_per_s'], 2)} "
            f"| {r['images_dropped']} | {r['verification_jobs_dropped']} | {_f(r['latency_p50_ms'])} "
            f"| {_f(r['latency_p99_ms'])} | {_f(lag['share'], 2)} | {_i(lag['max'])} | {_f(r['cpu_s']['node'])} "
            f"| {_f(r['cpu_s']['learner'])} | {_f(r['peak_rss_mib']['node'], 0)} "
            f"| {_f(r['peak_rss_mib']['learner'], 0)} | {_f(r['wall_s'])} |")


def table(doc: dict) -> str:
    lines = [f"Training rate, thread vs process (default mode {doc['default_mode']}); owed / done steps at the end "
             "of the replay (paid: done + forgiven); latency over all seeds' candidates; CPU summed, peak RSS "
             "worst over seeds", "",
             HEAD.format(first="mode"), "|---" * 17 + "|"]
    for mode in MODES:
        lines.append(f"| {mode} " + _cells(doc["modes"][mode]))
    lines += ["", HEAD.format(first="seed | mode"), "|---" * 18 + "|"]
    for s in doc["seeds"]:
        for mode in s["order"]:
            lines.append(f"| {s['seed']} | {mode} " + _cells(s["modes"][mode]))
    return "\n".join(lines)
