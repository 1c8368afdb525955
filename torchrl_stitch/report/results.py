"""The experiment's results: every stage's ``metrics.json`` read into ``results.json``'s
structure (driving with paired intervals, costs, alignment), by the names
:mod:`~torchrl_stitch.stage_names` gives the stages."""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

from torchrl_stitch.metrics import bootstrap_mean, paired_difference
from torchrl_stitch.registry import CASES
from torchrl_stitch.reporting import end_to_end
from torchrl_stitch.stage_names import (
    NO_ACTION,
    blind_name,
    method_stages,
    native_name,
    stitch_name,
)
from torchrl_stitch.stitching.kinds import STITCHERS


def _driving(runs: Sequence[Mapping]) -> dict:
    """RC and DS of one pipeline over seeds x routes (one ``metrics.json`` per seed): mean,
    std over all (seed, route) units, the two-level bootstrap 95 % interval of the mean DS,
    each seed's mean, and the per-unit scores the paired differences are computed from."""
    units, made_by = {}, {}
    for m in runs:
        seed = m["config"]["env"]["seed"]
        if seed in made_by:
            raise ValueError(
                f"two runs drove env seed {seed} for one pipeline, {made_by[seed]} and "
                f"{m['config']['run_dir']}: a table keys its runs by seed, so one would replace "
                "the other; give each run of a pipeline its own seed"
            )
        made_by[seed] = m["config"]["run_dir"]
        units.update({(seed, r["route_seed"]): r for r in m["driving"]["routes"]})
    seeds = sorted({s for s, _ in units})
    routes = sorted({r for _, r in units})
    grid = [[units[s, r]["ds"] for r in routes] for s in seeds]
    d_as = [(m.get("d_A") or {}) for m in runs]
    d_as = [d.get("total_variation", d.get("l2")) for d in d_as]
    return {
        "rc": _stat([u["rc"] for u in units.values()]),
        "ds": {**_stat([u["ds"] for u in units.values()]), "ci": bootstrap_mean(grid)},
        "ds_by_seed": {str(s): sum(row) / len(row) for s, row in zip(seeds, grid, strict=True)},
        "infractions_per_km": {
            k: sum(m["driving"]["infractions_per_km"][k] for m in runs) / len(runs)
            for k in runs[0]["driving"]["infractions_per_km"]
        },
        "d_A": None if None in d_as else sum(d_as) / len(d_as),
        "ds_by_route": {f"{s}/{r}": u["ds"] for (s, r), u in units.items()},
    }


def _stat(values: Sequence[float]) -> dict:
    n = len(values)
    mean = sum(values) / n
    std = (sum((v - mean) ** 2 for v in values) / (n - 1)) ** 0.5 if n > 1 else None
    return {"mean": mean, "std": std, "n": n}


def _mean_over_seeds(rows: Sequence[Mapping]) -> dict:
    """Field by field mean of per-seed rows (nested dicts too): a figure all seeds share stays
    as it is, one a seed lacks (``None``) is ``None``."""
    out = {}
    for key, first in rows[0].items():
        values = [r.get(key) for r in rows]
        if isinstance(first, Mapping):
            out[key] = _mean_over_seeds(values)
        elif all(v == first for v in values):
            out[key] = first
        elif any(v is None or isinstance(v, (bool, str)) for v in values):
            out[key] = None
        else:
            out[key] = sum(values) / len(values)
    return out


def route_units(by_route: Mapping[str, float]) -> dict[tuple[int, int], float]:
    """A run's per-route scores keyed ``"<seed>/<route>"`` as ``(seed, route)``: the units a
    paired difference matches."""
    return {tuple(int(x) for x in k.split("/")): v for k, v in by_route.items()}


def paired_to_no_shift(driving: Mapping[str, Mapping]) -> dict[str, dict | None]:
    """Each method's DS minus the no-shift DS on the same seeds and routes, with its paired
    bootstrap 95 % interval (``None`` for no shift itself). A method driven on fewer seeds
    (a baseline run on ``baseline_seeds``) is paired on its own seeds."""
    reference = route_units(driving["no shift"]["ds_by_route"])
    paired = {}
    for method, d in driving.items():
        if method == "no shift":
            paired[method] = None
            continue
        tested = route_units(d["ds_by_route"])
        seeds = {seed for seed, _ in tested}
        same_seeds = {unit: ds for unit, ds in reference.items() if unit[0] in seeds}
        paired[method] = paired_difference(tested, same_seeds)
    return paired


PAIRED_REFERENCE = "linear"
"""The paired stitcher an unpaired one is compared with, route by route."""


