"""Encode an update's paired dataset with both encoders, once for all its stitchers.

    python trainers/encode.py case=case5 preset=full
    python trainers/encode.py source=m3 target=m2        # any two registry models
    python trainers/encode.py source=runs/perception/mine/model target=m1   # a user's checkpoint

Runs the source encoder on the source side and the target encoder on the target side of both
splits, scores the native decoders on the test split and draws the layer-wise CKA and the
t-SNE; writes ``pairs.safetensors`` + ``pairs.json``, ``metrics.json``, ``cka.png`` and
``tsne.png`` to ``run_dir``, which ``trainers/stitch.py`` reads. Builds the dataset and the
registry perception models first, when missing or stale, through the stage graph of
:mod:`prerequisites`; a folder encoded with other settings is moved aside first.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from torchrl_stitch import prerequisites
from torchrl_stitch.devices import resolve_device
from torchrl_stitch.reporting import make_logger, write_json
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.run_settings import claim_run_dir, run_settings
from torchrl_stitch.training.encoded import encode_update
from torchrl_stitch.updates import update_of

register_resolvers()


@hydra.main(config_path="config", config_name="encode", version_base="1.3")
def main(cfg: DictConfig) -> None:
    device = resolve_device(cfg.device)
    update = update_of(cfg.case, cfg.source, cfg.target)
    claim_run_dir(cfg.run_dir, run_settings(cfg), rebuild=True)  # encoded whole each time
    stages = [
        prerequisites.perception_stage(cfg, r.model)
        for r in dict.fromkeys((update.source_ref, update.target_ref))
        if r.model is not None
    ]
    prerequisites.build_inputs(cfg, stages, cfg.build_logs)
    p = cfg.preset
    metrics = encode_update(
        update,
        update.source_ref.checkpoint(cfg.perception_root, p.name),
        update.target_ref.checkpoint(cfg.perception_root, p.name),
        update.dataset.path(cfg.data_root, p.name, steps=prerequisites.pairs_steps(cfg)),
        cfg.run_dir,
        seed=cfg.seed,
        device=device,
        figures=cfg.figures,
    )
    write_json(f"{cfg.run_dir}/metrics.json", metrics)
    logger = make_logger(
        cfg.logger.backend, cfg.run_dir, f"encode_{update.name}", cfg.logger.project
    )
    if logger is not None:
        for split, seconds in metrics["encode_s"].items():
            logger.log_scalar(f"encode/{split}_s", seconds)
    scores = metrics["decoder_scores"]
    metric = metrics["decoder_metric"]
    direct = scores["direct"][metric] if scores["direct"] else None
    print(
        f"{update.name}: {metrics['pairs']['train']} train / {metrics['pairs']['test']} test "
        f"pairs encoded in {sum(metrics['encode_s'].values()):.1f} s; target decoder {metric}: "
        f"native {scores['target_native'][metric]:.3f}, direct "
        f"{'-' if direct is None else f'{direct:.3f}'} -> {cfg.run_dir}"
    )


if __name__ == "__main__":
    main()
