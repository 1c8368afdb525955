"""The Hydra resolvers that let the trainers' configs name their folders
(``${sac_dir:root,native,preset,...}``) with the functions of :mod:`torchrl_stitch.layout`."""

from __future__ import annotations

from omegaconf import OmegaConf

from torchrl_stitch.layout import (
    dataset_dir,
    encoded_dir,
    perception_dir,
    sac_dir,
    stitch_dir,
    stitcher_label,
)
from torchrl_stitch.pipelines import run_mode
from torchrl_stitch.updates import perception_ref, update_name


def register_resolvers() -> None:
    """Make these folders available to Hydra configs: ``${sac_dir:root,native,preset,...}``,
    ``${update_name:case,source,target}``, ``${perception_label:ref}``, and a downstream
    run's mode, ``${sac_mode:mode,transform}``."""
    for fn in (dataset_dir, perception_dir, encoded_dir, stitch_dir, sac_dir):
        OmegaConf.register_new_resolver(fn.__name__, lambda *a, fn=fn: str(fn(*a)), replace=True)
    # a perception model or an update named by registry ids or checkpoints, as a folder name
    OmegaConf.register_new_resolver("update_name", update_name, replace=True)
    OmegaConf.register_new_resolver(
        "stitcher_label",
        lambda kind, checkpoint: stitcher_label(
            kind,
            OmegaConf.to_container(checkpoint) if OmegaConf.is_list(checkpoint) else checkpoint,
        ),
        replace=True,
    )
    OmegaConf.register_new_resolver(
        "perception_label", lambda ref: perception_ref(ref).label, replace=True
    )
    OmegaConf.register_new_resolver("sac_mode", run_mode, replace=True)
