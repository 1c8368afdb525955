"""Fitting a stitcher for a case and measuring the paper's alignment table.

Source encoder on the source side of the case's paired dataset, target encoder on the target
side; the stitcher is fitted on ``n_pairs`` training pairs and evaluated on the held-out test
split: alignment MSE and CKA, and the *target decoder's* metric on source-native,
target-native, direct and stitched latents. A stitcher that reads no old latent may instead
fit on a dataset of the new sensors only (``new_sensors_only``): the old sensors are gone, so
the measures that compare with target latents are ``None``.
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_stitch.analysis import linear_cka
from torchrl_stitch.data import load_dataset, load_manifest
from torchrl_stitch.devices import HostMemoryPeak, peak_host_memory_gb
from torchrl_stitch.downstream import (
    load_downstream,
)
from torchrl_stitch.figures import bev_comparison, detection_comparison
from torchrl_stitch.models import decode_detections
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import CaseSpec
from torchrl_stitch.reporting import write_json
from torchrl_stitch.stitching import make_stitcher, save_stitcher, stitcher_class
from torchrl_stitch.stitching.kinds import STITCHERS
from torchrl_stitch.training.encoded import (
    check_models,
    encode_new_side,
    encode_splits,
    load_pairs,
    native_scores,
)
from torchrl_stitch.training.perception import (
    evaluate_latents,
    ground_truth_boxes,
    manifest_hash,
    task_loss,
)
from torchrl_stitch.training.policy_objective import PolicyObjective
from torchrl_stitch.training.world_model_objective import WorldModelObjective
from torchrl_stitch.updates import Update, case_update

CLOSED_FORM_PAIRS = 2048
"""Pairs the paper fits its linear stitcher on."""


def pairs_cost(dataset_path: str | Path, pairs: int) -> dict:
    """What collecting ``pairs`` rows of the dataset cost: expert env steps (offline
    interaction, not the policy's) and their share of the collection's seconds."""
    manifest = load_manifest(dataset_path)
    return {
        "expert_steps": pairs,
        "dataset_rows": manifest["written"],
        "collect_s": manifest["collect_s"] * pairs / manifest["written"],
    }


def episode_pick(
    lengths: list[int], n_pairs: int | None, seed: int
) -> tuple[torch.Tensor, list[int]]:
    """Rows of whole episodes, in order, for stitchers fitted on sequences: episodes in the
    order ``seed`` shuffles them until ``n_pairs`` rows (``None``: all), the last one cut
    short (a context only looks back). Returns the rows and where each picked episode starts
    among them."""
    offsets = torch.tensor([0, *lengths]).cumsum(0)
    order = torch.randperm(len(lengths), generator=torch.Generator().manual_seed(seed))
    return _take_episodes(offsets, order.tolist(), n_pairs)


def _take_episodes(
    offsets: torch.Tensor, order: list[int], n_rows: int | None
) -> tuple[torch.Tensor, list[int]]:
    """The rows of episodes ``order`` (episode ``e`` holds rows ``offsets[e]`` to
    ``offsets[e + 1]``), whole and in that order, until ``n_rows`` rows (``None``: all; the
    last one cut short), and where each taken episode starts among them."""
    lengths = [int(offsets[e + 1] - offsets[e]) for e in order]
    wanted = sum(lengths) if n_rows is None else min(n_rows, sum(lengths))
    rows, starts, total = [], [], 0
    for e, length in zip(order, lengths, strict=True):
        if total >= wanted:
            break
        take = min(length, wanted - total)
        starts.append(total)
        rows.append(torch.arange(offsets[e], offsets[e] + take))
        total += take
    return torch.cat(rows), starts


def _route_halves(dataset_path: str | Path, seed: int):
    """The train split's episodes, shuffled by ``seed`` and split in two halves of disjoint
    route seeds (new side first): the episodes, their row offsets, the two halves and the
    generator, for the draws that follow."""
    episodes = [e for e in load_manifest(dataset_path)["episodes"] if e["split"] == "train"]
    if len(episodes) < 2:
        raise ValueError(
            f"an unpaired fit needs two train episodes or more (new and old sides on other "
            f"routes); {dataset_path} holds {len(episodes)}"
        )
    offsets = torch.tensor([0, *(e["length"] for e in episodes)]).cumsum(0)
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(episodes), generator=generator).tolist()
    halves = order[: len(order) // 2], order[len(order) // 2 :]
    return episodes, offsets, halves, generator


def _sides(episodes, halves) -> dict:
    return {
        side: sorted(episodes[e]["route_seed"] for e in half)
        for side, half in zip(("new", "old"), halves, strict=True)
    }


def unpaired_rows(
    dataset_path: str | Path, new_frames: int | None, seed: int
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Train rows for a stitcher fitted without pairs: the train split's episodes, shuffled by
    ``seed``, split in two halves of disjoint route seeds, the first seen through the new
    sensors only (``new_frames`` of its rows drawn by ``seed``; ``None``: all), the second
    through the old ones only. Returns the new-side rows, the old-side rows and the route
    seeds of each side."""
    episodes, offsets, halves, generator = _route_halves(dataset_path, seed)
    new, old = (torch.cat([torch.arange(offsets[e], offsets[e + 1]) for e in h]) for h in halves)
    new = new[torch.randperm(len(new), generator=generator)]
    new = new[:new_frames] if new_frames is not None else new
    return new, old, _sides(episodes, halves)


def unpaired_episodes(
    dataset_path: str | Path, new_frames: int | None, seed: int
) -> tuple[torch.Tensor, list[int], torch.Tensor, dict]:
    """:func:`unpaired_rows`' two sides for a stitcher fitted on sequences: the new side's
    episodes whole, in order, until ``new_frames`` rows (``None``: all; the last one cut
    short, a context only looks back). Returns the new-side rows, where each of their
    episodes starts among them, the old-side rows and the route seeds of each side."""
    episodes, offsets, halves, _ = _route_halves(dataset_path, seed)
    new, starts = _take_episodes(offsets, halves[0], new_frames)
    old = torch.cat([torch.arange(offsets[e], offsets[e + 1]) for e in halves[1]])
    return new, starts, old, _sides(episodes, halves)


def new_sensors_rows(
    dataset_path: str | Path, new_frames: int | None, seed: int
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Train rows of a dataset of the new sensors only, for a stitcher fitted without pairs:
    every train episode on the new side (``new_frames`` of its rows drawn by ``seed``;
    ``None``: all), none on the old side. Returns them as :func:`unpaired_rows` does."""
    episodes = [e for e in load_manifest(dataset_path)["episodes"] if e["split"] == "train"]
    rows = sum(e["length"] for e in episodes)
    new = torch.randperm(rows, generator=torch.Generator().manual_seed(seed))
    new = new[:new_frames] if new_frames is not None else new
    routes = {"new": sorted(e["route_seed"] for e in episodes), "old": []}
    return new, torch.zeros(0, dtype=torch.long), routes


def check_new_sensors_only(kind: str) -> None:
    """Refuse a stitcher that cannot fit on the new sensors alone, naming those that can."""
    able = [k for k, c in STITCHERS.items() if c.unpaired and not c.reads_target_latents]
    if kind not in able:
        stitcher_class(kind)  # an unknown kind: named as such
        raise ValueError(
            f"stitcher {kind!r} reads old latents (pairs, or old data of other routes), which "
            f"a dataset of the new sensors only does not hold; stitchers fitted on it: {able}"
        )


def pseudo_labels(source, z_src: torch.Tensor, batch_size: int = 256) -> TensorDict:
    """The BEV the source model's own decoder reads from ``z_src``: the labels an unpaired
    stitcher is trained on when no ground truth is kept."""
    if source.config.supervision != "bev":
        raise ValueError(
            f"pseudo-labels are decoded BEV maps; the source model decodes "
            f"{source.config.supervision}"
        )
    device = next(source.decoder.parameters()).device
    source.decoder.eval()
    with torch.no_grad():
        bev = torch.cat(
            [
                source.decoder(z_src[i : i + batch_size].to(device)).argmax(1).cpu()
                for i in range(0, z_src.shape[0], batch_size)
            ]
        )
    return TensorDict({"bev": bev}, batch_size=[z_src.shape[0]])


def split_episodes(dataset_path: str | Path, split: str) -> list[int]:
    """The lengths of ``split``'s episodes, in the order their rows are stored."""
    return [e["length"] for e in load_manifest(dataset_path)["episodes"] if e["split"] == split]


def stitch_case(
    case: CaseSpec | Update,
    kind: str,
    options: dict,
    source_checkpoint: str | Path,
    target_checkpoint: str | Path,
    dataset_path: str | Path,
    run_dir: str | Path,
    n_pairs: int | None = CLOSED_FORM_PAIRS,
    seed: int = 0,
    downstream_parameters: int | None = None,
    device: str | torch.device = "cpu",
    downstream_checkpoint: str | Path | None = None,
    figures: bool = True,
    pairs: str | Path | None = None,
    new_sensors_only: bool = False,
) -> dict:
    """Fit a ``kind`` stitcher for ``case`` (a registry case or any :class:`Update`) on
    ``n_pairs`` training pairs (``None``: all); write ``stitcher.*``, ``metrics.json`` and,
    with ``figures``, ``comparison.png`` to ``run_dir``; return the metrics. ``pairs`` is the
    update's encode stage (:func:`~torchrl_stitch.training.encoded.encode_update`: both
    splits encoded, the native decoders scored); without it both are computed here. A
    stitcher fitted through the policy (``policy``, ``policy_conv``) reads the frozen
    downstream at ``downstream_checkpoint`` and the pairs' recorded actions; ``world_model``
    reads it and the new side's recorded actions and rewards. With
    ``new_sensors_only``, ``dataset_path`` is a dataset of the new sensors only
    (:func:`check_new_sensors_only` says which kinds fit on it): its side that shows the
    source model's sensors is read, nothing else."""
    if n_pairs is not None and n_pairs <= 0:
        raise ValueError(f"n_pairs must be positive, got {n_pairs}")
    if new_sensors_only:
        check_new_sensors_only(kind)
    if isinstance(case, CaseSpec):
        case = case_update(case.name)
    run_dir = Path(run_dir)
    source, src_meta = load_perception(source_checkpoint)
    target, tgt_meta = load_perception(target_checkpoint)
    source.to(device)  # encoding on the device; the closed forms fit in float64 on the CPU
    target.to(device)
    check_models(case, src_meta, tgt_meta)
    if new_sensors_only:
        splits, encode_s = encode_new_side(source, dataset_path)
        natives = native_scores(source, target, splits["test"])
    elif pairs is None:
        splits, encode_s = encode_splits(case, source, target, dataset_path)
        natives = native_scores(source, target, splits["test"])
    else:  # the update's encode stage, shared by its stitchers
        splits, pairs_meta = load_pairs(pairs, dataset_path)
        encode_s, natives = pairs_meta["encode_s"], pairs_meta["decoder_scores"]
    train, test = splits["train"], splits["test"]
    available = train["z_src"].shape[0]
    stitcher = make_stitcher(
        kind, source.config.latent_shape, target.config.latent_shape, **options
    )
    unpaired = None
    if stitcher.through_policy:  # fitted on sequences: whole episodes
        pick, starts = episode_pick(split_episodes(dataset_path, "train"), n_pairs, seed)
    elif stitcher.reads_downstream:  # unpaired on sequences: the new side's episodes whole
        pick, starts, old_rows, routes = unpaired_episodes(dataset_path, n_pairs, seed)
        unpaired = {**routes, "new_frames": len(pick), "old_frames": len(old_rows)}
    elif stitcher.unpaired:  # the new side and the old side on disjoint routes
        rows = new_sensors_rows if new_sensors_only else unpaired_rows
        pick, old_rows, routes = rows(dataset_path, n_pairs, seed)
        unpaired = {**routes, "new_frames": len(pick), "old_frames": len(old_rows)}
    else:
        pick = torch.randperm(available, generator=torch.Generator().manual_seed(seed))
        pick = pick[:n_pairs] if n_pairs is not None else pick
    z_src, labels = train["z_src"][pick], train["labels"][pick]
    if unpaired is None:
        z_tgt = train["z_tgt"][pick]
    else:  # old latents of other states, for the kinds that read any
        z_tgt = train["z_tgt"][old_rows] if stitcher.reads_target_latents else None
        if stitcher.pseudo_labels:
            labels = pseudo_labels(source, z_src)

    supervision, extent = target.config.supervision, target.config.bev_extent_m
    decoder_metric = target.config.metric
    fit_kwargs, weights, objectives = {}, None, {}
    if stitcher.reads_downstream:
        if downstream_checkpoint is None:
            raise ValueError(
                f"{kind} is fitted through the frozen downstream: give the native stack of "
                f"{case.target} (downstream_checkpoint)"
            )
        downstream, _ = load_downstream(downstream_checkpoint, device=device)
        recorded = {split: load_dataset(dataset_path, split) for split in ("train", "test")}
        test_lengths = split_episodes(dataset_path, "test")
        test_starts = torch.tensor([0, *test_lengths[:-1]]).cumsum(0).tolist()
        starts_of = {"train": starts, "test": test_starts}
        rows_of = {"train": pick, "test": slice(None)}
        z_of = {"train": z_src, "test": test["z_src"]}
        for split in ("train", "test"):
            actions = recorded[split]["action"].float()[rows_of[split]]
            if stitcher.through_policy:  # against the native latents of the same states
                native = z_tgt if split == "train" else test["z_tgt"]
                objective = PolicyObjective(
                    downstream, native, actions, starts_of[split], stitcher.summary_weight
                )
            else:  # the new sensors' own recordings: actions and rewards
                rewards = recorded[split]["next", "reward"][rows_of[split]]
                objective = WorldModelObjective(
                    downstream, actions, rewards, starts_of[split], stitcher.reward_weight
                )
            objectives[split] = (objective, z_of[split])
        fit_kwargs["objective"] = objectives["train"][0]
    if stitcher.through_decoder:  # the decoder's loss as it was trained: its class weights
        weights = tgt_meta.get("class_weights")
        fit_kwargs |= {
            "decoder": target.decoder,
            "labels": labels,
            "task_loss": partial(
                task_loss,
                supervision=supervision,
                class_weights=None if weights is None else torch.tensor(weights, device=device),
                extent_m=extent,
            ),
        }
    curve, curve_s = [], 0.0
    if stitcher.through_decoder:  # the target metric against optimiser steps (1, 2, 4, ...)

        def observe(step, fitting):
            nonlocal curve_s
            if step & (step - 1) == 0:  # 0 and the powers of two
                tic = time.perf_counter()
                value = evaluate_latents(
                    target.decoder,
                    fitting(test["z_src"].to(device)),
                    test["labels"],
                    supervision,
                    extent,
                )[decoder_metric]
                # the map at this step, for measures read later (d_A through a native stack)
                snapshot = f"curve/step-{step:06d}"
                save_stitcher(run_dir / snapshot, fitting, case=case.name, step=step)
                curve.append({"step": step, decoder_metric: value, "checkpoint": snapshot})
                curve_s += time.perf_counter() - tic

        fit_kwargs["on_step"] = observe
    downstream_objective = {}
    if objectives:  # the objective at the closed-form start the fit refines
        start_map = stitcher.closed_form_start(z_src, z_tgt)
        downstream_objective = {
            split: {"start": objective.evaluate(start_map, z)}
            for split, (objective, z) in objectives.items()
        }
    start = time.perf_counter()
    with HostMemoryPeak() as fit_memory:
        stitcher.fit(z_src, z_tgt, **fit_kwargs)
    fit_time = time.perf_counter() - start - curve_s  # the curve's evaluations are not the fit
    stitcher.eval()
    for split, (objective, z) in objectives.items():
        downstream_objective[split]["end"] = objective.evaluate(stitcher, z)

    with torch.no_grad():
        stitched = stitcher(test["z_src"])

    table = {
        **natives,
        "stitched": evaluate_latents(target.decoder, stitched, test["labels"], supervision, extent),
    }
    alignment = alignment_measures(stitched, test["z_src"], test.get("z_tgt", None))
    n_params = stitcher.num_parameters()
    fit_steps = len(getattr(stitcher, "loss_curve", None) or [])
    if curve and curve[-1]["step"] != fit_steps:
        curve.append(
            {
                "step": fit_steps,
                decoder_metric: table["stitched"][decoder_metric],
                "checkpoint": "stitcher",
            }
        )
    metrics = {
        "case": case.name,
        "factor": case.factor,
        "source": case.source,
        "target": case.target,
        "stitcher": kind,
        "options": stitcher.options,
        "n_pairs": int(len(pick)),
        "n_pairs_requested": n_pairs,
        # unpaired stitchers: the routes of each side (disjoint) and the frames of each
        "unpaired": unpaired,
        "test_pairs": int(test["z_src"].shape[0]),
        "fit_time_s": fit_time,
        "fit_peak_host_memory_gb": fit_memory.peak_gb,
        "peak_host_memory_gb": peak_host_memory_gb(),
        # end to end: the pairs (driven by the expert, offline), both encoders on them, the fit
        "pairs_cost": pairs_cost(dataset_path, int(len(pick))),
        "encode_s": encode_s["train"],
        "stitcher_parameters": n_params,
        "downstream_parameters": downstream_parameters,
        "stitcher_parameters_pct_of_downstream": 100.0 * n_params / downstream_parameters
        if downstream_parameters
        else None,
        "decoder_metric": decoder_metric,
        "alignment_table": {
            k: (v[decoder_metric] if v is not None else None) for k, v in table.items()
        },
        "decoder_scores": table,
        "alignment": alignment,
        "loss_curve": getattr(stitcher, "loss_curve", None),
        "task_loss_class_weights": weights,
        # trained stitchers: the test metric at steps 0, 1, 2, 4, ... and after the last step,
        # each point with the map at that step (a checkpoint relative to run_dir)
        "fit_curve": curve,
        "fit_steps": fit_steps,
        # policy stitchers: action divergence and summary MSE to the native pipeline, at the
        # closed-form start and fitted, on the fitted pairs and the held-out test states
        "policy_objective": downstream_objective if stitcher.through_policy else None,
        # world_model: the surprise and the reward error on the new side's recordings, at the
        # moments start and fitted, on the fitted episodes and the test split's
        "world_model_objective": None if stitcher.through_policy else downstream_objective or None,
    }
    save_stitcher(
        run_dir / "stitcher",
        stitcher,
        case=case.name,
        source_checkpoint=str(source_checkpoint),
        target_checkpoint=str(target_checkpoint),
        dataset={"path": str(dataset_path), "manifest_hash": manifest_hash(dataset_path)},
        n_pairs=int(len(pick)),
        downstream=None if downstream_checkpoint is None else str(downstream_checkpoint),
    )
    if figures:
        comparison_figure(run_dir / "comparison.png", case, kind, source, target, test, stitched)
    write_json(run_dir / "metrics.json", metrics)
    return metrics


def alignment_measures(
    stitched: torch.Tensor, z_src: torch.Tensor, z_tgt: torch.Tensor | None
) -> dict:
    """The stitched and the source latents of the test states against their target latents
    (each ``None`` without target latents: a dataset of the new sensors only)."""
    held = z_tgt is not None
    return {
        "mse_stitched": float((stitched - z_tgt).pow(2).mean()) if held else None,
        # the held-out residual against the target latents' own spread (1: no better than
        # their mean)
        "relative_residual": float(
            (stitched - z_tgt).pow(2).sum() / (z_tgt - z_tgt.mean(0)).pow(2).sum()
        )
        if held
        else None,
        "mse_direct": float((z_src - z_tgt).pow(2).mean())
        if held and z_src.shape == z_tgt.shape
        else None,
        "cka_stitched": linear_cka(stitched, z_tgt) if held else None,
        "cka_source_target": linear_cka(z_src, z_tgt) if held else None,
    }


def comparison_figure(
    path, case: Update, kind: str, source, target, test: dict, stitched: torch.Tensor, n: int = 4
) -> Path:
    """The paper's visual comparison: ground truth / source native / target native / direct /
    stitched, on ``n`` test frames."""
    idx = torch.linspace(0, test["z_src"].shape[0] - 1, n).long()
    labels = test["labels"][idx]
    same_shape = source.config.latent_shape == target.config.latent_shape
    latents = {f"source ({case.source})": (source.decoder, test["z_src"][idx])}
    if "z_tgt" in test.keys():  # (a dataset of the new sensors only holds none)
        latents[f"target ({case.target})"] = (target.decoder, test["z_tgt"][idx])
    if same_shape:
        latents["direct"] = (target.decoder, test["z_src"][idx])
    latents[kind] = (target.decoder, stitched[idx])
    title = f"{case.name}: {case.source} -> {case.target}"
    with torch.no_grad():
        outputs = {name: decoder.eval()(z) for name, (decoder, z) in latents.items()}
    extent = target.config.bev_extent_m
    if target.config.supervision == "bev":
        panels = {"ground truth": labels["bev"].numpy()}
        panels.update({name: out.argmax(1).numpy() for name, out in outputs.items()})
        return bev_comparison(path, panels, title=title)
    panels = {name: [b for b, _ in decode_detections(out, extent)] for name, out in outputs.items()}
    return detection_comparison(
        path, labels["bev"].numpy(), ground_truth_boxes(labels, extent), panels, extent, title=title
    )
