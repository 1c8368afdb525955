"""Downstream training speed: collection frames/s (one process vs worker processes) and SAC +
world-model updates/s.

    python benchmarks/sac_speed.py --encoder runs/perception/m1_quick/model

Needs a perception checkpoint (``python trainers/perception.py model=m1``). Prints a table.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_stitch.models.downstream import DownstreamConfig
from torchrl_stitch.reporting import markdown_table
from torchrl_stitch.training.sac import Downstream, make_driving_env


def collect_rate(factory, policy, backend: str, workers: int, frames: int) -> float:
    collector = Collector(factory() if backend == "direct" else factory, policy,
                          frames_per_batch=50, total_frames=frames, backend=backend,
                          num_collectors=None if backend == "direct" else workers)
    start, seen = None, 0
    for data in collector:
        if start is None:  # the first batch pays for start-up
            start = time.perf_counter()
            continue
        seen += data.numel()
    collector.shutdown()
    return seen / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--encoder", required=True)
    parser.add_argument("--frames", type=int, default=500)
    args = parser.parse_args()
    factory = partial(make_driving_env, args.encoder, None, 4)
    env = factory()
    config = DownstreamConfig(latent_shape=tuple(env.observation_spec["z"].shape),
                              action="discrete")
    downstream = Downstream(config, env.action_spec)
    rows = [[f"collect, {b}, {w} worker(s)",
             f"{collect_rate(factory, downstream.acting_policy, b, w, args.frames):.1f} frames/s"]
            for b, w in (("direct", 1), ("process", 2))]
    data = env.rollout(200, downstream.policy(False), break_when_any_done=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=128)
    rb.extend(data)
    for _ in range(3):
        downstream.update(rb.sample())
    start = time.perf_counter()
    for _ in range(20):
        downstream.update(rb.sample())
    rows.append(["update (world model + SAC), batch 128",
                 f"{20 / (time.perf_counter() - start):.1f} updates/s"])
    print(markdown_table(["what", "speed"], rows))
    print(f"\n(torch {torch.__version__}, {torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main()
