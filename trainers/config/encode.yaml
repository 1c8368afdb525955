# python trainers/encode.py case=case5 preset=full
# python trainers/encode.py source=m3 target=m2          # any two registry models (or checkpoints)
defaults:
  - preset: quick
  - _self_

case: case1          # case1 ... case7: the update whose pairs are encoded
source: null         # the updated encoder, a registry id or a perception checkpoint (null: the case's)
target: null         # the frozen model, an id or a checkpoint (null: the case's target)
pairs_steps: null    # rows of the paired dataset of the downstream's world to encode (null: the
                     # preset's, preset.data.steps; N: a dataset of N rows of its own,
                     # collected into data_root/sim_<preset>_<N>steps)
seed: 0              # the t-SNE's seed
device: cpu          # where the encoders run: cpu | cuda | cuda:N
figures: true        # also write cka.png and tsne.png (layer-wise CKA, t-SNE of both latents)
data_root: runs/data # paired datasets (collected when missing)
perception_root: runs/perception  # perception checkpoints (trained when missing)
stitch_root: runs/stitch  # the pairs go to <update>_<preset>_encoded
build_logs: ${data_root}/../logs  # logs of the prerequisites this run builds (one per stage)
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group
run_dir: ${encoded_dir:${stitch_root},${update_name:${case},${source},${target}},${preset.name}}

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
