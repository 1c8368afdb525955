"""Encoder inference per frame (batch 1 and 64) and training samples/s, for each architecture.

    python benchmarks/perception_speed.py

Prints a Markdown table (random weights: speed does not depend on training).
"""

from __future__ import annotations

import time

import torch

from torchrl_stitch.envs import make_env
from torchrl_stitch.models import PerceptionModel
from torchrl_stitch.registry import MODELS
from torchrl_stitch.reporting import markdown_table
from torchrl_stitch.training.perception import task_loss


def timed(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def measure(name: str, td) -> list:
    """One table row: encoder latency at batch 1 and 64, training throughput at batch 64."""
    spec = MODELS[name]
    model = PerceptionModel(spec.config)
    inputs = [td["sensors", k] for k in spec.config.sensor_keys]
    model.eval()
    with torch.no_grad():
        one = timed(lambda: model.encoder(*[x[:1] for x in inputs]), 50)
        batch = timed(lambda: model.encoder(*inputs), 5)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)

    def step():
        z, kl = model.encoder.encode(*inputs)
        loss = (
            task_loss(
                model.decoder, z, td["labels"], spec.supervision, None, spec.config.bev_extent_m
            )
            + kl.mean()
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    train = timed(step, 5)
    return [
        name,
        f"{spec.representation}/{spec.modality}/{spec.suite}",
        f"{1000 * one:.2f}",
        f"{1000 * batch / 64:.3f}",
        f"{64 / train:.0f}",
    ]


def main() -> None:
    readings = {
        s: make_env(suite=s, seed=0).rollout(64, break_when_any_done=False)
        for s in ("suite1", "suite2")
    }
    rows = [measure(name, readings[MODELS[name].suite]) for name in ("m1", "m4", "m5", "m6", "m7")]
    print(
        markdown_table(
            [
                "model",
                "architecture",
                "encoder ms/frame (batch 1)",
                "encoder ms/frame (batch 64)",
                "train samples/s (batch 64)",
            ],
            rows,
        )
    )
    print(f"\n(torch {torch.__version__}, {torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main()
