"""The node's parameter table, part 4: environments, outputs, the fleet, the state and its saving, the
process and the diagnostics."""

from __future__ import annotations

from airloop_ros.settings.spec import ParamSpec

NODE: tuple[ParamSpec, ...] = (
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
    # ---- fleet (several robots sharing keyframes over DDS: airloop_ros/fleet/sharing.py)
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
    ParamSpec("memory.malloc_arenas", 2, "Cap on glibc malloc arenas for this process (airloop_ros/pipeline/training/allocator.py "
              "says why: many arenas let RSS climb in steps over hours). 0: glibc's default.", 0, 64),
    # ---- diagnostics
    ParamSpec("diagnostics.period_s", 1.0, "Period of /diagnostics in wall-clock seconds (the stamps follow the "
              "node clock, sim time with use_sim_time).", 0.05, 3600.0),
    ParamSpec("diagnostics.stale_after_s", 5.0, "The inputs status is STALE when no image or no odometry has "
              "arrived for this many wall-clock seconds (since start or the last message; 0 off).", 0.0, 1e9),
)
