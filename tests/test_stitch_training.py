"""The stitch trainer on tiny models: the alignment table is filled from real runs."""

import json
import shutil

import pytest
import torch

from torchrl_stitch.data import collect_dataset
from torchrl_stitch.devices import HostMemoryPeak
from torchrl_stitch.layout import perception_dir
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import CASES, MODELS
from torchrl_stitch.stitching import stitcher_class
from torchrl_stitch.training.encoded import encode_update, load_pairs
from torchrl_stitch.training.perception import train_perception
from torchrl_stitch.training.stitch import stitch_case
from torchrl_stitch.transforms import StitchTransform
from torchrl_stitch.updates import case_update

TINY = {"steps": 90, "epochs": 1, "batch_size": 16, "lr": 2e-3}


def module_root(tmp_path_factory, tiny_prerequisites, name):
    """A module's root holding copies of the session's tiny dataset and models m1, m2 and m6
    (found current by :func:`checkpoint` and ``collect_dataset``); the others are collected
    and trained there, once."""
    root = tmp_path_factory.mktemp(name)
    for folder in ("data", "perception"):
        shutil.copytree(tiny_prerequisites / folder, root / folder)
    return root


@pytest.fixture(scope="module")
def root(tmp_path_factory, tiny_prerequisites):
    return module_root(tmp_path_factory, tiny_prerequisites, "stitch")


def checkpoint(root, name):
    """A tiny perception model, trained once per module."""
    spec, run_dir = MODELS[name], perception_dir(root / "perception", name, "tiny")
    if not (run_dir / "model.safetensors").exists():
        dataset = collect_dataset(spec.dataset, root / "data", "tiny", TINY["steps"])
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
        ("case1", "conv_long"),
        ("case5", "procrustes"),
        ("case7", "spatial_linear"),
        ("case7", "conv"),
    ],
)
@pytest.mark.filterwarnings("ignore:underdetermined affine fit")
def test_stitch_case_fills_the_alignment_table(root, case, kind):
    spec = CASES[case]
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    dataset = collect_dataset(spec.dataset, root / "data", "tiny", TINY["steps"])
    run_dir = root / f"{case}_{kind}"
    conv = {"epochs": 1, "batch_size": 6}
    options = {
        "conv": conv,
        "conv_ls": conv,
        "conv_long": {**conv, "steps": 16},  # past its one epoch of 11 steps
        "linear": {"ridge": 1.0},
    }.get(kind, {})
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
        # the target metric against optimiser steps: 0, 1, 2, 4, 8 and the last, 11 (64
        # pairs in batches of 6), or conv_long's 16 steps
        last = 16 if kind == "conv_long" else 11
        assert [p["step"] for p in metrics["fit_curve"]] == [0, 1, 2, 4, 8, last]
        assert metrics["fit_steps"] == last
        assert metrics["fit_curve"][-1][metrics["decoder_metric"]] == table["stitched"]
        assert all(0.0 <= p[metrics["decoder_metric"]] <= 1.0 for p in metrics["fit_curve"])
    else:
        assert metrics["task_loss_class_weights"] is None and metrics["fit_curve"] == []
    assert (run_dir / "comparison.png").stat().st_size > 0
    transform = StitchTransform.from_checkpoint(run_dir / "stitcher")
    z = torch.randn(2, *MODELS[spec.source].config.latent_shape)
    assert transform._apply_transform(z).shape == (2, *MODELS[spec.target].config.latent_shape)


