# The world_model stitcher (beyond the paper, no pairs): the dense map started at moments and
# trained through the frozen native stack's world model on the new sensors' recordings
# (torchrl_stitch.stitching.WorldModelStitcher), shared by stitch.py, sac.py and experiment.py:
# override as world_model.lr=... on any of them.
steps: 2000          # Adam steps
batch_size: 128      # recorded steps (each with its context and next step) per optimiser step;
                     # the decoder term reads the first half of them
lr: 1.0e-3           # Adam learning rate from the moments start
reward_weight: 10.0  # weight of the reward head's squared error beside the surprise
decoder_weight: 1.0  # weight of decoder_pseudo's term (0: the world model's terms alone)
eps: 1.0e-6          # the moments start's diagonal load (times the mean eigenvalue)
