"""The paper's reported figures, defined once, and the tables that set a run's beside them.

The figures are those of *"A Stitch in Time Saves Nine"* (CARLA; the real domain nuScenes):
Table 1 (``table:driving-performance``), Table 2 (``table:update-efficiency``, case 5) and
Table 3 (``table:alignment-analysis``). Its conv stitcher is this project's ``conv``; its
cases are this registry's (:mod:`torchrl_stitch.registry`), in another simulator, so a figure
beside the paper's compares what each method does to its own no-shift stack, not the two
worlds' absolute scores.
"""

from __future__ import annotations

from collections.abc import Mapping

from torchrl_stitch.reporting import markdown_table, paired_interval

PAPER_NO_SHIFT_DS = 98.58
"""Table 1: the native stack's DS (RC 100.0)."""

PAPER_DS = {
    "case1": {
        "no action": 34.91,
        "retrain": 99.12,
        "finetune": 96.24,
        "linear": 96.00,
        "conv": 98.51,
    },
    "case5": {
        "no action": 15.31,
        "retrain": 97.56,
        "finetune": 97.97,
        "linear": 43.79,
        "conv": 91.19,
    },
    "case6": {
        "no action": 34.76,
        "retrain": 35.10,
        "finetune": 31.35,
        "linear": 35.63,
        "conv": 89.88,
    },
}
"""Table 1: DS per case and method."""

PAPER_ALIGNMENT = {
    "case1": ("miou", 0.586, 0.593, 0.203, 0.567, 0.563),
    "case2": ("miou", 0.604, 0.593, 0.207, 0.575, 0.566),
    "case3": ("miou", 0.556, 0.593, 0.188, 0.515, 0.522),
    "case4": ("miou", 0.575, 0.593, 0.191, 0.526, 0.514),
    "case5": ("miou", 0.601, 0.593, 0.186, 0.313, 0.542),
    "case6": ("miou", 0.178, 0.601, 0.183, 0.390, 0.499),
    "case7": ("map50", 0.011, 0.623, 0.000, None, 0.391),
}
"""Table 3: the target decoder's metric on the source native, target native, direct, linear
and conv latents (``None``: linear not applicable)."""

ALIGNMENT_COLUMNS = ("source_native", "target_native", "direct", "linear", "conv")

PAPER_EFFICIENCY = {
    "retrain": (100.0, 100.0, 70_000),
    "finetune": (100.0, 85.39, 50_000),
    "linear": (0.0, 0.09, 0),
    "conv": (0.001, 4.10, 0),
}
"""Table 2 (case 5): downstream parameters updated (%), runtime (% of retraining's 22.18 h,
simulator interaction included) and online interaction steps."""

EFFICIENCY_CASE = "case5"


def _pair(ours, paper, digits: int) -> str:
    """``ours / paper``, each ``-`` where absent."""

    def cell(value):
        return "-" if value is None else f"{value:,.{digits}f}"

    return f"{cell(ours)} / {cell(paper)}"


def _ds(driving: Mapping | None) -> float | None:
    return None if driving is None else driving["ds"]["mean"]


def driving_beside_paper(results: Mapping) -> str:
    """Table 1 beside the paper's: per case the paper drives and method, this run's DS and its
    paired difference to no shift (95 % interval), against the paper's DS and its difference
    to the paper's no shift. Empty where the run drove none of the paper's cases."""
    rows = []
    for name, methods in PAPER_DS.items():
        driving = results["cases"].get(name, {}).get("driving")
        if not driving:
            continue
        rows.append([name, "no shift", _pair(_ds(driving.get("no shift")), PAPER_NO_SHIFT_DS, 1)])
        rows[-1] += ["-", "-"]
        for method, paper_ds in methods.items():
            ours = driving.get(method)
            rows.append(
                [
                    name,
                    method,
                    _pair(_ds(ours), paper_ds, 1),
                    paired_interval(None if ours is None else ours.get("ds_minus_no_shift")),
                    f"{paper_ds - PAPER_NO_SHIFT_DS:+.1f}",
                ]
            )
    if not rows:
        return ""
    headers = ["case", "method", "DS (ours / paper)", "DS - no shift (ours, paired)"]
    return markdown_table([*headers, "DS - no shift (paper)"], rows)


def alignment_beside_paper(results: Mapping) -> str:
    """Table 3 beside the paper's: per case, each latent's target-decoder metric, this run's /
    the paper's. Empty where the run aligned none of the paper's cases."""
    rows = []
    for name, (metric, *paper) in PAPER_ALIGNMENT.items():
        alignment = results["cases"].get(name, {}).get("alignment")
        if alignment is None:
            continue
        cells = [
            _pair(alignment.get(k), p, 3) for k, p in zip(ALIGNMENT_COLUMNS, paper, strict=True)
        ]
        rows.append([name, metric, *cells])
    if not rows:
        return ""
    columns = [c.replace("_", " ") for c in ALIGNMENT_COLUMNS]
    return markdown_table(["case", "metric", *(f"{c} (ours / paper)" for c in columns)], rows)


def efficiency_beside_paper(results: Mapping) -> str:
    """Table 2 beside the paper's (case 5): parameters updated, end-to-end runtime as a share
    of retraining's and online interaction steps, this run's / the paper's. Empty where the
    run has no case 5 costs."""
    efficiency = results["cases"].get(EFFICIENCY_CASE, {}).get("efficiency")
    if not efficiency:
        return ""
    rows = []
    for method, (params, runtime, steps) in PAPER_EFFICIENCY.items():
        ours = efficiency.get(method, {})
        rows.append(
            [
                method,
                _pair(ours.get("parameters_pct_of_downstream"), params, 3),
                _pair(ours.get("end_to_end_pct_of_retrain"), runtime, 2),
                _pair(ours.get("interaction_steps"), steps, 0),
            ]
        )
    headers = ["parameters (% of downstream)", "runtime % of retrain", "interaction steps"]
    return markdown_table([f"{EFFICIENCY_CASE}: method", *headers], rows)
