"""The experiment runner end to end on the tiny preset, and its cache."""

import contextlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_stitch.evaluation import read_gif
from torchrl_stitch.launcher import run_captured
from torchrl_stitch.report import alignment_table, build_results, driving_table, unpaired_table
from torchrl_stitch.reporting import differing_figures
from torchrl_stitch.stage_names import NO_ACTION, method_stages, native_name, stitch_name
from torchrl_stitch.stages import code_commit

ROOT = Path(__file__).resolve().parents[1]
# tiny datasets have fewer pairs than a latent has inputs: the closed forms need a ridge
TINY = ["preset=tiny", "cases=[case1]", "extra_stitchers=[]", "ridge=1.0", "logger.backend=none"]
SYNCHRONOUS = "collector.backend=direct"  # the same weights collect the same steps, loaded or not


def experiment(root, *overrides):
    out = run_captured(
        [
            sys.executable,
            str(ROOT / "trainers" / "experiment.py"),
            *TINY,
            f"root={root}",
            *overrides,
        ],
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    report = root / "experiment" / "tiny_discrete"
    return json.loads((report / "results.json").read_text()), report


FIRST_RUN = pytest.mark.xdist_group("first_run")
"""The tests that read :func:`first_run`: one pytest-xdist worker runs them, so it runs once."""


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, tiny_prerequisites):
    root = tmp_path_factory.mktemp("experiment")
    for folder in ("data", "perception"):  # the session's tiny dataset and models, current
        shutil.copytree(tiny_prerequisites / folder, root / folder)
    results, report = experiment(root, SYNCHRONOUS)
    return root, results, report


@FIRST_RUN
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
    pooled, own = case["driving"]["conv"]["ds"], evals["driving"]["ds"]
    assert (pooled["mean"], pooled["n"]) == (own["mean"], own["n"])
    assert pooled["std"] == pytest.approx(own["std"])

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
    e2e = efficiency["retrain"]["end_to_end"]
    assert e2e == retrain["end_to_end"]
    parts = ("setup_s", "expert_demos_s", "training_s", "final_evaluation_s")
    assert e2e["total_s"] == pytest.approx(sum(e2e[k] for k in parts))
    assert e2e["expert_demos_s"] > 0 and retrain["expert_demo_steps"] > 0
    assert e2e["training_s"] >= retrain["training_time_s"] == efficiency["retrain"]["runtime_s"]
    assert e2e["total_s"] <= retrain["wall_time_s"]  # not its prerequisites, not start-up
    assert efficiency["retrain"]["end_to_end_pct_of_retrain"] == 100.0
    manifest = json.loads((root / "data" / "sim_tiny" / "manifest.json").read_text())
    for kind in ("linear", "conv"):
        fit = json.loads((root / "stitch" / f"case1_{kind}_tiny_s0" / "metrics.json").read_text())
        e2e = efficiency[kind]["end_to_end"]
        pairs = fit["n_pairs"]
        assert efficiency[kind]["expert_steps"] == pairs <= manifest["written"]
        assert e2e["collect_s"] == pytest.approx(
            manifest["collect_s"] * pairs / manifest["written"]
        )
        assert e2e["encode_s"] == fit["encode_s"] > 0 and e2e["fit_s"] == fit["fit_time_s"]
        assert e2e["total_s"] == pytest.approx(e2e["collect_s"] + e2e["encode_s"] + e2e["fit_s"])
        assert efficiency[kind]["end_to_end_pct_of_retrain"] > 0  # (no bound: timings)
        assert efficiency[kind]["peak_host_memory_gb"] == fit["fit_peak_host_memory_gb"] >= 0

    alignment = case["alignment"]
    assert alignment["metric"] == "miou"
    for key in ("source_native", "target_native", "direct", "linear", "conv"):
        assert 0.0 <= alignment[key] <= 1.0, key
    assert set(results["blind"]) == {"m1"}

    text = (report / "REPORT.md").read_text()
    for title in ("Table 1: driving", "Table 2: update efficiency", "Table 3: alignment"):
        assert title in text
    assert "## Beside the paper" in text and "| case1 | linear |" in text.split("Beside")[1]
    assert "preset `tiny`" in text.lower() and "torchrl 0.15" in text
    assert results["meta"]["overrides"][: len(TINY)] == TINY  # what a rerun of it passes
    assert f"Made by `python trainers/experiment.py {' '.join(TINY[:1])} " in text
    for path in results["figures"].values():
        assert (report / path).stat().st_size > 0
    assert "case1: learning curves of retraining and fine-tuning" in results["figures"]
    assert (
        "case1: target decoder metric against the stitchers' optimiser steps" in results["figures"]
    )
    assert list(case["fit_curves"]) == ["conv"] and case["fit_curves"]["conv"]["0"][0]["step"] == 0
    # each point's map, kept by the stitch stage, read through the native stack: d_A by step
    curve = case["fit_curves"]["conv"]["0"]
    assert all(0.0 <= p["d_A"] <= 1.0 for p in curve)
    assert curve[-1]["d_A"] == pytest.approx(case["driving"]["conv"]["d_A"])  # the fitted map
    # the pipelines on video, one above the other, each its own stage's recording
    video = results["figures"][
        "case1: native / no action / linear / conv on the same route, one above the other"
    ]
    side_by_side = read_gif(report / video)
    alone = read_gif(root / "sac" / "m1_tiny_eval_direct_m2_s0" / "drive.gif")
    assert side_by_side[0].shape[0] == 4 * alone[0].shape[0]
    assert len(side_by_side) >= len(alone) > 1


