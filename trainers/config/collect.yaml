# python trainers/collect.py env.suite=suite1 pair.suite=suite2 steps=2000
defaults:
  - env: default
  - _self_

dataset: null        # a registry dataset (sim | real): sets the world and both sides
pair:
  suite: suite2      # side b's suite (null: the env's suite)
  domain: null       # side b's rendering domain (null: the env's domain)
  modality: null     # side b's modality (null: the env's modality)
steps: 2000          # rows to write (one row per env step)
behaviour: expert    # behaviour policy, a reference driver: expert | random | idle | cruise15 | ...
expert_noise: 0.5    # in [0, 1]: per-route perturbation of the expert's IDM/MOBIL parameters
test_fraction: 0.2   # share of routes (by a hash of the route seed) in the test split
out_dir: runs/data/${env.scenario}_${env.suite}-${pair.suite}_${env.domain}  # dataset folder
overwrite: false     # replace a different dataset already in out_dir
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${out_dir}/hydra
  output_subdir: null
