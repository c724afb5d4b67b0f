"""ROS 2 node ``airloop_node``: wires topics, services and diagnostics to the Engine.

Topics (relative names resolve in the node's namespace; ``~`` = node name):

========================================  =====================================  ==============================
topic                                     type                                   QoS / when
========================================  =====================================  ==============================
``image.topic`` (camera/image_raw)        sensor_msgs/Image or CompressedImage   sub, sensor data (best effort, 5)
``odom.topic`` (odom)                     nav_msgs/Odometry or PoseStamped       sub, best effort keep-last 100
``environment.topic``                     std_msgs/String                        sub, reliable transient-local
(airloop/environment)                                                            keep-last 1 (latched)
``depth.topic`` (camera/depth/image_raw)  sensor_msgs/Image 32FC1 / 16UC1        sub, sensor data (best effort, 5)
``camera_info.topic`` (camera/camera_info) sensor_msgs/CameraInfo                sub, best effort keep-last 5
``/tf_static``, ``/tf``                    tf2_msgs/TFMessage                     sub when verification.enabled
                                                                                 and extrinsics.from_tf (/tf:
                                                                                 extrinsics.dynamic_tf),
                                                                                 reliable keep-last 100, /tf_static
                                                                                 transient-local (latched)
``labels.backend_path_topic``             nav_msgs/Path                          sub when labels.pose_source is
(airloop_pose_graph/path)                                                        backend, reliable keep-last 5
``proximity.poses_topic``                 airloop_msgs/KeyframePoses             sub when proximity.enabled,
(airloop_pose_graph/keyframe_poses)                                              reliable keep-last 5
``~/loop_candidates``                     airloop_msgs/LoopCandidate             pub, reliable keep-last 100
``~/keyframes``                           airloop_msgs/Keyframe                  pub, reliable keep-last 1000
``output.lio_sam.topic``                  std_msgs/Float64MultiArray             pub when output.lio_sam.enabled
(lio_loop/loop_closure_detection)         [t_query, t_match]
``output.markers.topic`` (~/loop_markers) visualization_msgs/MarkerArray         pub when output.markers.enabled
``/diagnostics``                          diagnostic_msgs/DiagnosticArray        pub every diagnostics.period_s (wall)
``fleet.topic``                           airloop_msgs/SharedKeyframe            pub + sub when fleet.enabled,
(/airloop/fleet/keyframes, absolute)                                             reliable keep-last 100
========================================  =====================================  ==============================

Services: ``~/begin_environment`` (airloop_msgs/srv/BeginEnvironment),
``~/save_state`` (SaveState), ``~/load_state`` (LoadState). The node is spun by a
SingleThreadedExecutor (``main``); save and load wait for the trainer on the
:class:`~airloop_ros.ros.service_worker.ServiceWorker` thread while their coroutine callbacks
are suspended, so the image and odometry callbacks keep running meanwhile.

The input topics are relative: in the root namespace they are the bags' absolute
``/camera/image_raw``, ``/odom``, ``/airloop/environment``; under ``-r __ns:=/robot1``
they become ``/robot1/camera/image_raw`` and so on. The environment topic is latched
(transient local) on both ends, so a name published before the node started (a bag
played first, a mission manager up earlier) still arrives; a volatile publisher does
not match it.

Diagnostics: the inputs status is STALE while an input has been silent for
``diagnostics.stale_after_s`` wall-clock seconds.

Fleet (``fleet.enabled``, :mod:`airloop_ros.fleet.sharing`): the node shares its keyframes on
``fleet.topic`` as ``fleet.robot_id`` (default: the namespace, ``/robot1`` -> ``robot1``),
stores the other robots' and publishes verified inter-robot candidates on
``~/loop_candidates`` with ``query_robot`` / ``match_robot`` set; refused keyframes are
counted (``dropped.fleet_*``), the ``<node>: fleet`` status lists the robots heard.

Callbacks only decode and enqueue (:class:`airloop_ros.pipeline.engine.Engine`); the
work happens in the engine's threads.
"""

from __future__ import annotations

import time
import traceback

import numpy as np
from airloop_msgs.msg import Keyframe, KeyframePoses, LoopCandidate
from airloop_msgs.msg import SharedKeyframe as SharedKeyframeMsg
from airloop_msgs.srv import BeginEnvironment, Consolidate, LoadState, SaveState
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Float64MultiArray, String
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