def _unpaired(metrics: Mapping, case: str, kinds: Sequence[str], seeds: Sequence[int]) -> dict:
    """Each unpaired stitcher's frames on the new side and on the old side (means over the
    seeds' fits; ``None`` on the old side for a fit that reads no old latent)."""
    rows = {}
    for kind in (k for k in kinds if STITCHERS[k].unpaired):
        sides = [metrics[stitch_name(case, kind, s)]["unpaired"] for s in seeds]
        mean = {
            side: sum(f[f"{side}_frames"] for f in sides) / len(sides) for side in ("new", "old")
        }
        rows[kind] = {
            "new_frames": mean["new"],
            "old_frames": mean["old"] if STITCHERS[kind].reads_target_latents else None,
        }
    return rows


def _fit_curve(metrics: dict, case: str, kind: str, seed: int, driven: bool) -> list[dict]:
    """A trained stitcher's fit curve (its stitch stage's), each point with the ``d_A`` its
    driven evaluation measured through the native stack at that step's snapshot."""
    curve = [dict(p) for p in metrics[stitch_name(case, kind, seed)]["fit_curve"]]
    evaluated = metrics.get(method_stages(case, [kind], [], seed)[kind]) if driven else None
    d_a = {
        p["step"]: p["total_variation"]
        for p in ((evaluated or {}).get("d_A") or {}).get("fit_curve", [])
    }
    for point in curve:
        if point["step"] in d_a:
            point["d_A"] = d_a[point["step"]]
    return curve


def build_results(
    metrics: Mapping[str, Mapping],
    driven: Sequence[str],
    aligned: Sequence[str],
    stitchers: Mapping[str, Sequence[str]],
    not_applicable: Mapping[str, Mapping[str, str]],
    baselines: Mapping[str, Sequence[str]],
    blind: bool,
    seeds: Sequence[int] = (0,),
    baseline_seeds: Sequence[int] | None = None,
    restored: Collection[str] = (),
) -> dict:
    """``results.json``'s tables from ``metrics`` (stage name -> its ``metrics.json``) of
    every seed; ``stitchers`` lists the stitchers fitted for each case, ``not_applicable`` why
    the others were not, ``baselines`` the baselines run for each driven case, on
    ``baseline_seeds`` (a subset of ``seeds``; ``None``: all of them). Driving figures pool
    the seeds x routes a method ran on; costs and alignment are means over those seeds. A
    driving row whose stages are all ``restored`` (read from the ledger or the shipped models'
    records, not run) says so (``"restored": true``)."""
    baseline_seeds = list(seeds if baseline_seeds is None else baseline_seeds)
    cases = {}
    for name in (c for c in CASES if c in {*driven, *aligned}):
        case, kinds = CASES[name], stitchers[name]
        entry = {
            "factor": case.factor,
            "source": case.source,
            "target": case.target,
            "alignment": _mean_over_seeds([_alignment(metrics, name, kinds, s) for s in seeds]),
            "fit_curves": {  # trained stitchers: the target metric against optimiser steps
                k: {str(s): _fit_curve(metrics, name, k, s, name in driven) for s in seeds}
                for k in kinds
                if metrics[stitch_name(name, k, seeds[0])].get("fit_curve")
            },
            "not_applicable": dict(not_applicable.get(name, {})),
        }
        if name in driven:
            methods = {
                s: method_stages(name, kinds, baselines[name] if s in baseline_seeds else [], s)
                for s in seeds
            }
            every_method = method_stages(name, kinds, baselines[name], seeds[0])
            ran_on = {m: [s for s in seeds if m in methods[s]] for m in every_method}
            ran_on = {m: on for m, on in ran_on.items() if on}
            entry["driving"] = {
                m: _driving([metrics[methods[s][m]] for s in on]) for m, on in ran_on.items()
            }
            for method, diff in paired_to_no_shift(entry["driving"]).items():
                entry["driving"][method]["ds_minus_no_shift"] = diff
            for m, on in ran_on.items():
                if all(methods[s][m] in restored for s in on):
                    entry["driving"][m]["restored"] = True
            entry["unpaired"] = _unpaired(metrics, name, kinds, seeds)
            if PAIRED_REFERENCE in entry["driving"]:
                reference = route_units(entry["driving"][PAIRED_REFERENCE]["ds_by_route"])
                for kind in entry["unpaired"]:
                    tested = route_units(entry["driving"][kind]["ds_by_route"])
                    diff = paired_difference(tested, reference)
                    entry["driving"][kind][f"ds_minus_{PAIRED_REFERENCE}"] = diff
            costs = {s: _costs(metrics, name, methods[s], kinds, s) for s in seeds}
            entry["efficiency"] = _with_shares_of_retrain(
                {
                    m: _mean_over_seeds([costs[s][m] for s in on])
                    for m, on in ran_on.items()
                    if m != "no shift"  # the reference, at no cost
                }
            )
            native_ds = entry["driving"]["no shift"]["ds"]["mean"]
            for method in (NO_ACTION, *kinds):  # no interaction: recovered or not at all
                recovered = entry["driving"][method]["ds"]["mean"] >= 0.9 * native_ds
                entry["efficiency"][method]["steps_to_90pct_native"] = 0 if recovered else None
        cases[name] = entry
    targets = sorted({CASES[c].target for c in driven})
    natives = {t: [metrics[native_name(t, s)] for s in seeds] for t in targets}
    return {
        "native": {
            t: {
                **_driving(runs),
                "interaction_steps": runs[0]["interaction_steps"],
                "training_time_s": sum(m["training_time_s"] for m in runs) / len(runs),
                "learning_curves": {
                    str(s): m["learning_curve"] for s, m in zip(seeds, runs, strict=True)
                },
            }
            for t, runs in natives.items()
        },
        "blind": {t: _driving([metrics[blind_name(t, s)] for s in seeds]) for t in targets}
        if blind
        else {},
        "cases": cases,
        "seeds": list(seeds),
        "baseline_seeds": baseline_seeds,
    }


