"""airloop_pose_graph over real DDS: a drifting run with verified loops ends closer to the truth."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

from airloop_core.metrics.ate import ate
from airloop_core.posegraph import read_tum

pytest.importorskip("rclpy")
pytest.importorskip("airloop_msgs.msg", reason="airloop_msgs is not built/installed (tools/setup_env.sh)")

import rclpy  # noqa: E402
import rclpy.node  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from airloop_ros.ros.qos import CANDIDATE_QOS, KEYFRAME_QOS, OUT_QOS  # noqa: E402
from airloop_ros.testing import wait_for  # noqa: E402

SPACING = 10
T0 = 2000.0


def _route():
    from bags_tools.synth import world
    from bags_tools.synth.loops import true_loops

    gt_all, track = world.route_odometry(3, "forest", 500)
    stamps_all = T0 + np.arange(500) / world.DEFAULT_RATE_HZ
    idx = np.arange(0, 500, SPACING)
    loops = true_loops(gt_all[idx], np.random.default_rng(3))
    return gt_all, track, stamps_all, idx, loops


class Driver(rclpy.node.Node):
    """Plays the AirLoop node's side (keyframes, candidates) and the odometry; records the backend."""

    def __init__(self, context):
        super().__init__("pose_graph_driver", context=context)
        from airloop_msgs.msg import Keyframe, LoopCandidate
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry, Path

        self.Keyframe, self.LoopCandidate, self.Odometry = Keyframe, LoopCandidate, Odometry
        self.pub_kf = self.create_publisher(Keyframe, "/airloop_node/keyframes", KEYFRAME_QOS)
        self.pub_lc = self.create_publisher(LoopCandidate, "/airloop_node/loop_candidates", CANDIDATE_QOS)
        self.pub_odom = self.create_publisher(Odometry, "/odom", 100)
        self.lock = threading.Lock()
        self.paths, self.tfs, self.diags, self.tf_broadcasts = [], [], [], []
        self.create_subscription(Path, "/airloop_pose_graph/path", self._keep(self.paths), OUT_QOS)
        self.create_subscription(TransformStamped, "/airloop_pose_graph/map_to_odom", self._keep(self.tfs), OUT_QOS)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._keep(self.diags), OUT_QOS)
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:   # tf2_msgs not built: only the /tf test needs it (and skips)
            TFMessage = None
        if TFMessage is not None:
            # What a tf2 TransformListener subscribes with: reliable, keep last 100, volatile.
            tf_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
            self.create_subscription(TFMessage, "/tf", self._keep(self.tf_broadcasts), tf_qos)

    def _keep(self, store):
        def cb(msg):
            with self.lock:
                store.append(msg)
        return cb

    @staticmethod
    def _time(t, s):
        ns = int(round(s * 1e9))
        t.sec, t.nanosec = ns // 10**9, ns % 10**9
        return t

    @staticmethod
    def _pose(msg_pose, p):
        msg_pose.position.x, msg_pose.position.y, msg_pose.position.z = (float(v) for v in p[:3])
        o = msg_pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in p[3:])

    def odom(self, s, pose, frame="odom"):
        m = self.Odometry()
        self._time(m.header.stamp, s)
        m.header.frame_id = frame
        self._pose(m.pose.pose, pose)
        self.pub_odom.publish(m)

    def keyframe(self, kid, s, pose, cov, frame="odom"):
        m = self.Keyframe()
        self._time(m.header.stamp, s)
        m.header.frame_id = frame
        m.keyframe_id = int(kid)
        m.environment = "forest"
        self._pose(m.pose.pose, pose)
        m.pose.covariance = np.asarray(cov, dtype=np.float64).ravel()
        self.pub_kf.publish(m)

    def candidate(self, q, m_, sq, sm, rel, cov, verified=True, match_robot=""):
        m = self.LoopCandidate()
        m.match_robot = match_robot
        self._time(m.header.stamp, sq)
        self._time(m.query_stamp, sq)
        self._time(m.match_stamp, sm)
        m.query_keyframe_id, m.match_keyframe_id = int(q), int(m_)
        m.verified = bool(verified)
        self._pose(m.relative_pose_match_query, rel)
        m.covariance = np.asarray(cov, dtype=np.float64).ravel()
        self.pub_lc.publish(m)

    def status(self) -> dict:
        with self.lock:
            for arr in reversed(self.diags):
                for st in arr.status:
                    if st.name.endswith(": pose_graph"):
                        return {kv.key: kv.value for kv in st.values}
        return {}

    def status_msg(self):
        """The newest pose_graph DiagnosticStatus itself (name, level, message)."""
        with self.lock:
            for arr in reversed(self.diags):
                for st in arr.status:
                    if st.name.endswith(": pose_graph"):
                        return st
        return None

    def last_path(self):
        with self.lock:
            return self.paths[-1] if self.paths else None


