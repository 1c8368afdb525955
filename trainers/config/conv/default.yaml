# The conv stitcher (paper: 1x1 conv + BN, 1 epoch, batch 16, lr 1e-3), shared by stitch.py and
# experiment.py: override as conv.lr=... on either.
depth: 1           # 1: conv + BN; 2: conv + BN + ReLU + conv + BN
epochs: 1          # passes over the training pairs
batch_size: 16     # pairs per optimiser step
lr: 1.0e-3         # Adam learning rate
align_weight: 1.0  # lambda: weight of the feature-alignment MSE to the target latent
init: closed_form  # closed_form (start from the spatial-linear solution) | identity
