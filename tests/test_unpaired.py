"""Stitchers fitted without pairs: the moments map, the decoder-only maps on labels or
pseudo-labels, and the new and old sides on disjoint routes."""

import itertools
import json
import sys
from pathlib import Path

import pytest
import torch
from test_stitch_training import TINY, checkpoint, module_root, tiny_downstream, tiny_native

from torchrl_stitch.data import collect_dataset, collect_paired, load_manifest
from torchrl_stitch.downstream import context_rows, policy_heads
from torchrl_stitch.launcher import run_captured
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import CASES, MODELS
from torchrl_stitch.stitching import accepted_options, make_stitcher, not_applicable
from torchrl_stitch.stitching import functional as F
from torchrl_stitch.training.stitch import (
    pseudo_labels,
    stitch_case,
    unpaired_episodes,
    unpaired_rows,
)
from torchrl_stitch.training.world_model_objective import WorldModelObjective

ROOT = Path(__file__).resolve().parents[1]
UNPAIRED_KINDS = [
    "moments",
    "decoder_label",
    "decoder_pseudo",
    "decoder_pseudo_dense",
    "moments_pseudo",
]


def gaussian(n, dim, generator, mean=0.0):
    return torch.randn(n, dim, generator=generator, dtype=torch.float64) + mean


def test_the_moments_map_carries_one_gaussian_onto_another_from_other_samples():
    g = torch.Generator().manual_seed(0)
    dim = 6
    q = torch.linalg.qr(torch.randn(dim, dim, generator=g, dtype=torch.float64))[0]
    spd = q @ torch.diag(torch.linspace(0.5, 2.0, dim, dtype=torch.float64)) @ q.T  # an OT map
    z_src = gaussian(20_000, dim, g, mean=1.0)
    z_tgt = gaussian(30_000, dim, g, mean=1.0) @ spd.T + 3.0  # other draws, another count
    a, b = F.fit_moments(z_src, z_tgt)
    assert torch.allclose(a, a.T) and torch.linalg.eigvalsh(a).min() > 0
    assert torch.allclose(a, spd, atol=0.05)  # the symmetric map between them is found
    mapped = z_src @ a.T + b
    assert torch.allclose(mapped.mean(0), z_tgt.mean(0), atol=0.05)
    assert torch.allclose(torch.cov(mapped.T), torch.cov(z_tgt.T), atol=0.1)


def test_the_moments_map_refuses_what_it_cannot_fit():
    g = torch.Generator().manual_seed(1)
    with pytest.raises(ValueError, match="equal size, got 4 and 5"):
        F.fit_moments(gaussian(10, 4, g), gaussian(10, 5, g))
    with pytest.raises(ValueError, match="eps must be >= 0"):
        F.fit_moments(gaussian(10, 4, g), gaussian(10, 4, g), eps=-1.0)
    bad = gaussian(10, 4, g)
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="target latents contain NaN"):
        F.fit_moments(gaussian(10, 4, g), bad)
    with pytest.raises(ValueError, match="too few source latents: 1"):
        F.fit_moments(gaussian(1, 4, g), gaussian(10, 4, g))


def test_an_unpaired_stitcher_takes_sets_of_other_counts_and_a_paired_one_refuses():
    g = torch.Generator().manual_seed(2)
    z_src, z_tgt = torch.randn(40, 2, 2, 2, generator=g), torch.randn(70, 2, 2, 2, generator=g)
    moments = make_stitcher("moments", (2, 2, 2), (2, 2, 2)).fit(z_src, z_tgt)
    assert moments(z_src).shape == (40, 2, 2, 2)
    with pytest.raises(ValueError, match="paired latents differ in count: 40 source vs 70"):
        make_stitcher("linear", (2, 2, 2), (2, 2, 2)).fit(z_src, z_tgt)


def test_the_decoder_only_kinds_take_no_alignment_weight_and_need_a_decoder():
    conv = {"epochs": 1, "batch_size": 4, "lr": 1e-3, "align_weight": 1.0, "depth": 1}
    assert "align_weight" in accepted_options("conv", conv)
    for kind in ("decoder_label", "decoder_pseudo", "decoder_pseudo_dense", "moments_pseudo"):
        options = accepted_options(kind, conv)
        assert "align_weight" not in options and options["batch_size"] == 4
        stitcher = make_stitcher(kind, (2, 2, 2), (2, 2, 2), **options)
        assert "align_weight" not in stitcher.options
        with pytest.raises(ValueError, match="trained through the frozen target decoder alone"):
            stitcher.fit(torch.randn(8, 2, 2, 2))


