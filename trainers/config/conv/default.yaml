# The conv stitchers (paper: 1x1 conv + BN, 1 epoch, batch 16, lr 1e-3; conv starts plain,
# conv_ls from least squares, conv_long is conv trained to convergence), shared by stitch.py, sac.py and experiment.py: override as
# conv.lr=... on any of them.
depth: 1           # 1: conv + BN; 2: conv + BN + ReLU + conv + BN
epochs: 1          # passes over the training pairs
steps: null        # optimiser steps instead of epochs (null: the kind's own; conv_long 1024)
batch_size: 16     # pairs per optimiser step
lr: 1.0e-3         # Adam learning rate
align_weight: 1.0  # lambda: weight of the feature-alignment MSE to the target latent