@pytest.fixture
def driver():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = Driver(ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        yield node
    finally:
        ex.shutdown(timeout_sec=5.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        th.join(10)


def _start(spawn, out_dir, *params):
    args = [sys.executable, "-m", "airloop_ros.backend.pose_graph_node", "--ros-args", "-p", f"output.dir:={out_dir}",
            "-p", "diagnostics.period_s:=0.2", *sum((["-p", x] for x in params), [])]
    return spawn(args)


def _wait_backend(driver, proc):
    # Diagnostics that arrive from now on come from this process (an earlier test's is gone),
    # so the subscription counts below are not stale discovery data of a dead backend.
    with driver.lock:
        driver.diags.clear()
    wait_for(lambda: proc.poll() is None and driver.status() and driver.count_subscribers("/airloop_node/keyframes") >= 1
             and driver.count_subscribers("/airloop_node/loop_candidates") >= 1
             and driver.count_subscribers("/odom") >= 1 and driver.count_publishers("/airloop_pose_graph/path") >= 1
             and driver.count_publishers("/diagnostics") >= 1, 30, "the backend's topics to match")


def _pose_array(path):
    return np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z, p.pose.orientation.x,
                      p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w] for p in path.poses])


def test_verified_loops_bring_the_path_closer_to_the_truth_and_bad_input_is_counted(driver, spawn, tmp_path):
    gt_all, track, stamps_all, idx, loops = _route()
    proc = _start(spawn, tmp_path / "out")
    _wait_backend(driver, proc)
    zero = np.zeros(36)
    by_query = {}
    for e in loops:
        by_query.setdefault(int(e.query), []).append(e)
    n_kf = len(idx)
    for k, frame in enumerate(idx):
        lo = idx[k - 1] + 1 if k else 0
        for f in range(lo, frame + 1):
            driver.odom(stamps_all[f], track.poses[f])
        driver.keyframe(k, stamps_all[frame], track.poses[frame], track.pose_covariance[frame])
        if k == 5:
            driver.keyframe(k, stamps_all[frame], track.poses[frame], track.pose_covariance[frame])  # duplicate
        for e in by_query.get(k, []):
            driver.candidate(k, e.match, stamps_all[frame], stamps_all[idx[e.match]], e.relative_pose_match_query,
                             e.covariance)
        if k == 30:
            # Bad candidates: unverified, zero covariance, NaN pose, a keyframe id newer than any
            # (kept pending, bounded: it may still come), a match stamp off by 0.5 s.
            rel = loops[0].relative_pose_match_query
            driver.candidate(k, 2, stamps_all[frame], stamps_all[idx[2]], rel, loops[0].covariance, verified=False)
            driver.candidate(k, 3, stamps_all[frame], stamps_all[idx[3]], rel, zero)
            driver.candidate(k, 4, stamps_all[frame], stamps_all[idx[4]], np.full(7, np.nan), loops[0].covariance)
            driver.candidate(k, 10**6, stamps_all[frame], 0.0, rel, loops[0].covariance)
            driver.candidate(k, 6, stamps_all[frame], stamps_all[idx[6]] + 0.5, rel, loops[0].covariance)
            # another robot's keyframe 2 (a fleet node's inter-robot candidate): not this graph's keyframe 2
            driver.candidate(k, 2, stamps_all[frame], stamps_all[idx[2]], rel, loops[0].covariance,
                             match_robot="robot2")
    # A NaN keyframe after the run (refused, the graph untouched).
    driver.keyframe(n_kf, stamps_all[-1] + 1.0, np.full(7, np.nan), zero)

    def done():
        s = driver.status()
        return s.get("graph_keyframes") == str(n_kf) and s.get("loops_added") == str(len(loops)) \
            and s.get("keyframe_bad_pose") == "1"
    wait_for(done, 60, f"{n_kf} keyframes and {len(loops)} loops in the graph")
    s = driver.status()
    assert s["keyframe_duplicate"] == "1"
    assert s["loop_unverified"] == "1"
    assert s["loop_other_robot"] == "1"
    assert s["loop_bad_covariance"] == "1"
    assert s["loop_bad_pose"] == "1"
    assert s["loop_stamp_mismatch"] == "1"
    # id 10**6 is newer than every keyframe: it waits (bounded), it does not enter the graph
    assert s["loops_pending"] == "1" and s["segments"] == "1"
    wait_for(lambda: driver.last_path() is not None and len(driver.last_path().poses) == n_kf
             and driver.status().get("loops_added") == str(len(loops)), 20, "the final path")
    path = driver.last_path()
    est = _pose_array(path)
    gt = gt_all[idx]
    raw = track.poses[idx]
    stamps = [p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in path.poses]
    np.testing.assert_allclose(stamps, stamps_all[idx], atol=1e-6)
    assert path.header.frame_id == "map"
    raw_end = np.linalg.norm(raw[-1, :3] - gt[-1, :3])
    opt_end = np.linalg.norm(est[-1, :3] - gt[-1, :3])
    assert opt_end < raw_end
    assert ate(est, gt).rmse <= 0.5 * ate(raw, gt).rmse
    with driver.lock:
        tf = driver.tfs[-1]
    assert tf.header.frame_id == "map" and tf.child_frame_id == "odom"

    # ~/write on request, then the files again at shutdown (SIGINT).
    from airloop_msgs.srv import SaveState
    cli = driver.create_client(SaveState, "/airloop_pose_graph/write")
    assert cli.wait_for_service(timeout_sec=30)
    fut = cli.call_async(SaveState.Request(path="asked"))   # relative: inside output.dir
    wait_for(fut.done, 30, "~/write")
    assert fut.result().success, fut.result().message
    assert fut.result().path == str(tmp_path / "out" / "asked")
    st, poses = read_tum(tmp_path / "out" / "asked" / "trajectory.tum")
    np.testing.assert_allclose(st, stamps_all[idx], atol=1e-6)
    np.testing.assert_allclose(poses[:, :3], est[:, :3], atol=1e-6)
    st_odom, odom = read_tum(tmp_path / "out" / "asked" / "odometry.tum")
    np.testing.assert_allclose(odom, raw, atol=1e-6)
    g2o = (tmp_path / "out" / "asked" / "pose_graph.g2o").read_text().splitlines()
    assert sum(x.startswith("VERTEX_SE3:QUAT") for x in g2o) == n_kf
    assert sum(x.startswith("EDGE_SE3:QUAT") for x in g2o) == n_kf - 1 + len(loops)
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr.read()
    assert (tmp_path / "out" / "trajectory.tum").is_file() and (tmp_path / "out" / "pose_graph.g2o").is_file()


