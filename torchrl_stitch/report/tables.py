"""The report's Markdown: the paper's Tables 1-3 and ``REPORT.md``, from :func:`build_results`'s
results."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torchrl_stitch.metrics import paired_difference
from torchrl_stitch.reporting import markdown_table, mean_std, paired_interval

from .paper import alignment_beside_paper, driving_beside_paper, efficiency_beside_paper
from .results import PAIRED_REFERENCE, route_units


def _fmt(value, digits: int = 1, suffix: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, int):
        return f"{value:,}{suffix}"
    return f"{value:.{digits}f}{suffix}"


def _count(value) -> str:
    """A step count, or a mean of counts over seeds, as a whole number."""
    return "-" if value is None else f"{round(value):,}"


def _interval(ci: Mapping) -> str:
    return f"[{ci['ci_low']:.1f}, {ci['ci_high']:.1f}]"


def _driving_cells(d: Mapping) -> list:
    """RC, DS, its interval, each seed's DS and the units they pool."""
    ci = d["ds"]["ci"]
    return [
        mean_std(d["rc"]),
        mean_std(d["ds"]),
        _interval(ci),
        ", ".join(f"{v:.1f}" for v in d["ds_by_seed"].values()),
        f"{ci['seeds']} x {ci['routes']}",
    ]


DRIVING_HEADERS = ["RC", "DS", "DS 95% CI", "DS per seed", "seeds x routes"]

RESTORED = "(ledger)"
"""The mark of a driving row read from the committed ledger or the shipped models' records
(its stages restored, not run here)."""


def driving_table(results: Mapping) -> str:
    """Table 1: RC and DS (mean ± std over seeds x routes, the two-level bootstrap 95 %
    interval of DS, each seed's DS), the paired difference to no shift on the same seeds and
    routes (bootstrap 95 % interval) and ``d_A`` per method."""
    rows = []
    for name, case in results["cases"].items():
        for method, d in case.get("driving", {}).items():
            rows.append(
                [
                    name,
                    f"{method} {RESTORED}" if d.get("restored") else method,
                    *_driving_cells(d),
                    paired_interval(d.get("ds_minus_no_shift")),
                    _fmt(d["d_A"], 3),
                ]
            )
    for target, d in results["blind"].items():
        native = results["native"][target]
        diff = paired_difference(route_units(d["ds_by_route"]), route_units(native["ds_by_route"]))
        rows.append(
            [
                f"blind ({target})",
                "constant latent",
                *_driving_cells(d),
                paired_interval(diff),
                _fmt(d["d_A"], 3),
            ]
        )
    return markdown_table(
        [
            "case",
            "method",
            *DRIVING_HEADERS,
            "DS - no shift (paired, 95% CI)",
            "d_A (action TV)",
        ],
        rows,
    )


def efficiency_table(results: Mapping) -> str:
    """Table 2: the cost of each method against retraining."""
    rows = []
    for name, case in results["cases"].items():
        for method, e in case.get("efficiency", {}).items():
            rows.append(
                [
                    name,
                    method,
                    _fmt(e["parameters_trained"]),
                    _fmt(e["parameters_pct_of_downstream"], 2, " %"),
                    _fmt(e["peak_host_memory_gb"], 2),
                    _fmt(e["peak_host_memory_gb_pct_of_retrain"], 0, " %"),
                    _fmt(e["peak_cuda_memory_gb"], 2),
                    _fmt(e["runtime_s"], 2),
                    _fmt(e["runtime_s_pct_of_retrain"], 3, " %"),
                    _fmt(e["end_to_end"]["total_s"], 1),
                    _fmt(e["end_to_end_pct_of_retrain"], 2, " %"),
                    _count(e["interaction_steps"]),
                    _count(e["expert_steps"]),
                    _count(e["steps_to_90pct_native"])
                    if e["steps_to_90pct_native"] is not None
                    else "not reached",
                ]
            )
    return markdown_table(
        [
            "case",
            "method",
            "parameters trained",
            "% of downstream",
            "peak host GB",
            "% of retrain",
            "peak GPU GB",
            "fit / training s",
            "% of retrain",
            "end to end s",
            "% of retrain",
            "policy interaction steps",
            "expert steps (offline)",
            "steps to 90% native DS",
        ],
        rows,
    )


def alignment_table(results: Mapping, stitchers: Sequence[str]) -> str:
    """Table 3: the target decoder's metric on each latent, per case."""
    rows = []
    for name, case in results["cases"].items():
        a = case["alignment"]
        rows.append(
            [
                name,
                case["factor"],
                f"{case['source']} -> {case['target']}",
                a["metric"],
                *(
                    _fmt(a[k], 3) if k in a else "n/a"
                    for k in ("source_native", "target_native", "direct", *stitchers)
                ),
                _fmt(a["cka_raw"], 3),
            ]
        )
    return markdown_table(
        [
            "case",
            "factor",
            "update",
            "metric",
            "source native",
            "target native",
            "direct",
            *stitchers,
            "CKA raw",
        ],
        rows,
    )


