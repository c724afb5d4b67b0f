# Preset: a car on roads (10-20 m/s, forward camera, GNSS/INS or lidar odometry).
#   airloop_node --ros-args --params-file airloop_ros/config/car.yaml
# Only what differs from the defaults (airloop.yaml lists every parameter).
/**:
  ros__parameters:
    model:
      freeze_stages: 5
    training:
      mode: "process"             # as indoor_robot.yaml: the learner beside the node, not in it
      store: "features"
    keyframes:
      min_distance_m: 2.0         # a keyframe every couple of metres at speed
      min_rotation_deg: 20.0
      max_interval_s: 0.0         # no keyframes while parked at a light
    labels:                       # road places are large: lane changes, other side of the road
      pos_dist_m: 5.0
      neg_dist_m: 20.0
    retrieval:
      exclude_recent_s: 30.0      # as LIO-SAM's loop search window
      exclude_recent_keyframes: 20
    odom:
      max_gap_s: 0.5              # at 20 m/s a 1 s gap is 20 m: do not interpolate across it
