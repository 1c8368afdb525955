# python trainers/chain.py preset=quick chain=[m4,m3,m2,m1]
defaults:
  - preset: quick
  - conv: default    # the conv stitchers' options (trainers/config/conv/default.yaml)
  - policy: default  # the policy stitchers' options (trainers/config/policy/default.yaml)
  - world_model: default  # the world_model stitcher's options (trainers/config/world_model/default.yaml)
  - runner           # root, restore, device, collector, logger (trainers/config/runner.yaml)
  - _self_

chain: [m4, m3, m2, m1]  # perception updates in turn, newest first: m2 replaced m1, m3 replaced
                     # m2, ...; the last is the frozen model whose decoder and downstream stay
stitcher: linear     # the stitcher of every link and of every direct map
ridge: 10.0          # ridge of linear / spatial_linear stitchers
seed: 0              # env seed of the native stack, and the pairs every fit samples
out_dir: ${root}/chain/${preset.name}_${stitcher}_${chain_name:${chain}}  # chain.md, results.json, logs