def test_odometry_reset_and_gap_are_counted(driver, spawn, tmp_path):
    proc = _start(spawn, tmp_path / "out", "odom.gap_s:=0.5")
    _wait_backend(driver, proc)
    cov = np.diag([1e-3] * 3 + [1e-7] * 3).ravel()
    pose = lambda x: np.array([x, 0, 0, 0, 0, 0, 1.0])  # noqa: E731
    for k in range(3):
        driver.odom(T0 + k * 0.1, pose(k * 0.1))
        driver.keyframe(k, T0 + k * 0.1, pose(k * 0.1), cov * (k + 1))
    # Silence of 2 s on the odometry, then keyframe 3: a gap.
    driver.odom(T0 + 2.2, pose(0.3))
    driver.keyframe(3, T0 + 2.2, pose(0.3), cov * 4)
    # Odometry goes back in time (a restarted odometry): the next keyframe starts a segment.
    driver.odom(T0 + 0.05, pose(0.0))
    wait_for(lambda: driver.status().get("odom_time_backwards") == "1", 30, "odometry reset seen")
    driver.keyframe(4, T0 + 2.3, pose(0.0), np.zeros(36))
    wait_for(lambda: driver.status().get("graph_keyframes") == "5", 30, "5 keyframes")
    s = driver.status()
    assert s["odometry_gap"] == "1" and s["odometry_reset"] == "1" and s["segments"] == "2"


