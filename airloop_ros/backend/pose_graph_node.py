"""``airloop_pose_graph``: the pose-graph backend fed by airloop_node (a thin rclpy node).

The maths is :class:`airloop_core.posegraph.PoseGraph`; this node converts
messages, holds the parameters and publishes.

topic / service                         type                                QoS / when
--------------------------------------  ----------------------------------  ----------------------------
in  airloop_node/keyframes              airloop_msgs/Keyframe               reliable, keep last 1000
in  airloop_node/loop_candidates        airloop_msgs/LoopCandidate          reliable, keep last 100
in  odom                                nav_msgs/Odometry                   best effort (matches any), 100
out ~/path                              nav_msgs/Path (frame map_frame)     reliable, after each change
out ~/map_to_odom                       geometry_msgs/TransformStamped      reliable, after each change
out /tf                                 tf2_msgs/TFMessage (map <- odom)    reliable, keep last 100, tf.publish_rate_hz
out ~/keyframe_poses                    airloop_msgs/KeyframePoses          reliable, after each change
out /diagnostics                        diagnostic_msgs/DiagnosticArray     every diagnostics.period_s (steady clock)
srv ~/write                             airloop_msgs/SaveState              graph + trajectories to a folder

One graph node per keyframe: its pose is the keyframe's odometry pose, so the
path is in the map frame that starts equal to the odometry frame at the first
keyframe. Each pose of ``~/path`` is stamped with its keyframe's image stamp.
Verified candidates that pass the consistency gate (``graph.consistency_gate``,
chi-square on 6 dof, 0 = off) become robust loop edges (``graph.robust_kernel``);
one the graph cannot check alone (between untied segments, or predicted looser
than ``graph.hold_sigma_m``) waits, bounded, for a second consistent loop
(``loops_held``; :class:`airloop_core.posegraph.PoseGraph`);
unverified ones are ignored (``candidates.use_unverified``), and so are inter-robot
candidates (``match_robot`` / ``query_robot`` set: counted ``loop_other_robot``; a fleet
graph would need one key space per robot). The odometry topic is only watched: a gap
longer than ``odom.gap_s`` before a keyframe inflates that keyframe's edge,
and odometry going back in time or changing frame starts a new segment.
Every refusal is counted by reason on ``/diagnostics``. A keyframe far ahead of
the newest one (``graph.max_stamp_jump_s``, ``graph.max_id_jump``) waits for the
next one to confirm it, so one bad stamp or id cannot lock the graph. Files (``~/write``,
only inside ``output.dir`` unless ``output.allow_any_path``,
and at shutdown when ``output.dir`` is set): ``pose_graph.g2o``,
``trajectory_segment_<k>.tum`` (optimised keyframes, one file per connected segment:
segments no loop ties share no frame), ``trajectory.tum`` (the one holding the newest
keyframe), ``odometry.tum`` (raw keyframe odometry), written atomically, then
``manifest.json`` (their sizes and SHA-256) last (:func:`airloop_core.posegraph.io.write_session`).

``/tf``: map_frame -> the odometry frame (the keyframes' frame_id, else the odometry's),
the value of ``~/map_to_odom``, broadcast every 1 / ``tf.publish_rate_hz`` s on the steady
clock (as diagnostics) so tf2 listeners keep it between graph changes. Stamped with the
newest odometry stamp received plus ``tf.future_dating_s`` (slam_toolbox's
transform_timeout): a listener can then look up map -> base_link at the newest odometry
stamp without extrapolating. Nothing is broadcast before the first odometry message (no
stamp to give it); from then until the first keyframe the value is identity (the map
frame starts as the odometry frame). ``tf.enabled`` false (or rate 0) leaves ``/tf`` to
another node.

Multi-session: ``graph.load_dir`` (a folder this node wrote, e.g. yesterday's
``output.dir``) starts the graph from that session
(:meth:`airloop_core.posegraph.PoseGraph.load_session`): its keyframes, odometry and
loop edges in yesterday's map frame; today's first keyframe starts a segment of its
own, which loops to yesterday's keyframes tie into the old map. Keyframe ids and
stamps must continue past yesterday's (airloop_node loaded from yesterday's state
numbers its keyframes on). A folder whose files do not match its manifest (a write
torn by a crash) or each other is refused at start, naming the file.

The diagnostics timer runs on the steady clock: with ``use_sim_time`` a ROS-time
timer stands still until ``/clock`` ticks, and a backend must report its state
while the bag is paused or not yet playing. Message stamps stay the data's
(keyframe stamps); only ``/diagnostics``' header takes the node's clock.
"""

