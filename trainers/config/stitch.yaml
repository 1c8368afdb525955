# python trainers/stitch.py case=case1 stitcher=linear
defaults:
  - preset: quick
  - _self_

case: case1          # case1 ... case7 (the paper's Table 4): which update to repair
stitcher: linear     # direct | linear | procrustes | spatial_linear | conv
n_pairs: null        # training pairs to fit on; null: 2048 for closed forms, all for conv (the paper)
ridge: 0.0           # ridge term of linear / spatial_linear (needed when pairs < latent size + 1)
conv:                # the conv stitcher (paper: 1x1 conv + BN, 1 epoch, batch 16, lr 1e-3)
  depth: 1           # 1: conv + BN; 2: conv + BN + ReLU + conv + BN
  epochs: 1
  batch_size: 16
  lr: 1.0e-3
  align_weight: 1.0  # lambda: weight of the feature-alignment MSE to the target latent
  init: closed_form  # closed_form (start from the spatial-linear solution) | identity
seed: 0              # pair sampling and conv training
data_root: runs/data # paired datasets (collected when missing)
perception_root: runs/perception  # perception checkpoints (trained when missing)
run_dir: ${stitch_dir:runs/stitch,${case},${stitcher},${preset.name}}  # stitcher checkpoint and metrics.json
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
