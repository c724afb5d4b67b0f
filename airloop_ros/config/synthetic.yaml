# Preset: the procedural world of `airloop-bags synth` (what `make demo` replays).
#   airloop_node --ros-args --params-file airloop_ros/config/synthetic.yaml
# Only what differs from the defaults (airloop.yaml lists every parameter).
/**:
  ros__parameters:
    use_sim_time: true            # the bag is replayed with /clock
    model:
      freeze_stages: 5            # train the head only: CPU steps fast enough for a replay
    training:
      store: "features"           # cache the frozen trunk's output (needs freeze_stages > 0)
      min_frames: 24
      snapshot_every_steps: 5
    reembed:
      min_version_delta: 20
    odom:
      wait_s: 1.0
    keyframes:                    # the world's 1 m route steps: a keyframe per place, not per frame
      min_distance_m: 1.0
      min_rotation_deg: 20.0
      max_interval_s: 0.0
    labels:
      neg_dist_m: 8.0             # a negative is clearly elsewhere in this world
    retrieval:                    # a lap of the world is short: exclude less than the default
      exclude_recent_s: 10.0
