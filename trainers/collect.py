"""Collect a paired dataset: one simulator state seen by two suites and/or domains.

    python trainers/collect.py env.suite=suite1 pair.suite=suite2 steps=2000

Writes a TensorDict memmap dataset and its manifest to ``out_dir``; rerun the same command
to resume an interrupted collection.
"""

from __future__ import annotations

import time
from functools import partial

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_stitch.data import collect
from torchrl_stitch.envs import make_env
from torchrl_stitch.envs.drivers import driver_policy, get_driver
from torchrl_stitch.reporting import make_logger


def make_collect_env(cfg: DictConfig):
    """The paired env the behaviour driver collects in (a factory, called once)."""
    driver = get_driver(cfg.behaviour)
    return partial(
        make_env,
        scenario=cfg.env.scenario,
        suite=cfg.env.suite,
        modality=cfg.env.modality,
        domain=cfg.env.domain,
        action=cfg.env.action,
        device=cfg.env.device,
        pair_suite=cfg.pair.suite or cfg.env.suite,
        pair_domain=cfg.pair.domain,
        pair_modality=cfg.pair.modality,
        ego=driver.ego,
        cruise_speed=driver.cruise_speed,
        expert_noise=cfg.expert_noise if driver.ego == "idm" else 0.0,
    )


def describe(cfg: DictConfig) -> dict:
    """What identifies the dataset in its manifest."""
    env = OmegaConf.to_container(cfg.env, resolve=True)
    env.pop("device")
    pair = OmegaConf.to_container(cfg.pair, resolve=True)
    pair = {
        "suite": pair["suite"] or env["suite"],
        "domain": pair["domain"] or env["domain"],
        "modality": pair["modality"] or env["modality"],
    }
    return {"env": env, "pair": pair, "behaviour": cfg.behaviour,
            "expert_noise": float(cfg.expert_noise)}


@hydra.main(config_path="config", config_name="collect", version_base="1.3")
def main(cfg: DictConfig) -> None:
    env_factory = make_collect_env(cfg)
    probe = env_factory()
    policy = driver_policy(get_driver(cfg.behaviour), probe.action_spec)
    probe.close()
    start = time.perf_counter()
    manifest = collect(
        cfg.out_dir, env_factory, policy, steps=cfg.steps, seed=cfg.env.seed,
        description=describe(cfg), test_fraction=cfg.test_fraction, overwrite=cfg.overwrite,
    )
    elapsed = time.perf_counter() - start
    splits = {s: sum(e["length"] for e in manifest["episodes"] if e["split"] == s)
              for s in ("train", "test")}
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
