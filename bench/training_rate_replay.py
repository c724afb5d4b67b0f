"""One replay of ``python -m bench.training_rate``: what the bench records around it (image, candidate and
diagnostics arrivals at its probe; the node's and the learner's ``/proc``), and that replay's row."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from airloop_ros.replay.bag_replay import NODES, render_bag, run_replay
from airloop_ros.ros.messages import stamp_to_ns
from bench.process_memory import rss_mib
from bench.process_stat import child_pid, cpu_seconds, stat_fields
from bench.training_rate_counts import (
    MODES,
    drop_counts,
    first_after,
    header_stamp_ns,
    lag_summary,
    paid,
    pair_latencies,
    percentile,
    reembed_lags,
    share,
    training_counts,
)
from bench.training_rate_report import line

NODE = NODES[0]          # /airloop_learning: training on
SAMPLE_PERIOD_S = 0.5


# ------------------------------------------------------------------------------------ /proc
def proc_sample(pid: int) -> dict | None:
    """``{'start', 'cpu_s', 'rss_mib', 'hwm_mib'}`` of ``pid`` now; None when it is gone (or a zombie)."""
    try:
        f = stat_fields(pid)
        rss, hwm = rss_mib(pid)
    except (OSError, IndexError, RuntimeError):
        return None
    return {"start": int(f[19]), "cpu_s": cpu_seconds(f), "rss_mib": rss, "hwm_mib": hwm}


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
        q = stamp_to_ns(msg.query_stamp)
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
        "paid_steps": paid(done, live["steps_forgiven"]),
        "paid_share": share(paid(done, live["steps_forgiven"]), owed),
        "all_steps": live["steps"], "unservable_steps": live["steps_unservable"],
        "forgiven_steps": live["steps_forgiven"], "extra_steps": live["steps_extra"],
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
        print(f"[seed {seed} {mode}] " + line(row), flush=True)
    out["wall_s"] = round(time.monotonic() - t0, 1)
    return out