def test_what_an_unpaired_kind_does_not_apply_to_is_said():
    assert "dense map" in not_applicable("moments", (32, 16, 16), (32, 16, 16))
    assert "dense map" in not_applicable("decoder_pseudo_dense", (32, 16, 16), (32, 16, 16))
    assert not_applicable("decoder_pseudo", (32, 16, 16), (32, 16, 16)) is None
    reason = not_applicable("decoder_pseudo", (32, 16, 16), (32, 16, 16), "detection")
    assert "pseudo-labels" in reason and "detection" in reason
    assert not_applicable("decoder_label", (32, 4, 4), (32, 4, 4), "detection") is None


@pytest.fixture(scope="module")
def root(tmp_path_factory, tiny_prerequisites):
    return module_root(tmp_path_factory, tiny_prerequisites, "unpaired")


def test_the_new_and_old_sides_share_no_state(root):
    dataset = collect_dataset(CASES["case1"].dataset, root / "data", "tiny", TINY["steps"])
    new, old, routes = unpaired_rows(dataset, None, seed=0)
    assert routes["new"] and routes["old"] and not set(routes["new"]) & set(routes["old"])
    episodes = [e for e in load_manifest(dataset)["episodes"] if e["split"] == "train"]
    route_of_row = [e["route_seed"] for e in episodes for _ in range(e["length"])]
    assert {route_of_row[i] for i in new.tolist()} == set(routes["new"])
    assert {route_of_row[i] for i in old.tolist()} == set(routes["old"])
    assert len(new) + len(old) == len(route_of_row)  # every train row, on one side only
    few, _, again = unpaired_rows(dataset, 10, seed=0)
    assert len(few) == 10 and set(few.tolist()) <= set(new.tolist()) and again == routes
    assert any(unpaired_rows(dataset, None, seed=s)[2] != routes for s in range(1, 6))


def test_the_sequence_side_takes_the_new_routes_episodes_whole(root):
    dataset = collect_dataset(CASES["case1"].dataset, root / "data", "tiny", TINY["steps"])
    new, starts, old, routes = unpaired_episodes(dataset, None, seed=0)
    rows_new, rows_old, same_routes = unpaired_rows(dataset, None, seed=0)
    assert routes == same_routes  # the sides of every unpaired kind at this seed
    assert sorted(new.tolist()) == sorted(rows_new.tolist()) and torch.equal(old, rows_old)
    episodes = [e for e in load_manifest(dataset)["episodes"] if e["split"] == "train"]
    route_of_row = [e["route_seed"] for e in episodes for _ in range(e["length"])]
    # each taken episode is consecutive rows of one new-side route, beginning where it starts
    for a, b in zip(starts, [*starts[1:], len(new)], strict=True):
        assert new[a:b].tolist() == list(range(int(new[a]), int(new[a]) + b - a))
        assert {route_of_row[i] for i in new[a:b].tolist()} <= set(routes["new"])
    few, few_starts, _, _ = unpaired_episodes(dataset, 7, seed=0)
    assert torch.equal(few, new[:7]) and few_starts == [s for s in starts if s < 7]


def rollout(downstream, n=90, starts=(0, 30, 60), seed=0):
    """A recorded sequence the world model of ``downstream`` explains exactly: episodes from a
    random first latent, each next latent and each reward its prediction from the step's
    context and a random action; and the new sensors' latents of it, a channel mix of the old
    ones (the old sensors' axes lost)."""
    g = torch.Generator().manual_seed(seed)
    shape, cfg = downstream.config.latent_shape, downstream.config
    actions = torch.nn.functional.one_hot(torch.randint(5, (n,), generator=g), 5).float()
    contexts, parts = context_rows(actions, starts, cfg.context, cfg.clock_steps)
    z_old, rewards = torch.randn(n, *shape, generator=g), torch.zeros(n)
    with torch.no_grad():
        for t in range(n):
            heads = policy_heads(downstream, z_old[contexts[t : t + 1]], parts[contexts[t : t + 1]])
            hidden, predicted = downstream.world_model.dynamics.module(
                heads["wm_state"], actions[t : t + 1]
            )
            rewards[t] = downstream.world_model.reward_head.module(hidden).reshape(-1)[0]
            if t + 1 < n and t + 1 not in starts:
                z_old[t + 1] = predicted[0]
    mix = torch.randn(shape[0], shape[0], generator=g)
    z_new = torch.einsum("oc,nchw->nohw", mix, z_old)
    return z_old, z_new, actions, rewards, list(starts)


