"""The presets hold every downstream setting, each read by exactly one of the settings."""

import inspect
from dataclasses import fields
from pathlib import Path

import pytest
import sac as script  # trainers/sac.py (pytest's pythonpath)
from omegaconf import OmegaConf

from torchrl_stitch.downstream import Downstream, TrainSettings
from torchrl_stitch.envs.driving_env import REWARD_SETTINGS
from torchrl_stitch.models.downstream import DownstreamConfig

ROOT = Path(__file__).resolve().parents[1]

FROM_THE_RUN = {
    "total_frames",  # the mode's budget (total_frames, retrain_frames or finetune_frames)
    "collector_backend",  # collector.*
    "num_workers",
    "collector_sync",
    "target_ds",  # the native stack's DS on the curve routes
    "seed",  # env.seed
    "latent_shape",  # what the env's perception writes
    "action",  # env.action
    "clock_steps",  # the env's time limit in decisions, where preset.sac.env.clock is true
}
"""Settings a run takes from its mode, its env and its collector, not from the preset."""


def composed(preset: str):
    """The preset as a trainer reads it: the base with the preset's own values on top."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        return compose("sac", overrides=[f"preset={preset}"]).preset


READERS = {
    "train": {f.name for f in fields(TrainSettings)} - FROM_THE_RUN,
    "model": {f.name for f in fields(DownstreamConfig)} - FROM_THE_RUN,
    "learning": set(inspect.signature(Downstream).parameters) - {"config", "action_spec", "device"},
    "env": {*REWARD_SETTINGS, "clock"},
    "run": {*script.BUDGETS.values(), "final_eval_routes"},
}
"""What reads each group of ``preset.sac``: every setting of each reader, nothing else."""


@pytest.mark.parametrize("preset", ["tiny", "quick", "full"])
def test_every_downstream_setting_is_in_every_preset_under_its_reader(preset):
    values = composed(preset).sac
    assert {group: set(values[group]) for group in values} == READERS


def test_a_key_its_reader_does_not_take_is_refused_naming_what_it_takes():
    cfg = OmegaConf.create({"preset": {"sac": {"train": {"polyak": 0.99, "batch_size": 8}}}})
    with pytest.raises(
        ValueError,
        match=r"train has keys TrainSettings does not read: \['polyak'\] \(it reads \[.*'batch_",
    ):
        script.preset_section(cfg, "train", TrainSettings)
    with pytest.raises(
        ValueError, match=r"preset.sac.learning has keys Downstream does not read: \['polyak'\]"
    ):
        script.preset_section(
            OmegaConf.create({"preset": {"sac": {"learning": {"polyak": 1}}}}),
            "learning",
            Downstream,
        )


def test_the_presets_reward_terms_are_the_training_envs_reward():
    from hydra import compose, initialize_config_dir

    overrides = [
        "preset=tiny",
        "env.transform=privileged",
        "preset.sac.env.collision_penalty=20",
        "preset.sac.env.ttc_penalty=2",
    ]
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        cfg = compose("sac", overrides=overrides)
    factory, _ = script.make_env_factory(cfg, routes="train")
    for env in (factory(), factory(privileged=True)):  # online steps and the demonstrations
        assert (env.base_env.collision_penalty, env.base_env.ttc_penalty) == (20.0, 2.0)


def test_the_code_defaults_are_the_base_presets():
    """Each downstream setting's default is the base preset's value (the recipe): a stack or
    a schedule built in code with no arguments is the full preset's."""
    base = OmegaConf.load(ROOT / "trainers" / "config" / "preset" / "base.yaml").sac
    defaults = {f.name: f.default for f in fields(TrainSettings) if f.name not in FROM_THE_RUN}
    defaults |= {f.name: f.default for f in fields(DownstreamConfig) if f.name not in FROM_THE_RUN}
    signature = inspect.signature(Downstream).parameters.values()
    defaults |= {p.name: p.default for p in signature if p.default is not inspect.Parameter.empty}
    defaults.pop("device")  # where it runs: not a setting of the recipe
    recipe = {k: v for group in ("train", "model", "learning") for k, v in base[group].items()}
    assert {k: recipe[k] for k in defaults} == defaults


def test_the_presets_state_only_what_differs_from_the_base():
    base = OmegaConf.load(ROOT / "trainers" / "config" / "preset" / "base.yaml")
    for name in ("quick", "tiny"):
        own = OmegaConf.load(ROOT / "trainers" / "config" / "preset" / f"{name}.yaml")
        assert list(own.defaults) == ["base", "_self_"]
        sections = {s: (own.get(s, {}), base[s]) for s in ("data", "perception", "experiment")}
        sections |= {f"sac.{g}": (v, base.sac[g]) for g, v in own.get("sac", {}).items()}
        for section, (values, of_base) in sections.items():
            same = [k for k, v in values.items() if v == of_base[k]]
            assert same == [], f"{name}.yaml restates the base's {section}: {same}"
