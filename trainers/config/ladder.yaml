# python trainers/ladder.py preset=full seeds=[0,1,2]
defaults:
  - preset: quick
  - _self_

rungs: [privileged, bev_label, native]  # inputs in place of the learned latent, truest first:
                     # privileged (true kinematics), bev_label (true BEV label, 5x8x8), native (m1)
native: m1           # the perception model of the native rung
seeds: [0, 1, 2]     # env.seed of every run (one downstream per rung and seed)
blind: true          # also drive each native stack on a constant latent (the perception control)
action: discrete     # discrete (meta-actions: DiscreteSACLoss) | continuous (SACLoss)
root: runs           # stages write <root>/{data,perception,sac}, shared with the trainers
out_dir: ${root}/ladder/${preset.name}_${action}  # ladder.md, results.json and stage logs
restore: true        # restore a stage whose key the shipped weights (pretrained/<preset>/) or
                     # the results ledger (docs/results/<preset>/) hold instead of running it
                     # (false: run every stage here)
device: cpu          # where every stage's networks train: cpu | cuda | cuda:N (not hashed)
collector:
  backend: process   # direct | process | ray: the collector of every downstream training run
  workers: 1         # worker processes for process / ray
  sync: false        # false: the worker collects while the trainer updates
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none: every stage's logger
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${out_dir}/hydra
  output_subdir: null