def test_the_world_model_objective_reads_each_step_with_a_next_one_in_its_episode():
    downstream = tiny_downstream((4, 2, 2))
    z_old, z_new, actions, rewards, starts = rollout(downstream)
    objective = WorldModelObjective(downstream, actions, rewards, starts)
    assert set(objective.rows_with_next.tolist()) == set(range(90)) - {29, 59, 89}
    assert objective.contexts[31].tolist() == [30, 30, 30, 31]  # an episode starts at 30
    identity = make_stitcher("linear", (4, 2, 2), (4, 2, 2)).fit(z_old, z_old)
    native = objective.evaluate(identity, z_old)  # the old latents: explained exactly
    assert native["surprise"] < 1e-6 and native["reward_mse"] < 1e-6
    new = objective.evaluate(identity, z_new)  # the new latents as they come: not
    assert new["surprise"] > 0.5 and new["reward_mse"] > 0
    with pytest.raises(ValueError, match="89 recorded rewards for 90 recorded actions"):
        WorldModelObjective(downstream, actions, rewards[:-1], starts)
    with pytest.raises(ValueError, match="reward_weight must be >= 0"):
        WorldModelObjective(downstream, actions, rewards, starts, reward_weight=-1.0)


def test_the_world_model_stitcher_lowers_its_objective_and_leaves_the_downstream():
    from torchrl_stitch.downstream import parameter_hash

    downstream = tiny_downstream((4, 2, 2))
    z_old, z_new, actions, rewards, starts = rollout(downstream)
    before = parameter_hash(downstream)
    objective = WorldModelObjective(downstream, actions, rewards, starts, reward_weight=1.0)
    stitcher = make_stitcher(
        "world_model", (4, 2, 2), (4, 2, 2), steps=200, batch_size=32, lr=3e-2, decoder_weight=0
    )
    other_states = rollout(downstream, seed=1)[0]  # old latents of other routes: the start
    start = objective.evaluate(stitcher.closed_form_start(z_new, other_states), z_new)
    stitcher.fit(z_new, other_states, objective=objective, progress=False)
    end = objective.evaluate(stitcher, z_new)
    assert end["surprise"] < 0.85 * start["surprise"]
    assert parameter_hash(downstream) == before  # the downstream stays frozen
    assert len(stitcher.loss_curve) == 200 and stitcher(z_new).shape == z_new.shape


def test_a_cosine_decay_anneals_the_world_model_stitcher_s_steps_to_nothing():
    """``lr_decay="cosine"``: the same start and batches, the steps shrinking to none at the
    end, where a constant rate keeps moving the map."""
    downstream = tiny_downstream((4, 2, 2))
    z_old, z_new, actions, rewards, starts = rollout(downstream)
    objective = WorldModelObjective(downstream, actions, rewards, starts, reward_weight=1.0)

    def moves(decay):
        weights = []
        stitcher = make_stitcher(
            "world_model", (4, 2, 2), (4, 2, 2), steps=40, batch_size=16, lr=3e-2,
            decoder_weight=0, lr_decay=decay,
        )  # fmt: skip
        stitcher.fit(
            z_new, z_old, objective=objective, progress=False,
            on_step=lambda step, s: weights.append(s.net.weight.clone()),
        )  # fmt: skip
        return [(b - a).norm().item() for a, b in itertools.pairwise(weights)]

    moves = {decay: moves(decay) for decay in ("none", "cosine")}
    assert moves["cosine"][0] == pytest.approx(moves["none"][0], rel=1e-4)  # lr at the start
    assert moves["cosine"][-1] < 0.01 * moves["none"][-1]
    with pytest.raises(ValueError, match=r"unknown lr_decay 'linear'; valid: \['none', 'cos"):
        make_stitcher("world_model", (4, 2, 2), (4, 2, 2), lr_decay="linear")


