# The real run: at most ~10 minutes per perception model on 2 cores.
name: full           # names the datasets and run folders of this preset
data:
  steps: 6000        # rows of each paired dataset
perception:
  epochs: 16         # passes over the train split
  batch_size: 64
  lr: 2.0e-3         # peak of the one-cycle learning-rate schedule
sac:                 # downstream (world model + SAC)
  total_frames: 12000  # environment steps of the native train run
  retrain_frames: 12000  # environment steps of a retrain run (from scratch, updated encoder)
  finetune_frames: 6000  # environment steps of a finetune run (from the native stack)
  init_random_frames: 1000
  frames_per_batch: 50
  batch_size: 128
  updates_per_frame: 1.0
  eval_every_frames: 2000
  eval_routes: 10    # routes of each evaluation during training
  final_eval_routes: 25  # routes of the final evaluation (all eval routes)
  checkpoint_every_frames: 2000
  context: 4         # steps of (latent, last action) the world model attends over
  d_model: 128
  layers: 2
  lr: 3.0e-4
  alpha_init: 0.1    # initial SAC entropy temperature (1.0 let entropy swamp the progress reward)
