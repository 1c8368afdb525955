# python trainers/sac.py env.transform=stitched mode=eval updated=m6 stitcher=linear
defaults:
  - env: default
  - preset: quick
  - conv: default    # the conv stitcher's options, for env.transform=stitched stitcher=conv
  - _self_

mode: train          # train (native, from scratch) | retrain (updated, from scratch) |
                     # finetune (updated, from the downstream checkpoint) | eval (frozen)
native: m1           # the perception model the downstream is trained with (registry id)
updated: null        # the updated perception model (direct / stitched / retrain / finetune)
stitcher: linear     # stitcher kind for env.transform=stitched (fitted when missing)
ridge: 0.0           # ridge of a linear / spatial_linear stitcher fitted here
downstream: null     # checkpoint to fine-tune / evaluate (null: this preset's native train run)
collector:
  backend: process   # direct (one process) | process (worker processes) | ray (needs [ray])
  workers: 1         # worker processes for process / ray
  sync: false        # false: the worker collects while the trainer updates (two cores busy)
threads: 1           # torch threads of the trainer and of each collector worker (these small
                     # networks run fastest on one thread; the other core collects)
data_root: runs/data
perception_root: runs/perception
stitch_root: runs/stitch
sac_root: runs/sac   # downstream runs: <native>_<preset>_<mode>_<native|direct_m6|stitched_m6_conv|blind>_s<seed>
run_dir: ${sac_dir:${sac_root},${native},${preset.name},${mode},${env.transform},${updated},${stitcher},${env.action},${env.seed}}
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