@FIRST_RUN
def test_rerun_is_cached_and_a_change_reruns_only_its_stages(first_run):
    root, results, _ = first_run
    prebuilt = ("collect/", "perception/")  # copied in, current: the rest ran here
    statuses = {s["name"]: s["status"] for s in results["meta"]["stages"]}
    assert statuses == {n: "cached" if n.startswith(prebuilt) else "ran" for n in statuses}
    assert {"collect/sim", "perception/m1", "perception/m2"} <= set(statuses)

    again, _ = experiment(root)
    assert {s["status"] for s in again["meta"]["stages"]} == {"cached"}
    assert again["cases"]["case1"]["driving"] == results["cases"]["case1"]["driving"]

    command = [sys.executable, str(ROOT / "trainers" / "experiment.py"), *TINY, f"root={root}"]
    planned = run_captured([*command, "conv.lr=0.002", "plan=true"], cwd=ROOT).stdout.splitlines()
    assert {"stale   stitch/case1/conv", "stale   eval/case1/conv"} <= set(planned)
    assert sum(line.startswith("cached ") for line in planned) == len(again["meta"]["stages"]) - 2
    changed, _ = experiment(root, "conv.lr=0.002")
    ran = {s["name"] for s in changed["meta"]["stages"] if s["status"] == "ran"}
    assert ran == {"stitch/case1/conv", "eval/case1/conv"}

    # one version of the code made every stage; a stage of another is refused unless allowed
    assert list(changed["meta"]["commits"]) == [code_commit(ROOT / "trainers")]
    record = root / "sac" / "m1_tiny_train_native_s0" / "stage.json"
    record.write_text(json.dumps({**json.loads(record.read_text()), "commit": "0" * 40}))
    refused = run_captured([*command, "conv.lr=0.002"], cwd=ROOT)
    assert refused.returncode != 0
    assert "would mix the results of 2 versions of the code" in refused.stderr
    assert f"{'0' * 40}: native/m1" in refused.stderr
    mixed, report = experiment(root, "conv.lr=0.002", "allow_mixed=true")
    assert mixed["meta"]["commits"]["0" * 40] == 1
    assert f"{'0' * 40} (1 stages)" in (report / "REPORT.md").read_text()


