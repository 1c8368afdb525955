# python trainers/chain.py preset=quick chain=[m4,m3,m2,m1]
defaults:
  - preset: quick
  - conv: default    # the conv stitchers' options (trainers/config/conv/default.yaml)
  - policy: default  # the policy stitchers' options (trainers/config/policy/default.yaml)
  - _self_

chain: [m4, m3, m2, m1]  # perception updates in turn, newest first: m2 replaced m1, m3 replaced
                     # m2, ...; the last is the frozen model whose decoder and downstream stay
stitcher: linear     # the stitcher of every link and of every direct map
ridge: 10.0          # ridge of linear / spatial_linear stitchers
seed: 0              # env seed of the native stack, and the pairs every fit samples
root: runs           # stages write <root>/{data,perception,stitch,sac}, shared with the trainers
out_dir: ${root}/chain/${preset.name}_${stitcher}_${chain_name:${chain}}  # chain.md, results.json, logs
restore: true        # restore a stage whose key the shipped weights (pretrained/<preset>/) or
                     # the results ledger (docs/results/<preset>/) hold instead of running it
                     # (false: run every stage here)
device: cpu          # where every stage's networks run (not hashed)
collector:
  backend: process   # the collector of the native stack's training run, if it is built here
  workers: 1
  sync: false
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch

hydra:
  run:
    dir: ${out_dir}/hydra
  output_subdir: null
