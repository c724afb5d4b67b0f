"""The pure parts of ``python -m bench.training_rate``: an image's stamp from its raw CDR, latency pairing,
percentiles, re-embedding lag, the node's training and drop counters (None where the node has no such
key), and one mode's aggregation over seeds into the fixed JSON keys."""

from __future__ import annotations

import numpy as np

MODES = ("thread", "process")   # training.mode: the trainer thread in the node, the learner process


def header_stamp_ns(raw: bytes) -> int:
    """Stamp (ns) of a serialized message that starts with a ``std_msgs/Header`` (CDR: a 4-byte
    encapsulation header, then ``int32 sec``, ``uint32 nanosec``), read without deserializing the
    rest (an image's pixels)."""
    if len(raw) < 12:
        raise ValueError(f"{len(raw)} bytes: too short for a CDR header stamp")
    kind = raw[1]  # 0x00 CDR big endian, 0x01 CDR little endian (PL_CDR: 0x02 / 0x03)
    order = "little" if kind & 1 else "big"
    sec = int.from_bytes(raw[4:8], order, signed=True)
    nsec = int.from_bytes(raw[8:12], order, signed=False)
    return sec * 1_000_000_000 + nsec


def percentile(xs, q: float) -> float | None:
    """The ``q`` percentile (linear interpolation) of ``xs``; None when empty."""
    a = np.asarray(list(xs), dtype=np.float64)
    return float(np.percentile(a, q)) if a.size else None


def pair_latencies(candidates, arrivals: dict[int, float]) -> tuple[list[float], int]:
    """(latency s per candidate whose query image the probe saw, count of the others).

    ``candidates``: (wall arrival s, query stamp ns) per candidate; ``arrivals``: image stamp ns ->
    wall arrival s of that image at the probe (the same clock)."""
    out, unpaired = [], 0
    for t, query_ns in candidates:
        t0 = arrivals.get(int(query_ns))
        if t0 is None:
            unpaired += 1
        else:
            out.append(float(t) - t0)
    return out, unpaired


def reembed_lags(versions) -> list[int]:
    """Per candidate ``model_version - match_model_version`` (``versions``: pairs of them)."""
    return [int(q) - int(m) for q, m in versions]


def lag_summary(lags) -> dict:
    """Share of candidates whose match was embedded by an older model, mean and max lag."""
    a = np.asarray(list(lags), dtype=np.int64)
    if not a.size:
        return {"candidates": 0, "lagging": 0, "share": None, "mean": None, "max": None}
    return {"candidates": int(a.size), "lagging": int(np.count_nonzero(a > 0)),
            "share": float(np.mean(a > 0)), "mean": float(a.mean()), "max": int(a.max())}


def as_int(value) -> int | None:
    """A diagnostics value as an int; None when absent or empty (a key the node does not have)."""
    if value is None:
        return None
    s = str(value).strip()
    if s == "" or s.lower() == "none":
        return None
    return int(float(s))


SCHEDULE_KEYS = ("steps", "steps_owed", "steps_owed_done", "steps_unservable", "steps_forgiven", "steps_extra",
                 "steps_idle",
                 "learner_pid", "learner_restarts", "learner_keyframes_lost", "model_version")


def training_counts(status: dict | None) -> dict:
    """The training-schedule keys of a ``<node>: training`` status (None for each key it lacks), and
    ``done``: the owed steps done, the node's ``steps_owed_done``; on a node without that key, its
    ``steps`` (there every step was paid from the schedule's credit), with ``done_from`` saying which."""
    s = status or {}
    out = {k: as_int(s.get(k)) for k in SCHEDULE_KEYS}
    mode = s.get("mode")
    out["mode"] = (str(mode) or None) if mode is not None else None
    if out["steps_owed_done"] is not None:
        out["done"], out["done_from"] = out["steps_owed_done"], "steps_owed_done"
    else:
        out["done"], out["done_from"] = out["steps"], None if out["steps"] is None else "steps"
    return out


def paid(done: int | None, forgiven: int | None) -> int | None:
    """Owed steps the schedule settled: done, or forgiven (credit beyond what a filling memory may keep owing)."""
    return None if done is None or forgiven is None else done + forgiven


def share(num, den) -> float | None:
    return None if num is None or den is None or den <= 0 else num / den


def drop_counts(inputs: dict | None, frames: int) -> dict:
    """Drops from a node's ``inputs`` diagnostics: ``images_dropped`` = ``image_queue_full`` + the
    bag's ``frames`` that never reached the node (``images_missing``), verification jobs, memory."""
    s = inputs or {}
    dropped = {k[len("dropped."):]: as_int(v) or 0 for k, v in s.items() if k.startswith("dropped.")}
    images = as_int(s.get("images")) or 0
    missing = max(0, frames - images)
    queue_full = dropped.get("image_queue_full", 0)
    return {"images": images, "images_missing": missing, "image_queue_full": queue_full,
            "images_dropped": queue_full + missing,
            "verification_jobs_dropped": dropped.get("verification_queue_full", 0),
            "memory_dropped": dropped.get("memory_queue_full", 0), "dropped": dropped}


