"""Issue 30 part 5: does the learning node keep its training schedule at 10 Hz, trainer thread vs learner process?

What it measures: per world seed, the demo's synthetic world (``airloop_ros.replay.render_bag``,
default the demo's first-day environments) is replayed over DDS at its real rate (10 Hz, /clock)
through ONE node, ``/airloop_learning`` with the shipped defaults for this world (the synthetic
preset ``airloop_ros/config/synthetic.yaml`` that ``make demo`` uses, training on) and its pose-graph
backend (``airloop_ros.replay.run_replay``), once with ``training.mode:=thread`` (the trainer thread
inside the node process) and once with ``training.mode:=process`` (the learner in a process of its
own): the two replays of a seed run back to back in this one command, the order alternating by
seed, so the modes never share the CPU. Per replay:

- training, read from ONE ``<node>: training`` diagnostics status, the first the probe receives
  after the bag's last image reached it (the end of the replay: what the node owed and did while
  the robot was driving): ``owed_steps`` (the node's ``steps_owed``: ``training.steps_per_keyframe``
  per keyframe stored), ``done_steps`` (its ``steps_owed_done``: owed steps that trained; a node
  without that key: its ``steps``, every step then being paid from the schedule, ``done_from``
  says which), ``owed_share`` = done / owed, ``paid_share`` = (done + ``steps_unservable``, credit
  spent while the memory could not serve a step yet) / owed, ``all_steps`` (``steps``: owed, extra
  and idle ones), ``extra_steps``, ``idle_steps``; the same after the node settled (``*_final``:
  the trainer catches up once the input stops); ``steps_per_s`` = all steps / seconds from the
  first image to the last; ``mode_reported``, ``learner_pid``, ``learner_restarts`` as the node
  reports them (null where the node has no such key: never a number the node did not give);
- drops (the node's ``inputs`` diagnostics after it settled): ``images_dropped`` = images that
  reached the node but were dropped because its worker's queue was full (``image_queue_full``)
  plus the bag's frames that never reached the node (``images_missing``: DDS, best-effort sensor
  QoS, lost while the node's executor was starved); ``verification_jobs_dropped``
  (``verification_queue_full``); ``memory_dropped`` (``memory_queue_full``); every ``dropped.*``;
- keyframe-to-candidate latency over DDS: the bench's probe subscribes to the node's image topic
  (``/camera/image_raw``, the node's sensor-data QoS) and records each image's wall arrival by
  stamp; a candidate's latency = its wall arrival at the probe - the arrival of its query image
  (``query_stamp``) at the probe (decode, queues, embedding, retrieval, verification, publication
  and the DDS hop back); p50 / p99, per seed and over all seeds' candidates;
- re-embedding lag per candidate = ``model_version`` (the model that described the query) -
  ``match_model_version`` (the model that embedded the match): the share of candidates with a lag
  above 0, its mean and max;
- per process (node, learner), sampled every 0.5 s from ``/proc/<pid>``: CPU seconds (user +
  system, ``stat``) at the last sample, i.e. over the process's life; peak RSS (``VmHWM``, MiB).
  The node is this bench's child started by ``run_replay``; the learner is the pid the node's
  training diagnostics name (process mode). A forked learner's pages shared with the node count in
  both peaks. Wall seconds of each replay.

Over seeds, under ``modes.<mode>``: ``owed_steps``, ``done_steps``, ``images_dropped``,
``verification_jobs_dropped`` (sums; ``owed_share`` of the sums), ``latency_p50_ms`` / ``latency_p99_ms`` (over every seed's
candidates together; ``latency_p99_ms_worst_seed``), ``steps_per_s`` (summed steps / summed
seconds), CPU seconds per process (sums), peak RSS per process (worst). ``default_mode`` is
``training.mode``'s shipped default (``airloop_ros.params.PARAMS``; "thread" while the parameter
does not exist). Every run happens in a ROS domain of its own (random); every process started is
stopped; work folders (bags, states, logs) are removed unless ``--keep``.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.training_rate --seeds 91 92 93 --json OUT
        [--frames 500] [--envs meadow_summer,city] [--keep]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from airloop_core.atomic import atomic_write_text
from bench.process_memory import rss_mib
from bench.results import jsonable
from airloop_ros.replay import NODES, PRESET, render_bag, run_replay
from airloop_ros.params import read_params_file

NODE = NODES[0]          # /airloop_learning: training on
MODES = ("thread", "process")
DEFAULT_SEEDS = (91, 92, 93)   # seeds no test or other benchmark uses
DEFAULT_ENVS = "meadow_summer,city"   # the demo's first day
# frames per environment (the world's own default): a seed, both modes, took 3.7 min on the 2-core development machine
DEFAULT_FRAMES = 500
SAMPLE_PERIOD_S = 0.5
MIB = 1024.0


# ------------------------------------------------------------------------------------ pure parts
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


SCHEDULE_KEYS = ("steps", "steps_owed", "steps_owed_done", "steps_unservable", "steps_extra", "steps_idle",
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


def paid(done: int | None, unservable: int | None) -> int | None:
    """Owed steps the trainer got to: done, or spent while the memory could not serve a step yet."""
    return None if done is None or unservable is None else done + unservable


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


def default_mode() -> tuple[str, str]:
    """(``training.mode``'s shipped default, where it came from)."""
    from airloop_ros.params import PARAMS

    for spec in PARAMS:
        if spec.name == "training.mode":
            return str(spec.default), "airloop_ros.params.PARAMS"
    return "thread", "fallback: airloop_ros.params.PARAMS has no training.mode"


# ------------------------------------------------------------------------------------ /proc
def _stat_fields(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def proc_sample(pid: int) -> dict | None:
    """``{'start', 'cpu_s', 'rss_mib', 'hwm_mib'}`` of ``pid`` now; None when it is gone (or a zombie)."""
    try:
        f = _stat_fields(pid)
        rss, hwm = rss_mib(pid)
    except (OSError, IndexError, RuntimeError):
        return None
    tck = os.sysconf("SC_CLK_TCK")
    return {"start": int(f[19]), "cpu_s": (int(f[11]) + int(f[12])) / tck, "rss_mib": rss, "hwm_mib": hwm}


def child_pid(needle: str, parent: int | None = None) -> int | None:
    """The pid of a child of ``parent`` (default this process) whose command line has ``needle``."""
    parent = os.getpid() if parent is None else parent
    want = needle.encode()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            if int(_stat_fields(int(d))[1]) != parent:
                continue
            if want in Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0"):
                return int(d)
        except (OSError, IndexError, ValueError):
            continue
    return None


class ProcTrack:
    """The newest sample of each process seen under one role (a restarted learner is a new pid)."""

    def __init__(self):
        self.last: dict[tuple[int, int], dict] = {}   # (pid, start) -> newest sample

    def add(self, pid: int, sample: dict | None) -> None:
        if sample is None:
            return
        key = (pid, sample["start"])
        old = self.last.get(key, {})
        self.last[key] = dict(sample, hwm_mib=max(sample["hwm_mib"], old.get("hwm_mib", 0.0)),
                              rss_max_mib=max(sample["rss_mib"], old.get("rss_max_mib", 0.0)))

    def cpu_s(self) -> float | None:
        return round(sum(s["cpu_s"] for s in self.last.values()), 2) if self.last else None

    def peak_mib(self) -> float | None:
        return round(max(s["hwm_mib"] for s in self.last.values()), 1) if self.last else None


# ------------------------------------------------------------------------------------ one replay
class Collector:
    """What the bench records around one replay: image and diagnostics arrivals, candidates, /proc."""

    def __init__(self, node: str = NODE):
        self.node = node
        self.hw = f"/{node}"
        self.lock = threading.Lock()
        self.images: dict[int, float] = {}            # stamp ns -> first wall arrival (monotonic s)
        self.candidates: list[tuple[float, int, int, int]] = []  # (arrival, query ns, version, match version)
        self.training: list[tuple[float, dict]] = []  # (arrival, training status)
        self.node_track, self.learner_track = ProcTrack(), ProcTrack()
        self.node_pid: int | None = None
        self._stop = threading.Event()
        self._sampler = threading.Thread(target=self._sample_loop, name="training-rate-sampler", daemon=True)

    # the hooks of run_replay
    def relay(self, probe) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image

        def on_image(raw):
            t = time.monotonic()
            ns = header_stamp_ns(raw)
            with self.lock:
                self.images.setdefault(ns, t)

        def on_diag(arr):
            t = time.monotonic()
            for st in arr.status:
                if st.hardware_id == self.hw and st.name.endswith("training"):
                    with self.lock:
                        self.training.append((t, {kv.key: kv.value for kv in st.values}))
        # the node's image topic (image.topic "camera/image_raw" in the root namespace), its QoS
        probe.create_subscription(Image, "/camera/image_raw", on_image, qos_profile_sensor_data, raw=True)
        probe.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
        self.probe = probe

    def on_candidate(self, name: str, msg) -> None:
        t = time.monotonic()
        if name != self.node:
            return
        q = msg.query_stamp.sec * 1_000_000_000 + msg.query_stamp.nanosec
        with self.lock:
            self.candidates.append((t, q, int(msg.model_version), int(msg.match_model_version)))

    # /proc sampling
    def start(self) -> None:
        self._sampler.start()

    def stop(self) -> None:
        self._stop.set()
        self._sampler.join(10)

    def latest_training(self) -> dict | None:
        with self.lock:
            return self.training[-1][1] if self.training else None

    def _sample_loop(self) -> None:
        needle = f"__node:={self.node}"
        while not self._stop.is_set():
            try:
                if self.node_pid is None:
                    pid = child_pid(needle)
                    if pid is not None:
                        self.node_pid = pid
                if self.node_pid is not None:
                    self.node_track.add(self.node_pid, proc_sample(self.node_pid))
                lp = training_counts(self.latest_training())["learner_pid"]
                if lp:
                    self.learner_track.add(lp, proc_sample(lp))
            except Exception as exc:  # never take the bench down; the numbers it misses stay null
                print(f"[training_rate] sampler: {type(exc).__name__}: {exc}", flush=True)
            self._stop.wait(SAMPLE_PERIOD_S)


def mode_row(seed: int, mode: str, frames: int, col: Collector, res, wall_s: float,
             steps_per_keyframe: float) -> dict:
    """One replay's row from what the collector recorded and run_replay returned."""
    with col.lock:
        images = dict(col.images)
        cands = list(col.candidates)
        training = list(col.training)
    first = min(images.values()) if images else None
    last = max(images.values()) if images else None
    live = training_counts(first_after(training, last) if last is not None else None)
    final = training_counts(training[-1][1] if training else None)
    lat_s, unpaired = pair_latencies([(t, q) for t, q, _, _ in cands], images)
    lat_ms = [round(1e3 * x, 2) for x in lat_s]
    lags = reembed_lags((v, m) for _, _, v, m in cands)
    drops = drop_counts(res.inputs.get(col.node), frames)
    keyframes = len(res.keyframes.get(col.node, []))
    owed, done = live["steps_owed"], live["done"]
    replay_s = (last - first) if first is not None else None
    lp = final["learner_pid"] or live["learner_pid"]
    row = {
        "seed": seed, "mode": mode, "mode_reported": final["mode"], "frames": frames, **drops,
        "keyframes": keyframes, "model_version": res.model_version.get(col.node),
        "owed_steps": owed, "done_steps": done, "done_from": live["done_from"], "owed_share": share(done, owed),
        "paid_steps": paid(done, live["steps_unservable"]),
        "paid_share": share(paid(done, live["steps_unservable"]), owed),
        "all_steps": live["steps"], "unservable_steps": live["steps_unservable"], "extra_steps": live["steps_extra"],
        "idle_steps": live["steps_idle"], "learner_keyframes_lost": final["learner_keyframes_lost"],
        # the schedule by the bench's own count (steps_per_keyframe x keyframes the node saved): a check
        # of the node's steps_owed, not a replacement for it
        "owed_steps_schedule_check": round(steps_per_keyframe * keyframes, 1),
        "owed_steps_final": final["steps_owed"], "done_steps_final": final["done"], "all_steps_final": final["steps"],
        "steps_per_s": share(live["steps"], replay_s), "replay_s": None if replay_s is None else round(replay_s, 2),
        "learner_pid": lp, "learner_restarts": final["learner_restarts"],
        "candidates": len(cands), "latency_unpaired": unpaired,
        "latency_p50_ms": percentile(lat_ms, 50), "latency_p99_ms": percentile(lat_ms, 99),
        "reembed_lag": lag_summary(lags),
        "cpu_s": {"node": col.node_track.cpu_s(), "learner": col.learner_track.cpu_s()},
        "cpu_s_node_at_settle": round(res.cpu_s[col.node], 2) if col.node in res.cpu_s else None,
        "peak_rss_mib": {"node": col.node_track.peak_mib(), "learner": col.learner_track.peak_mib()},
        "learner_pids_seen": sorted(p for p, _ in col.learner_track.last),
        "wall_s": round(wall_s, 1), "load_average_end": round(os.getloadavg()[0], 2),
        "latencies_ms": lat_ms, "reembed_lags": lags,
    }
    return row


def run_mode(seed: int, mode: str, bag: Path, frames: int, work: Path, steps_per_keyframe: float,
             extra: dict | None = None) -> dict:
    sub = work / mode
    sub.mkdir()
    col = Collector()
    col.start()
    t0 = time.monotonic()
    try:
        res = run_replay(sub, bag, {NODE: True}, n_images=frames, node_extra={**(extra or {}), "training.mode": mode},
                         relay=col.relay, on_candidate=col.on_candidate,
                         log=lambda s: print(f"[seed {seed} {mode}] {s}", flush=True))
    finally:
        col.stop()
    row = mode_row(seed, mode, frames, col, res, time.monotonic() - t0, steps_per_keyframe)
    if row["mode_reported"] is not None and row["mode_reported"] != mode:
        print(f"[seed {seed} {mode}] WARNING: the node reports training mode {row['mode_reported']!r}", flush=True)
    return row


def run_seed(index: int, seed: int, envs: list[str], frames_per_env: int, work: Path,
             steps_per_keyframe: float, extra: dict | None = None) -> dict:
    t0 = time.monotonic()
    bag = work / "bag"
    gt, _ = render_bag(bag, seed, envs, frames_per_env)
    print(f"[seed {seed}] rendered {len(gt)} frames in {time.monotonic() - t0:.0f} s", flush=True)
    order = MODES if index % 2 == 0 else MODES[::-1]   # alternate which mode gets the fresher machine
    out = {"seed": seed, "order": list(order), "frames": len(gt), "modes": {}}
    for mode in order:
        row = run_mode(seed, mode, bag, len(gt), work, steps_per_keyframe, extra)
        out["modes"][mode] = row
        print(f"[seed {seed} {mode}] " + _line(row), flush=True)
    out["wall_s"] = round(time.monotonic() - t0, 1)
    return out


# ------------------------------------------------------------------------------------ report
def _f(x, d=1):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{d}f}"


def _i(x):
    return "-" if x is None else str(x)


def _line(r: dict) -> str:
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
             "of the replay (paid: done + unservable); latency over all seeds' candidates; CPU summed, peak RSS "
             "worst over seeds", "",
             HEAD.format(first="mode"), "|---" * 17 + "|"]
    for mode in MODES:
        lines.append(f"| {mode} " + _cells(doc["modes"][mode]))
    lines += ["", HEAD.format(first="seed | mode"), "|---" * 18 + "|"]
    for s in doc["seeds"]:
        for mode in s["order"]:
            lines.append(f"| {s['seed']} | {mode} " + _cells(s["modes"][mode]))
    return "\n".join(lines)


