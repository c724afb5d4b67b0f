"""Every parameter of the node: name, default, description and allowed range.

ROS-free so the engine, the demo, the bench and the tests share one table; the
node turns each entry into a declared parameter with a ParameterDescriptor
(description, FloatingPointRange / IntegerRange, choices in the text).
Names with dots are nested in YAML (``image: {topic: ...}``).

One home for each default and each list of names: the learner's parameters
(``training.*``, ``model.bn_mode``) take their defaults from
:class:`airloop_core.learner.LearnerConfig`, except those the lifelong
benchmark tuned (``TUNED``), and map onto its fields (:func:`learner_config`); backbone, method, store, variant and BatchNorm mode
names come from the registries in ``airloop_core``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from airloop_core.geometry import QUAT_TOLERANCE
from airloop_core.learner import STORES, LearnerConfig
from airloop_core.methods import METHODS, VARIANTS, scaled_lambdas
from airloop_core.model import BACKBONES
from airloop_core.model.descriptor import BN_MODES

__all__ = ["ParamSpec", "PARAMS", "defaults", "validate", "learner_config", "read_params_file", "yaml_text"]


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    learner_field: str | None = None   # the LearnerConfig field this parameter sets


_LEARNER = LearnerConfig()


# The node's training defaults come from the lifelong benchmark: AirLoop's settings chosen on the
# validation split by bench/tune_lifelong.py (docs/results/forgetting_tuning/chosen.yaml; a test
# checks the two agree). The adverse benchmark's choice (docs/results/adverse/table1.yaml: lambdas
# x0.1, 1 step per keyframe; its later margin stage: 0.3) was tried in the real-time node and
# did worse there (docs/results/demo), so the node keeps these, measured in real time before.
# The learner's own defaults stay the authors' code's.
TUNED = {"lr": 0.003, "momentum": 0.0, "margin": 0.1, "variant": "reference", "steps_per_frame": 0.5,
         "lambda_scale": 1.0}


def _learner(name: str, field: str, description: str, min=None, max=None, choices=None, default=None) -> ParamSpec:
    """A parameter that is a LearnerConfig field; its default is the learner's unless given."""
    return ParamSpec(name, getattr(_LEARNER, field) if default is None else default, description, min, max,
                     choices, learner_field=field)

