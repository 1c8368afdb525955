"""Committed per-route records scored again with the current rules, offline.

    python -m torchrl_stitch.metrics.rescore            # writes docs/results/rescored.md

Every record keeps what happened on its route (distance, collisions, timeout, speeds), so a
change of the score's rules (:func:`~torchrl_stitch.metrics.route_score`) needs no driving:
this reads every committed ``metrics.json`` of the native stack's recipe probes, scores each
route again, and reports each set's DS as recorded and as scored now, then every recipe
decision's paired difference both ways, so a ranking or a decision that the rules change
shows. A record without ``static_collisions`` (made before the score told them apart) counts
its collisions as vehicle ones: x0.60 where CARLA's static x0.65 may apply.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

from torchrl_stitch.reporting import markdown_table, paired_interval

from .driving import RouteResult, paired_difference, route_score, seed_route_scores
from .paired import route_results

ROOT = Path(__file__).resolve().parents[2]
RESULTS = "docs/results"


@dataclass(frozen=True)
class RunSet:
    name: str
    """The recipe the set trained (a probe of ``docs/results/native_recipe_probes.md``)."""
    paths: tuple[str, ...]
    """Its ``metrics.json`` files under ``docs/results/``: one with ``{seed}``, or one a seed."""
    seeds: tuple[int, ...] = (0, 1, 2)


SETS = {
    s.name: s
    for s in (
        RunSet(
            "discount 0.95, 24,000 steps",
            (
                "native_m1_tightened_s0/native_metrics.json",
                "native_m1_tightened_3seeds/s1_native_metrics.json",
                "native_m1_tightened_3seeds/s2_native_metrics.json",
            ),
        ),
        RunSet("discount 0.9", ("native_gamma90_tightened/s{seed}_native_metrics.json",)),
        RunSet("ttc charge 4", ("native_ttc4_tightened/s{seed}_native_metrics.json",), (0, 1)),
        RunSet("n-step 3", ("native_nstep3_tightened/s{seed}_native_metrics.json",)),
        RunSet("clock", ("native_clock_tightened/s{seed}_native_metrics.json",)),
        RunSet("n-step 3 + clock", ("native_nstep3_clock_tightened/s{seed}_native_metrics.json",)),
        RunSet("36,000 steps", ("native_36k_tightened/s{seed}_native_metrics.json",)),
        RunSet(
            "36,000 steps, second set", ("native_36k_tightened_set2/s{seed}_native_metrics.json",)
        ),
    )
}
"""The native stack's committed sets of trainings on the tightened routes, by recipe."""

DECISIONS = (
    ("discount 0.9", "discount 0.95, 24,000 steps", "adopted"),
    ("ttc charge 4", "discount 0.9", "not adopted"),
    ("n-step 3", "discount 0.9", "not adopted"),
    ("clock", "discount 0.9", "not adopted"),
    ("n-step 3 + clock", "clock", "not adopted"),
    ("36,000 steps", "discount 0.9", "adopted"),
)
"""Each recipe decision: (tested, reference, what was decided on the recorded score)."""

_ROUTE_FIELDS = {f.name for f in fields(RouteResult)}


def rescored(routes: Sequence[Mapping]) -> list[dict]:
    """The routes of a record, each with its ``ds`` (and ``rc``) scored by today's rules and
    the recorded score kept as ``ds_recorded``."""
    out = []
    for r in routes:
        score = route_score(RouteResult(**{k: v for k, v in r.items() if k in _ROUTE_FIELDS}))
        out.append({**r, "ds_recorded": r["ds"], "ds": score["ds"], "rc": score["rc"]})
    return out


def set_routes(run_set: RunSet, root: Path = ROOT) -> dict[int, list[dict]]:
    """The set's per-route records, by seed, scored anew."""
    paths = [str(root / RESULTS / p) for p in run_set.paths]
    return {s: rescored(r) for s, r in route_results(paths, run_set.seeds).items()}


def records(root: Path = ROOT) -> list[Path]:
    """Every committed ``metrics.json`` under ``docs/results/`` that keeps its routes, but
    the results ledger's (a stage's record beside it: scored by today's rules when it ran)."""
    found = []
    for path in sorted((root / RESULTS).rglob("*.json")):
        if (path.parent / "stage.json").exists():
            continue
        driving = json.loads(path.read_text()).get("driving") if path.stat().st_size else None
        if isinstance(driving, dict) and driving.get("routes"):
            found.append(path)
    return found


def _mean(units: Mapping) -> float:
    return sum(units.values()) / len(units)


def report(root: Path = ROOT) -> str:
    """The sets' DS as recorded and as scored now, then every decision's paired difference."""
    runs = {name: set_routes(s, root) for name, s in SETS.items()}
    rows = []
    for name, by_seed in runs.items():
        routes = [r for rs in by_seed.values() for r in rs]
        rows.append(
            [
                name,
                len(by_seed),
                f"{_mean(seed_route_scores(by_seed, 'ds_recorded')):.1f}",
                f"{_mean(seed_route_scores(by_seed, 'ds')):.1f}",
                sum(bool(r["timed_out"]) for r in routes),
                sum(r["collisions"] > 0 for r in routes),
            ]
        )
    sets = markdown_table(["set", "seeds", "DS recorded", "DS now", "timed out", "collided"], rows)
    rows = []
    for tested, reference, decided in DECISIONS:
        cells = [f"{tested} vs {reference}", decided]
        for key in ("ds_recorded", "ds"):
            test = seed_route_scores(runs[tested], key)
            seeds = {s for s, _ in test}  # a set of fewer seeds pairs on its own
            ref = {
                u: v for u, v in seed_route_scores(runs[reference], key).items() if u[0] in seeds
            }
            d = paired_difference(test, ref)
            cells.append(paired_interval(d))
        rows.append(cells)
    decisions = markdown_table(
        ["decision (tested vs reference)", "decided", "paired DS recorded", "paired DS now"],
        rows,
    )
    rows = []
    for path in records(root):
        routes = rescored(json.loads(path.read_text())["driving"]["routes"])
        recorded = sum(r["ds_recorded"] for r in routes) / len(routes)
        now = sum(r["ds"] for r in routes) / len(routes)
        rows.append([f"`{path.relative_to(root / RESULTS)}`", len(routes), f"{recorded:.1f}"])
        rows[-1] += [f"{now:.1f}", f"{now - recorded:+.1f}"]
    every = markdown_table(["record", "routes", "DS recorded", "DS now", "change"], rows)
    return (
        "# The native sets and recipe decisions, scored again\n\n"
        "Written by `python -m torchrl_stitch.metrics.rescore` from the committed per-route "
        "records (`docs/results/native_*`): each route scored with the rules of "
        '`torchrl_stitch/metrics/driving.py`, no route driven again. "DS recorded" is the '
        "score the record was written with (a route timeout then cost x0.70).\n\n"
        f"{sets}\n\nPaired differences on the same seeds and routes, bootstrap 95 % "
        f"intervals:\n\n{decisions}\n\nEvery committed per-route record "
        f"(`driving.routes` of a `metrics.json` under `docs/results/`):\n\n{every}\n"
    )


def main(argv: Sequence[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(ROOT / RESULTS / "rescored.md"))
    args = parser.parse_args(argv)
    text = report()
    Path(args.out).write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main()
