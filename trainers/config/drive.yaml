# python trainers/drive.py env.scenario=merge drivers=[expert,cruise20]
defaults:
  - env: default
  - _self_

drivers: [expert, idm, cruise10, cruise15, cruise20, cruise25, idle, random, left_fast, right_fast,
          left_now, left_at_1s, left_at_2s, right_now, right_at_1s, right_at_2s]
                     # reference drivers to score (idm and the lane-change plans left_* /
                     # right_*: discrete only)
routes: eval         # eval (the fixed evaluation routes) | train
n_routes: 100        # how many routes of that list (eval has 100)
record: false        # true: write out_dir/drivers.gif, every driver on record_routes
record_routes: [1000000]  # the routes (eval route seeds) a recording drives
out_dir: runs/drive/${env.scenario}_${env.action}  # metrics.json and drivers.md go here
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${out_dir}/hydra
  output_subdir: null