def test_diagnostics_run_on_the_steady_clock_under_sim_time_without_clock(driver, spawn, tmp_path):
    # use_sim_time and nobody publishes /clock: a ROS-time timer would never fire.
    proc = _start(spawn, tmp_path / "out", "use_sim_time:=true")
    _wait_backend(driver, proc)  # waits for a diagnostics message from this backend
    assert driver.count_publishers("/clock") == 0
    with driver.lock:
        n = len(driver.diags)
    wait_for(lambda: len(driver.diags) >= n + 2, 30, "diagnostics to keep coming without /clock")
    cov = np.diag([1e-3] * 3 + [1e-7] * 3).ravel()
    for k in range(2):
        driver.keyframe(k, T0 + k, np.array([k * 0.5, 0, 0, 0, 0, 0, 1.0]), cov * (k + 1))
    wait_for(lambda: driver.status().get("graph_keyframes") == "2", 30, "2 keyframes on /diagnostics")
    wait_for(lambda: driver.last_path() is not None and len(driver.last_path().poses) == 2, 30, "the path")
    path = driver.last_path()
    # stamps stay the data's, not the (unset) sim time
    assert [p.header.stamp.sec for p in path.poses] == [int(T0), int(T0) + 1]
    assert path.header.stamp.sec == int(T0) + 1


def test_one_bad_message_cannot_stop_or_bend_the_backend_nor_make_it_write_elsewhere(driver, spawn, tmp_path):
    """Over DDS: a keyframe stamped 2^31-1 s and one with id 2^63 (each once), a quaternion of norm
    100, a loop with a 1e300 m translation, then ~/write at a folder outside output.dir that holds a
    user's pose_graph.g2o."""
    from airloop_msgs.srv import SaveState
    from diagnostic_msgs.msg import DiagnosticStatus

    proc = _start(spawn, tmp_path / "out")
    _wait_backend(driver, proc)
    assert driver.status_msg().level == DiagnosticStatus.OK
    cov = np.diag([1e-3] * 3 + [1e-7] * 3).ravel()
    pose = lambda x: np.array([x, 0, 0, 0, 0, 0, 1.0])  # noqa: E731
    for k in range(3):
        driver.keyframe(k, T0 + k * 0.1, pose(k * 0.1), cov * (k + 1))
    wait_for(lambda: driver.status().get("graph_keyframes") == "3", 30, "3 keyframes")
    driver.keyframe(3, 2.0**31 - 1, pose(0.3), cov * 4)            # far in the future
    wait_for(lambda: driver.status().get("keyframe_jump_held") == "1", 30, "the far keyframe held")
    driver.keyframe(3, T0 + 0.3, pose(0.3), cov * 4)
    driver.keyframe(2**63, T0 + 0.4, pose(0.4), cov * 5)           # an id no node issues
    for k in range(4, 24):                                          # 20 legitimate keyframes
        driver.keyframe(k, T0 + k * 0.1 + 0.05, pose(k * 0.1), cov * (k + 1))
    wait_for(lambda: driver.status().get("graph_keyframes") == "24", 30, "all 21 legitimate keyframes")
    bent = np.array([2.5, 0, 0, 0, 0, 0, 100.0])
    driver.keyframe(24, T0 + 2.5, bent, cov * 25)
    driver.candidate(23, 2, T0 + 2.35, T0 + 0.2, np.array([1e300, 0, 0, 0, 0, 0, 1.0]), np.eye(6).ravel() * 1e-4)
    wait_for(lambda: driver.status().get("keyframe_bad_pose") == "1" and driver.status().get("loop_bad_pose") == "1",
             30, "the bent quaternion and the huge loop refused")
    s = driver.status()
    assert s["keyframe_jump_refused"] == "2" and s.get("keyframe_out_of_order", "0") == "0"
    st = driver.status_msg()   # named by the backend's full name, WARN saying why
    assert st.name == "/airloop_pose_graph: pose_graph" and st.level == DiagnosticStatus.WARN
    assert "2 far-ahead keyframes refused" in st.message
    assert s["graph_keyframes"] == "24" and s["loops_added"] == "0" and proc.poll() is None

    elsewhere = tmp_path / "users_folder"
    elsewhere.mkdir()
    (elsewhere / "pose_graph.g2o").write_text("the user's own graph\n")
    cli = driver.create_client(SaveState, "/airloop_pose_graph/write")
    assert cli.wait_for_service(timeout_sec=30)
    for path in (str(elsewhere), "../users_folder"):
        fut = cli.call_async(SaveState.Request(path=path))
        wait_for(fut.done, 30, "~/write")
        assert not fut.result().success and "outside output.dir" in fut.result().message
    assert (elsewhere / "pose_graph.g2o").read_text() == "the user's own graph\n"

    # runtime parameters: the gate validated as at start and taken; anything else needs a restart
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    pc = driver.create_client(SetParameters, "/airloop_pose_graph/set_parameters")
    assert pc.wait_for_service(timeout_sec=30)

    def set_param(name, value):
        v = (ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value) if isinstance(value, float)
             else ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))
        fut = pc.call_async(SetParameters.Request(parameters=[ParameterMsg(name=name, value=v)]))
        wait_for(fut.done, 30, "set_parameters")
        return fut.result().results[0]
    assert not set_param("graph.consistency_gate", -7.0).successful   # out of range, as at start
    assert set_param("graph.consistency_gate", 30.0).successful
    r = set_param("keyframes.topic", "/elsewhere")
    assert not r.successful and "needs a restart" in r.reason


