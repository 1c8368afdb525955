# python trainers/stitch.py case=case1 stitcher=linear
# python trainers/stitch.py source=m3 target=m2 stitcher=linear          # any two registry models
# python trainers/stitch.py source=path/to/my_encoder/model target=m1     # a user's checkpoint
defaults:
  - preset: quick
  - conv: default    # the conv stitcher's options (trainers/config/conv/default.yaml)
  - policy: default  # the policy stitchers' options (trainers/config/policy/default.yaml)
  - world_model: default  # the world_model stitcher's options (trainers/config/world_model/default.yaml)
  - _self_

case: case1          # case1 ... case7 (the paper's Table 4): which update to repair
source: null         # the updated encoder, a registry id (m1 ... m9) or a perception checkpoint
                     # path (null: the case's source)
target: null         # the model whose decoder and downstream stay frozen, an id or a checkpoint
                     # (null: the case's target)
stitcher: linear     # direct | linear | procrustes | spatial_linear | conv | conv_ls | conv_long | policy |
                     # policy_conv | moments | decoder_label | decoder_pseudo | decoder_pseudo_dense |
                     # moments_pseudo | world_model (policy* and world_model: fitted through the
                     # frozen downstream; the last six without pairs: docs/beyond_the_paper.md)
downstream: null     # the native stack a policy or world_model stitcher is fitted through
                     # (null: the target's native run at this preset and seed, trained when
                     # missing)
pairs_steps: null    # rows of the paired dataset of the downstream's world the stitcher fits on
                     # (null: the preset's, preset.data.steps; N: a dataset of N rows of its
                     # own, collected into data_root/sim_<preset>_<N>steps)
new_data: null       # a dataset of the new sensors only (trainers/collect.py env.suite=<the new
                     # model's suite>): a stitcher that reads no old latent (decoder_label,
                     # decoder_pseudo, decoder_pseudo_dense) fits on its train split and is scored
                     # on its test split; null: the update's paired dataset
n_pairs: null        # training pairs to fit on; null: 2048 for closed forms, all for conv (the paper)
ridge: 0.0           # ridge term of linear / spatial_linear (needed when pairs < latent size + 1)
seed: 0              # pair sampling and conv training
device: cpu          # where the encoders run and conv trains: cpu | cuda | cuda:N
data_root: runs/data # paired datasets (collected when missing)
perception_root: runs/perception  # perception checkpoints (trained when missing)
stitch_root: runs/stitch  # stitchers: <case or source_to_target>_<stitcher>_<preset>_s<seed>
sac_root: runs/sac   # downstream runs (a policy or world_model stitcher's native stack)
figures: true        # also write comparison.png (decoded BEV / detections; cka.png and tsne.png:
                     # the update's encode stage)
build_logs: ${data_root}/../logs  # logs of the prerequisites this run builds (one per stage)
run_dir: ${stitch_dir:${stitch_root},${update_name:${case},${source},${target}},${stitcher},${preset.name},${seed}}  # stitcher checkpoint and metrics.json
logger:
  backend: csv       # csv | wandb (offline unless you are logged in) | none
  project: torchrl-stitch  # wandb project / csv experiment group

hydra:
  run:
    dir: ${run_dir}/hydra
  output_subdir: null
