"""The experiment runner end to end on the tiny preset, and its cache."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_stitch.evaluation import read_gif
from torchrl_stitch.experiment import NO_ACTION, alignment_table, build_results

ROOT = Path(__file__).resolve().parents[1]
# tiny datasets have fewer pairs than a latent has inputs: the closed forms need a ridge
TINY = ["preset=tiny", "cases=[case1]", "extra_stitchers=[]", "ridge=1.0", "logger.backend=none"]


def experiment(root, *overrides):
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "trainers" / "experiment.py"),
            *TINY,
            f"root={root}",
            *overrides,
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = root / "experiment" / "tiny_discrete"
    return json.loads((report / "results.json").read_text()), report


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("experiment")
    results, report = experiment(root)
    return root, results, report


def test_runner_fills_the_three_tables_from_real_runs(first_run):
    root, results, report = first_run
    case = results["cases"]["case1"]
    assert list(case["driving"]) == ["no shift", NO_ACTION, "retrain", "finetune", "linear", "conv"]
    for method, row in case["driving"].items():
        assert row["ds"]["n"] == 2 and 0.0 <= row["ds"]["mean"] <= 100.0, method
        assert row["d_A"] is not None and row["d_A"] >= 0.0, method
    assert case["driving"]["no shift"]["d_A"] == 0.0
    # the rows are the stages' own measurements
    evals = json.loads(
        (root / "sac" / "m1_tiny_eval_stitched_m2_conv_s0" / "metrics.json").read_text()
    )
    assert case["driving"]["conv"]["ds"] == evals["driving"]["ds"]

    efficiency = case["efficiency"]
    assert efficiency["retrain"]["parameters_pct_of_downstream"] == 100.0
    assert efficiency["retrain"]["interaction_steps"] == 60
    assert efficiency["finetune"]["interaction_steps"] == 60
    assert (
        efficiency["retrain"]["runtime_s"] > 0
        and efficiency["retrain"]["runtime_s_pct_of_retrain"] == 100.0
    )
    for kind in ("linear", "conv"):
        assert efficiency[kind]["interaction_steps"] == 0
        assert 0 < efficiency[kind]["parameters_trained"]
        assert efficiency[kind]["runtime_s_pct_of_retrain"] > 0
    assert efficiency[NO_ACTION]["parameters_trained"] == 0
    # end to end, from the stages' own parts
    retrain = json.loads(
        (root / "sac" / "m1_tiny_retrain_direct_m2_s0" / "metrics.json").read_text()
    )
    assert efficiency["retrain"]["end_to_end"]["total_s"] == retrain["wall_time_s"]
    assert efficiency["retrain"]["end_to_end"]["total_s"] > efficiency["retrain"]["runtime_s"]
    assert efficiency["retrain"]["end_to_end_pct_of_retrain"] == 100.0
    manifest = json.loads((root / "data" / "sim_tiny" / "manifest.json").read_text())
    for kind in ("linear", "conv"):
        fit = json.loads((root / "stitch" / f"case1_{kind}_tiny" / "metrics.json").read_text())
        e2e = efficiency[kind]["end_to_end"]
        pairs = fit["n_pairs"]
        assert efficiency[kind]["expert_steps"] == pairs <= manifest["written"]
        assert e2e["collect_s"] == pytest.approx(
            manifest["collect_s"] * pairs / manifest["written"]
        )
        assert e2e["encode_s"] == fit["encode_s"] > 0 and e2e["fit_s"] == fit["fit_time_s"]
        assert e2e["total_s"] == pytest.approx(e2e["collect_s"] + e2e["encode_s"] + e2e["fit_s"])
        assert 0 < efficiency[kind]["end_to_end_pct_of_retrain"] < 100
        assert efficiency[kind]["peak_host_memory_gb"] == fit["fit_peak_host_memory_gb"] >= 0

    alignment = case["alignment"]
    assert alignment["metric"] == "miou"
    for key in ("source_native", "target_native", "direct", "linear", "conv"):
        assert 0.0 <= alignment[key] <= 1.0, key
    assert set(results["blind"]) == {"m1"}

    text = (report / "REPORT.md").read_text()
    for title in ("Table 1: driving", "Table 2: update efficiency", "Table 3: alignment"):
        assert title in text
    assert "preset `tiny`" in text.lower() and "torchrl 0.15" in text
    for path in results["figures"].values():
        assert (report / path).stat().st_size > 0
    assert "case1: learning curves of retraining and fine-tuning" in results["figures"]
    # the pipelines on video, one above the other, each its own stage's recording
    video = results["figures"][
        "case1: native / no action / linear / conv on the same route, one above the other"
    ]
    side_by_side = read_gif(report / video)
    alone = read_gif(root / "sac" / "m1_tiny_eval_direct_m2_s0" / "drive.gif")
    assert side_by_side[0].shape[0] == 4 * alone[0].shape[0]
    assert len(side_by_side) >= len(alone) > 1


def test_rerun_is_cached_and_a_change_reruns_only_its_stages(first_run):
    root, results, _ = first_run
    assert all(s["status"] == "ran" for s in results["meta"]["stages"])

    again, _ = experiment(root)
    assert {s["status"] for s in again["meta"]["stages"]} == {"cached"}
    assert again["cases"]["case1"]["driving"] == results["cases"]["case1"]["driving"]

    changed, _ = experiment(root, "conv.lr=0.002")
    ran = {s["name"] for s in changed["meta"]["stages"] if s["status"] == "ran"}
    assert ran == {"stitch/case1/conv", "eval/case1/conv"}


def test_bad_case_is_named(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "trainers" / "experiment.py"),
            "cases=[case9]",
            f"root={tmp_path}",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode != 0
    assert "unknown case 'case9'" in out.stderr


def test_alignment_only_case_reports_stitchers_that_do_not_apply():
    fit = {
        "decoder_metric": "map50",
        "alignment_table": {
            "source_native": 0.05,
            "target_native": 0.5,
            "direct": 0.0,
            "stitched": 0.3,
        },
        "alignment": {"cka_source_target": 0.8, "cka_stitched": 0.9},
    }
    results = build_results(
        {"stitch/case7/conv": fit},
        driven=[],
        aligned=["case7"],
        stitchers={"case7": ["conv"]},
        not_applicable={"case7": {"linear": "too large"}},
        baselines=[],
        blind=False,
    )
    case = results["cases"]["case7"]
    assert "driving" not in case and case["not_applicable"] == {"linear": "too large"}
    row = alignment_table(results, ["linear", "conv"]).splitlines()[-1]
    assert row.split(" | ")[4:9] == ["0.050", "0.500", "0.000", "n/a", "0.300"]
