# Preset: a ground robot indoors (corridors, offices), walking pace, 15-30 Hz camera, wheel or
# visual-inertial odometry.   airloop_node --ros-args --params-file airloop_ros/config/indoor_robot.yaml
# Only what differs from the defaults (airloop.yaml lists every parameter).
/**:
  ros__parameters:
    model:
      freeze_stages: 5            # train the last four backbone stages + head on the cached trunk output
    training:
      mode: "process"             # steps that heavy keep up beside the node in a process of their own
                                  # (the synthetic preset's training, measured: docs/results/training_rate)
      store: "features"
    keyframes:                    # rooms are small and turns sharp: denser keyframes
      min_distance_m: 0.3
      min_rotation_deg: 10.0
    labels:                       # the same place indoors is within about a metre
      pos_dist_m: 1.0
      neg_dist_m: 3.0
    retrieval:
      exclude_recent_s: 30.0      # at walking pace the last 30 s still look alike
      exclude_recent_keyframes: 20
