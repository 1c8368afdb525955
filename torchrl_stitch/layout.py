"""Where each trainer writes, defined once: the standalone trainers, the experiment runner and
the cross-references between them (a downstream run finding its encoder, stitcher and native
stack) all build their folders here."""

from __future__ import annotations

import hashlib
from pathlib import Path

from torchrl_stitch.pipelines import get_pipeline


def dataset_dir(
    root: str | Path, dataset: str, preset: str, action: str = "discrete", steps: int | None = None
) -> Path:
    """A registry dataset collected at ``preset``'s size, or of ``steps`` rows (``_<steps>steps``
    appended), the expert driving through the ``action`` interface (``_continuous`` appended
    for continuous control)."""
    name = f"{dataset}_{preset}" + ("" if steps is None else f"_{steps}steps")
    return Path(root) / (name + ("" if action == "discrete" else f"_{action}"))


def perception_dir(root: str | Path, model: str, preset: str) -> Path:
    """A registry perception model trained with ``preset``."""
    return Path(root) / f"{model}_{preset}"


def stitch_dir(root: str | Path, case: str, kind: str, preset: str, seed: int = 0) -> Path:
    """A ``kind`` stitcher fitted for ``case`` on the pairs ``seed`` samples (the stitcher of
    the native stack with that env seed)."""
    return Path(root) / f"{case}_{kind}_{preset}_s{seed}"


def encoded_dir(root: str | Path, update: str, preset: str) -> Path:
    """An update's encoded pairs (both encoders on both splits), which its stitchers share."""
    return Path(root) / f"{update}_{preset}_encoded"


def stitcher_label(kind: str, checkpoint=None) -> str:
    """What names the stitcher in a downstream run's folder: its kind, or, for a given
    checkpoint (or chain of them), ``file_<hash of their paths>``, so that driving a stitcher of
    your own never writes into the folder of the kind's own run."""
    if checkpoint is None:
        return kind
    paths = [checkpoint] if isinstance(checkpoint, (str, Path)) else list(checkpoint)
    digest = hashlib.sha256("\n".join(str(p) for p in paths).encode()).hexdigest()[:8]
    return f"file_{digest}"


HEADLINE_SCENARIO = "merge"
"""The scenario every result is measured on: its runs carry no scenario in their folder names
or stage keys (another scenario's do)."""


def sac_dir(
    root: str | Path,
    native: str,
    preset: str,
    mode: str,
    transform: str,
    updated: str | None = None,
    stitcher: str | None = None,
    action: str = "discrete",
    seed: int = 0,
    scenario: str = "merge",
) -> Path:
    """A downstream run: ``<native>_<preset>_<mode>_<tag>_s<seed>`` (the tag says what
    perceives: :meth:`~torchrl_stitch.pipelines.Pipeline.tag`), ``_continuous``
    appended for continuous control and ``_<scenario>`` for a scenario other than
    :data:`HEADLINE_SCENARIO`. A rung of the perception ladder reads no perception model:
    ``oracle_<preset>_train_<privileged|bev_label>_s<seed>``."""
    suffix = "" if action == "discrete" else f"_{action}"
    suffix += "" if scenario == HEADLINE_SCENARIO else f"_{scenario}"
    pipeline = get_pipeline(transform)
    owner = "oracle" if pipeline.oracle else native
    tag = pipeline.tag(updated, stitcher)
    return Path(root) / f"{owner}_{preset}_{mode}_{tag}_s{int(seed)}{suffix}"


def native_downstream_dir(
    root: str | Path,
    native: str,
    preset: str,
    action: str = "discrete",
    seed: int = 0,
    scenario: str = "merge",
) -> Path:
    """The native stack's training run of ``seed`` (its checkpoint is ``downstream`` inside)."""
    return sac_dir(
        root, native, preset, "train", "native", action=action, seed=seed, scenario=scenario
    )