def unpaired_table(results: Mapping) -> str:
    """The stitchers fitted without pairs: DS, paired to no shift and to paired ``linear``
    on the same seeds and routes, ``d_A``, the target decoder's metric and the frames each
    fit read on the new side and the old side (empty where no case has one)."""
    rows = []
    for name, case in results["cases"].items():
        for kind, frames in case.get("unpaired", {}).items():
            d = case["driving"][kind]
            rows.append(
                [
                    name,
                    kind,
                    mean_std(d["ds"]),
                    paired_interval(d.get("ds_minus_no_shift")),
                    paired_interval(d.get(f"ds_minus_{PAIRED_REFERENCE}")),
                    _fmt(d["d_A"], 3),
                    _fmt(case["alignment"].get(kind), 3),
                    _count(frames["new_frames"]),
                    _count(frames["old_frames"]),
                ]
            )
    if not rows:
        return ""
    return markdown_table(
        [
            "case",
            "stitcher",
            "DS",
            "DS - no shift (paired)",
            f"DS - {PAIRED_REFERENCE} (paired)",
            "d_A",
            "target metric",
            "new-side frames",
            "old-side frames",
        ],
        rows,
    )


def _baseline_seeds_note(meta: Mapping) -> str:
    """Which seeds retrain / finetune ran on, where not every seed."""
    chosen = list(meta["baseline_seeds"])
    if chosen == list(meta["seeds"]):
        return ""
    return f" (retrain / finetune: seed {', '.join(map(str, chosen))})"


def render_report(
    results: Mapping, stitchers: Sequence[str], figures: Mapping[str, str], meta: Mapping
) -> str:
    """``REPORT.md``: provenance, the three tables and links to the figures."""
    lines = [
        "# torchrl-stitch experiment report",
        "",
        f"Preset `{meta['preset']}`, {meta['action']} actions, cases "
        f"{', '.join(meta['cases'])}; env seeds {', '.join(map(str, meta['seeds']))}"
        f"{_baseline_seeds_note(meta)}. "
        f"Wall time {meta['wall_time_s'] / 60:.1f} min ({meta['stages_ran']} stages ran, "
        f"{meta['stages_cached']} cached, {meta.get('stages_restored', 0)} restored). "
        f"Finished {meta['finished']} on {meta['machine']}.",
        "",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in meta["versions"].items()) + ".",
        "Code: "
        + ", ".join(f"{c or 'unrecorded'} ({n} stages)" for c, n in meta["commits"].items())
        + ".",
        *([f"Made by `{meta['command']}`."] if meta.get("command") else []),
        "",
        "Every number below was measured by this experiment's stages (a cached stage by an "
        "earlier run with the same config and inputs; `results.json` holds them all, "
        "with the per-route scores in each stage's `metrics.json`).",
        "",
        "## Native stacks",
        "",
        markdown_table(
            ["native", *DRIVING_HEADERS, "interaction steps", "training s (mean)"],
            [
                [
                    t,
                    *_driving_cells(n),
                    _fmt(n["interaction_steps"]),
                    _fmt(n["training_time_s"], 0),
                ]
                for t, n in results["native"].items()
            ],
        ),
        "",
        "## Table 1: driving (closed loop on the eval routes)",
        "",
        "`no shift` is the native stack with its own encoder; `d_A` is the mean total variation "
        "between the native pipeline's and the tested pipeline's action distributions on "
        "paired test states. A method marked (ledger) was not run here: its row is the "
        "committed results ledger's (or the shipped models' records'), restored by stage key.",
        "",
        driving_table(results),
        "",
        "## Table 2: update efficiency",
        "",
        "Fit / training s: the training time of retrain / finetune (collection, updates, "
        "evaluations during training) and a stitcher's fit, on this machine. End to end: a "
        "retrain / finetune run's whole wall time (expert demonstrations, training, the final "
        "evaluation); for a stitcher, collecting its pairs (the expert drives them offline: "
        "their share of the dataset's collection time), encoding them with both encoders and "
        "the fit. Peak host memory: the run's peak for retrain / finetune, the fit's own for a "
        "stitcher (above the loaded dataset). Steps to 90 % native DS: the first evaluation "
        "during training (on the `eval_routes` validation routes) at or above 90 % of the "
        "native stack's DS on the same routes (its selected curve point, or else its last); "
        "for a method without interaction, 0 if its DS on the eval routes reaches 90 % of the "
        "native one's there.",
        "",
        efficiency_table(results),
        "",
        "## Table 3: alignment (target decoder on the test split)",
        "",
        alignment_table(results, stitchers),
        "",
    ]
    beside = [driving_beside_paper(results), efficiency_beside_paper(results)]
    beside.append(alignment_beside_paper(results))
    if any(beside):
        lines += [
            "## Beside the paper",
            "",
            "This run's figures / the paper's (CARLA; its Tables 1, 2 and 3). The worlds "
            "differ, so compare each method's difference to its own stack's no shift, not "
            "absolute scores. Parameters: a stitcher's own parameters as a share of this "
            "run's downstream; the paper reports 0.0 % for its linear and 0.001 % for its conv "
            "stitcher, beside a far larger downstream.",
            "",
            *(f"{table}\n" for table in beside if table),
        ]
    unpaired = unpaired_table(results)
    if unpaired:
        lines += [
            "## Beyond the paper: stitching without pairs",
            "",
            "Fitted on the new sensors' data only (and, for `moments*` and `world_model`'s "
            "start, old latents of other routes: the two sides share no route; `world_model` "
            "through the frozen native stack it drives); each row paired route by route to no "
            "shift and to paired `linear` (95 % bootstrap intervals). Old-side frames: `-` where "
            "the fit reads no old latent.",
            "",
            unpaired,
            "",
        ]
    lines += [
        f"n/a: {kind} for {name}: {reason}."
        for name, case in results["cases"].items()
        for kind, reason in case["not_applicable"].items()
    ]
    lines += ["", "## Figures", ""]
    lines += [f"- [{label}]({path})" for label, path in figures.items()]
    return "\n".join(lines) + "\n"
