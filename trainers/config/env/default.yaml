# The driving world, shared by every trainer (select by name: env.scenario=highway ...).
scenario: merge      # merge (headline: ~300 m route, merge into dense traffic) | highway
suite: suite1        # sensor suite: suite1 (4 cameras + LiDAR) | suite2 (6 cameras + LiDAR)
modality: fused      # what the suite emits: fused | camera | lidar
domain: sim          # sim | real (a second domain standing for nuScenes)
action: discrete     # discrete (meta-actions, 1 Hz) | continuous (acceleration, steering, 5 Hz)
seed: 0              # seeds route draws and the order of evaluation routes
device: cpu          # where the env's output tensors live
transform: native    # sac.py: native | direct | stitched | blind (what perceives for the downstream)
