"""Two robots as two node PROCESSES over real DDS (this run's own ROS_DOMAIN_ID) share keyframes and
find verified inter-robot loops in the same synthetic meadow; bad shared keyframes are counted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("airloop_msgs", reason="airloop_msgs is not built/installed")

import rclpy.node  # noqa: E402
import rclpy.time  # noqa: E402
from airloop_msgs.msg import LoopCandidate  # noqa: E402
from airloop_msgs.msg import SharedKeyframe as SharedMsg  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from airloop_core.geometry import quat_normalize, relative_pose  # noqa: E402
from airloop_ros.ros.qos import CANDIDATE_QOS, FLEET_QOS  # noqa: E402
from airloop_ros.testing import wait_for  # noqa: E402
from airloop_ros.testing.sensors import ns, render_route  # noqa: E402
from bags_tools.synth.mounting import MOUNT  # noqa: E402
from bags_tools.synth.world import SynthEnvironment  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
TOPIC = "/airloop/fleet/keyframes"
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
STEPS = 24
OFFSET = 21  # robot2 starts this many frames ahead on the same route; robot1 takes the even frames, robot2 odd
# tiny model at the world's image size, one frozen model on both robots (same family), every frame a
# keyframe, no loops within a robot (exclusion over the whole run): only the other robot's keyframes match
NODE_ARGS = ["-p", "model.backbone:=tiny", "-p", "model.dim:=32", "-p", "model.input_height:=120",
             "-p", "model.input_width:=160", "-p", "training.enabled:=false",
             "-p", "keyframes.min_distance_m:=0.0", "-p", "keyframes.min_rotation_deg:=0.0",
             "-p", "keyframes.max_interval_s:=0.05", "-p", "retrieval.min_similarity:=-1.0",
             "-p", "retrieval.exclude_recent_s:=1000000.0", "-p", "verification.top_k:=1",
             "-p", "fleet.enabled:=true", "-p", "fleet.top_k:=3", "-p", "depth.wait_s:=5.0",
             "-p", "odom.wait_s:=2.0", "-p", "autosave_period_s:=0.0", "-p", "diagnostics.period_s:=0.2",
             "-p", "torch_threads:=1",
             # the world's camera mount (the odometry is base_link's; no tf in this test)
             "-p", "verification.body_T_camera:=[" + ",".join(f"{v!r}" for v in MOUNT.body_T_camera_pose7) + "]"]


@pytest.fixture(scope="module")
def meadow():
    # the first frames of the meadow's route sampled at 1000 frames (about 0.35 m apart), 10 Hz stamps
    env = SynthEnvironment(5, "meadow_summer", 1000)
    return render_route(env, OFFSET + 2 * STEPS)


class FleetProbe:
    """Each robot's sensors, its candidates, the fleet topic and /diagnostics."""

    def __init__(self, ros, robots):
        self.node = ros.add(rclpy.node.Node("fleet_probe", context=ros.context))
        n = self.node
        self.pubs = {r: dict(image=n.create_publisher(Image, f"/{r}/camera/image_raw", RELIABLE),
                             depth=n.create_publisher(Image, f"/{r}/camera/depth/image_raw", RELIABLE),
                             info=n.create_publisher(CameraInfo, f"/{r}/camera/camera_info", RELIABLE),
                             odom=n.create_publisher(Odometry, f"/{r}/odom", RELIABLE)) for r in robots}
        self.fleet_pub = n.create_publisher(SharedMsg, TOPIC, FLEET_QOS)
        self.candidates = {r: [] for r in robots}
        self.shared = []
        self.diagnostics = []
        for r in robots:
            n.create_subscription(LoopCandidate, f"/{r}/airloop_node/loop_candidates", self.candidates[r].append,
                                  CANDIDATE_QOS)
        self.shared_sub = n.create_subscription(SharedMsg, TOPIC, self.shared.append, FLEET_QOS)
        n.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 50)

    def status(self, robot, part) -> dict:
        for arr in reversed(list(self.diagnostics)):
            for st in arr.status:
                if st.name == f"/{robot}/airloop_node: {part}":
                    return {kv.key: kv.value for kv in st.values}
        return {}

    def shared_stamps(self, robot) -> set[int]:
        return {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in list(self.shared) if m.robot_id == robot}

    def frame(self, robot, rec):
        p = self.pubs[robot]
        stamp = rclpy.time.Time(nanoseconds=ns(rec)).to_msg()
        info = CameraInfo(width=rec.image.shape[1], height=rec.image.shape[0])
        info.k = [float(v) for v in rec.K.reshape(9)]
        p["info"].publish(info)
        o = Odometry()
        o.header.stamp, o.header.frame_id = stamp, "odom"
        o.pose.pose.position.x, o.pose.pose.position.y, o.pose.pose.position.z = (float(v) for v in rec.pose[:3])
        q = o.pose.pose.orientation
        q.x, q.y, q.z, q.w = (float(v) for v in rec.pose[3:])
        p["odom"].publish(o)
        z = rec.depth.astype(np.float32)
        d = Image(height=z.shape[0], width=z.shape[1], encoding="32FC1", step=z.shape[1] * 4, data=z.tobytes())
        d.header.stamp = stamp
        p["depth"].publish(d)
        img = Image(height=rec.image.shape[0], width=rec.image.shape[1], encoding="rgb8",
                    step=rec.image.shape[1] * 3, data=np.ascontiguousarray(rec.image).tobytes())
        img.header.stamp, img.header.frame_id = stamp, "camera"
        p["image"].publish(img)


