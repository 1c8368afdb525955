"""All nine perception presets train end to end (tiny sizes), resume, and reload."""

import json
import shutil

import pytest
import torch

from torchrl_stitch.data import collect_dataset
from torchrl_stitch.envs import BEV_CLASSES
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import DATASETS, MODELS
from torchrl_stitch.training.perception import train_perception


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, tiny_prerequisites):
    root = tmp_path_factory.mktemp("data")  # the session's sim dataset, copied: found current
    shutil.copytree(tiny_prerequisites / "data" / "sim_tiny", root / "sim_tiny")
    return {
        name: collect_dataset(DATASETS[name], root, "tiny", steps=90) for name in ("sim", "real")
    }


def train(name, datasets, run_dir, epochs=1, logger=None):
    spec = MODELS[name]
    return train_perception(
        spec.config,
        name,
        spec.seed,
        datasets[spec.dataset.name],
        spec.side,
        run_dir,
        epochs=epochs,
        batch_size=16,
        lr=2e-3,
        logger=logger,
    )


@pytest.mark.parametrize("name", list(MODELS))
def test_every_preset_trains(name, datasets, tmp_path):
    metrics = train(name, datasets, tmp_path)
    key = MODELS[name].config.metric
    assert key in metrics["test"] and len(metrics["loss_curve"]) == 1
    assert json.loads((tmp_path / "metrics.json").read_text())["model"] == name
    assert (tmp_path / "samples.png").stat().st_size > 0
    model, meta = load_perception(tmp_path / "model")
    assert meta["latent_shape"] == list(MODELS[name].config.latent_shape)
    assert meta["dataset"]["side"] == MODELS[name].side and meta["dataset"]["manifest_hash"]
    if MODELS[name].supervision == "bev":  # its loss's class weights, for stitchers trained on it
        assert len(meta["class_weights"]) == len(BEV_CLASSES)
        assert sum(meta["class_weights"]) / len(BEV_CLASSES) == pytest.approx(1.0)
    else:
        assert meta["class_weights"] is None


class KillAfterFirstEpoch:
    def log_scalar(self, *args, **kwargs):
        raise KeyboardInterrupt


def test_resume_after_a_kill_equals_an_uninterrupted_run(datasets, tmp_path):
    full = train("m1", datasets, tmp_path / "full", epochs=2)
    with pytest.raises(KeyboardInterrupt):
        train("m1", datasets, tmp_path / "part", epochs=2, logger=KillAfterFirstEpoch())
    resumed = train("m1", datasets, tmp_path / "part", epochs=2)
    assert resumed["loss_curve"] == pytest.approx(full["loss_curve"])
    a, _ = load_perception(tmp_path / "full" / "model")
    b, _ = load_perception(tmp_path / "part" / "model")
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        torch.testing.assert_close(x, y, msg=k)


def test_a_run_folder_of_other_settings_is_refused_naming_them(datasets, tmp_path):
    train("m1", datasets, tmp_path, epochs=1)
    with pytest.raises(ValueError, match="other settings \\(config: "):
        train("m3", datasets, tmp_path, epochs=1)
    with pytest.raises(
        ValueError, match="training: .*'epochs': 1.* in the checkpoint, .*'epochs': 2.* now"
    ):
        train("m1", datasets, tmp_path, epochs=2)


def test_bad_sizes(datasets, tmp_path):
    spec = MODELS["m1"]
    with pytest.raises(ValueError, match="must be positive"):
        train_perception(
            spec.config, "m1", 1, datasets["sim"], "a", tmp_path, epochs=0, batch_size=16, lr=1e-3
        )
    with pytest.raises(ValueError, match="too small"):
        train_perception(
            spec.config,
            "m1",
            1,
            datasets["sim"],
            "a",
            tmp_path,
            epochs=1,
            batch_size=10_000,
            lr=1e-3,
        )
