"""Both encoders of an update on its paired dataset, once: what every stitcher of the update
fits and is measured on.

:func:`encode_update` runs the source encoder on the source side and the target encoder on the
target side of both splits, scores the target decoder on the source-native, target-native and
direct latents of the test split, and measures the representations (CKA layer by layer,
t-SNE). ``trainers/encode.py`` writes it as a stage (``pairs.safetensors`` + ``pairs.json``,
``metrics.json``, ``cka.png``, ``tsne.png``) that a case's stitch stages share.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_stitch.analysis import (
    cka_heatmap,
    feature_maps,
    layerwise_cka,
    linear_cka,
    tsne_figure,
    tsne_pair,
)
from torchrl_stitch.checkpoints import load_checkpoint, save_checkpoint
from torchrl_stitch.data import load_manifest
from torchrl_stitch.models.perception import PerceptionModel, load_perception
from torchrl_stitch.training.perception import (
    encode,
    evaluate_latents,
    manifest_hash,
    side_data,
)
from torchrl_stitch.updates import Update

KIND = "encoded_pairs"
"""The checkpoint kind of an update's encoded pairs."""
SPLITS = ("train", "test")
ENCODER_LAYERS = ("camera_to_bev", "lidar_net", "fuse.0", "fuse.1", "fuse.2", "head")
"""Encoder stages compared by the layer-wise CKA (those a modality lacks are skipped)."""


def encode_splits(
    update: Update, source: PerceptionModel, target: PerceptionModel, dataset_path
) -> tuple[dict[str, TensorDict], dict[str, float]]:
    """Per split, the source latents ``z_src``, the target latents ``z_tgt`` and the target
    side's ``labels`` of the same states; and the seconds each split took."""
    splits, seconds = {}, {}
    src_keys, tgt_keys = source.config.sensor_keys, target.config.sensor_keys
    for split in SPLITS:
        tic = time.perf_counter()
        src = side_data(dataset_path, update.source_side, split, src_keys)
        tgt = side_data(dataset_path, update.target_side, split, tgt_keys)
        z_src = encode(source.encoder, src["sensors"], src_keys)
        splits[split] = TensorDict(
            {
                "z_src": z_src,
                "z_tgt": encode(target.encoder, tgt["sensors"], tgt_keys),
                "labels": tgt["labels"],
            },
            batch_size=[z_src.shape[0]],
        )
        seconds[split] = time.perf_counter() - tic
    return splits, seconds


def encode_new_side(
    source: PerceptionModel, dataset_path
) -> tuple[dict[str, TensorDict], dict[str, float]]:
    """Per split, the source latents ``z_src`` and the ``labels`` of a dataset of the new
    sensors only (the side that shows the source model's suite in its domain; no target
    latents: the old sensors are gone); and the seconds each split took."""
    side = new_sensors_side(dataset_path, source.config)
    keys = source.config.sensor_keys
    splits, seconds = {}, {}
    for split in SPLITS:
        tic = time.perf_counter()
        data = side_data(dataset_path, side, split, keys)
        if data.shape[0] == 0:
            raise ValueError(
                f"{dataset_path} holds no {split} rows: collect more steps (or a larger "
                "test_fraction), so that the stitcher has rows to fit on and to be scored on"
            )
        z_src = encode(source.encoder, data["sensors"], keys)
        splits[split] = TensorDict(
            {"z_src": z_src, "labels": data["labels"]}, batch_size=[z_src.shape[0]]
        )
        seconds[split] = time.perf_counter() - tic
    return splits, seconds


def new_sensors_side(dataset_path, config) -> str:
    """The side (``"a"``, else ``"b"``) of a collected dataset that shows ``config``'s suite
    rendered in its domain; refused, naming both sides, where neither does."""
    env = load_manifest(dataset_path)["identity"]["env"]
    sides = {"a": (env["suite"], env["domain"]), "b": (env["pair_suite"], env["pair_domain"])}
    for side, shown in sides.items():
        if shown == (config.suite, config.domain):
            return side
    raise ValueError(
        f"no side of {dataset_path} shows the new model's suite {config.suite!r} in domain "
        f"{config.domain!r} (sides: a={'/'.join(sides['a'])}, b={'/'.join(sides['b'])}): "
        "collect it with trainers/collect.py env.suite=<its suite> env.domain=<its domain>"
    )


def native_scores(source: PerceptionModel, target: PerceptionModel, test: TensorDict) -> dict:
    """The decoders' metrics on the test split without a stitcher: the source decoder on its
    own latents, the target decoder on its own (``None`` without target latents) and on the
    source's (``direct``, where the shapes match; else ``None``)."""
    extent = target.config.bev_extent_m

    def score(decoder, latents, supervision):
        return evaluate_latents(decoder, latents, test["labels"], supervision, extent)

    same_shape = source.config.latent_shape == target.config.latent_shape
    supervision = target.config.supervision
    return {
        "source_native": score(source.decoder, test["z_src"], source.config.supervision),
        "target_native": score(target.decoder, test["z_tgt"], supervision)
        if "z_tgt" in test.keys()
        else None,
        "direct": score(target.decoder, test["z_src"], supervision) if same_shape else None,
    }


