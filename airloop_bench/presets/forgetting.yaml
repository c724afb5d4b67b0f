# The lifelong benchmark with forgetting to prevent (issue 11; docs/results/forgetting/README.md).
#   python -m airloop_bench run --preset forgetting --out DIR [--evaluate val]
# The meadow under four conditions (one layout, so a later condition overwrites what the
# descriptor learnt of the same places), then two other places.
synth: 0
synth_args:
  frames_per_env: 200
  environments: [meadow_summer, meadow_night, meadow_fog, meadow_winter, city, forest]
# Labels at the world's scale (the node's synthetic preset and the demo's ground truth), not
# RobotCar's 20 m / 40 m: the meadow is a few tens of metres across.
train_pos_dist: 2.0
train_pos_yaw: 30.0
train_neg_dist: 8.0
train_neg_yaw: 60.0
test_pos_dist: 3.0
test_pos_yaw: 30.0
input_size: [48, 64]
split_mode: blocks
split_block: 25
test_fraction: 0.25
validation: true
evaluate: test
freeze_stages: 8
store: features
epochs: 3
steps_per_frame: 1
bn_mode: frozen
seeds: [0, 1, 2, 3, 4]
jobs: 2
