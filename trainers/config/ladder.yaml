# python trainers/ladder.py preset=full seeds=[0,1,2]
defaults:
  - preset: quick
  - runner           # root, restore, device, collector, logger (trainers/config/runner.yaml)
  - _self_

rungs: [privileged, bev_label, native]  # inputs in place of the learned latent, truest first:
                     # privileged (true kinematics), bev_label (true BEV label, 5x8x8), native (m1)
native: m1           # the perception model of the native rung
seeds: [0, 1, 2]     # env.seed of every run (one downstream per rung and seed)
blind: true          # also drive each native stack on a constant latent (the perception control)
action: discrete     # discrete (meta-actions: DiscreteSACLoss) | continuous (SACLoss)
out_dir: ${root}/ladder/${preset.name}_${action}  # ladder.md, results.json and stage logs