def test_bad_case_is_named(tmp_path):
    out = run_captured(
        [
            sys.executable,
            str(ROOT / "trainers" / "experiment.py"),
            "cases=[case9]",
            f"root={tmp_path}",
        ],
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
        baselines={},
        blind=False,
    )
    case = results["cases"]["case7"]
    assert "driving" not in case and case["not_applicable"] == {"linear": "too large"}
    row = alignment_table(results, ["linear", "conv"]).splitlines()[-1]
    assert row.split(" | ")[4:9] == ["0.050", "0.500", "0.000", "n/a", "0.300"]


def drive(seed: int, ds: list[float], d_a: float | None = 0.5) -> dict:
    """A downstream stage's metrics.json, as much as the tables read, on routes 0, 1, ..."""
    routes = [{"route_seed": r, "ds": v, "rc": v} for r, v in enumerate(ds)]
    per_km = {"collision": 1.0 + seed, "timeout": 0.0}
    return {
        "config": {"env": {"seed": seed}, "run_dir": f"runs/sac/run_s{seed}"},
        "driving": {"routes": routes, "infractions_per_km": per_km},
        "d_A": None if d_a is None else {"total_variation": d_a},
        "interaction_steps": 100,
        "training_time_s": 10.0 + seed,
        "wall_time_s": 20.0 + seed,
        "learning_curve": [],
        "parameters_updated": 1000,
        "parameters_updated_pct": 100.0,
        "peak_host_memory_gb": 1.0,
        "peak_cuda_memory_gb": None,
        "frames_to_90pct_native": None,
        "downstream_parameters": 1000,
        "expert_demo_steps": 50,
        "end_to_end": {"total_s": 20.0 + seed},
    }


def fitted(seed: int, miou: float) -> dict:
    return {
        "decoder_metric": "miou",
        "alignment_table": {
            "source_native": 0.9,
            "target_native": 0.9,
            "direct": 0.2,
            "stitched": miou,
        },
        "alignment": {"cka_source_target": 0.8, "cka_stitched": 0.9},
        "stitcher_parameters": 10,
        "fit_peak_host_memory_gb": 0.1,
        "fit_time_s": 1.0 + seed,
        "encode_s": 2.0,
        "pairs_cost": {"expert_steps": 64, "collect_s": 3.0},
    }


def test_seeds_pool_into_the_tables_as_computed_by_hand():
    per_seed = {  # no shift and linear on 2 seeds x 3 routes
        0: {"no shift": [80, 90, 100], "no action": [20, 30, 40], "linear": [70, 90, 100]},
        1: {"no shift": [60, 90, 90], "no action": [10, 30, 20], "linear": [60, 60, 90]},
    }
    metrics = {}
    for seed, scores in per_seed.items():
        for method, stage in method_stages("case1", ["linear"], [], seed).items():
            d_a = 0.0 if method == "no shift" else 0.2 + seed / 10
            metrics[stage] = drive(seed, scores[method], d_a)
        metrics[stitch_name("case1", "linear", seed)] = fitted(seed, 0.8 + seed / 10)
    results = build_results(
        metrics, ["case1"], ["case1"], {"case1": ["linear"]}, {}, {"case1": []}, False, [0, 1]
    )
    linear = results["cases"]["case1"]["driving"]["linear"]
    assert linear["ds"]["mean"] == pytest.approx(470 / 6) and linear["ds"]["n"] == 6
    assert linear["ds_by_seed"] == {"0": pytest.approx(260 / 3), "1": pytest.approx(70.0)}
    assert linear["ds"]["ci"]["seeds"] == 2 and linear["ds"]["ci"]["routes"] == 3
    assert linear["d_A"] == pytest.approx(0.25)  # mean of 0.2 and 0.3
    # paired on (seed, route): -10, 0, 0, 0, -30, 0 -> -40 / 6
    assert linear["ds_minus_no_shift"]["mean"] == pytest.approx(-40 / 6)
    assert results["cases"]["case1"]["alignment"]["linear"] == pytest.approx(0.85)
    cost = results["cases"]["case1"]["efficiency"]["linear"]
    assert cost["runtime_s"] == pytest.approx(1.5)  # fits of 1 s and 2 s
    assert cost["end_to_end"]["total_s"] == pytest.approx(3.0 + 2.0 + 1.5)
    assert cost["parameters_trained"] == 10
    assert results["native"]["m1"]["ds"]["mean"] == pytest.approx(510 / 6)
    assert results["native"]["m1"]["training_time_s"] == pytest.approx(10.5)
    assert "| case1 | linear |" in driving_table(results)