@pytest.mark.parametrize("case, kind", [("case1", "conv"), ("case1", "linear")])
@pytest.mark.filterwarnings("ignore:underdetermined affine fit")
def test_a_stitcher_fitted_on_the_encode_stages_pairs_is_the_one_fitted_on_its_own(
    root, case, kind
):
    """The pairs an update's encode stage writes are the latents a stitcher encodes itself:
    the same fit, scores and curve, to the bit."""
    spec = CASES[case]
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    dataset = collect_dataset(spec.dataset, root / "data", "tiny", TINY["steps"])
    encoded = encode_update(case_update(case), src, tgt, dataset, root / f"{case}_encoded")
    assert encoded["pairs"]["train"] + encoded["pairs"]["test"] == TINY["steps"]
    for figure in ("cka.png", "tsne.png"):
        assert (root / f"{case}_encoded" / figure).stat().st_size > 0
    cka = encoded["layerwise_cka"]
    assert len(cka["matrix"]) == len(cka["source_layers"]) and cka["source_layers"][-1] == "head"
    options = {"epochs": 1, "batch_size": 6} if kind == "conv" else {"ridge": 1.0}

    def fit(out, **kwargs):  # the metrics.json it writes
        stitch_case(spec, kind, options, src, tgt, dataset, root / out, **kwargs)
        metrics = json.loads((root / out / "metrics.json").read_text())
        varying = ("fit_time_s", "encode_s", "fit_peak_host_memory_gb", "peak_host_memory_gb")
        return {k: v for k, v in metrics.items() if k not in varying}

    shared = fit(f"{case}_{kind}_shared", pairs=root / f"{case}_encoded" / "pairs")
    assert shared == fit(f"{case}_{kind}_alone")
    native = json.loads((root / f"{case}_encoded" / "pairs.json").read_text())["decoder_scores"]
    assert shared["decoder_scores"]["target_native"] == native["target_native"]
    if kind == "linear":  # pairs encoded from another dataset are refused
        other = collect_dataset(spec.dataset, root / "other", "tiny", 30)
        with pytest.raises(ValueError, match="encoded from another dataset"):
            load_pairs(root / f"{case}_encoded" / "pairs", other)


def test_wrong_checkpoint_for_the_case_is_refused(root):
    src = checkpoint(root, "m2")
    dataset = collect_dataset(CASES["case1"].dataset, root / "data", "tiny", TINY["steps"])
    with pytest.raises(ValueError, match="case1 needs m1, but the checkpoint holds m2"):
        stitch_case(CASES["case1"], "linear", {}, src, src, dataset, root / "bad")


def test_host_memory_peak_is_what_the_block_adds():
    held = torch.ones(8_000_000)  # 32 MB before the block: not the block's
    with HostMemoryPeak() as peak:
        block = torch.ones(50_000_000)  # 200 MB
        block += 1
    del block, held
    assert 0.17 < peak.peak_gb < 0.5


def tiny_downstream(latent_shape, action="discrete"):
    from torchrl_stitch.downstream import Downstream
    from torchrl_stitch.envs import action_spec_for
    from torchrl_stitch.models.downstream import DownstreamConfig

    torch.manual_seed(0)
    config = DownstreamConfig(tuple(latent_shape), action, d_model=16, layers=1, hidden=32)
    downstream = Downstream(config, action_spec_for(action), compile=False)
    with torch.no_grad():  # a policy that reads its input (fresh heads barely do)
        for p in downstream.actor.parameters():
            p.mul_(3.0)
    return downstream


@pytest.mark.parametrize("kind", ["policy", "policy_conv"])
def test_policy_stitcher_lowers_the_action_divergence_and_leaves_the_downstream(kind):
    from torchrl_stitch.downstream import parameter_hash
    from torchrl_stitch.stitching import make_stitcher
    from torchrl_stitch.training.policy_objective import PolicyObjective

    g = torch.Generator().manual_seed(0)
    shape = (4, 2, 2)
    z_tgt = torch.randn(120, *shape, generator=g)
    actions = torch.nn.functional.one_hot(torch.randint(5, (120,), generator=g), 5).float()
    mix = torch.randn(4, 4, generator=g)
    z_src = torch.einsum("oc,nchw->nohw", mix, z_tgt) + 0.02 * torch.randn(120, *shape, generator=g)
    downstream = tiny_downstream(shape)
    before = parameter_hash(downstream)
    objective = PolicyObjective(downstream, z_tgt, actions, [0, 40, 80], summary_weight=0.0)
    assert objective.contexts.shape == (120, 4)
    assert objective.contexts[41].tolist() == [40, 40, 40, 41]  # an episode starts at 40
    # a start made poor by a large ridge, for the fit to improve on
    stitcher = make_stitcher(kind, shape, shape, epochs=10, batch_size=16, lr=1e-2, ridge=100.0)
    start = objective.evaluate(stitcher.closed_form_start(z_src, z_tgt), z_src)
    stitcher.fit(z_src, z_tgt, objective=objective, progress=False)
    end = objective.evaluate(stitcher, z_src)
    assert end["divergence"] < 0.5 * start["divergence"]
    assert parameter_hash(downstream) == before  # the downstream stays frozen
    assert len(stitcher.loss_curve) == 10 * 8