def build_doc(seeds: list[dict], config: dict) -> dict:
    mode, source = default_mode()
    return {"bench": "training_rate", "config": config, "default_mode": mode, "default_mode_source": source,
            "modes": {m: aggregate([s["modes"][m] for s in seeds]) for m in MODES}, "seeds": seeds,
            "wall_s": round(sum(s["wall_s"] for s in seeds), 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS),
                    help="world seeds (the issue's result needs at least 3)")
    ap.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames per environment (10 Hz)")
    ap.add_argument("--envs", default=DEFAULT_ENVS, help="comma-separated environments (default: the demo's "
                                                         "first day)")
    ap.add_argument("--json", default=None, help="write the results here (atomically)")
    ap.add_argument("--keep", action="store_true", help="keep the work folders (bags, states, logs)")
    ap.add_argument("--node-param", action="append", default=[], metavar="KEY:=VALUE",
                    help="a node parameter over the preset for both modes (e.g. a heavier training step: "
                         "model.freeze_stages:=5); repeatable")
    args = ap.parse_args(argv)
    extra = {}
    for item in args.node_param:
        key, sep, value = item.partition(":=")
        if not sep or not key:
            ap.error(f"--node-param wants KEY:=VALUE, got {item!r}")
        extra[key] = yaml.safe_load(value)
    if len(set(args.seeds)) != len(args.seeds):
        ap.error(f"--seeds must be distinct, got {args.seeds}")
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    if not envs:
        ap.error("--envs names no environment")
    if args.frames < 1:
        ap.error(f"--frames must be >= 1, got {args.frames}")
    if len(args.seeds) < 3:
        print(f"note: {len(args.seeds)} seed(s); the issue's result asks for at least 3", flush=True)
    os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 200))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    p = read_params_file(PRESET)
    spk = float(p["training.steps_per_keyframe"])
    mode, source = default_mode()
    print(f"load average at start {os.getloadavg()}; ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']}; "
          f"default training.mode {mode!r} ({source}); steps_per_keyframe {spk}", flush=True)
    t0 = time.monotonic()
    seeds = []
    for i, seed in enumerate(args.seeds):
        work = Path(tempfile.mkdtemp(prefix=f"bench_training_rate_{seed}_"))
        try:
            seeds.append(run_seed(i, seed, envs, args.frames, work, spk, extra))
        finally:
            if args.keep:
                print(f"[seed {seed}] kept {work}", flush=True)
            else:
                shutil.rmtree(work, ignore_errors=True)
        print(f"[seed {seed}] done in {seeds[-1]['wall_s']} s", flush=True)
    config = {"seeds": args.seeds, "envs": envs, "frames_per_env": args.frames, "rate_hz": 10.0,
              "node": NODE, "preset": str(PRESET.relative_to(PRESET.parents[2])),
              "node_params": {m: {**extra, "training.mode": m} for m in MODES}, "steps_per_keyframe": spk,
              "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "cpus": os.cpu_count(),
              "argv": sys.argv[1:] if argv is None else list(argv)}
    doc = build_doc(seeds, config)
    print()
    print(table(doc))
    print(f"\ntotal {time.monotonic() - t0:.0f} s")
    if args.json:
        atomic_write_text(args.json, json.dumps(jsonable(doc), indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
