"""Paired differences between two sets of runs, read from their ``metrics.json`` files.

    python -m torchrl_stitch.metrics.paired \\
        --tested 'docs/results/native_ttc4_tightened/s{seed}_native_metrics.json' \\
        --reference 'docs/results/native_gamma90_tightened/s{seed}_native_metrics.json' \\
        --seeds 0 1

(``--tested`` / ``--reference``: one path with ``{seed}``, or one path per seed) prints, for
DS and RC, ``tested - reference`` on the same seeds and routes with its paired
bootstrap 95 % interval (:func:`~torchrl_stitch.metrics.paired_difference`, the statistic
every table of the project uses), and each set's mean.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from .driving import paired_difference, seed_route_scores

KEYS = ("ds", "rc")


def route_results(paths: Sequence[str], seeds: Sequence[int]) -> dict[int, list[dict]]:
    """The per-route results (``metrics.json``'s ``driving.routes``) of the run of each seed:
    ``paths`` one path with ``{seed}`` in it, or one path per seed, in the seeds' order."""
    if len(paths) == 1 and ("{seed}" in paths[0] or len(seeds) > 1):
        if "{seed}" not in paths[0]:
            raise ValueError(
                f"one path for {len(seeds)} seeds must hold {{seed}}, got {paths[0]!r}"
            )
        paths = [paths[0].format(seed=s) for s in seeds]
    if len(paths) != len(seeds):
        raise ValueError(f"{len(paths)} paths for the {len(seeds)} seeds {list(seeds)}")
    out = {}
    for seed, name in zip(seeds, paths, strict=True):
        path = Path(name)
        if not path.is_file():
            raise FileNotFoundError(f"no metrics file for seed {seed}: {path}")
        driving = json.loads(path.read_text()).get("driving")
        if not driving or "routes" not in driving:
            raise ValueError(f"{path} holds no per-route driving results (driving.routes)")
        out[seed] = driving["routes"]
    return out


def paired_runs(
    tested: Sequence[str],
    reference: Sequence[str],
    seeds: Sequence[int],
    keys: Sequence[str] = KEYS,
) -> dict[str, dict]:
    """For each of ``keys``, the paired difference ``tested - reference`` and both means, on
    the reference's seeds and routes (``tested`` must drive every one of them); ``tested``
    and ``reference`` as :func:`route_results` reads them."""
    runs = route_results(tested, seeds), route_results(reference, seeds)
    out = {}
    for key in keys:
        test, ref = (seed_route_scores(r, key) for r in runs)
        diff = paired_difference(test, ref)
        out[key] = {
            "tested": sum(test[u] for u in ref) / len(ref),
            "reference": sum(ref.values()) / len(ref),
            "difference": diff,
        }
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    where = "a metrics.json path with {seed} in it, or one path per seed"
    parser.add_argument("--tested", nargs="+", required=True, help=where)
    parser.add_argument("--reference", nargs="+", required=True, help=where)
    parser.add_argument("--seeds", type=int, nargs="+", required=True)
    args = parser.parse_args(argv)
    result = paired_runs(args.tested, args.reference, args.seeds)
    for key, r in result.items():
        d = r["difference"]
        print(
            f"{key.upper()}: tested {r['tested']:.1f}, reference {r['reference']:.1f}, "
            f"paired {d['mean']:+.1f} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}] on "
            f"{d['seeds']} seeds x {d['routes']} routes"
        )
    return result


if __name__ == "__main__":
    main()