def _ns(t) -> int:
    return t.sec * 10**9 + t.nanosec


def _xyzq(tf) -> tuple:
    t, r = tf.transform.translation, tf.transform.rotation
    return (t.x, t.y, t.z, r.x, r.y, r.z, r.w)


def test_map_to_odom_is_broadcast_on_tf_at_its_rate_stamped_from_the_newest_odometry(driver, spawn, tmp_path):
    """/tf (tf2_msgs/TFMessage): nothing before odometry; then at ~tf.publish_rate_hz the value and
    frames of ~/map_to_odom, stamped newest odometry + tf.future_dating_s (changeable at runtime)."""
    pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs is not built/installed (tools/setup_env.sh)")
    proc = _start(spawn, tmp_path / "out", "map_frame:=world", "tf.publish_rate_hz:=20.0",
                  "tf.future_dating_s:=0.25")
    _wait_backend(driver, proc)
    wait_for(lambda: driver.count_publishers("/tf") >= 1, 30, "a /tf publisher (the backend)")
    # Matched and running, but no odometry yet: no stamp to give /tf, so nothing on it.
    n_diag = len(driver.diags)
    wait_for(lambda: len(driver.diags) >= n_diag + 3, 30, "0.6 s of the backend running")
    with driver.lock:
        assert driver.tf_broadcasts == []

    # Keyframe 3's odometry drifted 0.3 m; a tight loop 3 -> 1 pulls it back: map <- odom is not identity.
    cov = np.diag([1e-3] * 3 + [1e-7] * 3).ravel()
    xs = [0.0, 0.5, 1.0, 1.8]
    for k, x in enumerate(xs):
        driver.odom(T0 + k * 0.5, np.array([x, 0, 0, 0, 0, 0, 1.0]), frame="odom_a")
        driver.keyframe(k, T0 + k * 0.5, np.array([x, 0, 0, 0, 0, 0, 1.0]), cov * (k + 1), frame="odom_a")
    wait_for(lambda: driver.status().get("graph_keyframes") == "4", 30, "4 keyframes")
    driver.candidate(3, 1, T0 + 1.5, T0 + 0.5, np.array([1.0, 0, 0, 0, 0, 0, 1.0]), np.eye(6).ravel() * 1e-4)
    wait_for(lambda: driver.status().get("loops_added") == "1", 30, "the loop in the graph")
    last_odom = T0 + 1.6
    driver.odom(last_odom, np.array([1.9, 0, 0, 0, 0, 0, 1.0]), frame="odom_a")   # odometry runs on

    def want_ns(dating):
        return int(round((last_odom + dating) * 1e9))

    def fresh():
        with driver.lock:
            return [m for m in driver.tf_broadcasts if abs(_ns(m.transforms[0].header.stamp) - want_ns(0.25)) <= 1000]
    wait_for(lambda: fresh() and driver.tfs and abs(driver.tfs[-1].transform.translation.x) > 0.1, 30,
             "/tf stamped from the newest odometry, and the corrected ~/map_to_odom")
    with driver.lock:
        driver.tf_broadcasts.clear()
        m2o = driver.tfs[-1]
    time.sleep(2.0)
    assert proc.poll() is None
    with driver.lock:
        got = list(driver.tf_broadcasts)
    # 20 Hz for 2 s is ~40; bounds generous for a loaded machine, still far from 0 or a runaway.
    assert 5 <= len(got) <= 100, len(got)
    stamps = []
    for msg in got:
        assert len(msg.transforms) == 1
        tf = msg.transforms[0]
        assert (tf.header.frame_id, tf.child_frame_id) == ("world", "odom_a")
        assert (m2o.header.frame_id, m2o.child_frame_id) == ("world", "odom_a")
        assert _xyzq(tf) == _xyzq(m2o)   # the very value of ~/map_to_odom
        stamps.append(_ns(tf.header.stamp))
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))
    assert all(abs(s - want_ns(0.25)) <= 1000 for s in stamps), (stamps[:3], want_ns(0.25))
    assert _xyzq(m2o)[0] == pytest.approx(-0.28, abs=0.1)

    # tf.future_dating_s is taken at runtime; the rate is read at start.
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    pc = driver.create_client(SetParameters, "/airloop_pose_graph/set_parameters")
    assert pc.wait_for_service(timeout_sec=30)

    def set_param(name, value):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        fut = pc.call_async(SetParameters.Request(parameters=[ParameterMsg(name=name, value=v)]))
        wait_for(fut.done, 30, "set_parameters")
        return fut.result().results[0]
    assert set_param("tf.future_dating_s", 0.5).successful
    wait_for(lambda: any(abs(_ns(m.transforms[0].header.stamp) - want_ns(0.5)) <= 1000
                         for m in list(driver.tf_broadcasts)), 30, "/tf stamped with the new future dating")
    r = set_param("tf.publish_rate_hz", 5.0)
    assert not r.successful and "needs a restart" in r.reason
    assert not set_param("tf.future_dating_s", -1.0).successful   # out of range, as at start


