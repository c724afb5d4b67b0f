# The adverse benchmark (adverse.yaml) with environments three times as long (issue 11;
# docs/results/adverse_long/README.md).
#   python -m airloop_bench run --preset adverse_long --out DIR [--evaluate val]
#       [--config docs/results/adverse_tuning/table1.yaml: each method's schedule from the adverse search]
# Each route is driven at a third of the speed: 600 frames per environment instead of 200, the
# same places, three times the training steps (300 frames to train on, 150 to validate, 150 to test).
# At 200 frames Finetune's tuned schedule does not forget (validation BWT +0.023); at 600 the same
# schedule's validation BWT is -0.012 on both tuning seeds. The rest is adverse.yaml's:
# night and dense fog alternate while the place changes, so the invariance one condition teaches
# (dark, headlamp-lit near field) meets the opposite one next (washed-out, low contrast), and every
# place comes back under the other condition. The ImageNet trunk handles neither well, so training
# has something to teach (the first preset's daylight conditions left it little).
synth: 0
synth_args:
  frames_per_env: 600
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
# The three methods issue 11's targets compare, so a full run stays within the hour (its time is in
# docs/results/adverse_long/README.md); all eight are 40 cells instead of 15. --methods adds the others.
methods: [finetune, airloop, joint]
seeds: [0, 1, 2, 3, 4]
jobs: 2