PARAMS: tuple[ParamSpec, ...] = (
    # ---- inputs
    ParamSpec("image.topic", "camera/image_raw", "Camera topic (sensor_msgs/Image: mono8/16, rgb8, bgr8, 8UC3, "
              "rgba8, bgra8, uyvy/yuv422, yuyv/yuv422_yuy2, nv12, nv21, bayer_rggb8/bggr8/gbrg8/grbg8); relative "
              "names resolve in the node's namespace (sensor-data QoS: best effort, keep last 5)."),
    ParamSpec("image.compressed", False, "Subscribe to sensor_msgs/CompressedImage (PNG or JPEG) on "
              "<image.topic>/compressed, where image_transport's compressed plugin publishes, instead of "
              "sensor_msgs/Image on image.topic."),
    ParamSpec("image.max_pixels", 16777216, "Images with more pixels are dropped (reason too_large).", 1, 2**31 - 1),
    ParamSpec("image.queue_size", 64, "Decoded frames waiting for the worker; when full the oldest is dropped "
              "(reason image_queue_full).", 1, 10000),
    ParamSpec("odom.topic", "odom", "Odometry topic used for keyframes and pose labels (relative: in the node's "
              "namespace)."),
    ParamSpec("odom.type", "odometry", "Message type on odom.topic.", choices=("odometry", "pose_stamped")),
    ParamSpec("odom.history_size", 2000, "Odometry samples kept for interpolation.", 2, 1000000),
    ParamSpec("odom.tolerance_s", 0.1, "An image stamp this far outside the odometry history takes the nearest "
              "sample; further out the image has no pose (described and queried, not labelled).", 0.0, 60.0),
    ParamSpec("odom.max_gap_s", 1.0, "Odometry samples further apart than this are not interpolated across.",
              0.0, 600.0),
    ParamSpec("odom.wait_s", 1.0, "How long the worker waits for odometry to catch up with a newer image "
              "(a VIO front end's odometry lags its images by up to ~0.5 s, and the node's own callbacks add "
              "to that under load; the measured lag is odom_lag_s on the inputs diagnostics).", 0.0, 10.0),
    ParamSpec("odom.quat_tolerance", QUAT_TOLERANCE, "Quaternion norm deviation normalised away; larger is rejected "
              "(reason pose_bad_quaternion).", 0.0, 1.0),
    ParamSpec("odom.reset_backward_jump_s", 5.0, "Odometry or images this many seconds older than the newest "
              "are a restart (bag looped): history and keyframe timing reset. Smaller backward steps are "
              "dropped. 0 disables the reset.", 0.0, 1e9),
    ParamSpec("depth.topic", "camera/depth/image_raw", "Depth image topic (sensor_msgs/Image, 32FC1 metres or "
              "16UC1 millimetres, the colour camera's size and intrinsics, registered to its raw image) for metric "
              "verification; relative; empty: monocular verification only."),
    ParamSpec("depth.compressed", False, "Subscribe to sensor_msgs/CompressedImage from image_transport's "
              "compressedDepth plugin (PNG; 16UC1 or 32FC1) on <depth.topic>/compressedDepth instead of "
              "sensor_msgs/Image on depth.topic."),
    ParamSpec("depth.tolerance_s", 0.05, "A depth image pairs with the colour image whose stamp is this close "
              "(the nearest one; unsynchronised RGB-D cameras stamp the two tens of ms apart).", 0.0, 10.0),
    ParamSpec("depth.buffer_size", 96, "Depth images kept waiting for their colour keyframe: those of frames "
              "still queued for the worker (a frame that is no keyframe lets its depth go), so at least "
              "image.queue_size (when it is full the oldest leave; a "
              "keyframe that lost its depth so is counted: depth_evicted; a depth image that never met a colour "
              "image: depth_unmatched).", 1, 10000),
    ParamSpec("depth.wait_s", 0.3, "How long verification waits for a keyframe's depth image to arrive.",
              0.0, 10.0),
    ParamSpec("camera_info.topic", "camera/camera_info", "sensor_msgs/CameraInfo of the colour camera (K, and D "
              "of plumb_bob, rational_polynomial or equidistant: keypoints are undistorted for verification); "
              "relative. Verification needs it: keyframes before the first valid one are not verified "
              "(reason no_camera_info; a non-zero D of another model is refused: camera_info_distortion_model)."),
    # ---- keyframes
    ParamSpec("keyframes.min_distance_m", 1.5, "New keyframe after moving this far from the last one (0 off).",
              0.0, 1e6),
    ParamSpec("keyframes.min_rotation_deg", 15.0, "New keyframe after turning this much (3-D angle; 0 off).",
              0.0, 180.0),
    ParamSpec("keyframes.max_interval_s", 5.0, "New keyframe after this much time even without motion (0 off).",
              0.0, 1e6),
    ParamSpec("keyframes.min_interval_s", 0.0, "Never two keyframes closer in time than this.", 0.0, 1e6),
    # ---- model
    ParamSpec("model.backbone", "efficientnet_lite0", "Descriptor backbone.", choices=tuple(BACKBONES)),
    ParamSpec("model.dim", 1024, "Descriptor dimension.", 1, 65536),
    ParamSpec("model.input_height", 120, "Network input height (images are resized to it).", 8, 4096),
    ParamSpec("model.input_width", 160, "Network input width.", 8, 4096),
    ParamSpec("model.imagenet_norm", True, "Normalise inputs as the pretrained backbone expects."),
    ParamSpec("model.freeze_stages", 0, "Backbone stages kept frozen during training.", 0, 64),
    _learner("model.bn_mode", "bn_mode", "BatchNorm during online training: 'frozen' keeps the pretrained "
             "running statistics (affine parameters still learn); 'train' updates them from each 12-image "
             "batch, which drifts them and lowers recall (docs/results/synth_bnfrozen_sweep).",
             choices=BN_MODES, default="frozen"),
    ParamSpec("model.weights", "", "Backbone weights file; empty = the backbone's default weights."),
    ParamSpec("model.device", "cpu", "Torch device for training and inference (cpu, cuda, cuda:0, ...)."),
    ParamSpec("torch_threads", 0, "torch.set_num_threads for this process; 0 leaves torch's default.", 0, 256),
    # ---- lifelong training
    ParamSpec("training.enabled", True, "Train the model online (training.mode says where); off: no step and no "
              "new memory, the descriptor stays as it is. A runtime change takes effect at the next step."),
    _learner("training.method", "method", "Lifelong method (airloop_core.methods).", choices=tuple(METHODS)),
    _learner("training.lr", "lr", "SGD learning rate.", 0.0, 10.0, default=TUNED["lr"]),
    _learner("training.momentum", "momentum", "SGD momentum (reference code 0, paper 0.9).", 0.0, 1.0,
             default=TUNED["momentum"]),
    _learner("training.margin", "margin", "Triplet margin on cosine similarity (reference code 1.0).", 0.0, 2.0,
             default=TUNED["margin"]),
    _learner("training.triplets_per_step", "triplets_per_step", "Anchors per step (each with one positive, one "
             "negative).", 1, 1024),
    _learner("training.min_frames", "min_frames", "No training until the memory holds this many keyframes.",
             1, 1000000),
    _learner("training.memory_capacity", "memory_capacity", "Replay memory size (FIFO, per environment).",
             2, 1000000),
    ParamSpec("training.memory_max_ram_share", 0.5, "Refuse to start when the memory's relation matrix "
              "(training.memory_capacity^2 bytes) would take more than this share of the machine's RAM.", 0.001, 1.0),
    _learner("training.reset_memory_per_env", "reset_memory_per_env", "Clear the memory at each new "
             "environment (as the paper)."),
    _learner("training.store", "store", "What the memory keeps: frames, or the frozen trunk's features "
             "(needs model.freeze_stages > 0; much faster steps on a CPU).", choices=STORES),
    _learner("training.variant", "variant", "Method terms as in the paper or as in the authors' code.",
             choices=VARIANTS, default=TUNED["variant"]),
    ParamSpec("training.lambda_scale", TUNED["lambda_scale"], "Weight of the method's terms (RMAS, RKD, "
              "EWC, ...) as a multiple of their default lambdas (airloop_core.methods; 1 = the authors' code's).",
              0.0, 1e6),
    _learner("training.seed", "seed", "Seed of the triplet sampler and the model initialisation.", 0, 2**31 - 1),
    ParamSpec("training.cross_session_positives", True, "A verified loop to an older session's keyframe "
              "(another condition of the same place) brings that keyframe into the training memory as a "
              "positive of today's: the descriptor learns the change. Needs the older keyframe's thumbnail "
              "(reembed.enabled keeps them); one without is counted cross_session_positive_no_image."),
    ParamSpec("training.snapshot_every_steps", 10, "Copy the training weights for inference every N steps.",
              1, 1000000),
    ParamSpec("training.steps_per_keyframe", TUNED["steps_per_frame"], "Training steps owed per keyframe "
              "stored in the memory, as the lifelong benchmark schedules them (a step the memory cannot yet "
              "serve still uses its credit); 0 = train as fast as the CPU allows.", 0.0, 1000.0),
    ParamSpec("training.max_steps_per_s", 0.0, "Extra training steps per second beyond the owed ones, taken "
              "when the CPU is free (thread mode: no retrieval or verification queued; process mode: the "
              "learner's lower priority); 0 = the owed steps only.", 0.0, 1000.0),
    ParamSpec("training.mode", "thread", "Where the learner runs: 'thread' (a thread of the node, yielding to "
              "retrieval and verification) or 'process' (a process of its own at a lower priority: "
              "airloop_ros.learner_process).", choices=("thread", "process")),
    ParamSpec("training.process_threads", 1, "Process mode: torch threads of the learner process.", 1, 256),
    ParamSpec("training.process_nice", 10, "Process mode: how much lower the learner process's CPU priority is "
              "(nice increment): the node's callbacks, retrieval and verification come first.", 0, 19),
    ParamSpec("training.process_restart_s", 1.0, "Process mode: first wait before restarting a learner process "
              "that died (doubles on each failure, at most 30 s; back to this after 10 s up).", 0.0, 3600.0),
    ParamSpec("training.idle_after_s", 30.0, "Idle consolidation: this long without an image (the robot is "
              "parked or charging), train training.idle_steps steps on the memory, re-embed the database "
              "and save the state; once per idle period (0 = never; the ~/consolidate service does it on "
              "request).", 0.0, 1e6),
    ParamSpec("training.idle_steps", 300, "Steps of one idle consolidation (or ~/consolidate with steps 0); an "
              "image arriving ends it early.", 1, 10000000),
    ParamSpec("training.idle_reembed_wait_s", 300.0, "How long a consolidation waits for the re-embedding of the "
              "database before it saves the state anyway (the rest follows after the save).", 0.0, 1e6),
    ParamSpec("training.queue_size", 256, "Keyframes waiting to be pushed into the memory; when full the oldest "
              "is dropped (reason memory_queue_full).", 1, 100000),
    # ---- pose labels for training
    ParamSpec("labels.pos_dist_m", 2.0, "Positive pair: within this distance ...", 0.0, 1e6),
    ParamSpec("labels.pos_yaw_deg", 30.0, "... and this heading difference.", 0.0, 180.0),
    ParamSpec("labels.neg_dist_m", 6.0, "Negative pair: at least this far apart ...", 0.0, 1e6),
    ParamSpec("labels.neg_yaw_deg", 60.0, "... or at least this heading difference.", 0.0, 180.0),
    ParamSpec("labels.pose_source", "odometry", "Poses the memory is labelled from: the odometry, or the pose "
              "graph backend's optimised keyframe poses (labels.backend_path_topic) as they arrive.",
              choices=("odometry", "backend")),
    ParamSpec("labels.backend_path_topic", "airloop_pose_graph/path", "nav_msgs/Path of optimised keyframe "
              "poses (stamped with the keyframe image stamps) read with labels.pose_source backend; relative."),
    # ---- retrieval
    ParamSpec("retrieval.min_similarity", 0.8, "Cosine similarity a match needs to be verified (or, with "
              "verification.required false, published). Training lowers the similarities of true loops, the more "
              "the larger training.margin (docs/results/demo_sync, runs 3 and 4).", -1.0, 1.0),
    ParamSpec("retrieval.min_similarity_other_environment", 0.7, "The gate for a match from another environment "
              "(another condition: season, light, weather), while today's session is not tied into the older map "
              "(after that, proximity proposals find those places and this gate is retrieval.min_similarity): "
              "across conditions the similarities of true revisits are lower (bench/probe_cross_gate.py, "
              "docs/results/cross_gate).", -1.0, 1.0),
    ParamSpec("retrieval.exclude_recent_s", 20.0, "Ignore keyframes stamped within this many seconds before "
              "the query.", 0.0, 1e9),
    ParamSpec("retrieval.exclude_recent_keyframes", 10, "Ignore this many most recent keyframes.", 0, 1000000),
    ParamSpec("retrieval.max_candidates", 1, "Matches published per keyframe (best first).", 1, 100),
    ParamSpec("retrieval.within_environment", False, "Match only keyframes of the same environment (true when "
              "environments are different places with maps of their own); false: environments are conditions "
              "of one site (season, light) and a session started from a saved state matches its keyframes."),
    # ---- geometric verification
    ParamSpec("verification.enabled", True, "Check the top retrieval matches geometrically (local features, "
              "USAC PnP with depth, essential matrix without) in a thread of its own."),
    ParamSpec("verification.required", True, "Publish only verified candidates (false: unverified ones too, "
              "with verified = false)."),
    ParamSpec("verification.top_k", 3, "Retrieval matches verified per keyframe (best first); at most "
              "retrieval.max_candidates verified ones are published.", 1, 100),
    ParamSpec("verification.queue_size", 128, "Keyframes waiting for verification (each holds its image and "
              "depth image); when full the oldest is dropped (reason verification_queue_full).", 1, 10000),
    ParamSpec("verification.mono", "without_depth", "Monocular (essential-matrix) fits are accepted: "
              "without_depth = only while no depth image has arrived (with a depth camera, a pair with too "
              "little depth is rejected: reason mono_with_depth_stream); always; never.",
              choices=("without_depth", "always", "never")),
    ParamSpec("verification.features", "orb", "Local features.", choices=("orb", "sift")),
    ParamSpec("verification.depth_fallback", "cross_environment", "When the local features find no evidence "
              "either way (too few matches or inliers), register the two keyframes' depth samples instead "
              "(airloop_core.verification.depth_registration): cross_environment (only when the match was "
              "described in another environment: another season, light or weather, where features are "
              "expected to fail; within one, geometry alone accepts repeated structure such as a street of "
              "like buildings), always, never.", choices=("cross_environment", "always", "never")),
    ParamSpec("verification.cloud_points", 1024, "Depth samples kept per keyframe for the depth fallback "
              "(stored with its features; 0: none, no fallback).", 0, 8192),
    ParamSpec("verification.depth_max_queue", 2, "With this many keyframes waiting for verification, the depth "
              "fallback runs for each keyframe's first match only (the others' is shed, counted "
              "verification_depth_shed) before keyframes are dropped.", 0, 10000),
    ParamSpec("verification.shed_queue", 8, "With this many keyframes waiting for verification, each keyframe "
              "verifies only its best own match (the others counted verifications_shed), before keyframes are "
              "dropped; 0: never.", 0, 10000),
    ParamSpec("verification.n_features", 500, "Most keypoints per keyframe.", 8, 100000),
    ParamSpec("verification.detect_width", 320, "Width (pixels) the detector sees the keyframe image at.",
              32, 4096),
    ParamSpec("verification.body_T_camera", [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5], "Pose of the camera's "
              "optical frame (z forward, x right, y down) in the body frame the odometry describes, [x y z qx qy "
              "qz qw]; the fallback when tf (extrinsics.from_tf) does not give the transform between the "
              "odometry's child_frame_id and the image's frame_id. Default: the optical rotation with zero offset (a camera "
              "at the body origin looking along x)."),
    ParamSpec("verification.positive_labels", False, "A verified loop is a positive pair in the training "
              "memory whatever the odometry says. Off by default: its effect on recall was within noise "
              "(bench/bench_slam.py, docs/results/slam)."),
    # ---- camera extrinsics
    ParamSpec("extrinsics.from_tf", True, "Read the camera extrinsics (the transform from the image's "
              "header.frame_id to the odometry's child_frame_id) from /tf_static (transient local, as tf2 latches "
              "it) and /tf when published; they replace verification.body_T_camera, and the verification "
              "diagnostics WARN when the two disagree (by 1 cm or 1 degree) or when neither is known and the two "
              "frame names differ."),
    ParamSpec("extrinsics.dynamic_tf", True, "Also read /tf (the latest transform of each edge: a rigid mount "
              "that a robot_state_publisher sends at a rate), besides /tf_static."),
    # ---- proximity loops: once today's session is tied into an older map (airloop_core/proximity.py)
    ParamSpec("proximity.enabled", True, "Once the backend ties today's session into the map of an older one "
              "(a state loaded at start), propose the older keyframes near today's map pose as verification "
              "jobs, whatever their descriptor similarity (LoopCandidate.source proximity)."),
    ParamSpec("proximity.poses_topic", "airloop_pose_graph/keyframe_poses", "airloop_msgs/KeyframePoses of the "
              "backend (map poses, tied groups, the newest keyframe's covariance); relative."),
    ParamSpec("proximity.max_per_keyframe", 2, "Older keyframes proposed per new keyframe (nearest first); "
              "bounds the verification work.", 0, 100),
    ParamSpec("proximity.base_radius_m", 3.0, "Search radius around the predicted map position when the pose "
              "is certain: how far apart two views of one place may be.", 0.0, 1e6),
    ParamSpec("proximity.n_sigma", 3.0, "The radius grows by this many standard deviations of the newest "
              "optimised keyframe's horizontal position (and of its yaw for the heading test).", 0.0, 100.0),
    ParamSpec("proximity.drift_per_m", 0.05, "... and by this share of the odometry distance travelled since "
              "that keyframe (odometry drift).", 0.0, 10.0),
    ParamSpec("proximity.max_radius_m", 10.0, "The radius never exceeds this (also used when the covariance "
              "is unusable).", 0.0, 1e6),
    ParamSpec("proximity.max_yaw_deg", 30.0, "Older keyframes heading more than this away from today's "
              "look elsewhere and are not proposed.", 0.0, 180.0),
    # ---- database consistency
    ParamSpec("reembed.enabled", True, "Re-embed stored keyframes when the model advances: the query model moves "
              "to the newer snapshot and the stored descriptors follow, a slice at a time, the stalest first "
              "(candidates give both versions: model_version, match_model_version)."),
    ParamSpec("reembed.min_version_delta", 50, "Move the query model to a newer snapshot (and start re-embedding "
              "towards it) once that is this many steps ahead of the query model.", 1, 100000000),
    ParamSpec("reembed.thumbnail_quality", 90, "JPEG quality of the stored keyframe thumbnails.", 1, 100),
    ParamSpec("reembed.trunk_cache_mb", 256, "With model.freeze_stages > 0: RAM kept for the frozen trunk's output "
              "of stored keyframes, so re-embedding runs only the trained stages (past it, keyframes are re-embedded "
              "from their thumbnails; counted as trunk_cache_full); 0 = no cache.", 0, 1000000),
    ParamSpec("reembed.batch_size", 16, "Keyframes per re-embedding slice (one forward pass; the most one slice "
              "touches, whatever the database's size).", 1, 4096),
    # ---- environments
    ParamSpec("environment.initial", "default", "Name of the first environment."),
    ParamSpec("environment.topic", "airloop/environment", "std_msgs/String topic switching environments "
              "(as written into bags), subscribed transient-local (latched: the last name published before "
              "the node started arrives too; publishers must be transient-local); empty disables it."),
    ParamSpec("environment.auto_every_keyframes", 0, "Start a new environment every N keyframes (0 off).",
              0, 100000000),
    # ---- outputs
    ParamSpec("output.lio_sam.enabled", False, "Also publish std_msgs/Float64MultiArray [t_query, t_match]."),
    ParamSpec("output.lio_sam.topic", "lio_loop/loop_closure_detection", "LIO-SAM external loop topic."),
    ParamSpec("output.markers.enabled", False, "Also publish visualization_msgs/MarkerArray loop edges."),
    ParamSpec("output.markers.topic", "~/loop_markers", "Marker topic."),
    ParamSpec("output.markers.frame_id", "", "Frame of the markers; empty = the odometry header frame."),
    # ---- fleet (several robots sharing keyframes over DDS: airloop_ros/fleet.py)
    ParamSpec("fleet.enabled", False, "Share this robot's keyframes on fleet.topic, keep the other robots' "
              "(bounded, per robot), query each new keyframe against them too and publish verified "
              "inter-robot candidates on ~/loop_candidates (match_robot set)."),
    ParamSpec("fleet.robot_id", "", "This robot's id in the fleet (at most 64 bytes UTF-8); empty: the node's "
              "namespace without its leading slash (/robot1 -> robot1; the root namespace has none: set it)."),
    ParamSpec("fleet.topic", "/airloop/fleet/keyframes", "airloop_msgs/SharedKeyframe topic shared by all "
              "robots (absolute; reliable, keep last 100)."),
    ParamSpec("fleet.model_family", "", "Name of the descriptor model; keyframes of another family are refused "
              "(reason fleet_model_family_mismatch). Empty: backbone, dimension, input size and a hash of the "
              "initial weights (model.weights, training.seed; before any state is loaded): robots agree when "
              "they start from the same weights."),
    ParamSpec("fleet.share_features", True, "Share the verification features (keypoints, local descriptors, "
              "depths) with each keyframe; false: descriptors only (the others cannot verify against them)."),
    ParamSpec("fleet.top_k", 3, "Other robots' keyframes retrieved and verified per own keyframe (best "
              "first, at least retrieval.min_similarity); the verified ones are published.", 1, 100),
    ParamSpec("fleet.max_keyframes_per_robot", 2000, "Keyframes kept per other robot; the oldest leave "
              "first (counted: fleet_evicted).", 1, 10000000),
    ParamSpec("fleet.max_robots", 16, "Other robots kept; keyframes of more are refused (reason "
              "fleet_too_many_robots).", 1, 10000),
    ParamSpec("fleet.key_file", "", "File holding the fleet key (>= 16 bytes, readable by its owner only: chmod "
              "600); every shared keyframe is signed with it (HMAC-SHA256) and a received one whose signature "
              "does not verify is refused (fleet_signature_invalid). Empty: unauthenticated (diagnostics WARN)."),
    ParamSpec("fleet.allowed_robots", "", "Comma-separated robot ids whose keyframes are accepted (reason "
              "fleet_robot_not_allowed otherwise); empty: any robot (holding the key, with fleet.key_file)."),
    ParamSpec("fleet.max_mib_per_robot", 64.0, "Bytes kept per other robot (MiB); the oldest keyframes leave "
              "first (fleet_evicted).", 0.01, 1e6),
    ParamSpec("fleet.max_mib", 256.0, "Bytes kept for all other robots together (MiB); the oldest keyframe of "
              "the fleet leaves first.", 0.01, 1e6),
    ParamSpec("fleet.max_stamp_ahead_s", 60.0, "A received keyframe stamped further ahead of this node's clock is "
              "refused (fleet_stamp_ahead).", 0.0, 1e9),
    # ---- state
    ParamSpec("state_path", "", "Node state file: learner and keyframe database in one file (~/save_state, "
              "~/load_state default; loaded on start when it exists). Relative: inside state.directory."),
    ParamSpec("state.directory", "", "Saves and loads stay inside this folder (relative service paths resolve "
              "in it; others are refused). Empty: the folder of state_path, or ~/.ros/airloop without one."),
    ParamSpec("state.allow_any_path", False, "Let ~/save_state and ~/load_state use paths outside "
              "state.directory (an existing file that is not an AirLoop state is still never overwritten)."),
    ParamSpec("state.adopt_config", False, "Load a state whose method, memory capacity or other learner "
              "settings differ from this node's parameters, taking the file's (logged, and shown in the "
              "diagnostics). Off: such a load is refused, naming the keys. A model configuration that differs "
              "is always refused."),
    ParamSpec("load_on_start", True, "Load state_path on start when the file exists."),
    ParamSpec("lifecycle.managed", False, "Managed (lifecycle) mode: wait for configure (loads the state) and "
              "activate (starts processing); deactivate stops publishing and training, cleanup saves. False: "
              "configure and activate at start."),
    ParamSpec("autosave_period_s", 300.0, "Save to state_path this often (wall clock; 0 off).", 0.0, 1e9),
    ParamSpec("autosave_include_memory", False, "Autosaves include the replay memory."),
    # ---- process
    ParamSpec("memory.malloc_arenas", 2, "Cap on glibc malloc arenas for this process (airloop_ros/allocator.py "
              "says why: many arenas let RSS climb in steps over hours). 0: glibc's default.", 0, 64),
    # ---- diagnostics
    ParamSpec("diagnostics.period_s", 1.0, "Period of /diagnostics in wall-clock seconds (the stamps follow the "
              "node clock, sim time with use_sim_time).", 0.05, 3600.0),
    ParamSpec("diagnostics.stale_after_s", 5.0, "The inputs status is STALE when no image or no odometry has "
              "arrived for this many wall-clock seconds (since start or the last message; 0 off).", 0.0, 1e9),
)