from airloop_core.frame_tree import tf_edges
from airloop_ros.fleet.wire import robot_id_from_namespace
from airloop_ros.loop_node.diagnostics import (
    fleet_status,
    inputs_status,
    proximity_status,
    retrieval_status,
    training_status,
    verification_status,
)
from airloop_ros.loop_node.extrinsics import Extrinsics

# the topics' QoS and message conversions (importable from here too: tests and benches do)
from airloop_ros.loop_node.outputs import candidate_msg, edge_marker, keyframe_msg
from airloop_ros.loop_node.services import NodeServices
from airloop_ros.pipeline.admission import InputRejected
from airloop_ros.pipeline.engine import Candidate, Engine
from airloop_ros.ros.image_messages import ImageDecodeError, compressed_msg_to_rgb, depth_msg_to_depth, image_msg_to_rgb
from airloop_ros.ros.lifecycle import ManagedNode
from airloop_ros.ros.messages import pose_to_array, stamp_to_ns
from airloop_ros.ros.qos import (
    CANDIDATE_QOS,
    ENV_READER_QOS,
    FLEET_QOS,
    INFO_QOS,
    KEYFRAME_QOS,
    SENSOR_INFO_QOS,
    SENSOR_ODOM_QOS,
    TF_QOS,
    TF_STATIC_QOS,
)
from airloop_ros.ros.service_worker import ServiceWorker
from airloop_ros.settings import PARAMS, RUNTIME, ros_descriptor, runtime_changes

__all__ = ["AirLoopNode"]