def test_an_unpaired_row_is_paired_to_linear_on_the_same_routes():
    scores = {
        "no shift": [80, 90, 100],
        "no action": [20, 30, 40],
        "linear": [70, 90, 100],
        "moments": [60, 90, 70],
        "decoder_pseudo": [70, 100, 100],
    }
    kinds = ["linear", "moments", "decoder_pseudo"]
    metrics = {
        stage: drive(0, scores[m]) for m, stage in method_stages("case1", kinds, [], 0).items()
    }
    for kind in kinds:
        metrics[stitch_name("case1", kind, 0)] = fitted(0, 0.8)
    sides = {"new": 3, "old": 4, "new_frames": 300, "old_frames": 400}
    for kind in ("moments", "decoder_pseudo"):
        metrics[stitch_name("case1", kind, 0)]["unpaired"] = sides
    results = build_results(
        metrics, ["case1"], ["case1"], {"case1": kinds}, {}, {"case1": []}, False
    )
    case = results["cases"]["case1"]
    # the old side is read by moments only (decoder_pseudo reads no old latent)
    assert case["unpaired"] == {
        "moments": {"new_frames": 300, "old_frames": 400},
        "decoder_pseudo": {"new_frames": 300, "old_frames": None},
    }
    moments = case["driving"]["moments"]
    assert moments["ds_minus_linear"]["mean"] == pytest.approx(-40 / 3)  # -10, 0, -30
    assert moments["ds_minus_no_shift"]["mean"] == pytest.approx(-50 / 3)  # -20, 0, -30
    assert case["driving"]["decoder_pseudo"]["ds_minus_linear"]["mean"] == pytest.approx(10 / 3)
    assert "ds_minus_linear" not in case["driving"]["linear"]
    rows = {r.split(" | ")[1]: r.split(" | ") for r in unpaired_table(results).splitlines()[2:]}
    assert list(rows) == ["moments", "decoder_pseudo"]
    assert rows["moments"][4].startswith("-13.3 [") and rows["moments"][-2:] == ["300", "400 |"]
    assert rows["decoder_pseudo"][-1] == "- |"
    assert unpaired_table(build_results(
        metrics, ["case1"], ["case1"], {"case1": ["linear"]}, {}, {"case1": []}, False
    )) == ""  # fmt: skip


def test_a_row_read_from_the_ledger_is_marked():
    kinds = ["linear"]
    metrics = {
        s: drive(0, [80, 90]) for s in method_stages("case1", kinds, ["retrain"], 0).values()
    }
    metrics[stitch_name("case1", "linear", 0)] = fitted(0, 0.8)
    restored = {method_stages("case1", [], ["retrain"], 0)["retrain"]}
    results = build_results(
        metrics, ["case1"], ["case1"], {"case1": kinds}, {}, {"case1": ["retrain"]}, False,
        restored=restored,
    )  # fmt: skip
    driving = results["cases"]["case1"]["driving"]
    assert [m for m, d in driving.items() if d.get("restored")] == ["retrain"]
    methods = [row.split(" | ")[1] for row in driving_table(results).splitlines()[2:]]
    assert methods == ["no shift", NO_ACTION, "retrain (ledger)", "linear"]


