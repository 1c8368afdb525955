# python trainers/pairs.py preset=quick
defaults:
  - preset: quick
  - conv: default    # the conv stitchers' options (trainers/config/conv/default.yaml)
  - policy: default  # the policy stitchers' options (trainers/config/policy/default.yaml)
  - world_model: default  # the world_model stitcher's options (trainers/config/world_model/default.yaml)
  - runner           # root, restore, device, collector, logger (trainers/config/runner.yaml)
  - _self_

cases: [case1, case5]  # the updates swept (each driven in closed loop at every point)
stitchers: [linear, conv_ls]  # the stitchers fitted at every pair count
pairs: [16, 32, 64, 128, 256, null]  # training pairs m of each fit (null: every pair)
align_weights: [0.0, 1.0, 10.0]  # lambda of the conv stitcher (plain start) on every pair;
                     # 0: the decoder's task loss alone, which needs the new sensor's labels only
ridge: 10.0          # ridge of linear / spatial_linear at every m (m = 64 < 513 unknowns needs it)
seed: 0              # env seed of the native stack, and the pairs every fit samples
drive: true          # drive every point in closed loop (DS, d_A); false: the decoder's mIoU only
out_dir: ${root}/pairs/${preset.name}  # pairs.md, pairs.png, results.json, points and logs
