import os

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("WANDB_MODE", "offline")
# two cores shared by test workers, envs and torch: spinning OpenMP threads starve each other
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
