"""Training and evaluating perception models on a paired dataset side.

The pieces are reused by the stitch trainer: :func:`encode` turns sensors into latents, and
:func:`evaluate_latents` scores any latents through a decoder (the paper's alignment table).
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_stitch.checkpoints import (
    checkpoint_exists,
    load_checkpoint,
    load_state,
    save_checkpoint,
    save_state,
)
from torchrl_stitch.data import load_dataset, load_manifest
from torchrl_stitch.envs import BEV_CLASSES
from torchrl_stitch.figures import bev_comparison, detection_comparison
from torchrl_stitch.metrics import mean_average_precision, miou_from_confusion
from torchrl_stitch.metrics.perception import confusion_matrix
from torchrl_stitch.models import (
    PerceptionConfig,
    PerceptionModel,
    decode_detections,
    detection_loss,
    detection_targets,
)
from torchrl_stitch.models.perception import KIND
from torchrl_stitch.reporting import write_json

KL_WEIGHT = 0.01
"""Weight of the VAE's per-dimension KL term against the per-pixel cross-entropy."""


def manifest_hash(dataset_path: str | Path) -> str:
    manifest = load_manifest(dataset_path)
    payload = json.dumps(
        {"identity": manifest["identity"], "episodes": manifest["episodes"]}, sort_keys=True
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def side_data(dataset_path: str | Path, side: str, split: str, keys) -> TensorDict:
    """The sensors ``keys`` and labels of one side of a split, loaded in memory."""
    data = load_dataset(dataset_path, split)["pair", side]
    return TensorDict(
        {
            "sensors": data["sensors"].select(*keys).to_tensordict(),
            "labels": data["labels"].to_tensordict(),
        },
        batch_size=data.batch_size,
    )


def bev_class_weights(bev: torch.Tensor) -> torch.Tensor:
    """Inverse square-root class frequencies, normalised to mean 1."""
    counts = torch.bincount(bev.flatten().long(), minlength=len(BEV_CLASSES)).float()
    w = (counts.clamp(min=1) / counts.sum()).rsqrt()
    return w / w.mean()


def task_loss(
    model_decoder,
    z: torch.Tensor,
    labels: TensorDict,
    supervision: str,
    class_weights: torch.Tensor | None,
    extent_m: float,
) -> torch.Tensor:
    """The supervision's loss of decoding ``z`` (BEV cross-entropy or detection loss)."""
    out = model_decoder(z)
    if supervision == "bev":
        return F.cross_entropy(out, labels["bev"].long(), weight=class_weights)
    heat, reg, reg_mask = detection_targets(
        labels["boxes"], labels["boxes_mask"], out.shape[-1], extent_m
    )
    return detection_loss(out, heat, reg, reg_mask)


@torch.no_grad()
def encode(encoder, sensors: TensorDict, keys, batch_size: int = 256) -> torch.Tensor:
    """Latents of every row of ``sensors`` (eval mode: a VAE gives its mean), computed on the
    encoder's device, returned on the CPU."""
    was_training = encoder.training
    encoder.eval()
    device = next(encoder.parameters()).device
    out = [
        encoder(*[sensors[k][i : i + batch_size].to(device) for k in keys]).cpu()
        for i in range(0, sensors.shape[0], batch_size)
    ]
    encoder.train(was_training)
    return torch.cat(out)


@torch.no_grad()
def evaluate_latents(
    decoder,
    latents: torch.Tensor,
    labels: TensorDict,
    supervision: str,
    extent_m: float,
    batch_size: int = 256,
) -> dict:
    """The decoder's metric on ``latents``: mIoU (per class and mean) or mAP."""
    decoder.eval()
    device = next(decoder.parameters()).device

    def decode(i):
        return decoder(latents[i : i + batch_size].to(device)).cpu()

    if supervision == "bev":
        cm = torch.zeros(len(BEV_CLASSES), len(BEV_CLASSES), dtype=torch.int64)
        for i in range(0, latents.shape[0], batch_size):
            pred = decode(i).argmax(1)
            cm += confusion_matrix(pred, labels["bev"][i : i + batch_size].long(), len(BEV_CLASSES))
        result = miou_from_confusion(cm)
        return {
            "miou": result["mean"],
            "miou_per_class": dict(zip(BEV_CLASSES, result["per_class"], strict=True)),
        }
    predictions = []
    for i in range(0, latents.shape[0], batch_size):
        predictions += decode_detections(decode(i), extent_m)
    truth = ground_truth_boxes(labels, extent_m)
    return mean_average_precision(predictions, truth)


def ground_truth_boxes(labels: TensorDict, extent_m: float) -> list[np.ndarray]:
    """Per frame, the labelled boxes (x, y, length, width, heading) centred in the BEV area."""
    boxes, mask = labels["boxes"].numpy(), labels["boxes_mask"].numpy()
    inside = mask & (np.abs(boxes[..., 0]) < extent_m) & (np.abs(boxes[..., 1]) < extent_m)
    return [b[m, :5] for b, m in zip(boxes, inside, strict=True)]


def train_perception(
    config: PerceptionConfig,
    name: str,
    seed: int,
    dataset_path: str | Path,
    side: str,
    run_dir: str | Path,
    epochs: int,
    batch_size: int,
    lr: float,
    logger=None,
    device: str | torch.device = "cpu",
) -> dict:
    """Train ``config`` on ``side`` of the dataset (on ``device``), resuming from
    ``run_dir/last`` if present.

    Writes ``model.safetensors`` / ``model.json``, ``metrics.json`` and ``samples.png`` to
    ``run_dir`` and returns the metrics.
    """
    if epochs <= 0 or batch_size <= 0 or lr <= 0:
        raise ValueError(
            f"epochs, batch_size and lr must be positive, got {epochs}, {batch_size}, {lr}"
        )
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    keys = config.sensor_keys
    train = side_data(dataset_path, side, "train", keys)
    test = side_data(dataset_path, side, "test", keys)
    if train.shape[0] < batch_size or test.shape[0] == 0:
        raise ValueError(
            f"dataset {dataset_path} is too small: {train.shape[0]} train rows "
            f"(batch {batch_size}), {test.shape[0]} test rows"
        )
    torch.manual_seed(seed)
    model = PerceptionModel(config).to(device)
    steps_per_epoch = train.shape[0] // batch_size
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, lr, total_steps=epochs * steps_per_epoch, pct_start=0.15
    )
    weights = (
        bev_class_weights(train["labels", "bev"]).to(device)
        if config.supervision == "bev"
        else None
    )
    meta = {
        "kind": KIND,
        "name": name,
        "seed": seed,
        "config": config.to_dict(),
        "latent_shape": list(config.latent_shape),
        "sensor_keys": list(keys),
        "dataset": {
            "path": str(dataset_path),
            "side": side,
            "manifest_hash": manifest_hash(dataset_path),
        },
        "training": {"epochs": epochs, "batch_size": batch_size, "lr": lr},
        # the decoder's own class weights: a stitcher trained through it uses them too
        "class_weights": None if weights is None else weights.tolist(),
    }
    history, epoch, train_time = [], 0, 0.0
    last = run_dir / "last"
    if checkpoint_exists(last) and (run_dir / "last_state.pt").exists():
        state, saved_meta = load_checkpoint(last, kind=KIND)
        differ = [k for k in ("config", "dataset", "training") if saved_meta.get(k) != meta[k]]
        if differ:
            detail = "; ".join(
                f"{k}: {saved_meta.get(k)} in the checkpoint, {meta[k]} now" for k in differ
            )
            raise ValueError(
                f"{run_dir} holds a run made with other settings ({detail}): "
                "resume it with its own settings, or train into another folder"
            )
        model.load_state_dict({k: v.to(device) for k, v in state.items()})
        resume = load_state(run_dir / "last_state.pt")
        optimizer.load_state_dict(resume["optimizer"])
        schedule.load_state_dict(resume["schedule"])
        epoch, history, train_time = resume["epoch"], resume["history"], resume["train_time"]
        torch.set_rng_state(resume["rng"])
    bar = tqdm(
        total=epochs * steps_per_epoch,
        initial=epoch * steps_per_epoch,
        desc=f"train {name}",
        unit="batch",
    )
    while epoch < epochs:
        start = time.perf_counter()
        model.train()
        order = torch.randperm(
            train.shape[0], generator=torch.Generator().manual_seed(seed * 1000 + epoch)
        )
        losses = []
        for b in range(steps_per_epoch):
            batch = train[order[b * batch_size : (b + 1) * batch_size]].to(device)
            z, kl = model.encoder.encode(*[batch["sensors", k] for k in keys])
            loss = task_loss(
                model.decoder, z, batch["labels"], config.supervision, weights, config.bev_extent_m
            )
            loss = loss + KL_WEIGHT * kl.mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            losses.append(loss.item())
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
        epoch += 1
        train_time += time.perf_counter() - start
        history.append(float(np.mean(losses)))
        save_checkpoint(last, model.state_dict(), meta)
        save_state(
            run_dir / "last_state.pt",
            {
                "optimizer": optimizer.state_dict(),
                "schedule": schedule.state_dict(),
                "epoch": epoch,
                "history": history,
                "train_time": train_time,
                "rng": torch.get_rng_state(),
            },
        )
        if logger is not None:
            logger.log_scalar("perception/train_loss", history[-1], step=epoch)
    bar.close()

    model.eval()
    latents = encode(model.encoder, test["sensors"], keys)
    scores = evaluate_latents(
        model.decoder, latents, test["labels"], config.supervision, config.bev_extent_m
    )
    metrics = {
        "model": name,
        "test": scores,
        "loss_curve": history,
        "epochs": epochs,
        "train_rows": int(train.shape[0]),
        "test_rows": int(test.shape[0]),
        "train_time_s": train_time,
        "samples_per_s": epochs * steps_per_epoch * batch_size / max(train_time, 1e-9),
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    if logger is not None:
        key = config.metric
        if scores[key] is not None:
            logger.log_scalar(f"perception/test_{key}", scores[key], step=epoch)
    save_checkpoint(run_dir / "model", model.state_dict(), {**meta, "test": scores})
    write_json(run_dir / "metrics.json", metrics)
    sample_figure(run_dir / "samples.png", model, test, latents, name)
    return metrics


def sample_figure(
    path, model: PerceptionModel, test: TensorDict, latents: torch.Tensor, name: str, n: int = 4
) -> Path:
    """Ground truth against the model's prediction on ``n`` test frames spread over the split."""
    idx = torch.linspace(0, test.shape[0] - 1, n).long()
    labels = test["labels"][idx]
    with torch.no_grad():
        out = model.decoder(latents[idx].to(next(model.parameters()).device)).cpu()
    extent = model.config.bev_extent_m
    if model.config.supervision == "bev":
        return bev_comparison(
            path,
            {"ground truth": labels["bev"].numpy(), name: out.argmax(1).numpy()},
            title=f"{name} (test)",
        )
    predictions = [boxes for boxes, _ in decode_detections(out, extent)]
    return detection_comparison(
        path,
        labels["bev"].numpy(),
        ground_truth_boxes(labels, extent),
        {name: predictions},
        extent,
        title=f"{name} (test)",
    )
