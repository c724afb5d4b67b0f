# Preset: the procedural world of `airloop-bags synth` (what `make demo` replays).
#   airloop_node --ros-args --params-file airloop_ros/config/synthetic.yaml
# Only what differs from the defaults (airloop.yaml lists every parameter).
/**:
  ros__parameters:
    use_sim_time: true            # the bag is replayed with /clock
    model:
      freeze_stages: 5            # train the last four backbone stages + head: across the conditions of one
                                  # site that is what learns the change (docs/results/sessions_tuning)
    training:
      mode: "process"             # steps that heavy keep up at 10 Hz in a learner process of their own: on a
                                  # busy machine the node's thread did fewer of the owed steps in every run,
                                  # on an idle one both did all; a learner's crash stays out of the node
                                  # (docs/results/training_rate)
      store: "features"           # cache the frozen trunk's output (needs freeze_stages > 0)
      negative_pool: 8            # train on the hardest of 8 drawn negatives: half the uniform ones teach
                                  # nothing (docs/results/sessions_mining)
      min_frames: 24
      snapshot_every_steps: 5
    reembed:
      min_version_delta: 20
    keyframes:                    # no keyframe while standing still (the default's 5 s timer)
      max_interval_s: 0.0
    labels:
      neg_dist_m: 8.0             # a negative is clearly elsewhere in this world
    retrieval:                    # a lap of the world is short: exclude less than the default
      older_session_top_k: 6
      exclude_recent_s: 10.0
      within_environment: true    # the demo's worlds (meadow, city) are different places, scored apart;
                                  # bench/bench_multisession.py turns it off for the sessions of one meadow
