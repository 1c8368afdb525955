# python trainers/diagnose.py source=m6 target=m1     (or calibrate=true)
defaults:
  - preset: quick
  - _self_

case: case5          # the update diagnosed when source / target are not given
source: null         # the updated encoder: a registry id or a perception checkpoint (null: the case's)
target: null         # the frozen model whose decoder and native stack stay (null: the case's)
ridge: 10.0          # ridge of the linear stitcher the signals are measured on
n_pairs: 2048        # pairs it is fitted on (fewer when the dataset has fewer)
seed: 0              # the native stack's env seed, and the pairs sampled
calibrate: false     # true: recompute the calibration from every driven stitched row under root
calibration: docs/results/diagnose/calibration.json  # what predicts DS kept (read, or written)
root: runs           # where the trainers wrote (the rows calibrate reads, the models diagnose uses)
out_dir: ${root}/diagnose/${preset.name}  # the linear stitcher diagnose fits, and its signals
device: cpu
collector:
  backend: process   # the collector of the native stack's training run, if it is built here
  workers: 1
  sync: false
logger:
  backend: csv
  project: torchrl-stitch

hydra:
  run:
    dir: ${out_dir}/hydra
  output_subdir: null
