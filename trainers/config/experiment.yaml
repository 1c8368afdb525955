# python trainers/experiment.py preset=quick   (make demo; preset=full: the paper's Tables 1-3)
defaults:
  - preset: quick
  - conv: default    # the conv stitcher's options (trainers/config/conv/default.yaml)
  - policy: default  # the policy stitchers' options (trainers/config/policy/default.yaml)
  - world_model: default  # the world_model stitcher's options (trainers/config/world_model/default.yaml)
  - executor: serial # serial | ray: how the stages run (trainers/config/executor/)
  - runner           # root, restore, device, collector, logger (trainers/config/runner.yaml)
  - _self_

cases: ${preset.experiment.cases}  # the perception updates driven in closed loop
                     # (case1 ... case6; the preset's experiment.cases by default)
baseline_cases: ${preset.experiment.baseline_cases}  # driven cases that are also retrained
                     # and fine-tuned (null: every driven case; []: none)
alignment_cases: ${preset.experiment.alignment_cases}  # cases whose alignment row (Table 3)
                     # is measured, driven or not (null: the driven cases; e.g.
                     # [case1,case2,case3,case4,case5,case6,case7])
stitchers: [linear, conv]  # the paper's stitchers: fitted, aligned and driven for every case
                     # (n/a where one does not apply: linear on case7's detection maps)
extra_stitchers: [conv_ls, conv_long, spatial_linear, procrustes, policy, policy_conv]
                     # beyond the paper, measured the same way (conv_ls: conv warm-started by
                     # least squares; conv_long: conv trained to convergence, 1024 steps;
                     # procrustes: a scaled rotation; policy*: fitted through the frozen
                     # downstream)
unpaired_stitchers: ${preset.experiment.unpaired_stitchers}  # beyond the paper, fitted with
                     # no pairs (new sensors' data only; old latents of other routes for moments*
                     # and world_model's start; world_model reads the native stack)
pairs_steps: null    # rows of the paired dataset of the downstream's world that the stitchers
                     # fit on, the frozen evaluations measure d_A on and the blind control
                     # averages (null: the preset's, preset.data.steps; N: a dataset of N rows
                     # of its own, collected into data_root/sim_<preset>_<N>steps)
baselines: [retrain, finetune]  # downstream adaptations compared against (Table 1 and 2)
baselines_from: run  # run: the baselines' stages run here (or restore where held); ledger:
                     # they never run here: each row is read where the results ledger or
                     # this root holds its stage, and left out (named) where neither does
action: discrete     # discrete (meta-actions: DiscreteSACLoss) | continuous (SACLoss)
blind: true          # drive each native stack blind (a constant latent): the perception control
ridge: 0.0           # ridge term of linear / spatial_linear stitchers
record_routes: [1000000]  # eval routes each case's native / no action / stitched pipelines
                     # drive again on video (figures/<case>_drive.gif; []: no videos)
seeds: ${preset.experiment.seeds}  # env seeds: per seed a native stack, its stitchers (pairs
                     # sampled by the seed), every driven pipeline and baseline; tables pool them
baseline_seeds: null # the seeds whose retrain / finetune run (null: every seed; e.g. [0]: one
                     # seed's baselines, every other row on all seeds); a baseline's row pools
                     # its own seeds and is paired to no shift on them
fallback: null       # overrides to run with instead when a perception model or a native stack would
                     # be trained here, not restored or found cached (the demo: the quick preset);
                     # null: train them as configured
plan: false          # true: list every stage and what a run would do with it (cached, resume,
                     # stale, new), then stop without running any
workers: null        # with plan=true: also the critical path and the makespan on this many
                     # CPUs (or a list, e.g. [1,2,8,32]; a training holds two), from the
                     # stages' recorded times
restore_only: false  # true: copy every stage the shipped weights and the ledger hold into root,
                     # run none, then stop (a long run's root on a new machine, before its
                     # pinned checkout continues it)
only: null           # stage-name patterns (e.g. [native/*,retrain/*]): run only the stages they
                     # match and the stages those need, then stop without a report (null: all)
rerun: null          # stage-name patterns (e.g. [eval/case1/*]): run the matching stages here
                     # whatever holds their key (what they need restored or cached as usual),
                     # compare each one's metrics.json with its entry in the stores, write
                     # reproduced.md and stop: does this commit give the ledger's figures
                     # (null: none)
allow_mixed: false   # true: report stages that ran at different commits of the code together
                     # (REPORT.md lists them); false: refuse, naming the commits
out_dir: ${root}/experiment/${preset.name}_${action}  # results.json, REPORT.md, figures/ and stage logs
