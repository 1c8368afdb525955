# The policy stitchers (beyond the paper): the map fitted through the frozen downstream on the
# policy's objective (torchrl_stitch.stitching.PolicyStitcher), shared by stitch.py, sac.py and
# experiment.py: override as policy.lr=... on any of them.
epochs: null         # passes over the training pairs (recorded sequences: whole episodes);
                     # null: the kind's own (policy 8, policy_conv 4)
batch_size: 32       # recorded steps (each with its context) per optimiser step
lr: null             # Adam learning rate from the closed-form start; null: the kind's own
                     # (policy 1e-5 for its dense 262k weights, policy_conv 1e-4)
summary_weight: 1.0  # weight of the world-model summary's MSE beside the action KL
latent_weight: 0.0   # weight of the latent MSE to the target latent (0: the policy's terms only)
ridge: 10.0          # ridge of the least-squares start (quick case5: test KL 0.02 at 10 against 0.82 at 0)