def test_bad_baselines_from_is_named(tmp_path):
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=["preset=tiny", "baselines_from=wishful"])
    with pytest.raises(ValueError, match=r"unknown baselines_from 'wishful'; valid: \['run',"):
        runner.check_cfg(cfg)


def test_restore_only_without_restore_is_refused():
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=["preset=tiny", "restore_only=true", "restore=false"])
    with pytest.raises(ValueError, match=r"restore_only=true .* needs restore=true"):
        runner.check_cfg(cfg)


def test_rerun_without_restore_is_refused():
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=["preset=tiny", "rerun=[eval/*]", "restore=false"])
    with pytest.raises(ValueError, match=r"rerun= compares .* needs restore=true"):
        runner.check_cfg(cfg)


def test_restored_rows_are_marked_beside_rows_run_here_and_none_in_a_wholly_restored_report():
    import experiment as runner  # trainers/experiment.py

    from torchrl_stitch.stages import Outcome

    def outcomes(*statuses):
        return [Outcome(f"s{i}", "k", s, 0.0, "out", None) for i, s in enumerate(statuses)]

    assert runner.marked_restored(outcomes("restored", "ran", "cached")) == {"s0"}
    assert runner.marked_restored(outcomes("restored", "restored")) == set()


def test_a_case_s_video_stacks_the_native_stack_no_action_and_the_paper_s_stitchers():
    """Of the full preset's 14 kinds, the video stacks linear and conv under the native stack
    and the update as it is; the other kinds' drives keep their own recordings."""
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=["preset=full"])
    kinds = runner.case_stitchers(cfg, "case1")[0]
    assert len(kinds) > 10 and {"procrustes", "world_model"} <= set(kinds)
    clips = runner.video_clips(cfg, "case1", "m1", kinds, 0)
    assert clips == {
        "native": "record/m1",
        NO_ACTION: "eval/case1/direct",
        "linear": "eval/case1/linear",
        "conv": "eval/case1/conv",
    }


def test_two_runs_of_one_seed_in_a_row_are_refused_naming_both():
    metrics = {}
    for seed in (0, 1):
        for stage in method_stages("case1", ["linear"], [], seed).values():
            metrics[stage] = drive(0, [80, 90])  # seed 1's stages hold seed 0's runs
            metrics[stage]["config"]["run_dir"] = f"runs/{stage}"
        metrics[stitch_name("case1", "linear", seed)] = fitted(seed, 0.8)
    both = "runs/native/m1 and runs/native/m1/s1"
    with pytest.raises(ValueError, match=f"two runs drove env seed 0 for one pipeline, {both}"):
        build_results(
            metrics, ["case1"], ["case1"], {"case1": ["linear"]}, {}, {"case1": []}, False, [0, 1]
        )


def test_baselines_on_fewer_seeds_pool_and_pair_on_their_own_seeds():
    per_seed = {  # retrain on seed 1 only; the other rows on both seeds
        0: {"no shift": [80, 90, 100], "no action": [20, 30, 40], "linear": [70, 90, 100]},
        1: {"no shift": [60, 90, 90], "no action": [10, 30, 20], "linear": [60, 60, 90]},
    }
    metrics = {}
    for seed, scores in per_seed.items():
        for method, stage in method_stages("case1", ["linear"], [], seed).items():
            metrics[stage] = drive(seed, scores[method])
        metrics[stitch_name("case1", "linear", seed)] = fitted(seed, 0.8)
    metrics[method_stages("case1", [], ["retrain"], 1)["retrain"]] = drive(1, [70, 100, 90])
    results = build_results(
        metrics, ["case1"], ["case1"], {"case1": ["linear"]}, {}, {"case1": ["retrain"]},
        False, [0, 1], baseline_seeds=[1],
    )  # fmt: skip
    driving = results["cases"]["case1"]["driving"]
    assert list(driving) == ["no shift", "no action", "retrain", "linear"]
    retrain = driving["retrain"]
    assert retrain["ds"]["mean"] == pytest.approx(260 / 3) and retrain["ds"]["ci"]["seeds"] == 1
    # paired to seed 1's no shift only: +10, +10, 0
    assert retrain["ds_minus_no_shift"]["mean"] == pytest.approx(20 / 3)
    assert driving["linear"]["ds"]["n"] == 6  # the stitched rows keep both seeds
    cost = results["cases"]["case1"]["efficiency"]
    assert list(cost) == ["no action", "retrain", "linear"]
    assert cost["retrain"]["runtime_s"] == pytest.approx(11.0)  # seed 1's training
    # the linear fits' mean (1 s, 2 s) against seed 1's retraining
    assert cost["linear"]["runtime_s_pct_of_retrain"] == pytest.approx(100 * 1.5 / 11.0)
    assert results["baseline_seeds"] == [1]


