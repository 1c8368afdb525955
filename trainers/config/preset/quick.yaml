# Small sizes for tests and the demo: a minute or less per stage on 2 cores.
name: quick          # names the datasets and run folders of this preset
data:
  steps: 800         # rows of each paired dataset
perception:
  epochs: 4          # passes over the train split
  batch_size: 32
  lr: 2.0e-3         # peak of the one-cycle learning-rate schedule
