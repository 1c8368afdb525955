"""Fit a stitcher for one of the paper's cases and measure its alignment.

    python trainers/stitch.py case=case5 stitcher=conv preset=full

Builds the case's paired dataset and perception models first, when missing or stale, through
the stage graph of :mod:`prerequisites`. Writes ``stitcher.safetensors`` + ``stitcher.json``,
``metrics.json`` and ``comparison.png``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_stitch.devices import resolve_device
from torchrl_stitch.layout import perception_dir, register_resolvers
from torchrl_stitch.registry import get_case
from torchrl_stitch.reporting import make_logger, markdown_table
from torchrl_stitch.stitching import stitcher_class
from torchrl_stitch.training.stitch import CLOSED_FORM_PAIRS, stitch_case

import prerequisites  # trainers/prerequisites.py: the one build path


def make_options(cfg: DictConfig) -> dict:
    """The chosen stitcher's constructor options."""
    if cfg.stitcher in ("linear", "spatial_linear"):
        return {"ridge": cfg.ridge}
    if stitcher_class(cfg.stitcher).through_decoder:  # conv, conv_ls
        return {**OmegaConf.to_container(cfg.conv), "seed": cfg.seed}
    return {}


register_resolvers()


@hydra.main(config_path="config", config_name="stitch", version_base="1.3")
def main(cfg: DictConfig) -> None:
    case = get_case(cfg.case)
    p = cfg.preset
    prerequisites.build(
        prerequisites.with_prerequisites(
            cfg,
            [
                prerequisites.perception_stage(cfg, m)
                for m in dict.fromkeys((case.source, case.target))
            ],
        ),
        cfg.build_logs,
    )
    checkpoints = {
        role: perception_dir(cfg.perception_root, name, p.name) / "model"
        for role, name in (("source", case.source), ("target", case.target))
    }
    dataset = case.dataset.path(cfg.data_root, p.name)
    through_decoder = stitcher_class(cfg.stitcher).through_decoder  # an epoch over every pair
    n_pairs = cfg.n_pairs or (None if through_decoder else CLOSED_FORM_PAIRS)
    metrics = stitch_case(
        case,
        cfg.stitcher,
        make_options(cfg),
        checkpoints["source"],
        checkpoints["target"],
        dataset,
        cfg.run_dir,
        n_pairs=n_pairs,
        seed=cfg.seed,
        device=resolve_device(cfg.device),
    )
    logger = make_logger(cfg.logger.backend, cfg.run_dir, f"stitch_{case.name}", cfg.logger.project)
    table = metrics["alignment_table"]
    if logger is not None:
        logger.log_scalar("stitch/fit_time_s", metrics["fit_time_s"])
        for key, value in table.items():
            if value is not None:
                logger.log_scalar(f"stitch/{metrics['decoder_metric']}_{key}", value)

    def fmt(value):
        return "-" if value is None else f"{value:.3f}"

    print(
        f"\n{case.name} ({case.factor}): {case.source} -> {case.target}, {cfg.stitcher} "
        f"stitcher fitted on {metrics['n_pairs']} pairs in {metrics['fit_time_s']:.3f} s\n"
    )
    print(
        markdown_table(
            [
                "metric",
                "source native",
                "target native",
                "direct",
                cfg.stitcher,
                "CKA stitched",
                "CKA raw",
            ],
            [
                [
                    metrics["decoder_metric"],
                    *(
                        fmt(table[k])
                        for k in ("source_native", "target_native", "direct", "stitched")
                    ),
                    fmt(metrics["alignment"]["cka_stitched"]),
                    fmt(metrics["alignment"]["cka_source_target"]),
                ]
            ],
        )
    )


if __name__ == "__main__":
    main()