def test_baseline_seeds_choose_which_seeds_retrain(tmp_path):
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    overrides = ["preset=tiny", "cases=[case1]", "seeds=[0,1]", f"root={tmp_path}"]
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=[*overrides, "baseline_seeds=[1]"])
        bad = compose("experiment", overrides=[*overrides, "baseline_seeds=[2]"])
    runner.check_cfg(cfg)
    with pytest.raises(ValueError, match=r"baseline_seeds must list distinct seeds out of"):
        runner.check_cfg(bad)
    names = [s.name for s in runner.make_stages(cfg, ["case1"], ["case1"])]
    assert [n for n in names if n.startswith(("retrain/", "finetune/"))] == [
        "retrain/case1/s1",
        "finetune/case1/s1",
    ]
    assert "eval/case1/linear" in names and "eval/case1/linear/s1" in names


def test_every_seed_gets_its_own_stages(tmp_path):
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    overrides = ["preset=tiny", "cases=[case1]", "seeds=[0,1]", f"root={tmp_path}"]
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=overrides)
    stages = {s.name: s for s in runner.make_stages(cfg, ["case1"], ["case1"])}
    kinds = runner.case_stitchers(cfg, "case1")[0]
    for seed in (0, 1):
        names = method_stages("case1", kinds, runner.case_baselines(cfg, "case1"), seed)
        fit = stages[stitch_name("case1", "linear", seed)]
        assert fit.config["seed"] == seed
        for method, name in names.items():
            assert stages[name].config["env.seed"] == seed, method
        assert fit.name in stages[names["linear"]].needs
        assert native_name("m1", seed) in stages[names["retrain"]].needs
        assert ("record" in stages[names["linear"]].config) == (seed == 0)  # videos: one seed
    outputs = [s.output for s in stages.values()]
    assert len(set(outputs)) == len(outputs)  # no two stages share a folder


def test_baselines_run_only_for_baseline_cases_and_after_every_stitched_row(tmp_path):
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    overrides = [
        "preset=tiny",
        "cases=[case1,case2]",
        "baseline_cases=[case1]",
        "seeds=[0,1]",
        f"root={tmp_path}",
    ]
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=overrides)
        full = compose("experiment", overrides=["preset=full"])
        with pytest.raises(ValueError, match=r"baseline_cases \['case6'\] are not driven"):
            runner.check_cfg(
                compose("experiment", overrides=[*overrides, "baseline_cases=[case6]"])
            )
    names = [s.name for s in runner.make_stages(cfg, ["case1", "case2"], ["case1", "case2"])]
    baselines = [n for n in names if n.startswith(("retrain/", "finetune/"))]
    assert baselines == [  # seed by seed, none for case2
        "retrain/case1",
        "finetune/case1",
        "retrain/case1/s1",
        "finetune/case1/s1",
    ]
    first_baseline = names.index(baselines[0])
    assert all(not n.startswith("eval/") for n in names[first_baseline:])  # long runs last
    # the full preset names the paper's set: cases 1, 5, 6 with baselines, 2-4 stitched only
    assert list(full.cases) == ["case1", "case2", "case3", "case4", "case5", "case6"]
    assert [c for c in full.cases if runner.case_baselines(full, c)] == ["case1", "case5", "case6"]
    assert len(full.alignment_cases) == 7 and list(full.seeds) == [0, 1, 2]