def representation_figures(
    run_dir: Path, update: Update, source, target, dataset_path, seed: int, n: int = 256
) -> dict:
    """The paper's CKA heat-map (layer by layer, source against target encoder on the same
    test states) and t-SNE of both latents with shared clusters: ``cka.png``, ``tsne.png``."""
    feats = {}
    for role, model, side in (
        ("source", source, update.source_side),
        ("target", target, update.target_side),
    ):
        keys = model.config.sensor_keys
        data = side_data(dataset_path, side, "test", keys)[:n]
        modules = dict(model.encoder.named_modules())
        layers = [name for name in ENCODER_LAYERS if name in modules]
        feats[role] = feature_maps(
            model.encoder.eval(), layers, *[data["sensors", k] for k in keys]
        )
    names_a, names_b, matrix = layerwise_cka(feats["source"], feats["target"])
    cka_heatmap(
        run_dir / "cka.png",
        names_a,
        names_b,
        matrix,
        title=f"{update.name}: layer-wise CKA ({update.factor})",
        label_a=f"source {update.source}",
        label_b=f"target {update.target}",
    )
    z_src, z_tgt = feats["source"]["head"], feats["target"]["head"]
    tsne_figure(
        run_dir / "tsne.png",
        tsne_pair(z_src, z_tgt, seed=seed),
        title_a=f"source {update.source}",
        title_b=f"target {update.target}",
        title=f"{update.name} latents",
    )
    return {"source_layers": names_a, "target_layers": names_b, "matrix": matrix.tolist()}


def check_models(update: Update, source_meta: dict, target_meta: dict) -> None:
    """Refuse checkpoints that are not the registry models the update names."""
    for meta, ref in ((source_meta, update.source_ref), (target_meta, update.target_ref)):
        if ref.model is not None and meta["name"] != ref.model:
            raise ValueError(
                f"{update.name} needs {ref.model}, but the checkpoint holds {meta['name']}"
            )


def encode_update(
    update: Update,
    source_checkpoint: str | Path,
    target_checkpoint: str | Path,
    dataset_path: str | Path,
    run_dir: str | Path,
    seed: int = 0,
    device: str | torch.device = "cpu",
    figures: bool = True,
) -> dict:
    """Encode both splits of ``update``'s paired dataset with both encoders, score the native
    decoders on the test split and, with ``figures``, draw the representation figures; write
    ``pairs.*`` and ``metrics.json`` to ``run_dir``; return the metrics."""
    run_dir = Path(run_dir)
    source, src_meta = load_perception(source_checkpoint)
    target, tgt_meta = load_perception(target_checkpoint)
    check_models(update, src_meta, tgt_meta)
    source.to(device)
    target.to(device)
    splits, seconds = encode_splits(update, source, target, dataset_path)
    scores = native_scores(source, target, splits["test"])
    test = splits["test"]
    metrics = {
        "update": update.name,
        "factor": update.factor,
        "source": update.source,
        "target": update.target,
        "decoder_metric": target.config.metric,
        "decoder_scores": scores,
        "cka_source_target": linear_cka(test["z_src"], test["z_tgt"]),
        "mse_direct": float((test["z_src"] - test["z_tgt"]).pow(2).mean())
        if source.config.latent_shape == target.config.latent_shape
        else None,
        "pairs": {split: int(splits[split].shape[0]) for split in SPLITS},
        "encode_s": seconds,
    }
    meta = {
        "kind": KIND,
        "update": update.name,
        "source_checkpoint": str(source_checkpoint),
        "target_checkpoint": str(target_checkpoint),
        "dataset": {"path": str(dataset_path), "manifest_hash": manifest_hash(dataset_path)},
        "decoder_scores": scores,
        "encode_s": seconds,
    }
    state = {
        f"{split}.{key}": value
        for split in SPLITS
        for key, value in splits[split].flatten_keys(".").items()
    }
    save_checkpoint(run_dir / "pairs", state, meta)
    if figures:
        metrics["layerwise_cka"] = representation_figures(
            run_dir, update, source, target, dataset_path, seed
        )
    return metrics


def load_pairs(path: str | Path, dataset_path: str | Path) -> tuple[dict[str, TensorDict], dict]:
    """An update's encoded pairs (``path``: the ``pairs`` checkpoint of an encode stage) and
    their description; refused when they were encoded from another dataset."""
    state, meta = load_checkpoint(path, kind=KIND)
    if meta["dataset"]["manifest_hash"] != manifest_hash(dataset_path):
        raise ValueError(
            f"the pairs at {path} were encoded from another dataset than {dataset_path}: "
            "run trainers/encode.py on it again"
        )
    splits = {}
    for split in SPLITS:
        own = {k.split(".", 1)[1]: v for k, v in state.items() if k.startswith(f"{split}.")}
        rows = own["z_src"].shape[0]
        splits[split] = TensorDict(own, batch_size=[rows]).unflatten_keys(".")
    return splits, meta
