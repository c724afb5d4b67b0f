"""Replaying a bag through AirLoop nodes and their backends over DDS, and what a replay gives back.

:func:`run_replay` starts each node (``python -m airloop_ros.loop_node.main`` with a parameter file,
default the synthetic preset :data:`PRESET`) and its pose-graph backend ``/<node>_graph``
(:func:`backend_name`), replays a bag with ``bags_tools.play`` (/clock included), records every
candidate (:class:`Match`), saves each node's state and asks each backend for its files; a
:class:`ReplayResult` holds it all. :func:`render_bag` writes the synthetic world's bag with its
ground truth. Shared by ``make demo`` (:mod:`airloop_ros.replay.demo`) and the benches; scoring a replay
is :mod:`airloop_ros.replay.scoring`. Every process started is stopped at the end (SIGINT, then kill).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from airloop_ros.ros.messages import stamp_to_ns

NODES = ("airloop_learning", "airloop_frozen")
PRESET = Path(__file__).resolve().parents[1] / "config" / "synthetic.yaml"
PLAY_TOPICS = ("/camera/image_raw", "/odom", "/airloop/environment", "/camera/depth/image_raw", "/camera/camera_info",
               "/tf_static")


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


def node_cmd(name: str, state: Path, learning: bool, params_file=PRESET, extra: dict | None = None) -> list[str]:
    """The node under ``name`` with the preset and only what a replay must set."""
    # its backend's map poses (proximity loops): the backend of a replay is /<name>_graph
    p = {"state_path": str(state), "load_on_start": "false", "autosave_period_s": "0.0",
         "training.enabled": "true" if learning else "false", "diagnostics.period_s": "0.5",
         "proximity.poses_topic": f"/{backend_name(name)}/keyframe_poses"}
    p.update({k: str(v) for k, v in (extra or {}).items()})
    # The params file first: a later one would override the -p flags.
    cmd = [sys.executable, "-m", "airloop_ros.loop_node.main", "--ros-args", "-r", f"__node:={name}",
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
    cmd = [sys.executable, "-m", "airloop_ros.backend.pose_graph_node", "--ros-args", "-r",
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
    and its proximity and verification diagnostics ({} when the node has no such status); per backend name: its
    trajectories (stamps s, optimised, odometry; None when it had no keyframes) and its counters."""

    matches: dict[str, list[Match]] = field(default_factory=dict)
    keyframes: dict[str, list[tuple[int, str]]] = field(default_factory=dict)
    model_version: dict[str, int] = field(default_factory=dict)
    inputs: dict[str, dict] = field(default_factory=dict)
    proximity: dict[str, dict] = field(default_factory=dict)
    verification: dict[str, dict] = field(default_factory=dict)  # the node's '<node>: verification' status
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
               include_memory: bool = False, node_argv=None, params_file=PRESET, play_args=(),
               log=print) -> ReplayResult:
    """Start ``nodes`` (name -> learning on) and one backend each (:func:`backend_name`), replay
    ``bag``, settle, collect.

    ``node_extra``: more -p values for every node, or a function node name -> such a dict;
    ``include_memory``: the saved states (``work/<node>.ckpt``) keep the training memory;
    ``params_file``: the nodes' parameter file (default the synthetic preset).
    ``extra_backends``: more backends, name -> (node, candidates topic); ``relay(probe)`` is called
    before the replay (e.g. to republish a node's candidates on such a topic);
    ``on_candidate(node, msg)`` sees every candidate of a node; ``node_argv(cmd)`` rewrites each
    node's command line (a benchmark starting the node another way); ``play_args``: more options of
    ``bags_tools.play`` (``--best-effort``, say).
    """
    from airloop_msgs.msg import LoopCandidate
    from airloop_msgs.srv import SaveState

    from airloop_ros.ros.qos import CANDIDATE_QOS
    from airloop_ros.storage.database import KeyframeDatabase
    from airloop_ros.testing import RosHarness, wait_for
    from bags_tools.bag_reader import open_reader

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
                m = Match(stamp_to_ns(msg.query_stamp),
                          stamp_to_ns(msg.match_stamp), float(msg.similarity),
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
        with open_reader(bag) as reader:
            in_bag = set(reader.topics())  # an older bag has no /tf_static
        topics = [t for t in PLAY_TOPICS if t in in_bag and probe.count_subscribers(t) >= len(nodes)]
        log(f"[replay] nodes and backends up; replaying {n_images} frames at {play_rate}x on {' '.join(topics)}")
        play = rp.start("play", [sys.executable, "-m", "bags_tools.play", str(bag), "--rate", str(play_rate),
                                 "--topics", *topics, "--wait-for-subscribers", str(len(nodes)),
                                 "--wait-timeout", "60", "--quiet", *play_args])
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
            res.verification[name] = diag_status(probe, f"/{name}", "verification") or {}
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
    from airloop_core.posegraph.io import read_session

    # Every keyframe, from the graph: trajectory.tum holds only the newest connected segment.
    try:
        _, st, opt, _, odo = read_session(folder)
    except ValueError as e:
        raise RuntimeError(str(e)) from None
    return (st, opt, odo) if len(st) else None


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
