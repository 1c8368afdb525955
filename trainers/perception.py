"""Train one of the paper's perception models on its paired dataset side.

    python trainers/perception.py model=m1 preset=full

Builds the model's dataset first (when missing or stale, through the stage graph of
:mod:`prerequisites`), resumes an interrupted run (refusing a folder that holds other
settings: any key of the config but ``UNREAD`` and the bookkeeping), and writes
``model.safetensors`` + ``model.json``, ``metrics.json`` and ``samples.png`` to ``run_dir``.
"""

from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig

from torchrl_stitch import prerequisites
from torchrl_stitch.devices import resolve_device
from torchrl_stitch.registry import get_model
from torchrl_stitch.reporting import make_logger
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.run_settings import claim_run_dir, run_settings
from torchrl_stitch.training.perception import train_perception

register_resolvers()

UNREAD = ("preset.sac.*", "preset.experiment.*")
"""The preset's sections this trainer does not read: a run folder may be resumed with other
values of them; any other setting that differs from the folder's is refused."""


@hydra.main(config_path="config", config_name="perception", version_base="1.3")
def main(cfg: DictConfig) -> None:
    device = resolve_device(cfg.device)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    spec = get_model(cfg.model)
    claim_run_dir(cfg.run_dir, run_settings(cfg), UNREAD)
    data = prerequisites.dataset_stage(cfg, spec.dataset.name)
    prerequisites.build([data], cfg.build_logs, reads=[data.name])
    dataset = spec.dataset.path(cfg.data_root, cfg.preset.name)
    logger = make_logger(
        cfg.logger.backend, cfg.run_dir, f"perception_{spec.name}", cfg.logger.project
    )
    metrics = train_perception(
        spec.config,
        spec.name,
        spec.seed,
        dataset,
        spec.side,
        cfg.run_dir,
        epochs=cfg.preset.perception.epochs,
        batch_size=cfg.preset.perception.batch_size,
        lr=cfg.preset.perception.lr,
        logger=logger,
        device=device,
    )
    test = metrics["test"]
    score = f"mIoU {test['miou']:.3f}" if "miou" in test else f"mAP@50 {test['map50']:.3f}"
    print(
        f"{spec.name}: test {score} after {metrics['epochs']} epochs "
        f"({metrics['train_time_s']:.0f} s, {metrics['samples_per_s']:.0f} samples/s) "
        f"-> {cfg.run_dir}"
    )


if __name__ == "__main__":
    main()
