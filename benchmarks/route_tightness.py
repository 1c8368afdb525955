"""Do a scenario's routes test perception? The expert and every blind reference driver on
variants of it.

    python benchmarks/route_tightness.py --routes 50 \\
        --variant '{}' --variant '{"leader_speed": [4, 7]}'

A variant replaces fields of the scenario (:func:`~torchrl_stitch.envs.vary_scenario`; the
fields are those of ``Scenario`` in ``envs/scenarios.py``). Every driver drives the first
``--routes`` validation routes, never the eval routes a stack's DS is measured on, so a
tightening is not chosen on them. Prints a Markdown table, per variant: the expert's DS, the
best blind driver and its DS, and whether the variant meets the bars that issue 10 sets for
the routes: the expert at DS >= 95 and every blind reference driver at DS <= 40.
``--out`` also writes the table and every driver's scores (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from torchrl_stitch.envs import VALIDATION_ROUTES, vary_scenario  # noqa: E402
from torchrl_stitch.envs.drivers import DRIVERS  # noqa: E402
from torchrl_stitch.evaluation import evaluate_drivers  # noqa: E402
from torchrl_stitch.reporting import markdown_table, write_json  # noqa: E402

EXPERT_DS_BAR = 95.0
"""The expert must still drive a tightened route this well (issue 10)."""
BLIND_DS_BAR = 40.0
"""No blind reference driver may score more than this (issue 10)."""
BLIND_DRIVERS = tuple(name for name, driver in DRIVERS.items() if driver.blind)


def score_variant(scenario: str, overrides: dict, routes: int, domain: str) -> dict:
    """The expert's and every blind driver's scores on one variant (discrete actions)."""
    start = time.perf_counter()
    scores = evaluate_drivers(
        ["expert", *BLIND_DRIVERS],
        VALIDATION_ROUTES[:routes],
        scenario=vary_scenario(scenario, overrides),
        action="discrete",
        domain=domain,
    )
    summary = {
        name: {
            "ds": score["ds"]["mean"],
            "rc": score["rc"]["mean"],
            "collisions": sum(r["collisions"] > 0 for r in score["routes"]),
            "timeouts": sum(bool(r["timed_out"]) for r in score["routes"]),
        }
        for name, score in scores.items()
    }
    return {"overrides": overrides, "drivers": summary, "wall_s": time.perf_counter() - start}


def verdict(result: dict) -> dict:
    """The expert's DS, the best blind driver, and whether the variant meets both bars."""
    drivers = result["drivers"]
    best = max(BLIND_DRIVERS, key=lambda name: drivers[name]["ds"])
    expert_ds, best_ds = drivers["expert"]["ds"], drivers[best]["ds"]
    return {
        "expert_ds": expert_ds,
        "best_blind": best,
        "best_blind_ds": best_ds,
        "blind_over_bar": [n for n in BLIND_DRIVERS if drivers[n]["ds"] > BLIND_DS_BAR],
        "meets_bars": expert_ds >= EXPERT_DS_BAR and best_ds <= BLIND_DS_BAR,
    }


def table(results: list[dict]) -> str:
    rows = []
    for result in results:
        v, expert = verdict(result), result["drivers"]["expert"]
        rows.append(
            [
                json.dumps(result["overrides"]) if result["overrides"] else "(as defined)",
                f"{v['expert_ds']:.1f}",
                f"{expert['collisions']} / {expert['timeouts']}",
                f"{v['best_blind']} {v['best_blind_ds']:.1f}",
                ", ".join(v["blind_over_bar"]) or "-",
                "yes" if v["meets_bars"] else "no",
            ]
        )
    headers = [
        "variant",
        "expert DS",
        "expert collisions / timeouts",
        "best blind driver, DS",
        f"blind drivers above {BLIND_DS_BAR:.0f}",
        f"meets both bars (expert >= {EXPERT_DS_BAR:.0f}, blind <= {BLIND_DS_BAR:.0f})",
    ]
    return markdown_table(headers, rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="merge")
    parser.add_argument("--domain", default="sim")
    parser.add_argument(
        "--variant",
        action="append",
        type=json.loads,
        help="a JSON object of scenario fields to replace (repeat it; '{}': the scenario as is)",
    )
    parser.add_argument("--routes", type=int, default=50, help="validation routes per driver")
    parser.add_argument("--workers", type=int, default=2, help="variants driven at once")
    parser.add_argument("--out", default=None, help="a folder for route_tightness.md / .json")
    args = parser.parse_args()
    variants = args.variant or [{}]
    if not 0 < args.routes <= len(VALIDATION_ROUTES):
        parser.error(f"--routes must be in [1, {len(VALIDATION_ROUTES)}], got {args.routes}")
    for overrides in variants:  # refuse a bad field before any driving
        if not isinstance(overrides, dict):
            parser.error(f"a --variant is a JSON object of scenario fields, got {overrides!r}")
        vary_scenario(args.scenario, overrides)
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futures = [
            pool.submit(score_variant, args.scenario, o, args.routes, args.domain) for o in variants
        ]
        results = [f.result() for f in futures]
    header = (
        f"Expert and blind reference drivers on {args.routes} validation routes of variants of "
        f"`{args.scenario}` (discrete actions, {args.domain} domain; "
        f"{time.perf_counter() - start:.0f} s):"
    )
    text = f"{header}\n\n{table(results)}\n"
    print(f"\n{text}")
    if args.out is not None:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "route_tightness.md"), "w") as f:
            f.write(text)
        write_json(
            os.path.join(args.out, "route_tightness.json"),
            {"scenario": args.scenario, "routes": args.routes, "results": results},
        )


if __name__ == "__main__":
    main()
