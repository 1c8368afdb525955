# python trainers/sac.py env.transform=stitched mode=eval updated=m6 stitcher=linear
defaults:
  - env: default
  - preset: quick
  - conv: default    # the conv stitcher's options, for env.transform=stitched stitcher=conv
  - policy: default  # the policy stitchers' options (trainers/config/policy/default.yaml)
  - world_model: default  # the world_model stitcher's options (trainers/config/world_model/default.yaml)
  - _self_

mode: null           # null: env.transform's own (native, privileged, bev_label: train; direct,
                     # stitched, blind: eval); env.transform=native also takes eval (the saved
                     # native stack), env.transform=direct retrain (from scratch on the updated
                     # encoder) or finetune (from the native stack)
native: m1           # the perception model the downstream is trained with (registry id)
updated: m6          # the updated perception model of direct / stitched: a registry id (default:
                     # case 5) or a perception checkpoint path
stitcher: linear     # stitcher kind for env.transform=stitched (fitted when missing)
stitcher_checkpoint: null  # a fitted stitcher to use instead (trainers/stitch.py's
                     # <run_dir>/stitcher), or a list of them applied in order (a chain); its
                     # run folder ends in _file_<hash of the paths>, not in the stitcher kind
ridge: 0.0           # ridge of a linear / spatial_linear stitcher fitted here
pairs_steps: null    # rows of the paired dataset of the downstream's world a frozen evaluation
                     # reads (d_A's states, the blind control's mean latent; null: the
                     # preset's, preset.data.steps; N: a dataset of N rows of its own,
                     # collected into data_root/sim_<preset>_<N>steps; a training: the preset's)
downstream: null     # checkpoint to fine-tune / evaluate (null: this preset's native train run)
collector:
  backend: process   # direct (one process) | process (worker processes) | ray (needs [ray])
  workers: 1         # worker processes for process / ray
  sync: false        # false: the worker collects while the trainer updates (two cores busy)
record: false        # true: drive record_routes again and write run_dir/drive.gif (top view)
record_routes: [1000000, 1000001]  # the routes (eval route seeds) a recording drives
device: cpu          # the networks, losses and replay buffers: cpu | cuda | cuda:N (the envs
                     # and their tensors stay on the CPU, env.device)
threads: 1           # torch threads of the trainer and of each collector worker (these small
                     # networks run fastest on one thread; the other core collects)
data_root: runs/data
perception_root: runs/perception
stitch_root: runs/stitch
sac_root: runs/sac   # downstream runs: <native>_<preset>_<mode>_<native|direct_m6|stitched_m6_conv|blind>_s<seed>[_continuous][_highway]
build_logs: ${sac_root}/../logs  # logs of the prerequisites this run builds (one per stage)
run_dir: ${sac_dir:${sac_root},${native},${preset.name},${sac_mode:${mode},${env.transform}},${env.transform},${perception_label:${updated}},${stitcher_label:${stitcher},${stitcher_checkpoint}},${env.action},${env.seed},${env.scenario}}
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
