"""The paper's figures beside a run's: the tables, and the figures' cases and metrics against
the registry's."""

from torchrl_stitch.registry import MODELS, get_case
from torchrl_stitch.report.paper import (
    PAPER_ALIGNMENT,
    PAPER_DS,
    PAPER_EFFICIENCY,
    alignment_beside_paper,
    driving_beside_paper,
    efficiency_beside_paper,
)


def _driving(ds, diff=None):
    d = {"ds": {"mean": ds}}
    if diff is not None:
        d["ds_minus_no_shift"] = {"mean": diff, "ci_low": diff - 2.0, "ci_high": diff + 2.0}
    return d


RESULTS = {
    "cases": {
        "case1": {
            "driving": {"no shift": _driving(92.5), "linear": _driving(90.0, -2.5)},
            "alignment": {"metric": "miou", "source_native": 0.9, "linear": 0.85},
        },
        "case5": {
            "driving": {"no shift": _driving(92.5), "no action": _driving(20.0, -72.5)},
            "efficiency": {
                "linear": {
                    "parameters_pct_of_downstream": 27.3,
                    "end_to_end_pct_of_retrain": 0.5,
                    "interaction_steps": 0,
                }
            },
        },
        "case9": {"driving": {"no shift": _driving(50.0)}},  # not a case of the paper
    }
}


def _rows(table: str) -> dict:
    return {tuple(r.split(" | ")[:2]): r for r in table.splitlines()[2:]}


def test_each_driven_case_sits_beside_the_papers_row_and_its_difference_to_no_shift():
    rows = _rows(driving_beside_paper(RESULTS))
    assert (
        rows["| case1", "linear"] == "| case1 | linear | 90.0 / 96.0 | -2.5 [-4.5, -0.5] | -2.6 |"
    )
    assert rows["| case1", "retrain"] == "| case1 | retrain | - / 99.1 | - | +0.5 |"
    assert rows["| case5", "no shift"] == "| case5 | no shift | 92.5 / 98.6 | - | - |"
    assert rows["| case5", "no action"].endswith("| -72.5 [-74.5, -70.5] | -83.3 |")
    assert not any(case == "| case9" for case, _ in rows)  # the paper drove no case 9
    assert driving_beside_paper({"cases": {"case2": {"driving": {}}}}) == ""


def test_alignment_and_costs_beside_the_papers_with_dashes_where_this_run_has_none():
    (row,) = alignment_beside_paper(RESULTS).splitlines()[2:]
    assert (
        row
        == "| case1 | miou | 0.900 / 0.586 | - / 0.593 | - / 0.203 | 0.850 / 0.567 | - / 0.563 |"
    )
    rows = _rows(efficiency_beside_paper(RESULTS))
    assert rows["| linear", "27.300 / 0.000"] == "| linear | 27.300 / 0.000 | 0.50 / 0.09 | 0 / 0 |"
    assert [method for method, _ in rows] == [f"| {m}" for m in PAPER_EFFICIENCY]
    assert efficiency_beside_paper({"cases": {"case1": {}}}) == ""


def test_the_papers_cases_and_metrics_are_the_registrys():
    for name in {*PAPER_DS, *PAPER_ALIGNMENT}:
        case = get_case(name)  # refused if the registry lacks it
        metric = MODELS[case.target].config.metric
        if name in PAPER_ALIGNMENT:
            assert PAPER_ALIGNMENT[name][0] == metric, name
    assert set(PAPER_DS) == {"case1", "case5", "case6"}  # the paper drove these three