def start(spawn, robot, tmp_path):
    cmd = [sys.executable, "-m", "airloop_ros.loop_node.main", "--ros-args", "-r", f"__ns:=/{robot}", *NODE_ARGS]
    with open(tmp_path / f"{robot}.log", "w") as log:  # the child keeps its own copy of the descriptor
        return spawn(cmd, cwd=REPO, env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"), stdout=log,
                     stderr=subprocess.STDOUT)


def test_two_robot_processes_find_verified_inter_robot_loops_and_count_bad_keyframes(ros, spawn, tmp_path, meadow):
    robots = ("robot1", "robot2")
    procs = {r: start(spawn, r, tmp_path) for r in robots}
    logs = lambda: "\n".join((tmp_path / f"{r}.log").read_text()[-3000:] for r in robots)  # noqa: E731
    probe = FleetProbe(ros, robots)
    n = probe.node

    def discovered():
        assert all(p.poll() is None for p in procs.values()), logs()
        # matched, not only discovered: a share sent before its reader matched is lost (volatile)
        return (n.count_publishers(TOPIC) == 3 and n.count_subscribers(TOPIC) == 3
                and probe.shared_sub.get_publisher_count() == 3 and probe.fleet_pub.get_subscription_count() == 3
                and all(probe.pubs[r]["image"].get_subscription_count() == 1
                        and probe.pubs[r]["depth"].get_subscription_count() == 1
                        # a camera_info lost at step 0 leaves that keyframe without K: never shared
                        and probe.pubs[r]["info"].get_subscription_count() == 1
                        and probe.pubs[r]["odom"].get_subscription_count() == 1 for r in robots)
                and all(n.count_publishers(f"/{r}/airloop_node/loop_candidates") == 1 for r in robots)
                # and from each robot's side: its fleet reader matched the other robot's writer (and the
                # probe's and its own), or the other robot's shares never reach it
                and all(probe.status(r, "fleet").get("publishers_matched") == "3"
                        and probe.status(r, "fleet").get("subscribers_matched") == "3" for r in robots))
    wait_for(discovered, 60, "both node processes discovered")

    routes = {"robot1": meadow[0:2 * STEPS:2], "robot2": meadow[OFFSET:OFFSET + 2 * STEPS:2]}
    for step in range(STEPS):
        for r in robots:
            probe.frame(r, routes[r][step])
        sent = {r: time.monotonic() for r in robots}

        def shared_or_resent():
            # the node takes images best effort (a camera's QoS): under load one can be lost on the
            # way. A robot whose diagnostics say its image of this step never arrived gets it again,
            # as a camera would send the next one; an image that arrived is never sent twice.
            missing = [r for r in robots if ns(routes[r][step]) not in probe.shared_stamps(r)]
            for r in missing:
                images = probe.status(r, "inputs").get("images")
                if images is not None and int(images) <= step and time.monotonic() - sent[r] > 3.0:
                    probe.frame(r, routes[r][step])
                    sent[r] = time.monotonic()
            return not missing
        # each robot's keyframe goes out on the fleet topic once its features exist: the pace of the run
        wait_for(shared_or_resent, 30, f"both robots' keyframes of step {step} shared\n{logs()}")

    wait_for(lambda: probe.status("robot1", "fleet").get("candidates_inter_robot") == str(len(probe.candidates[
        "robot1"])), 30, "robot1's inter-robot candidates delivered")
    got = list(probe.candidates["robot1"])
    # a str, not a tuple: pytest cuts a tuple's repr short, and the fleet counters (received, refused.*) are
    # what tells a lost DDS match from a refusal
    assert len(got) >= 3, (f"{len(got)} candidates\nrobot1 verification {probe.status('robot1', 'verification')}"
                           f"\nrobot1 fleet {probe.status('robot1', 'fleet')}\nrobot2 fleet "
                           f"{probe.status('robot2', 'fleet')}\n{logs()}")
    by_stamp = {ns(rec): rec for rec in meadow}
    own = {ns(rec) for rec in routes["robot1"]}
    other = {ns(rec) for rec in routes["robot2"]}
    errors = []
    for c in got:
        assert c.verified and c.query_robot == "robot1" and c.match_robot == "robot2"
        q = c.query_stamp.sec * 10**9 + c.query_stamp.nanosec
        m = c.match_stamp.sec * 10**9 + c.match_stamp.nanosec
        assert q in own and m in other
        # odometry is the world's ground truth for both: the edge is robot2's body -> robot1's body
        gt = relative_pose(by_stamp[m].pose, by_stamp[q].pose)
        p, o = c.relative_pose_match_query.position, c.relative_pose_match_query.orientation
        errors.append(np.linalg.norm([p.x - gt[0], p.y - gt[1], p.z - gt[2]]))
        dq = abs(float(np.dot(quat_normalize([o.x, o.y, o.z, o.w]), quat_normalize(gt[3:]))))
        assert np.degrees(2 * np.arccos(min(1.0, dq))) < 5.0
        cov = np.array(c.covariance).reshape(6, 6)
        assert np.all(np.linalg.eigvalsh((cov + cov.T) / 2) > 0)
    # the right place on the other robot's route (its frames are 0.35 m apart); the verifier's own
    # accuracy at these short baselines has a tail (in-process, the same pairs reach 1.1 m at worst)
    assert np.median(errors) < 0.25 and max(errors) < 1.5, errors
    assert {c.match_keyframe_id for c in got} <= {m.keyframe_id for m in probe.shared if m.robot_id == "robot2"}
    # each node hears its own last shares back after the probe did: wait for its diagnostics to say so
    wait_for(lambda: all(int(probe.status(r, "fleet").get("own_ignored", 0)) >= STEPS - 1 for r in robots), 30,
             "each robot's diagnostics counting its own shares heard back")
    for r, o in (("robot1", "robot2"), ("robot2", "robot1")):
        st = probe.status(r, "fleet")
        assert st["robot_id"] == r and st["robots"] == "1" and int(st[f"keyframes.{o}"]) > STEPS // 2, st
        assert st["refused"] == "0" and int(st["own_ignored"]) >= STEPS - 1, st
    assert probe.status("robot1", "fleet")["model_family"] == probe.status("robot2", "fleet")["model_family"]

    # bad keyframes on the shared topic: each refused by both robots with its reason, in the drop counters
    good = next(m for m in reversed(list(probe.shared)) if m.robot_id == "robot2")
    bad = {"fleet_descriptor_not_finite": dict(descriptor_fp16=np.full(32, np.nan, "<f2").tobytes()),
           "fleet_robot_id_empty": dict(robot_id=""),
           "fleet_robot_id_too_long": dict(robot_id="x" * 100_000),
           "fleet_descriptor_dim_mismatch": dict(descriptor_dim=64, descriptor_fp16=np.ones(64, "<f2").tobytes()),
           "fleet_model_family_mismatch": dict(model_family="efficientnet_lite0-d32-120x160-0000"),
           "fleet_duplicate": {}}
    for fields in bad.values():
        m = SharedMsg()
        for k in SharedMsg.get_fields_and_field_types():
            setattr(m, k, getattr(good, k))
        for k, v in fields.items():
            setattr(m, k, v)
        probe.fleet_pub.publish(m)
    for r in robots:
        want = dict.fromkeys(bad, "1")
        if r == "robot2":  # its own keyframe, echoed (the duplicate) or broken, is not refused twice
            want = {"fleet_robot_id_empty": "1", "fleet_robot_id_too_long": "1"}
        wait_for(lambda: all(probe.status(r, "inputs").get(f"dropped.{k}") == v for k, v in want.items()), 30,
                 f"{r} counts the bad keyframes: {probe.status(r, 'inputs')}")
    for r, p in procs.items():
        p.send_signal(signal.SIGINT)
    for r, p in procs.items():
        assert p.wait(30) == 0, logs()
