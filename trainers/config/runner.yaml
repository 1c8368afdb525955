# The fields every stage runner shares (experiment, pairs, chain, ladder: each names it in its
# defaults and sets its own out_dir).
root: runs           # stages write <root>/{data,perception,stitch,sac}, shared with the trainers
restore: true        # restore a stage whose key the shipped weights (pretrained/<preset>/) or
                     # the results ledger (docs/results/<preset>/) hold instead of running it
                     # (false: run every stage here)
stop_by: null        # a duration from the start (2h30m, 45m) or a time (ISO 8601, YYYY-MM-DDTHH:MM,
                     # UTC unless it names a zone): no stage starts that would end after it,
                     # by its estimated time (plan's: its record, else its kind's median); what
                     # is left is named, no report is written, and a later run continues it
                     # (null: no limit)
device: cpu          # where every stage's networks run: cpu | cuda | cuda:N (not hashed)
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
