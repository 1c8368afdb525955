# Smallest sizes, for the tests: every stage runs in seconds (numbers are not meaningful).
defaults:
  - base
  - _self_

name: tiny           # names the datasets and run folders of this preset
data:
  steps: 90
perception:
  epochs: 1
  batch_size: 16
sac:
  run:
    total_frames: 60
    retrain_frames: 60
    finetune_frames: 60
    final_eval_routes: 2
  env:
    ttc_penalty: 0.0
  train:
    init_random_frames: 20
    frames_per_batch: 10
    batch_size: 16
    demo_frames: 20
    updates_per_frame: 0.5
    eval_every_frames: 30
    eval_routes: 1
    keep_best: true  # on here, so the tests drive model selection
    checkpoint_every_frames: 30
  model:
    context: 2
    d_model: 32
    layers: 1
  learning:
    gamma: 0.95
    compile: false
experiment:          # what `python trainers/experiment.py preset=tiny` runs (the tests)
  cases: [case1]
  baseline_cases: [case1]
  alignment_cases: null
  seeds: [0]
  unpaired_stitchers: []
