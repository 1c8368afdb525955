# make demo: python trainers/experiment.py --config-name demo
# The paper's effect in minutes: cases 1 and 5 from the shipped full-preset models (pretrained/full:
# the perception models and the native stack restore, nothing is trained), each case's stitchers fitted
# on a small paired dataset of their own, every pipeline driven on the full preset's 100 eval routes.
defaults:
  - experiment
  - override preset: full
  - _self_

cases: [case1, case5]
baseline_cases: [case1, case5]
alignment_cases: null
seeds: [0]
stitchers: [linear, conv]
extra_stitchers: []
unpaired_stitchers: []
baselines: [retrain, finetune]
baselines_from: ledger  # a full-preset training each: read from the results ledger, never run here
pairs_steps: 1000    # the stitchers' paired dataset: 1,000 rows (the full preset's: 6,000)
record_routes: []    # no videos
collector:
  backend: direct    # nothing here collects; named so that no run depends on machine load
out_dir: ${root}/experiment/demo
fallback:            # no shipped model matches (a changed recipe): the quick preset, trained here
  [preset=quick, pairs_steps=null, "out_dir=${root}/experiment/demo_quick"]
allow_mixed: true    # the shipped stages were made at the commit their manifest names (REPORT.md lists it)