def test_tf_broadcast_is_off_at_rate_zero(driver, spawn, tmp_path):
    pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs is not built/installed (tools/setup_env.sh)")
    proc = _start(spawn, tmp_path / "out", "tf.publish_rate_hz:=0.0")
    _wait_backend(driver, proc)
    driver.odom(T0, np.array([0.0, 0, 0, 0, 0, 0, 1.0]))
    driver.keyframe(0, T0, np.array([0.0, 0, 0, 0, 0, 0, 1.0]), np.diag([1e-3] * 3 + [1e-7] * 3).ravel())
    wait_for(lambda: driver.status().get("graph_keyframes") == "1", 30, "1 keyframe")
    # (an earlier test's backend is gone: its /tf publisher leaves the graph)
    wait_for(lambda: driver.count_publishers("/tf") == 0, 30, "no /tf publisher")
    with driver.lock:
        driver.tf_broadcasts.clear()
    n_diag = len(driver.diags)
    wait_for(lambda: len(driver.diags) >= n_diag + 3, 30, "0.6 s more of the backend running")
    assert driver.tf_broadcasts == [] and driver.tfs   # ~/map_to_odom stays


def test_health_warnings_name_what_makes_the_backend_warn():
    from airloop_ros.backend.pose_graph_node import health_warnings

    assert health_warnings({"graph_keyframes": 5, "loops_added": 1}) == []
    assert health_warnings({"loop_held_expired": 2, "session_tied_in": True}) == ["2 held loops expired unconfirmed"]
    assert health_warnings({"session_tied_in": False}) == ["today's session not yet tied into the loaded map"]