_BY_NAME = {p.name: p for p in PARAMS}


def defaults(specs: tuple[ParamSpec, ...] = PARAMS) -> dict[str, Any]:
    return {p.name: list(p.default) if isinstance(p.default, list) else p.default for p in specs}


# Parameters a running node takes at its next frame (each part reads them where it uses them);
# ros2 param set on any other is refused with a message saying it needs a restart.
RUNTIME = frozenset({"training.enabled",
                     "retrieval.min_similarity", "retrieval.min_similarity_other_environment",
                     "verification.shed_queue", "training.idle_after_s", "training.idle_steps",
                     "diagnostics.stale_after_s"})


def validate(values: dict[str, Any], specs: tuple[ParamSpec, ...] | None = None) -> dict[str, Any]:
    """Defaults overridden by ``values``; KeyError/TypeError/ValueError name the bad parameter.
    ``specs``: another node's table (the backend's), default this node's :data:`PARAMS`."""
    by_name = _BY_NAME if specs is None else {p.name: p for p in specs}
    out = defaults(PARAMS if specs is None else specs)
    for name, v in values.items():
        spec = by_name.get(name)
        if spec is None:
            raise KeyError(f"unknown parameter {name!r}")
        d = spec.default
        if isinstance(d, bool):
            if not isinstance(v, bool):
                raise TypeError(f"parameter {name} must be a bool, got {v!r}")
        elif isinstance(d, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"parameter {name} must be an integer, got {v!r}")
        elif isinstance(d, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"parameter {name} must be a number, got {v!r}")
            v = float(v)
        elif isinstance(d, str) and not isinstance(v, str):
            raise TypeError(f"parameter {name} must be a string, got {v!r}")
        elif isinstance(d, list):
            try:
                v = [float(x) for x in v]
            except (TypeError, ValueError):
                raise TypeError(f"parameter {name} must be a list of numbers, got {v!r}") from None
            if len(v) != len(d):
                raise ValueError(f"parameter {name} must have {len(d)} numbers, got {len(v)}")
        if spec.min is not None and v < spec.min or spec.max is not None and v > spec.max:
            raise ValueError(f"parameter {name}={v!r} outside [{spec.min}, {spec.max}]")
        if spec.choices is not None and v not in spec.choices:
            raise ValueError(f"parameter {name}={v!r} not one of {list(spec.choices)}")
        out[name] = v
    if specs is None:
        check_memory_fits(out)
    return out


