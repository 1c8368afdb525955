# Every setting of a preset, at the recipe's values (the full preset's): the other presets state
# only what differs (Hydra defaults). The code's defaults are these values (tests/test_presets.py).
name: full           # names the datasets and run folders of this preset
data:
  steps: 6000        # rows of each paired dataset
perception:
  epochs: 16         # passes over the train split
  batch_size: 64
  lr: 2.0e-3         # peak of the one-cycle learning-rate schedule
sac:                 # downstream (world model + SAC), grouped by what reads each setting
  run:               # the trainer itself (trainers/sac.py): each mode's budget, the final evaluation
    total_frames: 36000  # environment steps of the native train run (the recipe's budget: docs/recipe.md)
    retrain_frames: 36000  # environment steps of a retrain run (from scratch, updated encoder; the native budget)
    finetune_frames: 36000  # environment steps of a finetune run (from the native stack; the native budget)
    final_eval_routes: 100  # routes of the final evaluation (all eval routes)
  env:               # the training env (DrivingEnv's reward, the context step)
    collision_penalty: 5.0  # reward a collision costs in training (a route's progress is worth 10; the metrics ignore it)
    ttc_penalty: 2.0  # reward lost per second closing in on a car at time-to-collision 0, none from 2 s (0: no charge)
    clock: false     # the route's time left in every context step, a timeout terminal in the SAC targets (false: a timeout is bootstrapped through)
  train:             # the schedule (TrainSettings)
    init_random_frames: 1000
    frames_per_batch: 50
    batch_size: 128
    demo_frames: 3000  # expert demonstration steps (RLPD: a buffer of their own), before training
    demo_ratio: 0.5  # share of every batch drawn from the demonstrations
    updates_per_frame: 1.0
    n_steps: 1       # steps of reward in the SAC value targets (n-step returns; 1: one-step targets)
    wm_update_every: 1  # one world-model update every this many SAC updates
    eval_every_frames: 2000
    eval_routes: 20  # validation routes of each evaluation during training (the same ones each time)
    keep_best: false  # true: keep the curve point with the best validation DS
    ema_decay: null  # deploy a running average of the weights with this Polyak factor (null: the last weights)
    checkpoint_every_frames: 2000
    buffer_size: 100000  # replay capacity (capped at the run's budget)
  model:             # the architecture (DownstreamConfig)
    context: 4       # steps of (latent, last action) the world model attends over
    d_model: 64      # world-model width
    layers: 2
    heads: 4         # world-model attention heads per layer
    hidden: 256      # width of the SAC actor and critic MLPs and of the world-model heads
    layer_norm: true  # LayerNorm in the critic MLPs (keeps them sane off the demonstrations)
  learning:          # the losses and optimisers (Downstream)
    lr: 3.0e-4       # Adam learning rate of the SAC actor, critics and temperature
    wm_lr: 3.0e-4    # Adam learning rate of the world model
    gamma: 0.9       # discount of the SAC value targets
    target_eps: 0.995  # Polyak factor of the target critics (SoftUpdate's eps)
    alpha_init: 0.1  # initial SAC entropy temperature (tuned automatically after)
    target_entropy_weight: 0.3  # discrete SAC's target entropy, as a share of the uniform policy's
    compile: true    # torch.compile the update's losses (faster updates, ~15 s to compile: benchmarks/sac_speed.py)
experiment:          # what `python trainers/experiment.py preset=<name>` runs (full: the paper's Tables 1-3)
  cases: [case1, case2, case3, case4, case5, case6]  # driven in closed loop
  baseline_cases: [case1, case5, case6]  # driven cases also retrained / fine-tuned (the others:
                     # no action and the stitchers only, to keep the compute bounded)
  alignment_cases: [case1, case2, case3, case4, case5, case6, case7]  # Table 3's rows
  seeds: [0, 1, 2]   # env seeds: per seed every downstream run and a stitcher fitted on its pairs
  unpaired_stitchers:  # the stitchers fitted without pairs, beside the paired ones
    [moments, decoder_label, decoder_pseudo, decoder_pseudo_dense, moments_pseudo, world_model]