class AirLoopNode(NodeServices, ManagedNode):
    """See the module docstring. ``engine_hook(engine)`` runs before the engine starts (tests)."""

    def __init__(self, node_name: str = "airloop_node", engine_hook=None, **kwargs):
        super().__init__(node_name, **kwargs)
        for spec in PARAMS:
            self.declare_parameter(spec.name, spec.default, ros_descriptor(spec, spec.name in RUNTIME))
        self.engine: Engine | None = None   # the last one configured (kept, stopped, after cleanup)
        self._engine_live = False
        self._engine_hook = engine_hook
        self._service_worker = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        if not self.get_parameter("lifecycle.managed").value:
            self._bring_up()

    # ---------------------------------------------------------------- lifecycle (airloop_ros.ros.lifecycle)
    def _count(self, name: str) -> None:
        self.engine.stats.count(name)

    def _set_active(self, on: bool) -> None:
        self.engine.trainer.hold(not on)

    def _save(self) -> None:
        """Cleanup: to state_path when set and anything changed since the last save."""
        eng = self.engine
        if eng.config.state.path and eng.trainer.unsaved():
            eng.save_state()
            self.get_logger().info(f"cleanup: saved state to {eng.config.state.path}")

    def _release(self, final_save: bool) -> None:
        if self._service_worker is not None:
            self._service_worker.stop()
            self._service_worker = None
        if self._engine_live:
            self.engine.stop(final_save=final_save)
            self._engine_live = False

    def _build(self) -> None:
        """Build the engine (which loads the state), the topics, services and timers; start the engine."""
        values = {spec.name: self.get_parameter(spec.name).value for spec in PARAMS}
        if values["fleet.enabled"] and not values["fleet.robot_id"]:
            values["fleet.robot_id"] = robot_id_from_namespace(self.get_namespace())
        self._create(values)
        if self._engine_hook is not None:
            self._engine_hook(self.engine)
        self.engine.start()
        c = self.engine.config
        self.get_logger().info(
            f"airloop_node up: {c.model.backbone} {c.model.input_height}x{c.model.input_width}, "
            f"method {c.training.method} (training {'on' if c.training.enabled else 'off'}), "
            f"images {c.image.topic}{' (compressed)' if c.image.compressed else ''}, "
            f"odometry {c.odom.topic}, model version {self.engine.learner_version()}")

    def _create(self, values: dict) -> None:
        self._odom_frame = ""
        self.engine = Engine(values, on_candidate=self._publish_candidate, logger=self.get_logger())
        self._engine_live = True
        c = self.engine.config   # the sections this node reads (the engine hands the others to its parts)
        self._max_pixels = c.image.max_pixels
        self._marker_frame = c.output.markers_frame_id
        self._extrinsics = Extrinsics(c.verification, apply=self.engine.set_body_T_camera,
                                      tf=c.extrinsics.from_tf and c.verification.enabled)
        # Wall-clock (monotonic) arrival of the last message per input, for STALE in diagnostics;
        # counted from start so an input that never arrives is stale too. One writer per key.
        now = time.monotonic()
        self._last_arrival = {"image": now, "odometry": now}
        self._odom_checked = 0.0
        self._odom_topic = self.resolve_topic_name(c.odom.topic)

        self.pub_candidates = self.create_publisher(LoopCandidate, "~/loop_candidates", CANDIDATE_QOS)
        out = c.output
        self.pub_lio = (self.create_publisher(Float64MultiArray, out.lio_sam_topic, CANDIDATE_QOS)
                        if out.lio_sam_enabled else None)
        self.pub_markers = (self.create_publisher(MarkerArray, out.markers_topic, CANDIDATE_QOS)
                            if out.markers_enabled else None)
        self.pub_keyframes = self.create_publisher(Keyframe, "~/keyframes", KEYFRAME_QOS)
        self.engine.on_keyframe = self._publish_keyframe
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

        # One group per input: each topic's callbacks run in order (stamps are checked against the
        # previous message), and odometry never waits behind an image decode.
        images, odom = MutuallyExclusiveCallbackGroup(), MutuallyExclusiveCallbackGroup()
        if c.image.compressed:  # image_transport's compressed plugin publishes on <base>/compressed
            self.create_subscription(CompressedImage, f"{c.image.topic}/compressed", self._on_compressed,
                                     qos_profile_sensor_data, callback_group=images)
        else:
            self.create_subscription(Image, c.image.topic, self._on_image, qos_profile_sensor_data,
                                     callback_group=images)
        if c.odom.type == "odometry":
            self.create_subscription(Odometry, c.odom.topic, self._on_odometry, SENSOR_ODOM_QOS, callback_group=odom)
        else:
            self.create_subscription(PoseStamped, c.odom.topic, self._on_pose_stamped, SENSOR_ODOM_QOS,
                                     callback_group=odom)
        if c.depth.topic and c.verification.enabled:
            # image_transport's compressedDepth plugin publishes on <base>/compressedDepth
            depth_type, depth_topic = ((CompressedImage, f"{c.depth.topic}/compressedDepth")
                                       if c.depth.compressed else (Image, c.depth.topic))
            self.create_subscription(depth_type, depth_topic, self._on_depth, qos_profile_sensor_data,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        if c.verification.enabled:
            self.create_subscription(CameraInfo, c.camera_info.topic, self._on_camera_info, SENSOR_INFO_QOS,
                                     callback_group=odom)
        if self._extrinsics.tf:
            tf_group = MutuallyExclusiveCallbackGroup()
            self.create_subscription(TFMessage, "/tf_static", self._on_tf_static, TF_STATIC_QOS,
                                     callback_group=tf_group)
            if c.extrinsics.dynamic_tf:
                self.create_subscription(TFMessage, "/tf", self._on_tf, TF_QOS, callback_group=tf_group)
        if c.labels.pose_source == "backend":
            self.create_subscription(Path, c.labels.backend_path_topic, self._on_backend_path, INFO_QOS,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        if self.engine.proximity is not None:
            self.create_subscription(KeyframePoses, c.proximity.poses_topic, self._on_map_poses, INFO_QOS,
                                     callback_group=MutuallyExclusiveCallbackGroup())
        if c.environment.topic:
            # with the images: a switch and the frames around it keep their order
            self.create_subscription(String, c.environment.topic, self._on_environment, ENV_READER_QOS,
                                     callback_group=images)
        self.pub_fleet = self.sub_fleet = None
        if self.engine.fleet is not None:
            self.pub_fleet = self.create_publisher(SharedKeyframeMsg, c.fleet.topic, FLEET_QOS)
            self.engine.fleet.on_share = self._publish_shared
            self.sub_fleet = self.create_subscription(SharedKeyframeMsg, c.fleet.topic, self._on_shared, FLEET_QOS,
                                                      callback_group=MutuallyExclusiveCallbackGroup())

        # Reentrant: a save suspended on the service thread does not keep the next request
        # ready-but-blocked (which makes rclpy's wait loop spin); the thread serialises them.
        self._service_worker = ServiceWorker(self)
        services = ReentrantCallbackGroup()
        self.create_service(BeginEnvironment, "~/begin_environment", self._srv_begin_environment,
                            callback_group=services)
        self.create_service(SaveState, "~/save_state", self._srv_save_state, callback_group=services)
        self.create_service(LoadState, "~/load_state", self._srv_load_state, callback_group=services)
        self.create_service(Consolidate, "~/consolidate", self._srv_consolidate, callback_group=services)
        # Steady clock: diagnostics keep coming while a replayed /clock pauses or ends; their
        # header stamp is the node clock (sim time under use_sim_time).
        self.create_timer(c.diagnostics.period_s, self._publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup(),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))

    # ---------------------------------------------------------------- input callbacks
    def _on_image(self, msg: Image) -> None:
        self._submit(msg, image_msg_to_rgb)

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._submit(msg, compressed_msg_to_rgb)

    def _submit(self, msg, decode) -> None:
        if self._inactive():
            return
        now = time.monotonic()
        if now - self._odom_checked > 1.0:   # a graph query, once a second
            self._odom_checked = now
            self.engine.worker.expect_odometry = self.count_publishers(self._odom_topic) > 0
        self._last_arrival["image"] = now  # a bad message still shows the input is alive
        try:
            rgb = decode(msg, self._max_pixels)
        except ImageDecodeError as exc:
            self.engine.reject_image(exc.reason, str(exc))
            return
        self._extrinsics.set_camera_frame(msg.header.frame_id)
        self.engine.submit_image(stamp_to_ns(msg.header.stamp), msg.header.frame_id, rgb)

    def _on_depth(self, msg: Image | CompressedImage) -> None:
        if self._inactive():
            return
        try:
            depth = depth_msg_to_depth(msg, self._max_pixels)
        except ImageDecodeError as exc:
            self.engine.drop(f"depth_{exc.reason}" if not exc.reason.startswith("depth_") else exc.reason, str(exc))
            return
        self.engine.submit_depth(stamp_to_ns(msg.header.stamp), depth)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self.engine.set_camera_info(np.asarray(msg.k, np.float64).reshape(3, 3), int(msg.width), int(msg.height),
                                    np.asarray(msg.d, np.float64), msg.distortion_model)

    def _on_backend_path(self, msg: Path) -> None:
        try:
            stamps = [stamp_to_ns(ps.header.stamp) for ps in msg.poses]
            poses = [pose_to_array(ps.pose) for ps in msg.poses]
            self.engine.update_keyframe_poses(stamps, np.array(poses).reshape(-1, 7))
        except ValueError as exc:  # a bad pose in the path: counted, labels stay
            self.engine.drop("backend_path_invalid", str(exc))

    def _on_map_poses(self, msg: KeyframePoses) -> None:
        """The backend's map poses: where today's keyframes lie in the older map, once tied in."""
        poses = np.array([pose_to_array(p) for p in msg.poses], np.float64).reshape(-1, 7)
        self.engine.update_map_poses(np.asarray(msg.keyframe_ids, np.int64), poses,
                                     np.asarray(msg.groups, np.int64), int(msg.newest_keyframe_id),
                                     np.asarray(msg.newest_covariance, np.float64))

    def _on_odometry(self, msg: Odometry) -> None:
        self._extrinsics.set_body_frame(msg.child_frame_id)
        self._submit_pose(msg.header, msg.pose.pose, np.asarray(msg.pose.covariance, np.float64))

    def _on_pose_stamped(self, msg: PoseStamped) -> None:
        self._submit_pose(msg.header, msg.pose, None)  # PoseStamped has no covariance

    def _submit_pose(self, header, pose, covariance) -> None:
        if self._inactive():
            return
        self._last_arrival["odometry"] = time.monotonic()
        self._odom_frame = header.frame_id
        self.engine.submit_pose(stamp_to_ns(header.stamp), pose_to_array(pose), covariance)

    # The transform tree is state, not work: taken while inactive too (a latched /tf_static comes once).
    def _on_tf_static(self, msg: TFMessage) -> None:
        self._extrinsics.add_transforms(tf_edges(msg), static=True)

    def _on_tf(self, msg: TFMessage) -> None:
        self._extrinsics.add_transforms(tf_edges(msg), static=False)

    def _on_environment(self, msg: String) -> None:
        name = msg.data.strip()
        if not name:
            self.engine.drop("environment_empty", "empty environment name on the environment topic")
            return
        if name != self.engine.environment:
            try:
                self.engine.begin_environment(name)
            except InputRejected as exc:  # too long: counted, the environment stays
                self.engine.drop(exc.reason, str(exc))
                return
            self.get_logger().info(f"environment topic: switched to {name!r}")

    def _on_set_parameters(self, params):
        """``ros2 param set``: the :data:`~airloop_ros.settings.RUNTIME` parameters, validated as at start, are
        set on the engine's configuration (``config.set``: the section objects the parts hold and read at
        their next frame); any other is refused: it needs a restart."""
        from rcl_interfaces.msg import SetParametersResult

        if not self._configured:   # configure reads and validates every parameter
            return SetParametersResult(successful=True)
        taken, refused = runtime_changes(params, RUNTIME, restart="a node restart")
        if not refused and taken.get("training.enabled") and self.engine.config.training.mode == "process" \
                and self.engine.trainer.remote is None:
            refused = ("training.enabled: this node started without a learner process (training off in "
                       "training.mode process); turning training on needs a node restart")
        if refused:
            return SetParametersResult(successful=False, reason=refused)
        for name, value in taken.items():
            self.engine.config.set(name, value)
            self.get_logger().info(f"parameter {name} set to {value!r} (from the next frame)")
        return SetParametersResult(successful=True)

    def _on_shared(self, msg) -> None:
        if self._inactive():
            return
        try:
            self.engine.fleet.receive(msg, self.get_clock().now().nanoseconds)
        except Exception as exc:  # a bug in decoding must not stop the subscription
            self.engine.drop("fleet_decode_error", f"{type(exc).__name__}: {exc}")

    # ---------------------------------------------------------------- outputs
    def _publish_keyframe(self, kf) -> None:
        """One airloop_msgs/Keyframe per keyframe with a pose (worker thread; :func:`keyframe_msg`)."""
        if self._held_output():
            return
        self.pub_keyframes.publish(keyframe_msg(kf, self._odom_frame))

    def _publish_shared(self, kf) -> None:
        """This robot's keyframe on the fleet topic (verification thread; the worker's without verification)."""
        if self._held_output():
            return
        self.pub_fleet.publish(self.engine.fleet.to_message(kf, SharedKeyframeMsg()))

    def _publish_candidate(self, c: Candidate) -> None:
        if self._held_output():
            return
        # the pose is between body frames: the body's name (the odometry's child_frame_id), the
        # image's frame only where the odometry names none
        self.pub_candidates.publish(candidate_msg(c, self._extrinsics.body or c.query_frame_id))
        if self.pub_lio is not None:
            self.pub_lio.publish(Float64MultiArray(data=[c.query_stamp_ns * 1e-9, c.match_stamp_ns * 1e-9]))
        if self.pub_markers is not None and c.query_pose is not None and c.match_pose is not None:
            self.pub_markers.publish(edge_marker(c, self._marker_frame or self._odom_frame or "odom"))

    # ---------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        if not self._active:
            return
        try:
            self.pub_diag.publish(self.diagnostics())
        except Exception:  # diagnostics must never take the node down
            self.get_logger().error(f"diagnostics failed:\n{traceback.format_exc()}")

    def diagnostics(self) -> DiagnosticArray:
        """The node's statuses (airloop_ros/loop_node/diagnostics.py) from one engine status view."""
        s = self.engine.status()
        name = self.get_fully_qualified_name()
        c = self.engine.config
        now = time.monotonic()
        silent = {k: now - t for k, t in self._last_arrival.items()}
        statuses = [inputs_status(name, s, c.odom, c.diagnostics, silent), training_status(name, s, c.training),
                    retrieval_status(name, s)]
        if c.verification.enabled:
            statuses.append(verification_status(name, s, self._extrinsics.view(), self._extrinsics.warning()))
        if self.engine.fleet is not None:
            # matched DDS endpoints on the fleet topic (this node's own included): a robot whose reader
            # matched no other writer hears no one, whatever it shares
            s["fleet_matched"] = (self.sub_fleet.get_publisher_count(), self.pub_fleet.get_subscription_count())
            statuses.append(fleet_status(name, s))
        if self.engine.proximity is not None:
            statuses.append(proximity_status(name, s))
        arr = DiagnosticArray(status=statuses)
        arr.header.stamp = self.get_clock().now().to_msg()
        return arr
