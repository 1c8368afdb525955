# The real run: at most ~10 minutes per perception model on 2 cores.
name: full           # names the datasets and run folders of this preset
data:
  steps: 6000        # rows of each paired dataset
perception:
  epochs: 16         # passes over the train split
  batch_size: 64
  lr: 2.0e-3         # peak of the one-cycle learning-rate schedule