def within(tree, keys):
    """``tree`` cut to the keys of ``keys``, level by level."""
    if isinstance(keys, dict):
        return {k: within(tree[k], v) for k, v in keys.items()}
    return tree


@contextlib.contextmanager
def cores_loaded():
    """Another process busy for as long as the block runs: a loaded machine (at the lowest
    priority, so that the run it loads still ends: Ray's workers run niced)."""
    hog = subprocess.Popen([sys.executable, "-c", "import os\nos.nice(19)\nwhile True: pass"])
    try:
        yield
    finally:
        hog.kill()
        hog.wait()


@FIRST_RUN
def test_a_run_on_ray_on_a_loaded_machine_gives_the_quiet_serial_runs_figures(
    first_run, tmp_path, tiny_prerequisites
):
    """The demo's pipelines (no shift, no action, the stitchers, the blind control; no
    retraining) with a synchronous collector, as Ray tasks while another process loads the
    cores, from the first run's native stack (as the demo starts from the shipped one): every
    figure of their rows equals the quiet serial first run's (the seconds and memory apart),
    so a table does not depend on the executor or on the machine's load."""
    pytest.importorskip("ray")
    demo = ["baselines=[]", "record_routes=[]", SYNCHRONOUS, "executor=ray"]
    demo.append("allow_mixed=true")  # as the demo's: the native stage records its own commit
    for folder in ("data", "perception"):
        shutil.copytree(tiny_prerequisites / folder, tmp_path / folder)
    native = Path("sac") / "m1_tiny_train_native_s0"
    shutil.copytree(first_run[0] / native, tmp_path / native)
    with cores_loaded():
        loaded, _ = experiment(tmp_path, *demo)
    statuses = {s["name"]: s["status"] for s in loaded["meta"]["stages"]}
    assert statuses.pop("native/m1") == "cached"
    assert {v for k, v in statuses.items() if k.startswith(("stitch/", "eval/"))} == {"ran"}
    quiet = first_run[1]
    case = loaded["cases"]["case1"]
    assert list(case["driving"]) == ["no shift", NO_ACTION, "linear", "conv"]
    for method, row in case["driving"].items():
        assert differing_figures(row, quiet["cases"]["case1"]["driving"][method])[1] == [], method
    assert case["alignment"] == within(quiet["cases"]["case1"]["alignment"], case["alignment"])
    assert differing_figures(loaded["blind"], quiet["blind"])[1] == []


def test_with_no_shipped_model_the_fallback_runs_instead_and_says_so_first(
    tmp_path, tiny_prerequisites
):
    """fallback= (the demo's: the quick preset) runs when a perception model or a native stack
    would train here; the first line says so and names them. Here the fallback only plans."""
    import experiment as runner  # trainers/experiment.py
    from hydra import compose, initialize_config_dir

    from torchrl_stitch import prerequisites

    for folder in ("data", "perception"):  # the perception models: cached; the native: not
        shutil.copytree(tiny_prerequisites / folder, tmp_path / folder)
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=[*TINY, f"root={tmp_path}"])
    stages = runner.make_stages(cfg, ["case1"], ["case1"])
    assert prerequisites.hubs_to_train(stages) == ["native/m1"]
    out = run_captured(
        [
            sys.executable,
            str(ROOT / "trainers" / "experiment.py"),
            *TINY,
            f"root={tmp_path}",
            'fallback=["plan=true"]',
            "baselines_from=ledger",  # (the ledger holds no tiny baseline: said after the first)
        ],
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    first, *planned = out.stdout.splitlines()
    assert first.startswith("No shipped model matches this recipe (native/m1 would train here)")
    assert "running plan=true instead" in first and "new     native/m1" in planned
    assert not (tmp_path / "sac").exists()  # the fallback planned: nothing ran
