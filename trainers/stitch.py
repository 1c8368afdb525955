"""Fit a stitcher for a perception update and measure its alignment.

    python trainers/stitch.py case=case5 stitcher=conv preset=full
    python trainers/stitch.py source=m3 target=m2 stitcher=linear       # any two registry models
    python trainers/stitch.py source=runs/perception/mine/model target=m1   # a user's checkpoint
    python trainers/stitch.py case=case5 stitcher=policy                # through the downstream
    python trainers/stitch.py case=case1 stitcher=world_model           # through it, no pairs
    python trainers/stitch.py source=m6 target=m1 stitcher=decoder_pseudo new_data=runs/data/mine

``source`` / ``target`` are registry ids or perception checkpoints (default: the case's); the
pairs come from the paired dataset whose sides show both suites, encoded once per update by
``trainers/encode.py``; with ``new_data``, a dataset of the new sensors only (the old ones
gone) is read instead, by the source model alone. Builds the dataset, the registry
perception models, the encoded pairs and (for a policy or world_model stitcher) the target's
native stack first, when missing or stale, through the stage graph of :mod:`prerequisites`. Writes
``stitcher.safetensors`` + ``stitcher.json``, ``metrics.json`` and the figures; a folder that
holds a fit with other settings is moved aside first.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from torchrl_stitch import prerequisites
from torchrl_stitch.devices import resolve_device
from torchrl_stitch.layout import encoded_dir
from torchrl_stitch.reporting import make_logger, markdown_table
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.run_settings import claim_run_dir, run_settings
from torchrl_stitch.stitching import accepted_options, stitcher_class
from torchrl_stitch.training.stitch import (
    CLOSED_FORM_PAIRS,
    check_new_sensors_only,
    stitch_case,
)
from torchrl_stitch.updates import update_of


def make_options(cfg: DictConfig) -> dict:
    """The chosen stitcher's constructor options: its configured ones (a null: the kind's own
    default) and the seed where it takes one."""
    _, options = prerequisites.configured_options(cfg, cfg.stitcher)
    options = {k: v for k, v in options.items() if v is not None}
    return {**options, **accepted_options(cfg.stitcher, {"seed": cfg.seed})}


def make_update(cfg: DictConfig):
    """The update to repair: ``source`` -> ``target``, each defaulting to the case's."""
    return update_of(cfg.case, cfg.source, cfg.target)


register_resolvers()


@hydra.main(config_path="config", config_name="stitch", version_base="1.3")
def main(cfg: DictConfig) -> None:
    device = resolve_device(cfg.device)  # a device that is not there, refused before any work
    update = make_update(cfg)
    if cfg.new_data is not None:  # a kind that reads old latents, refused before any work
        check_new_sensors_only(cfg.stitcher)
    claim_run_dir(cfg.run_dir, run_settings(cfg), rebuild=True)  # a fit is made whole each time
    p = cfg.preset
    through_downstream = stitcher_class(cfg.stitcher).reads_downstream
    downstream = cfg.downstream
    if cfg.new_data is not None:  # the new sensors only: the two models, nothing paired
        refs = (update.source_ref.model, update.target_ref.model)
        stages = [prerequisites.perception_stage(cfg, m) for m in refs if m is not None]
    else:
        stages = [prerequisites.encode_stage(cfg, cfg.case, cfg.source, cfg.target)]
    if through_downstream and downstream is None:  # the target's native stack, this seed's
        if update.target_ref.model is None:
            raise ValueError(
                f"stitcher={cfg.stitcher} onto the checkpoint {update.target} needs its "
                "downstream: pass downstream=<its native stack checkpoint>"
            )
        stages.append(prerequisites.native_stage(cfg, update.target_ref.model, cfg.seed))
        downstream = prerequisites.native_checkpoint(
            cfg, update.target_ref.model, cfg.seed, "discrete"
        )
    if stages:  # (two checkpoints on a dataset of the new sensors: nothing to build)
        prerequisites.build_inputs(cfg, stages, cfg.build_logs, pairs=cfg.new_data is None)
    checkpoints = {
        "source": update.source_ref.checkpoint(cfg.perception_root, p.name),
        "target": update.target_ref.checkpoint(cfg.perception_root, p.name),
    }
    dataset = cfg.new_data or update.dataset.path(
        cfg.data_root, p.name, steps=prerequisites.pairs_steps(cfg)
    )
    kind = stitcher_class(cfg.stitcher)
    n_pairs = cfg.n_pairs or (
        None if kind.through_decoder or kind.reads_downstream else CLOSED_FORM_PAIRS
    )  # conv: an epoch over every pair (the paper); policy, world_model: every recorded episode
    metrics = stitch_case(
        update,
        cfg.stitcher,
        make_options(cfg),
        checkpoints["source"],
        checkpoints["target"],
        dataset,
        cfg.run_dir,
        n_pairs=n_pairs,
        seed=cfg.seed,
        device=device,
        downstream_checkpoint=downstream,
        figures=cfg.figures,
        pairs=None if cfg.new_data else encoded_dir(cfg.stitch_root, update.name, p.name) / "pairs",
        new_sensors_only=cfg.new_data is not None,
    )
    logger = make_logger(
        cfg.logger.backend, cfg.run_dir, f"stitch_{update.name}", cfg.logger.project
    )
    table = metrics["alignment_table"]
    if logger is not None:
        logger.log_scalar("stitch/fit_time_s", metrics["fit_time_s"])
        for key, value in table.items():
            if value is not None:
                logger.log_scalar(f"stitch/{metrics['decoder_metric']}_{key}", value)

    def fmt(value):
        return "-" if value is None else f"{value:.3f}"

    print(
        f"\n{update.name} ({update.factor}): {update.source} -> {update.target}, {cfg.stitcher} "
        f"stitcher fitted on {metrics['n_pairs']} {'new-side frames' if kind.unpaired else 'pairs'}"
        f" in {metrics['fit_time_s']:.3f} s\n"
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
