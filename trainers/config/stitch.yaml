# python trainers/stitch.py case=case1 stitcher=linear
defaults:
  - preset: quick
  - conv: default    # the conv stitcher's options (trainers/config/conv/default.yaml)
  - _self_

case: case1          # case1 ... case7 (the paper's Table 4): which update to repair
stitcher: linear     # direct | linear | procrustes | spatial_linear | conv
n_pairs: null        # training pairs to fit on; null: 2048 for closed forms, all for conv (the paper)
ridge: 0.0           # ridge term of linear / spatial_linear (needed when pairs < latent size + 1)
seed: 0              # pair sampling and conv training
device: cpu          # where the encoders run and conv trains: cpu | cuda | cuda:N
data_root: runs/data # paired datasets (collected when missing)
perception_root: runs/perception  # perception checkpoints (trained when missing)
build_logs: ${data_root}/../logs  # logs of the prerequisites this run builds (one per stage)
run_dir: ${stitch_dir:runs/stitch,${case},${stitcher},${preset.name},${seed}}  # stitcher checkpoint and metrics.json
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
