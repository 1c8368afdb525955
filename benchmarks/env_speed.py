"""Steps per second: raw highway-env, our route simulator, and our env with sensors and labels.

    python benchmarks/env_speed.py [--steps 200]

Prints a Markdown table. The sensor overhead is measured against the same simulator (same
traffic) stepped without rendering; plain ``merge-v0`` / ``highway-fast-v0`` are shown for
reference (they have 5 / 20 cars instead of our route traffic).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402, F401  (registers the envs)
import torch  # noqa: E402

from torchrl_stitch.envs import make_env  # noqa: E402
from torchrl_stitch.reporting import markdown_table  # noqa: E402


def raw_steps_per_s(env_id: str, steps: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    action = 1  # IDLE
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def ours_steps_per_s(steps: int, render: bool, **kwargs) -> tuple[float, float]:
    """Env steps/s, and the share of each step spent rendering sensors and labels."""
    env = make_env(ego="idm", seed=0, **kwargs)
    env.reset()
    action = env.action_spec.zero()
    sim_time = render_time = 0.0
    td = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        if render:
            td = env.step(td.set("action", action))["next"]
            if td["done"].any():
                td = env.reset()
        else:
            t0 = time.perf_counter()
            env._sim.step(1)
            env._sim.prune_behind()
            sim_time += time.perf_counter() - t0
            if env._sim.vehicle.crashed or env._sim.time >= env.scenario.time_limit_s:
                env.reset()
    total = time.perf_counter() - start
    if render:
        t0 = time.perf_counter()
        for _ in range(20):
            env._observe(reset=False)
        render_time = (time.perf_counter() - t0) / 20
    return steps / total, render_time


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for scenario, raw_id in (("merge", "merge-v0"), ("highway", "highway-fast-v0")):
        raw = raw_steps_per_s(raw_id, args.steps)
        bare, _ = ours_steps_per_s(args.steps, render=False, scenario=scenario)
        full, render = ours_steps_per_s(args.steps, render=True, scenario=scenario)
        pair, pair_render = ours_steps_per_s(
            args.steps, render=True, scenario=scenario, pair_suite="suite2", pair_domain="real"
        )
        rows.append(
            [
                scenario,
                f"{raw:.1f}",
                f"{bare:.1f}",
                f"{full:.1f}",
                f"{100 * (bare / full - 1):.1f}",
                f"{1000 * render:.2f}",
                f"{pair:.1f}",
                f"{100 * (bare / pair - 1):.1f}",
                f"{1000 * pair_render:.2f}",
            ]
        )
    print(
        markdown_table(
            [
                "scenario",
                f"raw highway-env ({'/'.join(['merge-v0', 'highway-fast-v0'])}) steps/s",
                "our simulator, no sensors",
                "suite1 + labels",
                "overhead %",
                "render ms",
                "paired suite1 + suite2/real",
                "overhead %",
                "render ms",
            ],
            rows,
        )
    )
    print("\n(discrete actions: one env step is 1 s of driving; single process, 1 torch thread)")


if __name__ == "__main__":
    main()
