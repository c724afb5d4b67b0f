# airloop_node parameters: every one, with its default and what it does.
#   airloop_node --ros-args --params-file airloop_ros/config/airloop.yaml
#   (or: .venv/bin/python -m airloop_ros.loop_node.main --ros-args --params-file ...)
# Generated from airloop_ros/settings/ (python -m airloop_ros.settings > this file);
# test/ros/settings/test_params.py checks the two agree. Read at start (configure); the
# thresholds and gates in settings.RUNTIME may also change with ros2 param set,
# the others refuse a change that needs a restart. use_sim_time makes the node clock
# follow /clock; image and odometry stamps always come from the message headers.
# Keyed /** so it applies under any namespace and node name (-r __ns:=/robot1,
# -r __node:=x); input topics are relative and move with the namespace.
# Presets for typical set-ups beside this file (synthetic.yaml, indoor_robot.yaml,
# car.yaml) set only what differs from these defaults: --params-file car.yaml.
/**:
  ros__parameters:
    use_sim_time: false
    image:
      # Camera topic (sensor_msgs/Image: mono8/16, rgb8, bgr8, 8UC3, rgba8, bgra8, uyvy/yuv422,
      # yuyv/yuv422_yuy2, nv12, nv21, bayer_rggb8/bggr8/gbrg8/grbg8); relative names resolve in the
      # node's namespace (sensor-data QoS: best effort, keep last 5).
      topic: "camera/image_raw"
      # Subscribe to sensor_msgs/CompressedImage (PNG or JPEG) on <image.topic>/compressed, where
      # image_transport's compressed plugin publishes, instead of sensor_msgs/Image on image.topic.
      compressed: false
      # Images with more pixels are dropped (reason too_large). Range [1, 2147483647].
      max_pixels: 16777216
      # Decoded frames waiting for the worker; when full the oldest is dropped (reason
      # image_queue_full). Range [1, 10000].
      queue_size: 64
    odom:
      # Odometry topic used for keyframes and pose labels (relative: in the node's namespace).
      topic: "odom"
      # Message type on odom.topic. One of: odometry, pose_stamped.
      type: "odometry"
      # Odometry samples kept for interpolation. Range [2, 1000000].
      history_size: 2000
      # An image stamp this far outside the odometry history takes the nearest sample; further out
      # the image has no pose (described and queried, not labelled). Range [0, 60].
      tolerance_s: 0.1
      # Odometry samples further apart than this are not interpolated across. Range [0, 600].
      max_gap_s: 1.0
      # How long the worker waits for odometry to catch up with a newer image (a VIO front end's
      # odometry lags its images by up to ~0.5 s, and the node's own callbacks add to that under
      # load; the measured lag is odom_lag_s on the inputs diagnostics). Range [0, 10].
      wait_s: 1.0
      # Quaternion norm deviation normalised away; larger is rejected (reason pose_bad_quaternion).
      # Range [0, 1].
      quat_tolerance: 0.01
      # Odometry or images this many seconds older than the newest are a restart (bag looped):
      # history and keyframe timing reset. Smaller backward steps are dropped. 0 disables the reset.
      # Range [0, 1e+09].
      reset_backward_jump_s: 5.0
    depth:
      # Depth image topic (sensor_msgs/Image, 32FC1 metres or 16UC1 millimetres, the colour camera's
      # size and intrinsics, registered to its raw image) for metric verification; relative; empty:
      # monocular verification only.
      topic: "camera/depth/image_raw"
      # Subscribe to sensor_msgs/CompressedImage from image_transport's compressedDepth plugin (PNG;
      # 16UC1 or 32FC1) on <depth.topic>/compressedDepth instead of sensor_msgs/Image on
      # depth.topic.
      compressed: false
      # A depth image pairs with the colour image whose stamp is this close (the nearest one;
      # unsynchronised RGB-D cameras stamp the two tens of ms apart). Range [0, 10].
      tolerance_s: 0.05
      # Depth images kept waiting for their colour keyframe: those of frames still queued for the
      # worker (a frame that is no keyframe lets its depth go), so at least image.queue_size (when
      # it is full the oldest leave; a keyframe that lost its depth so is counted: depth_evicted; a
      # depth image that never met a colour image: depth_unmatched). Range [1, 10000].
      buffer_size: 96
      # How long verification waits for a keyframe's depth image to arrive. Range [0, 10].
      wait_s: 0.3
    camera_info:
      # sensor_msgs/CameraInfo of the colour camera (K, and D of plumb_bob, rational_polynomial or
      # equidistant: keypoints are undistorted for verification); relative. Verification needs it:
      # keyframes before the first valid one are not verified (reason no_camera_info; a non-zero D
      # of another model is refused: camera_info_distortion_model).
      topic: "camera/camera_info"
    keyframes:
      # New keyframe after moving this far from the last one (0 off). Range [0, 1e+06].
      min_distance_m: 1.5
      # New keyframe after turning this much (3-D angle; 0 off). Range [0, 180].
      min_rotation_deg: 15.0
      # New keyframe after this much time even without motion (0 off). Range [0, 1e+06].
      max_interval_s: 5.0
      # Never two keyframes closer in time than this. Range [0, 1e+06].
      min_interval_s: 0.0
    model:
      # Descriptor backbone. One of: efficientnet_lite0, vgg19, tiny.
      backbone: "efficientnet_lite0"
      # Descriptor dimension. Range [1, 65536].
      dim: 1024
      # Network input height (images are resized to it). Range [8, 4096].
      input_height: 120
      # Network input width. Range [8, 4096].
      input_width: 160
      # Normalise inputs as the pretrained backbone expects.
      imagenet_norm: true
      # Backbone stages kept frozen during training. Range [0, 64].
      freeze_stages: 0
      # BatchNorm during online training: 'frozen' keeps the pretrained running statistics (affine
      # parameters still learn); 'train' updates them from each 12-image batch, which drifts them
      # and lowers recall (docs/results/synth_bnfrozen_sweep). One of: train, frozen.
      bn_mode: "frozen"
      # Backbone weights file; empty = the backbone's default weights.
      weights: ""
      # Torch device for training and inference (cpu, cuda, cuda:0, ...).
      device: "cpu"
    # torch.set_num_threads for this process; 0 leaves torch's default. Range [0, 256].
    torch_threads: 0
    training:
      # Train the model online (training.mode says where); off: no step and no new memory, the
      # descriptor stays as it is. A runtime change takes effect at the next step.
      enabled: true
      # Lifelong method (airloop_core.methods). One of: finetune, joint, ewc, si, mas, rmas, kd,
      # rkd, airloop, ifgir.
      method: "airloop"
      # SGD learning rate. Range [0, 10].
      lr: 0.003
      # SGD momentum (reference code 0, paper 0.9). Range [0, 1].
      momentum: 0.0
      # Triplet margin on cosine similarity (reference code 1.0). Range [0, 2].
      margin: 0.1
      # Anchors per step (each with one positive, one negative). Range [1, 1024].
      triplets_per_step: 4
      # Candidate negatives drawn per anchor; a step trains on the one whose descriptor is most like
      # the anchor's (1: a uniform negative, as the paper). Range [1, 256].
      negative_pool: 1
      # No training until the memory holds this many keyframes. Range [1, 1000000].
      min_frames: 32
      # Replay memory size (FIFO, per environment). Range [2, 1000000].
      memory_capacity: 1000
      # Refuse to start when the memory's relation matrix (training.memory_capacity^2 bytes) would
      # take more than this share of the machine's RAM. Range [0.001, 1].
      memory_max_ram_share: 0.5
      # Clear the memory at each new environment (as the paper).
      reset_memory_per_env: true
      # What the memory keeps: frames, or the frozen trunk's features (needs model.freeze_stages >
      # 0; much faster steps on a CPU). One of: frames, features.
      store: "frames"
      # Method terms as in the paper or as in the authors' code. One of: paper, reference.
      variant: "reference"
      # Weight of the method's terms (RMAS, RKD, EWC, ...) as a multiple of their default lambdas
      # (airloop_core.methods; 1 = the authors' code's). Range [0, 1e+06].
      lambda_scale: 1.0
      # Seed of the triplet sampler and the model initialisation. Range [0, 2147483647].
      seed: 0
      # A verified loop to an older session's keyframe (another condition of the same place) brings
      # that keyframe into the training memory as a positive of today's: the descriptor learns the
      # change. Needs the older keyframe's thumbnail (reembed.enabled keeps them); one without is
      # counted cross_session_positive_no_image.
      cross_session_positives: true
      # Copy the training weights for inference every N steps. Range [1, 1000000].
      snapshot_every_steps: 10
      # Training steps owed per keyframe stored in the memory (the floor). A step the memory cannot
      # serve yet (fewer than training.min_frames keyframes of the environment) keeps its credit
      # until it can, up to the steps that min_frames keyframes owe; beyond that it is forgiven
      # (steps_forgiven). 0 = train as fast as the CPU allows. Range [0, 1000].
      steps_per_keyframe: 0.5
      # Extra training steps per second beyond the owed ones, taken when the CPU is free (thread
      # mode: no retrieval or verification queued; process mode: the learner's lower priority); 0 =
      # the owed steps only. Range [0, 1000].
      max_steps_per_s: 0.0
      # Where the learner runs: 'thread' (a thread of the node, yielding to retrieval and
      # verification) or 'process' (a process of its own at a lower priority:
      # airloop_ros.pipeline.training.learner_process). One of: thread, process.
      mode: "thread"
      # Process mode: torch threads of the learner process. Range [1, 256].
      process_threads: 1
      # Process mode: how much lower the learner process's CPU priority is (nice increment): the
      # node's callbacks, retrieval and verification come first. Range [0, 19].
      process_nice: 10
      # Process mode: first wait before restarting a learner process that died (doubles on each
      # failure, at most 30 s; back to this after 10 s up). Range [0, 3600].
      process_restart_s: 1.0
      # Idle consolidation: this long without an image (the robot is parked or charging), train
      # training.idle_steps steps on the memory, re-embed the database and save the state; once per
      # idle period (0 = never; the ~/consolidate service does it on request). Range [0, 1e+06].
      idle_after_s: 30.0
      # Steps of one idle consolidation (or ~/consolidate with steps 0); an image arriving ends it
      # early. Range [1, 10000000].
      idle_steps: 300
      # How long a consolidation waits for the re-embedding of the database before it saves the
      # state anyway (the rest follows after the save). Range [0, 1e+06].
      idle_reembed_wait_s: 300.0
      # Keyframes waiting to be pushed into the memory; when full the oldest is dropped (reason
      # memory_queue_full). Range [1, 100000].
      queue_size: 256
    labels:
      # Positive pair: within this distance ... Range [0, 1e+06].
      pos_dist_m: 2.0
      # ... and this heading difference. Range [0, 180].
      pos_yaw_deg: 30.0
      # Negative pair: at least this far apart ... Range [0, 1e+06].
      neg_dist_m: 6.0
      # ... or at least this heading difference. Range [0, 180].
      neg_yaw_deg: 60.0
      # Poses the memory is labelled from: the odometry, or the pose graph backend's optimised
      # keyframe poses (labels.backend_path_topic) as they arrive. One of: odometry, backend.
      pose_source: "odometry"
      # nav_msgs/Path of optimised keyframe poses (stamped with the keyframe image stamps) read with
      # labels.pose_source backend; relative.
      backend_path_topic: "airloop_pose_graph/path"
    retrieval:
      # Cosine similarity a match needs to be verified (or, with verification.required false,
      # published). Training lowers the similarities of true loops, the more the larger
      # training.margin (docs/results/demo_sync, runs 3 and 4). Range [-1, 1].
      min_similarity: 0.8
      # The gate for a match from another environment (another condition: season, light, weather),
      # while today's session is not tied into the older map (after that, proximity proposals find
      # those places and this gate is retrieval.min_similarity): across conditions the similarities
      # of true revisits are lower (bench/probe_cross_gate.py, docs/results/cross_gate). Range [-1,
      # 1].
      min_similarity_other_environment: 0.7
      # While today's session is not tied into the older map: the best matches among older sessions'
      # keyframes (any environment, no similarity gate: the rank decides) verified besides today's
      # own top verification.top_k, so that a session under another condition can be tied in even
      # when today's keyframes rank above yesterday's and the similarity scale has moved with
      # training (docs/results/sessions_mining); 0: none. Range [0, 100].
      older_session_top_k: 3
      # Ignore keyframes stamped within this many seconds before the query. Range [0, 1e+09].
      exclude_recent_s: 20.0
      # Ignore this many most recent keyframes. Range [0, 1000000].
      exclude_recent_keyframes: 10
      # Matches published per keyframe (best first). Range [1, 100].
      max_candidates: 1
      # Match only keyframes of the same environment (true when environments are different places
      # with maps of their own); false: environments are conditions of one site (season, light) and
      # a session started from a saved state matches its keyframes.
      within_environment: false
    verification:
      # Check the top retrieval matches geometrically (local features, USAC PnP with depth,
      # essential matrix without) in a thread of its own.
      enabled: true
      # Publish only verified candidates (false: unverified ones too, with verified = false).
      required: true
      # Retrieval matches verified per keyframe (best first); at most retrieval.max_candidates
      # verified ones are published. Range [1, 100].
      top_k: 3
      # Keyframes waiting for verification (each holds its image and depth image); when full the
      # oldest is dropped (reason verification_queue_full). Range [1, 10000].
      queue_size: 128
      # Monocular (essential-matrix) fits are accepted: without_depth = only while no depth image
      # has arrived (with a depth camera, a pair with too little depth is rejected: reason
      # mono_with_depth_stream); always; never. One of: without_depth, always, never.
      mono: "without_depth"
      # Local features. One of: orb, sift.
      features: "orb"
      # When the local features find no evidence either way (too few matches or inliers), register
      # the two keyframes' depth samples instead (airloop_core.verification.depth_registration):
      # cross_environment (only when the match was described in another environment: another season,
      # light or weather, where features are expected to fail; within one, geometry alone accepts
      # repeated structure such as a street of like buildings), always, never. One of:
      # cross_environment, always, never.
      depth_fallback: "cross_environment"
      # Depth samples kept per keyframe for the depth fallback (stored with its features; 0: none,
      # no fallback). Range [0, 8192].
      cloud_points: 1024
      # With this many keyframes waiting for verification, the depth fallback runs for each
      # keyframe's first match only (the others' is shed, counted verification_depth_shed) before
      # keyframes are dropped. Range [0, 10000].
      depth_max_queue: 2
      # With this many keyframes waiting for verification, each keyframe verifies only its best own
      # match (the others counted verifications_shed), before keyframes are dropped; 0: never. Range
      # [0, 10000].
      shed_queue: 8
      # Most keypoints per keyframe. Range [8, 100000].
      n_features: 500
      # Width (pixels) the detector sees the keyframe image at. Range [32, 4096].
      detect_width: 320
      # Pose of the camera's optical frame (z forward, x right, y down) in the body frame the
      # odometry describes, [x y z qx qy qz qw]; the fallback when tf (extrinsics.from_tf) does not
      # give the transform between the odometry's child_frame_id and the image's frame_id. Default:
      # the optical rotation with zero offset (a camera at the body origin looking along x).
      body_T_camera: [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
      # A verified loop is a positive pair in the training memory whatever the odometry says. Off by
      # default: its effect on recall was within noise (bench/bench_slam.py, docs/results/slam).
      positive_labels: false
    extrinsics:
      # Read the camera extrinsics (the transform from the image's header.frame_id to the odometry's
      # child_frame_id) from /tf_static (transient local, as tf2 latches it) and /tf when published;
      # they replace verification.body_T_camera, and the verification diagnostics WARN when the two
      # disagree (by 1 cm or 1 degree) or when neither is known and the two frame names differ.
      from_tf: true
      # Also read /tf (the latest transform of each edge: a camera on a moving joint, or a mount
      # that is sent at a rate), besides /tf_static. Off by default: a fixed mount is on /tf_static
      # (robot_state_publisher's fixed joints), while /tf carries every moving frame of the robot
      # (odometry, the backend's map -> odom), each message decoded in Python.
      dynamic_tf: false
    proximity:
      # Once the backend ties today's session into the map of an older one (a state loaded at
      # start), propose the older keyframes near today's map pose as verification jobs, whatever
      # their descriptor similarity (LoopCandidate.source proximity).
      enabled: true
      # airloop_msgs/KeyframePoses of the backend (map poses, tied groups, the newest keyframe's
      # covariance); relative.
      poses_topic: "airloop_pose_graph/keyframe_poses"
      # Older keyframes proposed per new keyframe (nearest first); bounds the verification work.
      # Range [0, 100].
      max_per_keyframe: 2
      # Search radius around the predicted map position when the pose is certain: how far apart two
      # views of one place may be. Range [0, 1e+06].
      base_radius_m: 3.0
      # The radius grows by this many standard deviations of the newest optimised keyframe's
      # horizontal position (and of its yaw for the heading test). Range [0, 100].
      n_sigma: 3.0
      # ... and by this share of the odometry distance travelled since that keyframe (odometry
      # drift). Range [0, 10].
      drift_per_m: 0.05
      # The radius never exceeds this (also used when the covariance is unusable). Range [0, 1e+06].
      max_radius_m: 10.0
      # Older keyframes heading more than this away from today's look elsewhere and are not
      # proposed. Range [0, 180].
      max_yaw_deg: 30.0
      # Before the tie-in, a verified loop to an older keyframe places today's odometry in the older
      # map as a hypothesis: for this many keyframes the older keyframes near that prediction are
      # proposed too, so the second loop the backend needs to tie the session in is looked for where
      # it must be (graph.hold_keyframes: how long the backend holds the first); 0 = off. Range [0,
      # 100000].
      hypothesis_keyframes: 20
    reembed:
      # Re-embed stored keyframes when the model advances: the query model moves to the newer
      # snapshot and the stored descriptors follow, a slice at a time, the stalest first (candidates
      # give both versions: model_version, match_model_version).
      enabled: true
      # Move the query model to a newer snapshot (and start re-embedding towards it) once that is
      # this many steps ahead of the query model. Range [1, 100000000].
      min_version_delta: 50
      # JPEG quality of the stored keyframe thumbnails. Range [1, 100].
      thumbnail_quality: 90
      # With model.freeze_stages > 0: RAM kept for the frozen trunk's output of stored keyframes, so
      # re-embedding runs only the trained stages (past it, keyframes are re-embedded from their
      # thumbnails; counted as trunk_cache_full); 0 = no cache. Range [0, 1000000].
      trunk_cache_mb: 256
      # Keyframes per re-embedding slice (one forward pass; the most one slice touches, whatever the
      # database's size). Range [1, 4096].
      batch_size: 16
    environment:
      # Name of the first environment.
      initial: "default"
      # std_msgs/String topic switching environments (as written into bags), subscribed transient-
      # local (latched: the last name published before the node started arrives too; publishers must
      # be transient-local); empty disables it.
      topic: "airloop/environment"
      # Start a new environment every N keyframes (0 off). Range [0, 100000000].
      auto_every_keyframes: 0
    output:
      lio_sam:
        # Also publish std_msgs/Float64MultiArray [t_query, t_match].
        enabled: false
        # LIO-SAM external loop topic.
        topic: "lio_loop/loop_closure_detection"
      markers:
        # Also publish visualization_msgs/MarkerArray loop edges.
        enabled: false
        # Marker topic.
        topic: "~/loop_markers"
        # Frame of the markers; empty = the odometry header frame.
        frame_id: ""
    fleet:
      # Share this robot's keyframes on fleet.topic, keep the other robots' (bounded, per robot),
      # query each new keyframe against them too and publish verified inter-robot candidates on
      # ~/loop_candidates (match_robot set).
      enabled: false
      # This robot's id in the fleet (at most 64 bytes UTF-8); empty: the node's namespace without
      # its leading slash (/robot1 -> robot1; the root namespace has none: set it).
      robot_id: ""
      # airloop_msgs/SharedKeyframe topic shared by all robots (absolute; reliable, keep last 100).
      topic: "/airloop/fleet/keyframes"
      # Name of the descriptor model; keyframes of another family are refused (reason
      # fleet_model_family_mismatch). Empty: backbone, dimension, input size and a hash of the
      # initial weights (model.weights, training.seed; before any state is loaded): robots agree
      # when they start from the same weights.
      model_family: ""
      # Share the verification features (keypoints, local descriptors, depths) with each keyframe;
      # false: descriptors only (the others cannot verify against them).
      share_features: true
      # Other robots' keyframes retrieved and verified per own keyframe (best first, at least
      # retrieval.min_similarity); the verified ones are published. Range [1, 100].
      top_k: 3
      # Keyframes kept per other robot; the oldest leave first (counted: fleet_evicted). Range [1,
      # 10000000].
      max_keyframes_per_robot: 2000
      # Other robots kept; keyframes of more are refused (reason fleet_too_many_robots). Range [1,
      # 10000].
      max_robots: 16
      # File holding the fleet key (>= 16 bytes, readable by its owner only: chmod 600); every
      # shared keyframe is signed with it (HMAC-SHA256) and a received one whose signature does not
      # verify is refused (fleet_signature_invalid). Empty: unauthenticated (diagnostics WARN).
      key_file: ""
      # Comma-separated robot ids whose keyframes are accepted (reason fleet_robot_not_allowed
      # otherwise); empty: any robot (holding the key, with fleet.key_file).
      allowed_robots: ""
      # Bytes kept per other robot (MiB); the oldest keyframes leave first (fleet_evicted). Range
      # [0.01, 1e+06].
      max_mib_per_robot: 64.0
      # Bytes kept for all other robots together (MiB); the oldest keyframe of the fleet leaves
      # first. Range [0.01, 1e+06].
      max_mib: 256.0
      # A received keyframe stamped further ahead of this node's clock is refused
      # (fleet_stamp_ahead). Range [0, 1e+09].
      max_stamp_ahead_s: 60.0
    # Node state file: learner and keyframe database in one file (~/save_state, ~/load_state
    # default; loaded on start when it exists). Relative: inside state.directory.
    state_path: ""
    state:
      # Saves and loads stay inside this folder (relative service paths resolve in it; others are
      # refused). Empty: the folder of state_path, or ~/.ros/airloop without one.
      directory: ""
      # Let ~/save_state and ~/load_state use paths outside state.directory (an existing file that
      # is not an AirLoop state is still never overwritten).
      allow_any_path: false
      # Load a state whose method, memory capacity or other learner settings differ from this node's
      # parameters, taking the file's (logged, and shown in the diagnostics). Off: such a load is
      # refused, naming the keys. A model configuration that differs is always refused.
      adopt_config: false
    # Load state_path on start when the file exists.
    load_on_start: true
    lifecycle:
      # Managed (lifecycle) mode: wait for configure (loads the state) and activate (starts
      # processing); deactivate stops publishing and training, cleanup saves. False: configure and
      # activate at start.
      managed: false
    # Save to state_path this often (wall clock; 0 off). Range [0, 1e+09].
    autosave_period_s: 300.0
    # Autosaves include the replay memory.
    autosave_include_memory: false
    memory:
      # Cap on glibc malloc arenas for this process (airloop_ros/pipeline/training/allocator.py says
      # why: many arenas let RSS climb in steps over hours). 0: glibc's default. Range [0, 64].
      malloc_arenas: 2
    diagnostics:
      # Period of /diagnostics in wall-clock seconds (the stamps follow the node clock, sim time
      # with use_sim_time). Range [0.05, 3600].
      period_s: 1.0
      # The inputs status is STALE when no image or no odometry has arrived for this many wall-clock
      # seconds (since start or the last message; 0 off). Range [0, 1e+09].
      stale_after_s: 5.0
