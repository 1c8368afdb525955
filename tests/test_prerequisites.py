"""The one build path: what a trainer's run needs, keyed so nothing stale is reused."""

import dataclasses
from pathlib import Path

import sac as script  # trainers/sac.py (pytest's pythonpath)
import stitch as stitch_script  # trainers/stitch.py
from hydra import compose, initialize_config_dir

from torchrl_stitch import prerequisites
from torchrl_stitch.stages import order, stage_key

ROOT = Path(__file__).resolve().parents[1]


def sac_config(*overrides):
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        return compose("sac", overrides=list(overrides))


def test_a_stitcher_is_built_from_the_options_its_stage_key_names():
    """The stitch trainer's constructor options and the stage's overrides come from one
    place: the kind's ``options_group`` (or the top-level ``ridge``), nulls left to the kind."""
    from torchrl_stitch.stitching import STITCHERS, make_stitcher

    overrides = {}
    for kind in set(STITCHERS) - {"chain"}:
        with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
            cfg = compose("stitch", overrides=[f"stitcher={kind}", "seed=3", "world_model.lr=0.01"])
        options = stitch_script.make_options(cfg)
        overrides[kind] = prerequisites.stitcher_options(cfg, kind)
        named = {k.rsplit(".", 1)[-1]: v for k, v in overrides[kind].items()}
        assert {k: v for k, v in named.items() if v is not None} == {
            k: v for k, v in options.items() if k != "seed"
        }, kind
        make_stitcher(kind, (8, 2, 2), (8, 2, 2), **options)  # every option is the kind's
        assert options.get("seed", 3) == 3, kind
    assert overrides["world_model"]["world_model.lr"] == 0.01
    assert set(overrides["linear"]) == {"ridge"} and overrides["procrustes"] == {}
    assert "conv.align_weight" in overrides["conv"]
    assert "conv.align_weight" not in overrides["decoder_pseudo"]
    assert overrides["policy"]["policy.lr"] is None  # null in the key: the kind's own default


def test_another_scenario_is_another_native_stack_and_another_folder():
    merge = sac_config("env.transform=stitched")
    highway = sac_config("env.transform=stitched", "env.scenario=highway")
    stacks = [prerequisites.native_stage(c, "m1") for c in (merge, highway)]
    assert "env.scenario" not in stacks[0].config  # the headline scenario keeps its keys
    assert stacks[1].config["env.scenario"] == "highway"
    upstream = {name: "same inputs" for name in stacks[0].needs}
    assert stage_key(stacks[0], upstream) != stage_key(stacks[1], upstream)
    assert stacks[0].output != stacks[1].output
    assert stacks[1].output.name == "m1_quick_train_native_s0_highway"
    assert merge.run_dir.endswith("m1_quick_eval_stitched_m6_linear_s0")
    assert highway.run_dir.endswith("m1_quick_eval_stitched_m6_linear_s0_highway")
    # the stack a stitched run evaluates is the native stack of its own scenario
    assert script.native_path(highway).parent == stacks[1].output


def test_a_given_stitcher_checkpoint_gets_a_folder_of_its_own():
    own = sac_config("env.transform=stitched")
    given = sac_config("env.transform=stitched", "stitcher_checkpoint=/somewhere/stitcher")
    chain = sac_config("env.transform=stitched", "stitcher_checkpoint=[/a/stitcher,/b/stitcher]")
    assert own.run_dir.endswith("m1_quick_eval_stitched_m6_linear_s0")
    assert "_stitched_m6_file_" in given.run_dir and "_stitched_m6_file_" in chain.run_dir
    assert len({own.run_dir, given.run_dir, chain.run_dir}) == 3


def test_a_trainer_given_only_perception_stages_gets_each_model_s_own_dataset():
    # trainers/stitch.py hands its source's and target's perception stages; m8 (case 6's
    # source) trains on the real-domain dataset, which no case pairs on
    cfg = sac_config()
    graph = prerequisites.with_prerequisites(
        cfg, [prerequisites.perception_stage(cfg, m) for m in ("m8", "m6")]
    )
    assert [s.name for s in order(graph)] == [
        "collect/real",
        "collect/sim",
        "perception/m8",
        "perception/m6",
    ]


def test_a_tightened_route_makes_the_datasets_and_the_stacks_stale(monkeypatch):
    from torchrl_stitch.envs import SCENARIOS, vary_scenario

    cfg = sac_config("env.transform=native")
    stages = [prerequisites.dataset_stage(cfg, "sim"), prerequisites.native_stage(cfg, "m1")]
    upstream = {name: "same inputs" for s in stages for name in s.needs}
    before = [stage_key(s, upstream) for s in stages]
    tighter = vary_scenario("merge", {"time_limit_s": SCENARIOS["merge"].time_limit_s - 1.0})
    monkeypatch.setitem(SCENARIOS, "merge", tighter)
    after = [
        stage_key(s, upstream)
        for s in (prerequisites.dataset_stage(cfg, "sim"), prerequisites.native_stage(cfg, "m1"))
    ]
    assert all(b != a for b, a in zip(before, after, strict=True))
    # hashed, never passed: the command is the one the stage had without them
    bare = dataclasses.replace(stages[0], definitions={})
    assert stages[0].definitions and bare.command() == stages[0].command()


def keys(stages):
    """Each stage's key, its needs' keys in: the graph's own keying."""
    out = {}
    for stage in order(stages):
        out[stage.name] = stage_key(stage, {n: out[n] for n in stage.needs})
    return out


def test_a_paired_dataset_of_its_own_leaves_the_perception_and_the_stacks_alone():
    """pairs_steps=N: the stitchers, the frozen evaluations (d_A, the blind control) read a
    dataset of N rows, its own stage and folder; the perception models, the native stack and
    every training keep their keys."""
    stages = {}
    for pairs in ("null", "500", "6000"):  # 6000: the preset's own size, its own dataset
        cfg = sac_config(
            "preset=full", "mode=eval", "env.transform=stitched", f"pairs_steps={pairs}"
        )
        graph = prerequisites.with_prerequisites(cfg, script.prerequisite_stages(cfg))
        graph.append(
            prerequisites.downstream_stage(cfg, "retrain/case5", "retrain", "direct", "m1", "m6")
        )
        graph.append(prerequisites.downstream_stage(cfg, "blind/m1", "eval", "blind", "m1"))
        stages[pairs] = graph
    plain, own, same = (keys(stages[p]) for p in ("null", "500", "6000"))
    assert same == plain
    assert set(own) == set(plain) | {"collect/sim_500steps"}
    for name in ("collect/sim", "perception/m1", "perception/m6", "native/m1", "retrain/case5"):
        assert own[name] == plain[name], name
    by_name = {s.name: s for s in stages["500"]}
    for name in ("encode/case5", "stitch/case5/linear", "blind/m1"):
        assert own[name] != plain[name], name
        assert "collect/sim_500steps" in by_name[name].needs, name
        assert by_name[name].config["pairs_steps"] == 500, name
    assert by_name["collect/sim_500steps"].config["steps"] == 500
    assert by_name["collect/sim_500steps"].output.name == "sim_full_500steps"
