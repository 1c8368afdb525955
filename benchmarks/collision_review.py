"""What the native stacks' collisions look like: each collision route driven again, decision by
decision.

    python benchmarks/collision_review.py --runs runs/sac --seeds 0 1 2

For every seed's native run (``<runs>/m1_<preset>_train_native_s<seed>``) it re-drives, with
the same weights and the deterministic policy, each eval route its ``metrics.json`` scores as
a collision, and logs per decision the ego's speed and lane and the nearest car ahead within
2.5 m sideways (centre to centre). Prints one line per route and a summary: how many
decisions before the impact a car ahead first came within the BEV's range, and how many
collisions followed a lane change in the last three decisions.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchrl_stitch.downstream import load_downstream, make_driving_env
from torchrl_stitch.envs.sensors import LabelConfig
from torchrl_stitch.evaluation import drive_route

SIDEWAYS_M = 2.5
"""A car this close sideways (centre to centre) counts as in the ego's path."""


def review_route(env, policy, route_seed: int) -> dict:
    """One route driven again: per decision the ego's speed, its lane and the gap to the
    nearest car ahead in its path (``None`` when there is none)."""
    speeds, lanes, gaps = [], [], []

    def on_step(e, td):
        sim = e.base_env.simulator
        ego = sim.vehicle
        ahead = [
            v.position[0] - ego.position[0]
            for v in sim.road.vehicles
            if v is not ego
            and abs(v.position[1] - ego.position[1]) < SIDEWAYS_M
            and v.position[0] > ego.position[0]
        ]
        speeds.append(round(float(ego.speed), 1))
        lanes.append(int(ego.lane_index[2]))
        gaps.append(round(float(min(ahead)), 1) if ahead else None)

    result = drive_route(env, policy, route_seed, on_step=on_step)
    return {
        "route": route_seed,
        "collided": bool(result.collisions),
        "speeds": speeds,
        "lanes": lanes,
        "gaps": gaps,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", default="runs/sac", help="the folder of the native runs")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--preset", default="full")
    parser.add_argument("--out", default=None, help="also write the per-route logs here (JSON)")
    args = parser.parse_args()
    extent = LabelConfig().bev_extent_m
    rows = []
    for seed in args.seeds:
        run = Path(args.runs) / f"m1_{args.preset}_train_native_s{seed}"
        metrics = json.loads((run / "metrics.json").read_text())
        sac = metrics["config"]["preset"]["sac"]
        env = make_driving_env(
            metrics["perception"]["encoder"],
            None,
            sac["model"]["context"],
            routes="eval",
            seed=seed,
            clock=sac["env"]["clock"],
        )
        downstream, _ = load_downstream(run / "downstream", env.action_spec)
        policy = downstream.policy(deterministic=True)
        for route in metrics["driving"]["routes"]:
            if not route["collisions"]:
                continue
            row = {"seed": seed, **review_route(env, policy, route["route_seed"])}
            seen = [i for i, gap in enumerate(row["gaps"]) if gap is not None and gap < extent]
            row["in_view_decisions"] = len(row["gaps"]) - 1 - seen[0] if seen else None
            row["lane_change"] = len(set(row["lanes"][-3:])) > 1
            rows.append(row)
            print(
                f"seed {seed} route {row['route']}: collided again {row['collided']}, "
                f"in view {row['in_view_decisions']} decisions before, lane change "
                f"{row['lane_change']}; speeds {row['speeds']} gaps {row['gaps']}",
                flush=True,
            )
    short = sum(r["in_view_decisions"] is not None and r["in_view_decisions"] <= 1 for r in rows)
    print(
        f"{len(rows)} collision routes ({sum(r['collided'] for r in rows)} collide again): "
        f"{short} with a car ahead first within {extent} m one decision or less before the "
        f"impact, {sum(r['lane_change'] for r in rows)} after a lane change in the last three "
        "decisions"
    )
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