def test_the_world_model_stitcher_refuses_what_it_cannot_fit():
    downstream = tiny_downstream((4, 2, 2))
    z_old, z_new, actions, rewards, starts = rollout(downstream)
    objective = WorldModelObjective(downstream, actions, rewards, starts)
    stitcher = make_stitcher("world_model", (4, 2, 2), (4, 2, 2), steps=2, batch_size=4)
    with pytest.raises(ValueError, match="through the frozen downstream's world model: pass obj"):
        stitcher.fit(z_new, z_old)
    with pytest.raises(ValueError, match="starts at the moments map: give old latents"):
        stitcher.fit(z_new, None, objective=objective)
    with pytest.raises(ValueError, match="decoder_weight=1.0 needs decoder, labels and task_los"):
        stitcher.fit(z_new, z_old, objective=objective)
    with pytest.raises(ValueError, match="contexts for 90 steps, the sequence has 89"):
        stitcher.fit(z_new[:-1], z_old, objective=objective, decoder_weight=0.0)
    with pytest.raises(
        ValueError, match="world_model needs latents of equal size, got 16 and 8 values"
    ):
        make_stitcher("world_model", (4, 2, 2), (2, 2, 2))
    with pytest.raises(ValueError, match="batch_size must be 2 or more"):
        make_stitcher("world_model", (4, 2, 2), (4, 2, 2), batch_size=1)


def test_stitch_case_fits_world_model_on_the_new_sides_episodes(root):
    spec = CASES["case1"]
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    dataset = collect_dataset(spec.dataset, root / "data", "tiny", TINY["steps"])
    path = tiny_native(root)
    options = {"steps": 4, "batch_size": 8}
    metrics = stitch_case(
        spec,
        "world_model",
        options,
        src,
        tgt,
        dataset,
        root / "wm",
        n_pairs=None,
        downstream_checkpoint=path,
        figures=False,
    )
    new, _, old, routes = unpaired_episodes(dataset, None, seed=0)
    sides = metrics["unpaired"]
    assert {k: sides[k] for k in ("new", "old")} == routes and not set(routes["new"]) & set(
        routes["old"]
    )
    assert metrics["n_pairs"] == sides["new_frames"] == len(new) and sides["old_frames"] == len(old)
    for split in ("train", "test"):
        terms = metrics["world_model_objective"][split]
        assert set(terms) == {"start", "end"} and set(terms["end"]) == {"surprise", "reward_mse"}
    assert metrics["policy_objective"] is None and metrics["fit_steps"] == 4
    assert [p["step"] for p in metrics["fit_curve"]] == [0, 1, 2, 4]  # the decoder metric's curve
    with pytest.raises(ValueError, match="give the native stack of m1"):
        stitch_case(spec, "world_model", options, src, tgt, dataset, root / "nope")


def test_pseudo_labels_are_the_source_models_own_decoded_bev(root):
    model, _ = load_perception(checkpoint(root, "m2"))
    z = torch.randn(5, *MODELS["m2"].config.latent_shape)
    with torch.no_grad():
        expected = model.decoder.eval()(z).argmax(1)
    assert torch.equal(pseudo_labels(model, z)["bev"], expected)
    detection, _ = load_perception(checkpoint(root, "m7"))
    with pytest.raises(ValueError, match="source model decodes detection"):
        pseudo_labels(detection, torch.randn(2, *MODELS["m7"].config.latent_shape))


@pytest.mark.parametrize("kind", UNPAIRED_KINDS)
def test_an_unpaired_stitcher_fits_on_the_new_side_and_records_both_sides_routes(root, kind):
    spec = CASES["case1"]
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    dataset = collect_dataset(spec.dataset, root / "data", "tiny", TINY["steps"])
    options = {"epochs": 1, "batch_size": 6} if kind != "moments" else {}
    metrics = stitch_case(spec, kind, options, src, tgt, dataset, root / kind, n_pairs=None)
    sides = metrics["unpaired"]
    assert not set(sides["new"]) & set(sides["old"])
    assert metrics["n_pairs"] == sides["new_frames"] > 0 and sides["old_frames"] > 0
    assert metrics["alignment_table"]["stitched"] is not None
    written = json.loads((root / kind / "metrics.json").read_text())
    assert written["unpaired"] == sides and written["stitcher"] == kind


