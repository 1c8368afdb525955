"""Any update by name or checkpoint: which dataset sides it reads, and how its stage is keyed."""

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_stitch import prerequisites
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.stages import Stage, stage_key
from torchrl_stitch.updates import perception_ref, resolve_update

ROOT = Path(__file__).resolve().parents[1]


def user_checkpoint(tmp_path, suite="suite2", kind="perception"):
    """A perception checkpoint outside the registry (its description is what is read)."""
    path = tmp_path / "mine" / "model"
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"kind": kind, "name": "mine", "config": {"suite": suite}}
    path.with_name("model.json").write_text(json.dumps(meta))
    path.with_name("model.safetensors").write_bytes(b"weights v1")
    return path


def test_registry_pairs_are_their_case_and_other_pairs_are_named_by_both():
    assert resolve_update("m2", "m1").name == "case1"
    update = resolve_update("m3", "m2")
    assert (update.name, update.source, update.target) == ("m3_to_m2", "m3", "m2")
    assert (update.source_side, update.target_side) == ("a", "a")
    assert resolve_update("m6", "m2").source_side == "b"  # suite2 is side b of sim


def test_a_user_checkpoint_reads_the_side_of_its_suite(tmp_path):
    path = user_checkpoint(tmp_path)
    ref = perception_ref(str(path))
    assert (ref.label, ref.suite, ref.model, ref.path) == ("mine_model", "suite2", None, path)
    update = resolve_update(str(path) + ".safetensors", "m1")
    assert update.name == "mine_model_to_m1" and update.source_side == "b"
    assert ref.checkpoint("runs/perception", "quick") == path


def test_bad_references_say_what_is_allowed(tmp_path):
    with pytest.raises(ValueError, match="neither a registry model .*m1.* nor a perception"):
        perception_ref("m42")
    with pytest.raises(ValueError, match="holds a 'stitcher' checkpoint"):
        perception_ref(str(user_checkpoint(tmp_path, kind="stitcher")))
    odd = user_checkpoint(tmp_path / "odd", suite="suite7")
    with pytest.raises(ValueError, match="needs a dataset with suite7/sim on one side"):
        resolve_update(str(odd), "m1")


def stitch_config(*overrides):
    register_resolvers()
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        return compose("stitch", overrides=list(overrides))


def test_a_checkpoint_stage_is_keyed_by_the_file_contents(tmp_path):
    path = user_checkpoint(tmp_path)
    cfg = stitch_config(f"source={path}")
    stage = prerequisites.stitch_stage(cfg, None, "linear", source=str(path), target="m1")
    assert stage.name == "stitch/mine_model_to_m1/linear"
    # the user's model is no stage; its pairs are encoded by a stage of the update's
    assert stage.needs == ["perception/m1", "encode/mine_model_to_m1", "collect/sim"]
    assert stage.output.name == "mine_model_to_m1_linear_quick_s0"
    assert cfg.run_dir.endswith(stage.output.name)  # the trainer writes where the stage says
    encode = prerequisites.encode_stage(cfg, None, source=str(path), target="m1")
    assert encode.name == "encode/mine_model_to_m1" and encode.output.name.endswith("_encoded")
    upstream = {n: "k" for n in stage.needs}
    before = stage_key(stage, upstream), stage_key(encode, upstream)
    path.with_name("model.safetensors").write_bytes(b"weights v2")
    after = stage_key(stage, upstream), stage_key(encode, upstream)
    assert after[0] != before[0] and after[1] != before[1]  # retrained: both are stale


def test_a_stage_without_files_keeps_its_key():
    import hashlib

    stage = Stage("s", "x.py", {"a": 1}, Path("out"))
    # the payload of a stage without files is the one every cached folder was keyed with
    payload = {"script": "x.py", "config": {"a": "1"}, "needs": {}}
    assert (
        stage_key(stage, {})
        == hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
    )


def test_a_policy_stitcher_needs_its_target_native_stack():
    cfg = stitch_config("stitcher=policy")
    stage = prerequisites.stitch_stage(cfg, "case5", "policy")
    assert "native/m1" in stage.needs
    assert stage.config["policy.lr"] == cfg.policy.lr  # its options are in its key
    assert "sac_root" in stage.paths
