"""Where each trainer writes, defined once: the standalone trainers, the experiment runner and
the cross-references between them (a downstream run finding its encoder, stitcher and native
stack) all build their folders here."""

from __future__ import annotations

from pathlib import Path


def dataset_dir(root: str | Path, dataset: str, preset: str) -> Path:
    """A registry dataset collected at ``preset``'s size."""
    return Path(root) / f"{dataset}_{preset}"


def perception_dir(root: str | Path, model: str, preset: str) -> Path:
    """A registry perception model trained with ``preset``."""
    return Path(root) / f"{model}_{preset}"


def stitch_dir(root: str | Path, case: str, kind: str, preset: str) -> Path:
    """A ``kind`` stitcher fitted for ``case``."""
    return Path(root) / f"{case}_{kind}_{preset}"


def run_tag(transform: str, updated: str | None, stitcher: str | None) -> str:
    """The part of a downstream run's name that says what perceives: ``native``,
    ``direct_m6``, ``stitched_m6_conv``, ``blind``."""
    if transform in ("native", "blind"):
        return transform
    return f"{transform}_{updated}" + (f"_{stitcher}" if transform == "stitched" else "")


def sac_dir(root: str | Path, native: str, preset: str, mode: str, transform: str,
            updated: str | None = None, stitcher: str | None = None,
            action: str = "discrete") -> Path:
    """A downstream run: ``<native>_<preset>_<mode>_<run_tag>``, ``_continuous`` appended for
    continuous control."""
    suffix = "" if action == "discrete" else f"_{action}"
    return Path(root) / f"{native}_{preset}_{mode}_{run_tag(transform, updated, stitcher)}{suffix}"


def native_downstream_dir(root: str | Path, native: str, preset: str,
                          action: str = "discrete") -> Path:
    """The native stack's training run (its checkpoint is ``downstream`` inside)."""
    return sac_dir(root, native, preset, "train", "native", action=action)


def register_resolvers() -> None:
    """Make these folders available to Hydra configs: ``${sac_dir:root,native,preset,...}``."""
    from omegaconf import OmegaConf

    for fn in (dataset_dir, perception_dir, stitch_dir, sac_dir):
        OmegaConf.register_new_resolver(fn.__name__, lambda *a, fn=fn: str(fn(*a)),
                                        replace=True)
