# python trainers/perception.py model=m1 preset=full
defaults:
  - preset: quick
  - _self_

model: m1            # a registry model: m1 ... m9 (the paper's Table 3)
data_root: runs/data # where the paired datasets live (collected here when missing)
build_logs: ${data_root}/../logs  # logs of the prerequisites this run builds (one per stage)
run_dir: ${perception_dir:runs/perception,${model},${preset.name}}  # checkpoint, metrics.json, samples.png
device: cpu          # training device: cpu | cuda | cuda:N
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
