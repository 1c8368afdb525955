"""The stitch trainer on tiny models: the alignment table is filled from real runs."""

import json

import pytest
import torch

from torchrl_stitch.layout import perception_dir
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import CASES, MODELS
from torchrl_stitch.stitching import stitcher_class
from torchrl_stitch.training.perception import train_perception
from torchrl_stitch.training.stitch import HostMemoryPeak, stitch_case
from torchrl_stitch.transforms import StitchTransform

TINY = {"steps": 90, "epochs": 1, "batch_size": 16, "lr": 2e-3}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("stitch")


def checkpoint(root, name):
    """A tiny perception model, trained once per module."""
    spec, run_dir = MODELS[name], perception_dir(root / "perception", name, "tiny")
    if not (run_dir / "model.safetensors").exists():
        dataset = spec.dataset.collect(root / "data", "tiny", TINY["steps"])
        train_perception(
            spec.config,
            name,
            spec.seed,
            dataset,
            spec.side,
            run_dir,
            epochs=TINY["epochs"],
            batch_size=TINY["batch_size"],
            lr=TINY["lr"],
        )
    return run_dir / "model"


@pytest.mark.parametrize(
    "case, kind",
    [
        ("case1", "linear"),
        ("case1", "conv"),
        ("case1", "conv_ls"),
        ("case5", "procrustes"),
        ("case7", "spatial_linear"),
        ("case7", "conv"),
    ],
)
@pytest.mark.filterwarnings("ignore:underdetermined affine fit")
def test_stitch_case_fills_the_alignment_table(root, case, kind):
    spec = CASES[case]
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    dataset = spec.dataset.collect(root / "data", "tiny", TINY["steps"])
    run_dir = root / f"{case}_{kind}"
    conv = {"epochs": 1, "batch_size": 6}
    options = {"conv": conv, "conv_ls": conv, "linear": {"ridge": 1.0}}.get(kind, {})
    metrics = stitch_case(
        spec, kind, options, src, tgt, dataset, run_dir, n_pairs=64, downstream_parameters=1000
    )
    table = metrics["alignment_table"]
    assert metrics["decoder_metric"] == ("map50" if case == "case7" else "miou")
    assert table["target_native"] is not None and table["stitched"] is not None
    assert table["direct"] is not None  # every case pairs latents of one shape
    assert metrics["n_pairs"] == 64 and metrics["fit_time_s"] > 0
    assert metrics["stitcher_parameters_pct_of_downstream"] == pytest.approx(
        100 * metrics["stitcher_parameters"] / 1000
    )
    assert -1.0 <= metrics["alignment"]["cka_stitched"] <= 1.0
    assert json.loads((run_dir / "metrics.json").read_text())["stitcher"] == kind
    # trained through the target decoder with the loss it was trained on: its class weights
    if stitcher_class(kind).through_decoder:
        expected = load_perception(tgt)[1]["class_weights"]
        assert metrics["task_loss_class_weights"] == expected
        assert (expected is None) == (case == "case7")  # detection has no classes to weight
        # the target metric against optimiser steps: 0, 1, 2, 4, 8 and the last, 11
        assert [p["step"] for p in metrics["fit_curve"]] == [0, 1, 2, 4, 8, 11]
        assert metrics["fit_steps"] == 11  # 64 pairs in batches of 6
        assert metrics["fit_curve"][-1][metrics["decoder_metric"]] == table["stitched"]
        assert all(0.0 <= p[metrics["decoder_metric"]] <= 1.0 for p in metrics["fit_curve"])
    else:
        assert metrics["task_loss_class_weights"] is None and metrics["fit_curve"] == []
    for figure in ("comparison.png", "cka.png", "tsne.png"):
        assert (run_dir / figure).stat().st_size > 0
    cka = metrics["layerwise_cka"]
    assert len(cka["matrix"]) == len(cka["source_layers"]) and cka["source_layers"][-1] == "head"
    transform = StitchTransform.from_checkpoint(run_dir / "stitcher")
    z = torch.randn(2, *MODELS[spec.source].config.latent_shape)
    assert transform._apply_transform(z).shape == (2, *MODELS[spec.target].config.latent_shape)


def test_wrong_checkpoint_for_the_case_is_refused(root):
    src = checkpoint(root, "m2")
    dataset = CASES["case1"].dataset.collect(root / "data", "tiny", TINY["steps"])
    with pytest.raises(ValueError, match="case1 needs m1, but the checkpoint holds m2"):
        stitch_case(CASES["case1"], "linear", {}, src, src, dataset, root / "bad")


def test_host_memory_peak_is_what_the_block_adds():
    held = torch.ones(8_000_000)  # 32 MB before the block: not the block's
    with HostMemoryPeak() as peak:
        block = torch.ones(50_000_000)  # 200 MB
        block += 1
    del block, held
    assert 0.17 < peak.peak_gb < 0.5