def runtime_changes(params, runtime: frozenset, specs: tuple[ParamSpec, ...] | None = None,
                    restart: str = "a restart") -> tuple[dict[str, Any], str]:
    """What a ``ros2 param set`` (rclpy ``Parameter`` objects) may change on a running node:
    (validated name -> value, "") when every one is in ``runtime``; ({}, the reason) for the first
    that is not (it needs ``restart``) or fails validation as at start. rclpy's ``use_sim_time`` passes."""
    taken = {}
    for prm in params:
        if prm.name == "use_sim_time":
            continue
        if prm.name not in runtime:
            return {}, (f"{prm.name} is read at start: changing it needs {restart} (changeable at runtime: "
                        f"{', '.join(sorted(runtime))})")
        try:
            taken[prm.name] = validate({prm.name: prm.value}, specs)[prm.name]
        except (KeyError, TypeError, ValueError) as exc:
            return {}, str(exc)
    return taken, ""


def ros_descriptor(spec: ParamSpec, runtime: bool):
    """The rcl_interfaces ParameterDescriptor of ``spec``: description (saying whether a running node
    takes a change), range, choices. Not read_only: the node's set-parameters callback refuses a
    change it cannot take, saying why."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    text = spec.description
    if spec.choices:
        text += f" One of: {', '.join(spec.choices)}."
    text += " Changeable at runtime." if runtime else " Read at start (a change needs a restart)."
    d = ParameterDescriptor(description=text, read_only=False)
    if spec.min is not None and not isinstance(spec.default, bool):
        if isinstance(spec.default, int):
            d.integer_range = [IntegerRange(from_value=int(spec.min), to_value=int(spec.max), step=1)]
        elif isinstance(spec.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(spec.min), to_value=float(spec.max),
                                                         step=0.0)]
    if spec.choices:
        d.additional_constraints = f"one of {list(spec.choices)}"
    return d


def check_memory_fits(p: dict[str, Any], ram_bytes: int | None = None) -> None:
    """ValueError naming the size when the training memory's relation matrix (int8, capacity x
    capacity: :class:`airloop_core.memory.MemoryBuffer`) would exceed ``training.memory_max_ram_share``
    of the RAM (``ram_bytes``, default this machine's): refused at start rather than killed later."""
    if not p["training.enabled"]:
        return
    import os

    ram = ram_bytes if ram_bytes is not None else os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    need = int(p["training.memory_capacity"]) ** 2
    if need > p["training.memory_max_ram_share"] * ram:
        raise ValueError(f"parameter training.memory_capacity={p['training.memory_capacity']} needs a "
                         f"{need / 2**30:.1f} GiB relation matrix, more than training.memory_max_ram_share="
                         f"{p['training.memory_max_ram_share']} of this machine's {ram / 2**30:.1f} GiB RAM")


def read_params_file(path) -> dict[str, Any]:
    """The node's parameters with a ROS parameter file's ``/**`` values over the defaults (flat dotted
    names; a preset such as ``config/synthetic.yaml``). Keys rclpy declares itself (``use_sim_time``)
    are left out; the rest is not validated here (:func:`validate` does)."""
    from pathlib import Path

    import yaml

    doc = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a ROS parameter file (a mapping at the top)")
    out = dict(defaults())

    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                flat(v, f"{prefix}{k}.")
            elif f"{prefix}{k}" != "use_sim_time":
                out[f"{prefix}{k}"] = v
    flat(((doc.get("/**") or {}).get("ros__parameters")) or {})
    return out


def learner_config(p: dict[str, Any]) -> LearnerConfig:
    """The learner's arguments from validated parameters (every spec with a ``learner_field``, and the
    lambdas ``training.lambda_scale`` gives; none at scale 1, so the method's defaults apply)."""
    kw = {s.learner_field: p[s.name] for s in PARAMS if s.learner_field}
    if p["training.lambda_scale"] != 1.0:
        kw["lambdas"] = scaled_lambdas(kw["method"], p["training.lambda_scale"], kw["variant"])
    return LearnerConfig(**kw)


_HEADER = """\
# airloop_node parameters: every one, with its default and what it does.
#   airloop_node --ros-args --params-file airloop_ros/config/airloop.yaml
#   (or: .venv/bin/python -m airloop_ros.main --ros-args --params-file ...)
# Generated from airloop_ros/params.py (python -m airloop_ros.params > this file);
# test/ros/test_params.py checks the two agree. Read at start (configure); the
# thresholds and gates in params.RUNTIME may also change with ros2 param set,
# the others refuse a change that needs a restart. use_sim_time makes the node clock
# follow /clock; image and odometry stamps always come from the message headers.
# Keyed /** so it applies under any namespace and node name (-r __ns:=/robot1,
# -r __node:=x); input topics are relative and move with the namespace.
# Presets for typical set-ups beside this file (synthetic.yaml, indoor_robot.yaml,
# car.yaml) set only what differs from these defaults: --params-file car.yaml.
"""


def yaml_text() -> str:
    """The documented example parameter file (airloop_ros/config/airloop.yaml)."""
    import json
    import textwrap

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        return json.dumps(v) if isinstance(v, str) else repr(v)

    def num(x, like):
        return str(int(x)) if isinstance(like, int) else f"{x:g}"

    lines = [_HEADER.rstrip("\n"), "/**:", "  ros__parameters:", "    use_sim_time: false"]
    group = sub = None
    for p in PARAMS:
        parts = p.name.split(".")
        top = parts[0] if len(parts) > 1 else None
        if top != group:
            group, sub = top, None
            if top:
                lines.append(f"    {top}:")
        if len(parts) == 3 and sub != parts[1]:
            sub = parts[1]
            lines.append(f"      {sub}:")
        indent = "    " + "  " * (len(parts) - 1)
        text = p.description
        if p.choices:
            text += f" One of: {', '.join(p.choices)}."
        if p.min is not None and not isinstance(p.default, bool):
            text += f" Range [{num(p.min, p.default)}, {num(p.max, p.default)}]."
        lines += [f"{indent}# {line}" for line in textwrap.wrap(text, 98 - len(indent))]
        lines.append(f"{indent}{parts[-1]}: {value(p.default)}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(yaml_text(), end="")
