"""Fitting a stitcher for a case and measuring the paper's alignment table.

Source encoder on the source side of the case's paired dataset, target encoder on the target
side; the stitcher is fitted on ``n_pairs`` training pairs and evaluated on the held-out test
split: alignment MSE and CKA, and the *target decoder's* metric on source-native,
target-native, direct and stitched latents.
"""

from __future__ import annotations

import os
import resource
import threading
import time
from functools import partial
from pathlib import Path

import torch

from torchrl_stitch.analysis import (
    cka_heatmap,
    feature_maps,
    layerwise_cka,
    linear_cka,
    tsne_figure,
    tsne_pair,
)
from torchrl_stitch.data import load_manifest
from torchrl_stitch.figures import bev_comparison, detection_comparison
from torchrl_stitch.models import decode_detections
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import MODELS, CaseSpec
from torchrl_stitch.reporting import write_json
from torchrl_stitch.stitching import make_stitcher, save_stitcher
from torchrl_stitch.training.perception import (
    encode,
    evaluate_latents,
    ground_truth_boxes,
    manifest_hash,
    side_data,
    task_loss,
)

CLOSED_FORM_PAIRS = 2048
"""Pairs the paper fits its linear stitcher on."""


def peak_host_memory_gb() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _resident_gb() -> float:
    """Resident memory of this process now (Linux: ``/proc/self/statm``)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


class HostMemoryPeak:
    """The host memory a block adds at its peak, above what the process held when it began
    (sampled every ``interval_s`` on a thread): a fit's own memory, not its dataset's."""

    def __init__(self, interval_s: float = 0.002):
        self.interval_s, self.peak_gb = interval_s, 0.0
        self._stop = threading.Event()

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak_gb = max(self.peak_gb, _resident_gb() - self._start)
            self._stop.wait(self.interval_s)

    def __enter__(self) -> HostMemoryPeak:
        self._start = _resident_gb()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_gb = max(self.peak_gb, _resident_gb() - self._start)


def pairs_cost(dataset_path: str | Path, pairs: int) -> dict:
    """What collecting ``pairs`` rows of the dataset cost: expert env steps (offline
    interaction, not the policy's) and their share of the collection's seconds (``None`` for
    a dataset collected before its manifest kept the time)."""
    manifest = load_manifest(dataset_path)
    seconds = manifest.get("collect_s")
    return {
        "expert_steps": pairs,
        "dataset_rows": manifest["written"],
        "collect_s": None if seconds is None else seconds * pairs / manifest["written"],
    }


def stitch_case(
    case: CaseSpec,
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
) -> dict:
    """Fit a ``kind`` stitcher for ``case`` on ``n_pairs`` training pairs (``None``: all);
    write ``stitcher.*``, ``metrics.json`` and ``comparison.png`` to ``run_dir``; return the
    metrics."""
    if n_pairs is not None and n_pairs <= 0:
        raise ValueError(f"n_pairs must be positive, got {n_pairs}")
    run_dir = Path(run_dir)
    source, src_meta = load_perception(source_checkpoint)
    target, tgt_meta = load_perception(target_checkpoint)
    source.to(device)  # encoding on the device; the closed forms fit in float64 on the CPU
    target.to(device)
    for meta, name in ((src_meta, case.source), (tgt_meta, case.target)):
        if meta["name"] != name:
            raise ValueError(f"{case.name} needs {name}, but the checkpoint holds {meta['name']}")
    src_keys, tgt_keys = source.config.sensor_keys, target.config.sensor_keys
    splits, encode_s = {}, {}
    for split in ("train", "test"):
        tic = time.perf_counter()
        src = side_data(dataset_path, case.source_side, split, src_keys)
        tgt = side_data(dataset_path, case.target_side, split, tgt_keys)
        splits[split] = {
            "z_src": encode(source.encoder, src["sensors"], src_keys),
            "z_tgt": encode(target.encoder, tgt["sensors"], tgt_keys),
            "labels": tgt["labels"],
        }
        encode_s[split] = time.perf_counter() - tic
    train, test = splits["train"], splits["test"]
    available = train["z_src"].shape[0]
    pick = torch.randperm(available, generator=torch.Generator().manual_seed(seed))
    pick = pick[:n_pairs] if n_pairs is not None else pick
    z_src, z_tgt, labels = train["z_src"][pick], train["z_tgt"][pick], train["labels"][pick]

    supervision, extent = target.config.supervision, target.config.bev_extent_m
    decoder_metric = "miou" if supervision == "bev" else "map50"
    same_shape = source.config.latent_shape == target.config.latent_shape
    stitcher = make_stitcher(
        kind, source.config.latent_shape, target.config.latent_shape, **options
    )
    fit_kwargs, weights = {}, None
    if stitcher.through_decoder:  # the decoder's loss as it was trained: its class weights
        weights = tgt_meta.get("class_weights")
        fit_kwargs = {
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
                curve.append({"step": step, decoder_metric: value})
                curve_s += time.perf_counter() - tic

        fit_kwargs["on_step"] = observe
    start = time.perf_counter()
    with HostMemoryPeak() as fit_memory:
        stitcher.fit(z_src, z_tgt, **fit_kwargs)
    fit_time = time.perf_counter() - start - curve_s  # the curve's evaluations are not the fit
    stitcher.eval()

    with torch.no_grad():
        stitched = stitcher(test["z_src"])

    def score(decoder, latents, sup):
        return evaluate_latents(decoder, latents, test["labels"], sup, extent)

    table = {
        "source_native": score(source.decoder, test["z_src"], source.config.supervision),
        "target_native": score(target.decoder, test["z_tgt"], supervision),
        "direct": score(target.decoder, test["z_src"], supervision) if same_shape else None,
        "stitched": score(target.decoder, stitched, supervision),
    }
    alignment = {
        "mse_stitched": float((stitched - test["z_tgt"]).pow(2).mean()),
        "mse_direct": float((test["z_src"] - test["z_tgt"]).pow(2).mean()) if same_shape else None,
        "cka_stitched": linear_cka(stitched, test["z_tgt"]),
        "cka_source_target": linear_cka(test["z_src"], test["z_tgt"]),
    }
    n_params = stitcher.num_parameters()
    fit_steps = len(getattr(stitcher, "loss_curve", None) or [])
    if curve and curve[-1]["step"] != fit_steps:
        curve.append({"step": fit_steps, decoder_metric: table["stitched"][decoder_metric]})
    metrics = {
        "case": case.name,
        "factor": case.factor,
        "source": case.source,
        "target": case.target,
        "stitcher": kind,
        "options": stitcher.options,
        "n_pairs": int(len(pick)),
        "n_pairs_requested": n_pairs,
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
        # trained stitchers: the test metric at steps 0, 1, 2, 4, ... and after the last step
        "fit_curve": curve,
        "fit_steps": fit_steps,
    }
    save_stitcher(
        run_dir / "stitcher",
        stitcher,
        case=case.name,
        source_checkpoint=str(source_checkpoint),
        target_checkpoint=str(target_checkpoint),
        dataset={"path": str(dataset_path), "manifest_hash": manifest_hash(dataset_path)},
        n_pairs=int(len(pick)),
    )
    metrics["layerwise_cka"] = representation_figures(
        run_dir, case, source, target, dataset_path, seed
    )
    write_json(run_dir / "metrics.json", metrics)
    comparison_figure(run_dir / "comparison.png", case, kind, source, target, test, stitched)
    return metrics


ENCODER_LAYERS = ("camera_to_bev", "lidar_net", "fuse.0", "fuse.1", "fuse.2", "head")
"""Encoder stages compared by the layer-wise CKA (those a modality lacks are skipped)."""


def representation_figures(
    run_dir: Path, case: CaseSpec, source, target, dataset_path, seed: int, n: int = 256
) -> dict:
    """The paper's CKA heat-map (layer by layer, source against target encoder on the same
    test states) and t-SNE of both latents with shared clusters: ``cka.png``, ``tsne.png``."""
    feats = {}
    for role, model, side in (
        ("source", source, case.source_side),
        ("target", target, case.target_side),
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
        title=f"{case.name}: layer-wise CKA ({case.factor})",
        label_a=f"source {case.source}",
        label_b=f"target {case.target}",
    )
    z_src, z_tgt = feats["source"]["head"], feats["target"]["head"]
    tsne_figure(
        run_dir / "tsne.png",
        tsne_pair(z_src, z_tgt, seed=seed),
        title_a=f"source {case.source}",
        title_b=f"target {case.target}",
        title=f"{case.name} latents",
    )
    return {"source_layers": names_a, "target_layers": names_b, "matrix": matrix.tolist()}


def comparison_figure(
    path, case: CaseSpec, kind: str, source, target, test: dict, stitched: torch.Tensor, n: int = 4
) -> Path:
    """The paper's visual comparison: ground truth / source native / target native / direct /
    stitched, on ``n`` test frames."""
    idx = torch.linspace(0, test["z_src"].shape[0] - 1, n).long()
    labels = test["labels"][idx]
    same_shape = source.config.latent_shape == target.config.latent_shape
    latents = {
        f"source ({case.source})": (source.decoder, test["z_src"][idx]),
        f"target ({case.target})": (target.decoder, test["z_tgt"][idx]),
    }
    if same_shape:
        latents["direct"] = (target.decoder, test["z_src"][idx])
    latents[kind] = (target.decoder, stitched[idx])
    title = f"{case.name}: {MODELS[case.source].name} -> {MODELS[case.target].name}"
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