from __future__ import annotations

import os
import sys
from collections import Counter, deque
from pathlib import Path

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.executors import SingleThreadedExecutor

from airloop_core.posegraph import PoseGraph, Rejected
from airloop_core.posegraph.io import read_session
from airloop_ros.backend.tf_broadcast import TfBroadcaster, map_to_odom_msg
from airloop_ros.ros.process import run
from airloop_ros.ros.lifecycle import ManagedNode
from airloop_ros.ros.messages import fill_pose, pose_to_array, set_stamp_s, stamp_s
from airloop_ros.ros.qos import CANDIDATE_QOS, KEYFRAME_QOS, OUT_QOS, SENSOR_ODOM_QOS
from airloop_ros.settings import ros_descriptor, runtime_changes, validate

# the backend's parameter table and its sections (PARAMS: importable here too)
from airloop_ros.settings.backend import PARAMS, RUNTIME, SPECS, BackendConfig  # noqa: F401

__all__ = ["PoseGraphNode", "main", "NODE_REASONS"]

NODE_REASONS = {
    "loop_unverified": "candidate not geometrically verified (candidates.use_unverified is false)",
    "odom_time_backwards": "odometry stamp older than the previous one (a reset; next keyframe starts a segment)",
    "odom_frame_changed": "odometry frame_id changed (a reset; next keyframe starts a segment)",
    "keyframe_frame_changed": "keyframe frame_id changed (a new odometry; a new segment)",
    "loop_other_robot": "candidate names another robot's keyframe (query_robot / match_robot set): this "
                        "single-robot graph holds only its own robot's keyframes",
}

# counters that mean the map is less than it should be: the backend's diagnostics are WARN while any is
# non-zero (each named in the message)
HEALTH = {"loop_held_expired": "held loops expired unconfirmed", "odometry_jump": "odometry jumps (new segments)",
          "keyframe_jump_refused": "far-ahead keyframes refused", "optimizer_error": "optimiser errors",
          "loop_pending_expired": "loops whose keyframe never came"}


def health_warnings(status: dict) -> list[str]:
    """What makes the backend's diagnostics WARN, from its :meth:`PoseGraphNode.status` counters."""
    out = [f"{status[k]} {what}" for k, what in HEALTH.items() if status.get(k)]
    if status.get("session_tied_in") is False:
        out.append("today's session not yet tied into the loaded map")
    return out


def graph_from_config(g) -> PoseGraph:
    """The graph of the ``graph`` section (:class:`~airloop_ros.settings.backend.BackendGraphConfig`),
    from ``graph.load_dir`` when set."""
    graph = PoseGraph(robust_kernel=g.robust_kernel, robust_param=g.robust_param, max_speed_mps=g.max_speed_mps,
                      consistency_gate=g.consistency_gate or None, stamp_tolerance_s=g.stamp_tolerance_s,
                      hold_sigma_m=g.hold_sigma_m, hold_keyframes=g.hold_keyframes,
                      max_stamp_jump_s=g.max_stamp_jump_s, max_id_jump=g.max_id_jump)
    if g.load_dir:
        graph.load_session(*read_session(g.load_dir))
    return graph