def test_policy_stitcher_needs_the_objective():
    from torchrl_stitch.stitching import make_stitcher

    z = torch.randn(10, 8)
    with pytest.raises(ValueError, match="fitted through the frozen downstream: pass objective"):
        make_stitcher("policy", (8,), (8,)).fit(z, z)


def tiny_native(root):
    """A tiny stand-in for m1's native stack, saved under ``root``: its checkpoint."""
    from torchrl_stitch.downstream import save_downstream

    downstream = tiny_downstream(MODELS["m1"].config.latent_shape)
    return save_downstream(root / "native" / "downstream", downstream, {})


def test_stitch_case_fits_a_policy_stitcher_on_whole_episodes(root):
    spec = CASES["case1"]
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    dataset = collect_dataset(spec.dataset, root / "data", "tiny", TINY["steps"])
    path = tiny_native(root)
    options = {"epochs": 1, "batch_size": 8, "lr": 1e-3, "ridge": 1.0}
    metrics = stitch_case(
        spec,
        "policy",
        options,
        src,
        tgt,
        dataset,
        root / "policy",
        n_pairs=30,
        downstream_checkpoint=path,
        figures=False,
    )
    assert metrics["n_pairs"] == 30 and metrics["stitcher_parameters"] == 512 * 513
    for split in ("train", "test"):
        terms = metrics["policy_objective"][split]
        assert set(terms) == {"start", "end"} and terms["end"]["divergence"] >= 0
    assert not (root / "policy" / "tsne.png").exists()  # figures=False
    with pytest.raises(ValueError, match="give the native stack of m1"):
        stitch_case(spec, "policy", options, src, tgt, dataset, root / "nope", n_pairs=30)


def test_episode_pick_takes_whole_episodes_in_order():
    from torchrl_stitch.training.stitch import episode_pick

    rows, starts = episode_pick([3, 4, 5], 8, seed=0)
    assert len(rows) == 8
    # each picked episode's rows are consecutive, starting where ``starts`` says
    for a, b in zip(starts, [*starts[1:], len(rows)], strict=True):
        assert rows[a:b].tolist() == list(range(int(rows[a]), int(rows[a]) + b - a))
    assert episode_pick([3, 4, 5], None, seed=1)[0].sort().values.tolist() == list(range(12))


def test_stitch_case_takes_user_checkpoints_on_both_sides(root):
    import shutil

    from torchrl_stitch.updates import resolve_update

    src, tgt = checkpoint(root, "m6"), checkpoint(root, "m1")
    mine = root / "user" / "encoder"
    mine.parent.mkdir(exist_ok=True)
    for ext in (".safetensors", ".json"):  # a model of the user's, under their own name
        shutil.copy(src.with_name(src.name + ext), mine.with_name(mine.name + ext))
    update = resolve_update(str(mine), str(tgt))
    assert update.name == "user_encoder_to_m1_tiny_model"  # named by both checkpoints' folders
    assert (update.source_side, update.target_side) == ("b", "a")  # suite2 and suite1 of sim
    dataset = collect_dataset(update.dataset, root / "data", "tiny", TINY["steps"])
    metrics = stitch_case(
        update,
        "linear",
        {"ridge": 1.0},
        mine,
        tgt,
        dataset,
        root / "user_fit",
        n_pairs=64,
        figures=False,
    )
    assert metrics["case"] == update.name and metrics["alignment_table"]["stitched"] is not None
