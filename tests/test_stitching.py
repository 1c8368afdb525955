"""Stitchers: closed forms against numpy, learning through a frozen decoder, save/load, errors."""

import warnings

import numpy as np
import pytest
import torch
from torch import nn

from torchrl_stitch.stitching import (
    STITCHERS,
    ChainStitcher,
    ConvLongStitcher,
    ConvLSStitcher,
    ConvStitcher,
    LinearStitcher,
    load_stitcher,
    make_stitcher,
    not_applicable,
    save_stitcher,
)

SHAPE = (8, 2, 2)  # 32 values


def latents(m, shape=SHAPE, seed=0):
    return torch.randn(m, *shape, generator=torch.Generator().manual_seed(seed))


def test_linear_recovers_a_known_affine_map_exactly():
    z = latents(200)
    a = torch.randn(32, 32, generator=torch.Generator().manual_seed(1))
    b = torch.randn(32, generator=torch.Generator().manual_seed(2))
    target = (z.flatten(1) @ a.T + b).view(200, *SHAPE)
    stitcher = LinearStitcher(SHAPE, SHAPE).fit(z, target)
    torch.testing.assert_close(stitcher.weight, a, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(stitcher(z), target, rtol=1e-4, atol=1e-4)


def test_linear_equals_numpy_lstsq_with_a_bias_column():
    z_src, z_tgt = latents(300), latents(300, seed=5)
    stitcher = LinearStitcher(SHAPE, SHAPE).fit(z_src, z_tgt)
    x = np.c_[z_src.flatten(1).double().numpy(), np.ones(300)]
    solution = np.linalg.lstsq(x, z_tgt.flatten(1).double().numpy(), rcond=None)[0]
    np.testing.assert_allclose(stitcher.weight.numpy(), solution[:-1].T, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stitcher.bias.numpy(), solution[-1], rtol=1e-5, atol=1e-6)


def test_underdetermined_linear_warns_and_needs_ridge():
    z = latents(20)
    with (
        pytest.warns(UserWarning, match="underdetermined"),
        pytest.raises(ValueError, match="pass ridge > 0"),
    ):
        LinearStitcher(SHAPE, SHAPE).fit(z, z)
    with pytest.warns(UserWarning, match="underdetermined"):
        stitcher = LinearStitcher(SHAPE, SHAPE, ridge=1e-3).fit(z, z)
    assert torch.isfinite(stitcher(z)).all()


def test_procrustes_recovers_a_rotation_and_scale():
    z = latents(100)
    q, _ = torch.linalg.qr(torch.randn(32, 32, generator=torch.Generator().manual_seed(3)))
    target = (3.0 * z.flatten(1) @ q.T + 1.0).view(100, *SHAPE)
    out = make_stitcher("procrustes", SHAPE, SHAPE).fit(z, target)(z)
    torch.testing.assert_close(out, target, rtol=1e-4, atol=1e-4)


def test_spatial_linear_recovers_a_1x1_convolution():
    z = latents(50, shape=(8, 16, 16))
    conv = nn.Conv2d(8, 4, 1)
    with torch.no_grad():
        target = conv(z)
    stitcher = make_stitcher("spatial_linear", (8, 16, 16), (4, 16, 16)).fit(z, target)
    torch.testing.assert_close(stitcher(z), target, rtol=1e-4, atol=1e-4)
    assert stitcher.num_parameters() == 8 * 4 + 4


@pytest.mark.parametrize("depth", [1, 2])
def test_conv_stitching_reduces_the_task_loss_through_a_frozen_decoder(depth):
    torch.manual_seed(0)
    z_tgt = latents(512)
    decoder = nn.Sequential(nn.Conv2d(8, 3, 1))  # a frozen "target decoder" -> 3 classes
    with torch.no_grad():
        labels = decoder(z_tgt).argmax(1)
    mix = torch.randn(8, 8, generator=torch.Generator().manual_seed(4))
    z_src = torch.einsum("oc,nchw->nohw", mix, z_tgt) + 0.5  # the updated encoder

    def task_loss(dec, z, y):
        return nn.functional.cross_entropy(dec(z), y)

    stitcher = ConvStitcher(SHAPE, SHAPE, depth=depth, epochs=10, batch_size=32, lr=1e-2)
    with torch.no_grad():
        before = task_loss(decoder, z_src, labels).item()
    stitcher.fit(z_src, z_tgt, decoder=decoder, labels=labels, task_loss=task_loss, progress=False)
    with torch.no_grad():
        after = task_loss(decoder, stitcher(z_src), labels).item()
    assert after < 0.5 * before
    assert not any(p.requires_grad for p in decoder.parameters())


def test_conv_starts_plain_and_conv_ls_from_least_squares():
    z_src = latents(256)
    z_tgt = torch.einsum("oc,nchw->nohw", torch.randn(8, 8), z_src) + 0.3
    # one full-batch step at a vanishing lr: what each one starts from
    options = {"lr": 1e-12, "batch_size": 256}
    plain = ConvStitcher(SHAPE, SHAPE, **options).fit(z_src, z_tgt, progress=False)
    warm = ConvLSStitcher(SHAPE, SHAPE, **options).fit(z_src, z_tgt, progress=False)
    closed = make_stitcher("spatial_linear", SHAPE, SHAPE).fit(z_src, z_tgt)
    torch.testing.assert_close(warm(z_src), closed(z_src), rtol=1e-2, atol=1e-2)
    conv = plain.net[0]
    torch.testing.assert_close(conv.weight[:, :, 0, 0], torch.eye(8), atol=1e-6, rtol=0)
    assert (plain(z_src) - z_tgt).pow(2).mean() > 10 * (warm(z_src) - z_tgt).pow(2).mean()
    # a 1x1 conv and BatchNorm's affine pair are fitted; its running statistics are measured
    assert plain.num_parameters() == warm.num_parameters() == 8 * 8 + 8 + 2 * 8
    assert "init" not in plain.options and plain.kind != warm.kind
    with pytest.raises(ValueError, match="depth must be 1"):
        ConvLSStitcher(SHAPE, SHAPE, depth=2)


def test_conv_long_is_the_paper_conv_trained_for_its_steps():
    z_src = latents(100)  # batches of 16: 7 steps an epoch (six of 16, one of 4)
    z_tgt = torch.einsum("oc,nchw->nohw", torch.randn(8, 8), z_src)
    one_epoch = ConvStitcher(SHAPE, SHAPE).fit(z_src, z_tgt, progress=False)
    assert len(one_epoch.loss_curve) == 7
    same = ConvStitcher(SHAPE, SHAPE, steps=7).fit(z_src, z_tgt, progress=False)
    torch.testing.assert_close(same(z_src), one_epoch(z_src))  # steps=an epoch: that epoch
    seen = []
    long = make_stitcher("conv_long", SHAPE, SHAPE, steps=20).fit(
        z_src, z_tgt, progress=False, on_step=lambda step, _: seen.append(step)
    )
    assert len(long.loss_curve) == 20 and seen == list(range(21))  # across three passes
    assert long.options["steps"] == 20 and long.kind == "conv_long"
    assert ConvLongStitcher(SHAPE, SHAPE).steps == ConvLongStitcher.default_steps
    error = (long(z_src) - z_tgt).pow(2).mean()
    assert error < (one_epoch(z_src) - z_tgt).pow(2).mean()
    with pytest.raises(ValueError, match="steps must be positive"):
        ConvLongStitcher(SHAPE, SHAPE, steps=0)


class LatentObjective:
    """A stand-in for the downstream's objective: contexts of one step, the latent MSE."""

    device = torch.device("cpu")

    def __init__(self, z_tgt):
        self.z_tgt, self.contexts = z_tgt, torch.arange(len(z_tgt))[:, None]

    def __call__(self, mapped, rows):
        return (mapped[:, -1] - self.z_tgt[rows]).pow(2).mean()


class NextLatentObjective:
    """A stand-in for the world model's objective: contexts of one step, each next stitched
    latent against the one before it."""

    device = torch.device("cpu")

    def __init__(self, n):
        self.contexts, self.rows_with_next = torch.arange(n)[:, None], torch.arange(n - 1)

    def __call__(self, mapped_contexts, mapped_next, rows):
        return (mapped_next - mapped_contexts[:, -1]).pow(2).mean()


@pytest.mark.parametrize("kind", list(STITCHERS))
def test_save_load_round_trip(kind, tmp_path):
    z_src, z_tgt = latents(64), latents(64, seed=1)
    if kind == "world_model":  # through a stand-in world model, the decoder term off
        stitcher = make_stitcher(kind, SHAPE, SHAPE, steps=3, batch_size=8, decoder_weight=0.0)
        stitcher.fit(z_src, z_tgt, objective=NextLatentObjective(64), progress=False)
        save_stitcher(tmp_path / "s", stitcher)
        torch.testing.assert_close(load_stitcher(tmp_path / "s")[0](z_src), stitcher(z_src))
        return
    options = {"epochs": 1} if STITCHERS[kind].through_decoder else {}
    if STITCHERS[kind].through_policy:
        options = {"objective": LatentObjective(z_tgt)}
    if STITCHERS[kind].through_decoder and STITCHERS[kind].unpaired:
        # trained on the decoder alone: a stand-in decoder and labels of its output's shape
        options = {
            "decoder": torch.nn.Conv2d(SHAPE[0], SHAPE[0], 1),
            "labels": z_tgt,
            "task_loss": lambda decoder, z, labels: (decoder(z) - labels).pow(2).mean(),
        }
    stitcher = make_stitcher(kind, SHAPE, SHAPE, **({"epochs": 1} if options else {}))
    stitcher = stitcher.fit(z_src, z_tgt, progress=False, **options)
    save_stitcher(tmp_path / "s", stitcher, source="m2", target="m1")
    loaded, meta = load_stitcher(tmp_path / "s")
    assert meta["stitcher"] == kind and meta["source"] == "m2"
    torch.testing.assert_close(loaded(z_src), stitcher.eval()(z_src))


def test_a_chain_equals_its_links_in_turn_and_refuses_shapes_that_do_not_chain(tmp_path):
    z3, z2, z1 = latents(64, (4, 2, 2)), latents(64, seed=1), latents(64, (6, 2, 2), seed=2)
    t32 = LinearStitcher((4, 2, 2), SHAPE).fit(z3, z2)
    t21 = make_stitcher("spatial_linear", SHAPE, (6, 2, 2)).fit(z2, z1)
    chain = ChainStitcher([t32, t21])
    assert (chain.source_shape, chain.target_shape) == ((4, 2, 2), (6, 2, 2))
    torch.testing.assert_close(chain(z3), t21(t32(z3)))
    assert chain(z3.view(2, 32, 4, 2, 2)).shape == (2, 32, 6, 2, 2)
    with pytest.raises(ValueError, match=r"do not chain: the first maps to \(6, 2, 2\)"):
        ChainStitcher([t21, t32])
    with pytest.raises(ValueError, match="not fitted"):
        ChainStitcher([t32, make_stitcher("linear", SHAPE, SHAPE)])
    with pytest.raises(ValueError, match="save each link"):
        save_stitcher(tmp_path / "chain", chain)
    # composed at load time, from the links' checkpoints
    paths = [save_stitcher(tmp_path / n, t) for n, t in (("t32", t32), ("t21", t21))]
    loaded, meta = load_stitcher(paths)
    assert meta["stitcher"] == "chain" and [m["stitcher"] for m in meta["links"]] == [
        "linear",
        "spatial_linear",
    ]
    torch.testing.assert_close(loaded(z3), chain(z3))


def test_batch_dimensions_are_kept():
    stitcher = LinearStitcher(SHAPE, (4, 2, 2)).fit(latents(64), latents(64, (4, 2, 2)))
    assert stitcher(latents(6).view(2, 3, *SHAPE)).shape == (2, 3, 4, 2, 2)
    assert stitcher(latents(1)[0]).shape == (4, 2, 2)


def test_bad_inputs():
    with pytest.raises(ValueError, match="valid stitchers"):
        make_stitcher("mlp", SHAPE, SHAPE)
    with pytest.raises(ValueError, match="equal latent shapes"):
        make_stitcher("direct", SHAPE, (4, 2, 2))
    with pytest.raises(ValueError, match="do not end in"):
        LinearStitcher(SHAPE, SHAPE).fit(latents(50, (4, 2, 2)), latents(50))
    bad = latents(50)
    bad[3, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or Inf"):
        LinearStitcher(SHAPE, SHAPE).fit(bad, latents(50))
    with pytest.raises(ValueError, match="too few pairs"):
        make_stitcher("spatial_linear", SHAPE, SHAPE).fit(latents(1), latents(1))
    with pytest.raises(ValueError, match="differ in count"):
        LinearStitcher(SHAPE, SHAPE).fit(latents(50), latents(49))
    with pytest.raises(RuntimeError, match="not fitted"):
        LinearStitcher(SHAPE, SHAPE)(latents(2))
    with pytest.raises(ValueError, match="depth must be 1 or 2"):
        ConvStitcher(SHAPE, SHAPE, depth=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        LinearStitcher(SHAPE, SHAPE).fit(latents(64), latents(64))  # no warning when determined


def test_a_refusal_names_the_sizes_and_the_limit():
    """Which kinds refuse which shapes: the next test; here, what the refusal says."""
    detection = (32, 16, 16)
    for kind in ("linear", "procrustes"):
        assert "8192 -> 8192 latent values exceed the 4096" in not_applicable(
            kind, detection, detection
        )
    assert "equal size" in not_applicable("procrustes", (32, 4, 4), (16, 4, 4))
    with pytest.raises(ValueError, match="unknown stitcher 'affine'"):
        not_applicable("affine", detection, detection)


def test_a_kind_refuses_at_construction_the_shapes_it_is_reported_not_to_apply_to():
    """``not_applicable`` and the constructors read one rule (``Stitcher.shape_refusal``)."""
    shapes = {
        "bev": ((32, 4, 4), (32, 4, 4)),
        "detection": ((32, 16, 16), (32, 16, 16)),
        "fewer channels": ((32, 4, 4), (16, 4, 4)),
        "another grid": ((8, 4, 4), (32, 2, 2)),  # 128 values each
    }
    refused = {name: set() for name in shapes}
    for kind in STITCHERS:
        for name, (source, target) in shapes.items():
            reason = not_applicable(kind, source, target)
            if reason is None:
                make_stitcher(kind, source, target)
                continue
            refused[name].add(kind)
            with pytest.raises(ValueError) as refusal:
                make_stitcher(kind, source, target)
            assert str(refusal.value) == reason, kind
    dense = {"linear", "procrustes", "policy", "moments", "decoder_pseudo_dense", "world_model"}
    one_grid = {"spatial_linear", "conv", "conv_ls", "policy_conv", "decoder_pseudo"}
    assert refused["bev"] == set()
    assert refused["detection"] == dense | {"moments_pseudo"}
    assert refused["fewer channels"] == {"direct", "procrustes", "moments", "moments_pseudo"} | {
        "world_model"
    }
    assert one_grid | {"direct"} <= refused["another grid"]
    assert not refused["another grid"] & dense


def test_the_divergences_match_torch_distributions():
    from torch.distributions import Categorical, Normal, kl_divergence

    from torchrl_stitch.stitching import functional as F

    g = torch.Generator().manual_seed(0)
    p, q = torch.randn(6, 5, generator=g), torch.randn(6, 5, generator=g)
    expected = kl_divergence(Categorical(logits=p), Categorical(logits=q))
    torch.testing.assert_close(F.categorical_kl(p, q), expected)
    loc_p, loc_q = torch.randn(6, 2, generator=g), torch.randn(6, 2, generator=g)
    s_p, s_q = torch.rand(6, 2, generator=g) + 0.1, torch.rand(6, 2, generator=g) + 0.1
    expected = kl_divergence(Normal(loc_p, s_p), Normal(loc_q, s_q)).sum(-1)
    torch.testing.assert_close(F.gaussian_kl(loc_p, s_p, loc_q, s_q), expected)