def new_sensors_dataset(root):
    """A dataset of case 5's new sensors only (suite2 on both sides, other routes than the
    paired dataset's: another seed), as a user after the hardware change collects it."""
    sides = {"scenario": "merge", "suite": "suite2", "domain": "sim"}
    path = root / "data" / "new_sensors_only"
    if not (path / "manifest.json").exists():
        both = {**sides, "pair_suite": "suite2", "pair_domain": "sim"}
        collect_paired(path, both, TINY["steps"], seed=7, test_fraction=0.5)  # both splits
    return path


def test_a_dataset_of_the_new_sensors_only_fits_through_the_new_model_alone(root):
    spec = CASES["case5"]  # m6 (suite2) -> m1 (suite1): suite1 is gone
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    new_data = new_sensors_dataset(root)
    options = {"epochs": 1, "batch_size": 6}
    metrics = stitch_case(
        spec, "decoder_pseudo", options, src, tgt, new_data, root / "new", new_sensors_only=True
    )
    episodes = [e for e in load_manifest(new_data)["episodes"] if e["split"] == "train"]
    assert metrics["unpaired"]["new"] == sorted(e["route_seed"] for e in episodes)
    assert metrics["unpaired"]["old"] == [] and metrics["unpaired"]["old_frames"] == 0
    assert metrics["n_pairs"] == sum(e["length"] for e in episodes)  # every new-side frame
    table = metrics["alignment_table"]
    assert table["target_native"] is None  # the old sensors are gone: nothing to compare
    assert 0.0 <= table["stitched"] <= 1.0 and 0.0 <= table["source_native"] <= 1.0
    assert set(metrics["alignment"].values()) == {None}
    assert metrics["pairs_cost"]["dataset_rows"] == load_manifest(new_data)["written"]


def test_a_dataset_of_the_new_sensors_only_refuses_what_it_cannot_fit(root):
    spec = CASES["case5"]
    src, tgt = checkpoint(root, spec.source), checkpoint(root, spec.target)
    new_data = new_sensors_dataset(root)
    with pytest.raises(ValueError, match=r"'moments' reads old latents .* \['decoder_label'"):
        stitch_case(spec, "moments", {}, src, tgt, new_data, root / "m", new_sensors_only=True)
    with pytest.raises(ValueError, match="no side of .* shows the new model's suite 'suite1'"):
        stitch_case(  # case 1's new model sees suite1, which this dataset does not show
            CASES["case1"],
            "decoder_pseudo",
            {"epochs": 1},
            checkpoint(root, "m2"),
            tgt,
            new_data,
            root / "m2",
            new_sensors_only=True,
        )


def test_the_trainer_fits_on_a_dataset_of_the_new_sensors_only(root, tiny_root):
    new_data = new_sensors_dataset(root)  # (collected by this module: anywhere on disk)
    command = [
        sys.executable,
        str(ROOT / "trainers" / "stitch.py"),
        "preset=tiny",
        "logger.backend=none",
        f"data_root={tiny_root}/data",
        f"perception_root={tiny_root}/perception",
        f"stitch_root={tiny_root}/stitch",
        "source=m6",
        "target=m1",
        "stitcher=decoder_pseudo",
        f"new_data={new_data}",
    ]
    out = run_captured(command, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "building" not in out.stdout  # its two models are current; nothing paired is read
    metrics = json.loads(
        next((tiny_root / "stitch").glob("case5_decoder_pseudo_*/metrics.json")).read_text()
    )
    assert metrics["unpaired"]["old"] == [] and metrics["alignment_table"]["target_native"] is None
    refused = run_captured([*command[:-2], "stitcher=linear", f"new_data={new_data}"], cwd=ROOT)
    assert refused.returncode != 0 and "'linear' reads old latents" in refused.stderr
