# Small sizes for tests and the demo: a minute or less per stage on 2 cores.
defaults:
  - base
  - _self_

name: quick          # names the datasets and run folders of this preset
data:
  steps: 800
perception:
  epochs: 4
  batch_size: 32
sac:
  run:
    total_frames: 4000
    retrain_frames: 1000  # shorter than native here, to keep the demo to minutes
    finetune_frames: 500
    final_eval_routes: 10
  env:
    ttc_penalty: 0.0  # quick and tiny are not tuned for their short budgets: no time-to-collision
  train:             # charge, discount 0.95
    init_random_frames: 200
    batch_size: 64
    demo_frames: 1000
    eval_every_frames: 500
    eval_routes: 5
    checkpoint_every_frames: 500
  model:
    layers: 1
  learning:
    gamma: 0.95
    compile: false   # compiling (~15 s) pays off over long runs only
experiment:          # what `python trainers/experiment.py preset=quick` runs (make demo)
  cases: [case1, case5]
  baseline_cases: [case1, case5]
  alignment_cases: null
  seeds: [0]
  unpaired_stitchers: []