def first_after(timed: list[tuple[float, dict]], t: float) -> dict | None:
    """The first ``(time, status)``'s status at ``t`` or later (``timed`` in arrival order); the
    last one when none is that late; None when empty."""
    for ti, st in timed:
        if ti >= t:
            return st
    return timed[-1][1] if timed else None


def _sum(values) -> int | float | None:
    """Sum; None when any value is None (a counter some replay lacked) or there are none."""
    vals = list(values)
    if not vals or any(v is None for v in vals):
        return None
    return sum(vals)


def _max(values):
    vals = [v for v in values if v is not None]
    return max(vals) if vals else None


def _ms(x):
    return None if x is None else 1e3 * x


def aggregate(rows: list[dict]) -> dict:
    """One mode over seeds (``rows``: that mode's per-seed rows, :func:`mode_row`): the fixed keys
    ``owed_steps``, ``done_steps``, ``images_dropped`` (sums) and ``latency_p99_ms`` (over all the
    seeds' candidates together), and the rest beside them."""
    lat = [x for r in rows for x in r["latencies_ms"]]
    lags = [x for r in rows for x in r["reembed_lags"]]
    owed, done = _sum(r["owed_steps"] for r in rows), _sum(r["done_steps"] for r in rows)
    paid_ = _sum(r["paid_steps"] for r in rows)
    replay_s = sum(r["replay_s"] or 0.0 for r in rows)
    return {
        "seeds": [r["seed"] for r in rows],
        "owed_steps": owed, "done_steps": done, "owed_share": share(done, owed),
        "paid_steps": paid_, "paid_share": share(paid_, owed),
        "all_steps": _sum(r["all_steps"] for r in rows),
        "unservable_steps": _sum(r["unservable_steps"] for r in rows),
        "forgiven_steps": _sum(r["forgiven_steps"] for r in rows),
        "extra_steps": _sum(r["extra_steps"] for r in rows), "idle_steps": _sum(r["idle_steps"] for r in rows),
        "done_from": sorted({str(r["done_from"]) for r in rows}),
        "owed_steps_final": _sum(r["owed_steps_final"] for r in rows),
        "done_steps_final": _sum(r["done_steps_final"] for r in rows),
        "steps_per_s": share(_sum(r["all_steps"] for r in rows), replay_s),
        "images_dropped": sum(r["images_dropped"] for r in rows),
        "images_missing": sum(r["images_missing"] for r in rows),
        "image_queue_full": sum(r["image_queue_full"] for r in rows),
        "verification_jobs_dropped": sum(r["verification_jobs_dropped"] for r in rows),
        "memory_dropped": sum(r["memory_dropped"] for r in rows),
        "frames": sum(r["frames"] for r in rows), "images": sum(r["images"] for r in rows),
        "keyframes": sum(r["keyframes"] for r in rows),
        "candidates": sum(r["candidates"] for r in rows),
        "latency_candidates": len(lat), "latency_unpaired": sum(r["latency_unpaired"] for r in rows),
        "latency_p50_ms": percentile(lat, 50), "latency_p99_ms": percentile(lat, 99),
        "latency_p99_ms_worst_seed": _max(r["latency_p99_ms"] for r in rows),
        "reembed_lag": lag_summary(lags),
        "cpu_s": {p: _sum(r["cpu_s"][p] for r in rows) for p in ("node", "learner")},
        "peak_rss_mib": {p: _max(r["peak_rss_mib"][p] for r in rows) for p in ("node", "learner")},
        "learner_restarts": _sum(r["learner_restarts"] for r in rows),
        "modes_reported": sorted({str(r["mode_reported"]) for r in rows}),
        "wall_s": round(sum(r["wall_s"] for r in rows), 1),
    }


def default_mode(preset: dict | None = None) -> tuple[str, str]:
    """(``training.mode``'s shipped default for the benchmarked world, where it came from): the preset's
    (``preset``: its flat parameters, with ``preset_name``) when it sets one, else the table's."""
    from airloop_ros.settings import PARAMS

    if preset and "training.mode" in preset:
        return str(preset["training.mode"]), str(preset.get("preset_name", "the preset"))
    for spec in PARAMS:
        if spec.name == "training.mode":
            return str(spec.default), "airloop_ros.settings.PARAMS"
    return "thread", "fallback: airloop_ros.settings.PARAMS has no training.mode"
