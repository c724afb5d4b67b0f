"""The node's parameter table, part 3: retrieval, geometric verification, camera extrinsics, proximity
loops and the database's re-embedding."""

from __future__ import annotations

from airloop_ros.settings.spec import ParamSpec

MATCHING: tuple[ParamSpec, ...] = (
    # ---- retrieval
    ParamSpec("retrieval.min_similarity", 0.8, "Cosine similarity a match needs to be verified (or, with "
              "verification.required false, published). Training lowers the similarities of true loops, the more "
              "the larger training.margin (docs/results/demo_sync, runs 3 and 4).", -1.0, 1.0),
    ParamSpec("retrieval.min_similarity_other_environment", 0.7, "The gate for a match from another environment "
              "(another condition: season, light, weather), while today's session is not tied into the older map "
              "(after that, proximity proposals find those places and this gate is retrieval.min_similarity): "
              "across conditions the similarities of true revisits are lower (bench/probe_cross_gate.py, "
              "docs/results/cross_gate).", -1.0, 1.0),
    ParamSpec("retrieval.older_session_top_k", 3, "While today's session is not tied into the older map: the "
              "best matches among older sessions' keyframes (any environment, no similarity gate: the rank "
              "decides) verified besides today's own top verification.top_k, so that a session under another "
              "condition can be tied in even when today's keyframes rank above yesterday's and the similarity "
              "scale has moved with training (docs/results/sessions_mining); 0: none.", 0, 100),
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
    ParamSpec("extrinsics.dynamic_tf", False, "Also read /tf (the latest transform of each edge: a camera on a "
              "moving joint, or a mount that is sent at a rate), besides /tf_static. Off by default: a fixed "
              "mount is on /tf_static (robot_state_publisher's fixed joints), while /tf carries every moving "
              "frame of the robot (odometry, the backend's map -> odom), each message decoded in Python."),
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
    ParamSpec("proximity.hypothesis_keyframes", 20, "Before the tie-in, a verified loop to an older keyframe "
              "places today's odometry in the older map as a hypothesis: for this many keyframes the older "
              "keyframes near that prediction are proposed too, so the second loop the backend needs to tie the "
              "session in is looked for where it must be (graph.hold_keyframes: how long the backend holds the "
              "first); 0 = off.", 0, 100000),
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
)
