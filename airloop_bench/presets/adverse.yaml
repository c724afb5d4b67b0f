# The lifelong benchmark under adverse conditions, at the node's input size (issue 11;
# docs/results/adverse/README.md).
#   python -m airloop_bench run --preset adverse --out DIR [--evaluate val]
# Night and dense fog alternate while the place changes, so the invariance one condition teaches
# (dark, headlamp-lit near field) meets the opposite one next (washed-out, low contrast), and every
# place comes back under the other condition. The ImageNet trunk handles neither well, so training
# has something to teach (the first preset's daylight conditions left it little).
synth: 0
synth_args:
  frames_per_env: 200
  environments: [meadow_night, city_fog, forest_night, meadow_dense_fog, city_night, forest_fog]
# Labels at the world's scale, as the forgetting preset (the node's synthetic preset).
train_pos_dist: 2.0
train_pos_yaw: 30.0
train_neg_dist: 8.0
train_neg_yaw: 60.0
test_pos_dist: 3.0
test_pos_yaw: 30.0
# The node's model.input_height / input_width: what is measured is what the node runs.
input_size: [120, 160]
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