def _alignment(metrics: Mapping, case: str, stitchers: Sequence[str], seed: int = 0) -> dict:
    """Target-decoder metric of source native, target native, direct and each stitcher."""
    fitted = {k: metrics[stitch_name(case, k, seed)] for k in stitchers}
    first = next(iter(fitted.values()))
    table = first["alignment_table"]
    return {
        "metric": first["decoder_metric"],
        "source_native": table["source_native"],
        "target_native": table["target_native"],
        "direct": table["direct"],
        **{k: m["alignment_table"]["stitched"] for k, m in fitted.items()},
        "cka_raw": first["alignment"]["cka_source_target"],
        "cka_stitched": {k: m["alignment"]["cka_stitched"] for k, m in fitted.items()},
    }


def _costs(
    metrics: Mapping, case: str, methods: Mapping[str, str], stitchers: Sequence[str], seed: int = 0
) -> dict:
    """What each method costs on one seed: parameters trained, memory, runtime, interaction
    steps."""
    native = metrics[methods["no shift"]]
    downstream = native["downstream_parameters"]
    rows = {
        NO_ACTION: {
            "parameters_trained": 0,
            "parameters_pct_of_downstream": 0.0,
            "peak_host_memory_gb": None,
            "peak_cuda_memory_gb": None,
            "runtime_s": 0.0,
            "end_to_end": {"total_s": 0.0},
            "interaction_steps": 0,
            "expert_steps": 0,
        }
    }
    for method, stage in methods.items():
        m = metrics[stage]
        if method in ("no shift", NO_ACTION) or method in stitchers:
            continue
        rows[method] = {
            "parameters_trained": m["parameters_updated"],
            "parameters_pct_of_downstream": m["parameters_updated_pct"],
            "peak_host_memory_gb": m["peak_host_memory_gb"],
            "peak_cuda_memory_gb": m["peak_cuda_memory_gb"],
            "runtime_s": m["training_time_s"],
            "end_to_end": m["end_to_end"],  # the whole run, by part
            "interaction_steps": m["interaction_steps"],
            "expert_steps": m["expert_demo_steps"],
            "steps_to_90pct_native": m["frames_to_90pct_native"],
        }
    for kind in stitchers:
        fit = metrics[stitch_name(case, kind, seed)]
        parts = {
            "collect_s": fit["pairs_cost"]["collect_s"],
            "encode_s": fit["encode_s"],
            "fit_s": fit["fit_time_s"],
        }
        rows[kind] = {
            "parameters_trained": fit["stitcher_parameters"],
            "parameters_pct_of_downstream": 100.0 * fit["stitcher_parameters"] / downstream,
            "peak_host_memory_gb": fit["fit_peak_host_memory_gb"],  # the fit's own
            "peak_cuda_memory_gb": fit.get("peak_cuda_memory_gb"),
            "runtime_s": fit["fit_time_s"],
            "end_to_end": end_to_end(parts),
            "interaction_steps": 0,
            "expert_steps": fit["pairs_cost"]["expert_steps"],
        }
    return rows


def _with_shares_of_retrain(rows: dict) -> dict:
    """``rows`` (method -> its costs, means over the seeds it ran on) with each cost as a
    percentage of retraining's (``None`` without a retrain row)."""
    reference = rows.get("retrain")

    def share(row, ref):
        return 100.0 * row / ref if ref and row is not None else None

    for row in rows.values():
        for key in ("peak_host_memory_gb", "runtime_s"):
            row[f"{key}_pct_of_retrain"] = share(row[key], reference and reference[key])
        row["end_to_end_pct_of_retrain"] = share(
            row["end_to_end"]["total_s"], reference and reference["end_to_end"]["total_s"]
        )
    return rows