class PoseGraphNode(ManagedNode):
    """See the module docstring; ``cfg`` (:class:`~airloop_ros.settings.backend.BackendConfig`) is built
    at configure from the declared parameters."""

    def __init__(self, node_name: str = "airloop_pose_graph", **kwargs):
        super().__init__(node_name, **kwargs)
        for spec in SPECS:
            self.declare_parameter(spec.name, spec.default, ros_descriptor(spec, spec.name in RUNTIME))
        self.counts: Counter = Counter()
        self.graph: PoseGraph | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        if not self.get_parameter("lifecycle.managed").value:
            self._bring_up()

    # ------------------------------------------------------------ lifecycle (airloop_ros.ros.lifecycle)
    def _count(self, name: str) -> None:
        self.counts[name] += 1

    def _save(self) -> None:
        """Cleanup: the graph and trajectories into output.dir, when set."""
        if self.cfg.output.dir:
            out = self.write_outputs(self.cfg.output.dir)
            self.get_logger().info(f"cleanup: wrote {out}")

    def _release(self, final_save: bool) -> None:
        if final_save and self.graph is not None and self.cfg.output.dir:
            try:
                out = self.write_outputs(self.cfg.output.dir)
                print(f"airloop_pose_graph: wrote {out}", file=sys.stderr)
            except (OSError, ValueError) as e:
                print(f"airloop_pose_graph: could not write {self.cfg.output.dir}: {e}", file=sys.stderr)

    def _build(self) -> None:
        """The graph (from graph.load_dir when set), the topics, the service and the timers."""
        from airloop_msgs.msg import Keyframe, KeyframePoses, LoopCandidate
        from airloop_msgs.srv import SaveState
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from nav_msgs.msg import Path as PathMsg

        cfg = self.cfg = BackendConfig.from_params(
            validate({spec.name: self.get_parameter(spec.name).value for spec in SPECS}, SPECS))
        self.graph = graph_from_config(cfg.graph)
        self._odom_frame: str | None = None
        self._kf_frame: str | None = None
        self._odom_stamps: deque = deque(maxlen=100_000)
        self._last_odom_stamp: float | None = None
        self._reset_pending = False
        self._Path, self._TransformStamped, self._DiagnosticArray = PathMsg, TransformStamped, DiagnosticArray

        self.pub_path = self.create_publisher(PathMsg, "~/path", OUT_QOS)
        self.pub_tf = self.create_publisher(TransformStamped, "~/map_to_odom", OUT_QOS)
        self.pub_poses = self.create_publisher(KeyframePoses, "~/keyframe_poses", OUT_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", OUT_QOS)
        self.create_subscription(Keyframe, cfg.keyframes.topic, self._on_keyframe, KEYFRAME_QOS)
        self.create_subscription(LoopCandidate, cfg.candidates.topic, self._on_candidate, CANDIDATE_QOS)
        self.create_subscription(Odometry, cfg.odom.topic, self._on_odom, SENSOR_ODOM_QOS)
        self.create_service(SaveState, "~/write", self._on_write)
        self.create_timer(cfg.diagnostics.period_s, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.tf = TfBroadcaster(self, cfg.tf, lambda: self._last_odom_stamp, self._map_to_odom_msg,
                                lambda: self._active)

    # ------------------------------------------------------------ inputs

    def _on_odom(self, msg) -> None:
        if self._inactive():
            return
        t = stamp_s(msg.header.stamp)
        frame = msg.header.frame_id
        if self._odom_frame is not None and frame != self._odom_frame:
            self.counts["odom_frame_changed"] += 1
            self._reset_pending = True
            self._odom_stamps.clear()
        elif self._last_odom_stamp is not None and t < self._last_odom_stamp:
            self.counts["odom_time_backwards"] += 1
            self._reset_pending = True
            self._odom_stamps.clear()
        self._odom_frame = frame
        self._last_odom_stamp = t
        self._odom_stamps.append(t)

    def _odometry_gap(self, t0: float, t1: float) -> bool:
        """Whether the watched odometry left an interval longer than odom.gap_s inside [t0, t1]."""
        if not self._odom_stamps:
            return False  # odometry not watched (or not yet): nothing to judge by
        st = np.fromiter(self._odom_stamps, dtype=np.float64)
        inside = np.sort(st[(st >= t0) & (st <= t1)])
        edges = np.concatenate([[t0], inside, [t1]])
        return bool(np.diff(edges).max() > self.cfg.odom.gap_s)

    def _on_set_parameters(self, params):
        """``ros2 param set``: the :data:`RUNTIME` parameters validated and applied now (on the sections the
        callbacks read, and on the graph's own copy of its settings); any other refused: the graph and
        the subscriptions were built from it at start."""
        from rcl_interfaces.msg import SetParametersResult

        if not self._configured:   # configure reads and validates every parameter
            return SetParametersResult(successful=True)
        taken, refused = runtime_changes(params, RUNTIME, SPECS)
        if refused:
            return SetParametersResult(successful=False, reason=refused)
        for name, value in taken.items():
            self.cfg.set(name, value)
        if "graph.consistency_gate" in taken:
            self.graph.consistency_gate = float(taken["graph.consistency_gate"]) or None
        if "graph.hold_sigma_m" in taken:
            self.graph.hold_sigma_m = float(taken["graph.hold_sigma_m"])
        return SetParametersResult(successful=True)

    def _on_keyframe(self, msg) -> None:
        if self._inactive():
            return
        kid = int(msg.keyframe_id)
        t = stamp_s(msg.header.stamp)
        reset = self._reset_pending
        if self._kf_frame is not None and msg.header.frame_id != self._kf_frame:
            self.counts["keyframe_frame_changed"] += 1
            reset = True
        gap = False
        if len(self.graph) and not reset:
            gap = self._odometry_gap(self.graph.trajectory()[1][-1], t)
        try:
            idx = self.graph.add_keyframe(kid, t, pose_to_array(msg.pose.pose), np.asarray(msg.pose.covariance),
                                          reset=reset and len(self.graph) > 0, gap=gap)
        except Rejected as e:
            self.get_logger().warning(f"keyframe {kid} refused: {e}", throttle_duration_sec=5.0)
            return
        if idx is None:   # far ahead of the newest: waits for the next keyframe to confirm it (counted)
            self.get_logger().warning(f"keyframe {kid} at {t:.3f} s jumps far ahead of the graph; held until the "
                                      "next keyframe confirms it", throttle_duration_sec=5.0)
            return
        self._kf_frame = msg.header.frame_id
        self._reset_pending = False
        self.counts["keyframes"] += 1
        self._publish()

    def _on_candidate(self, msg) -> None:
        if self._inactive():
            return
        self.counts["candidates"] += 1
        if not msg.verified and not self.cfg.candidates.use_unverified:
            self.counts["loop_unverified"] += 1
            return
        if msg.query_robot or msg.match_robot:  # ids of another robot would alias this robot's keyframes
            self.counts["loop_other_robot"] += 1
            return
        q, m = int(msg.query_keyframe_id), int(msg.match_keyframe_id)
        loops_before = self.graph.n_loops
        try:
            status = self.graph.add_loop(q, m, pose_to_array(msg.relative_pose_match_query), np.asarray(msg.covariance),
                                         query_stamp=stamp_s(msg.query_stamp), match_stamp=stamp_s(msg.match_stamp))
        except Rejected as e:
            self.get_logger().warning(f"loop {m} -> {q} refused: {e}", throttle_duration_sec=5.0)
            return
        if status == "added" and self.graph.n_loops > loops_before:
            self._publish()

    # ------------------------------------------------------------ outputs

    def _publish(self) -> None:
        from geometry_msgs.msg import PoseStamped

        _, stamps, poses = self.graph.trajectory()
        if not len(stamps):
            return
        path = self._Path()
        path.header.frame_id = self.cfg.map.frame
        set_stamp_s(path.header.stamp, stamps[-1])
        for s, pose in zip(stamps, poses):
            ps = PoseStamped()
            ps.header.frame_id = self.cfg.map.frame
            set_stamp_s(ps.header.stamp, s)
            fill_pose(ps.pose, pose)
            path.poses.append(ps)
        self.pub_path.publish(path)
        self.pub_tf.publish(self._map_to_odom_msg(stamps[-1]))
        self._publish_keyframe_poses(stamps[-1], poses)

    def _map_to_odom_msg(self, stamp: float):
        """map_frame <- odometry frame (the graph's newest segment's correction) at ``stamp``."""
        return map_to_odom_msg(self._TransformStamped(), self.cfg.map.frame,
                               self._kf_frame or self._odom_frame or "odom", stamp, self.graph.map_to_odom())

    def _publish_keyframe_poses(self, newest_stamp: float, poses: np.ndarray) -> None:
        """Map poses, tied groups and the newest keyframe's marginal covariance, for airloop_node's proximity."""
        from airloop_msgs.msg import KeyframePoses
        from geometry_msgs.msg import Pose

        ids = self.graph.keyframe_ids
        msg = KeyframePoses()
        msg.header.frame_id = self.cfg.map.frame
        set_stamp_s(msg.header.stamp, newest_stamp)
        msg.keyframe_ids = [int(i) for i in ids]
        for pose in poses:
            p = Pose()
            fill_pose(p, pose)
            msg.poses.append(p)
        msg.groups = [int(g) for g in self.graph.groups()]
        msg.newest_keyframe_id = int(ids[-1])
        try:
            msg.newest_covariance = [float(v) for v in self.graph.marginal_covariance(ids[-1]).reshape(36)]
        except (RuntimeError, KeyError, ValueError):  # no marginal yet (GTSAM raises): all zero = unknown
            self.counts["marginal_unavailable"] += 1
        self.pub_poses.publish(msg)

    def status(self) -> dict[str, int]:
        """Every counter: the node's and the graph's (reasons of airloop_core.posegraph.REASONS)."""
        out = dict(self.counts)
        out.update(self.graph.counts)
        out["graph_keyframes"] = len(self.graph)
        out["loops_added"] = self.graph.n_loops
        out["loops_pending"] = self.graph.n_pending
        out["loops_held"] = self.graph.n_held
        out["segments"] = self.graph.n_segments
        out["session_keyframes_loaded"] = n0 = self.graph.n_loaded
        if n0 and len(self.graph) > n0:   # today's newest keyframe in one frame with the loaded session?
            groups = self.graph.groups()
            out["session_tied_in"] = bool(groups[-1] == groups[n0 - 1])
        return out

    def _publish_diagnostics(self) -> None:
        if not self._active:
            return
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        arr = self._DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        # the fully qualified name: two robots' backends under their namespaces stay apart
        name = self.get_fully_qualified_name()
        st = DiagnosticStatus(name=f"{name}: pose_graph", hardware_id=name)
        s = self.status()
        warnings = health_warnings(s)
        st.level = DiagnosticStatus.WARN if warnings else DiagnosticStatus.OK
        st.message = f"{s['graph_keyframes']} keyframes, {s['loops_added']} loops" + (
            f"; {'; '.join(warnings)}" if warnings else "")
        st.values = [KeyValue(key=k, value=str(v)) for k, v in sorted(s.items())]
        arr.status = [st]
        self.pub_diag.publish(arr)

    def write_outputs(self, folder) -> Path:
        """pose_graph.g2o, trajectory.tum, trajectory_segment_<k>.tum, odometry.tum and manifest.json into
        ``folder`` (created if missing)."""
        return self.graph.write_session(folder)

    def write_folder(self, path: str) -> str:
        """Where ``~/write`` with ``path`` writes (empty: ``output.dir``); ValueError when it leaves
        ``output.dir`` (relative paths lie inside it; symlinks resolved first), unless
        ``output.allow_any_path``: a service call must not replace files elsewhere."""
        base = self.cfg.output.dir
        if not path:
            if not base:
                raise ValueError("no folder: give path or set output.dir")
            return os.path.abspath(os.path.expanduser(base))
        if self.cfg.output.allow_any_path:
            return os.path.abspath(os.path.join(os.path.expanduser(base) or os.getcwd(), os.path.expanduser(path)))
        if not base:
            raise ValueError(f"refusing to write {path!r}: output.dir is not set, and ~/write only writes inside it "
                             "(output.allow_any_path=true permits any folder)")
        full = os.path.abspath(os.path.join(os.path.expanduser(base), os.path.expanduser(path)))
        real_base, real = os.path.realpath(os.path.expanduser(base)), os.path.realpath(full)
        if os.path.commonpath([real_base, real]) != real_base:
            raise ValueError(f"refusing to write {path!r}: it resolves to {real}, outside output.dir {real_base} "
                             "(output.allow_any_path=true permits any folder)")
        return full

    def _on_write(self, request, response):
        try:
            folder = self.write_folder(request.path)
        except ValueError as e:
            response.success, response.message = False, str(e)
            return response
        try:
            response.path = str(self.write_outputs(folder))
            response.success = True
        except (OSError, ValueError) as e:
            response.success, response.message = False, f"{type(e).__name__}: {e}"
        return response


def main(argv: list[str] | None = None) -> int:
    # One thread: the graph is touched by one callback at a time, no lock needed.
    return run("airloop_pose_graph", PoseGraphNode, SingleThreadedExecutor, argv)


if __name__ == "__main__":
    sys.exit(main())
