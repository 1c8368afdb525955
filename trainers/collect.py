"""Collect a paired dataset: one simulator state seen by two suites and/or domains.

    python trainers/collect.py env.suite=suite1 pair.suite=suite2 steps=2000
    python trainers/collect.py dataset=sim steps=6000      # one of the registry's datasets

Writes a TensorDict memmap dataset and its manifest to ``out_dir``; rerun the same command
to resume an interrupted collection.
"""

from __future__ import annotations

import time

import hydra
from omegaconf import DictConfig

from torchrl_stitch.data import collect_paired
from torchrl_stitch.registry import get_dataset
from torchrl_stitch.reporting import make_logger


def make_env_kwargs(cfg: DictConfig) -> dict:
    """The world and both sides, from ``dataset=`` or from ``env.*`` and ``pair.*``."""
    if cfg.dataset is not None:
        return {**get_dataset(cfg.dataset).env_kwargs(), "action": cfg.env.action}
    return {
        "scenario": cfg.env.scenario,
        "suite": cfg.env.suite,
        "modality": cfg.env.modality,
        "domain": cfg.env.domain,
        "action": cfg.env.action,
        "pair_suite": cfg.pair.suite or cfg.env.suite,
        "pair_domain": cfg.pair.domain or cfg.env.domain,
        "pair_modality": cfg.pair.modality or cfg.env.modality,
    }


@hydra.main(config_path="config", config_name="collect", version_base="1.3")
def main(cfg: DictConfig) -> None:
    start = time.perf_counter()
    manifest = collect_paired(
        cfg.out_dir,
        make_env_kwargs(cfg),
        steps=cfg.steps,
        seed=cfg.env.seed,
        behaviour=cfg.behaviour,
        expert_noise=cfg.expert_noise,
        test_fraction=cfg.test_fraction,
        overwrite=cfg.overwrite,
        device=cfg.env.device,
    )
    elapsed = time.perf_counter() - start
    splits = {
        s: sum(e["length"] for e in manifest["episodes"] if e["split"] == s)
        for s in ("train", "test")
    }
    logger = make_logger(cfg.logger.backend, cfg.out_dir, "collect", cfg.logger.project)
    if logger is not None:
        logger.log_scalar("collect/wall_time_s", elapsed)
        logger.log_scalar("collect/routes", len(manifest["episodes"]))
    print(
        f"dataset {cfg.out_dir}: {manifest['written']} steps over {len(manifest['episodes'])} "
        f"routes (train {splits['train']}, test {splits['test']}) in {elapsed:.1f} s"
    )


if __name__ == "__main__":
    main()
