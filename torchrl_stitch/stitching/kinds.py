"""The stitcher kinds by name, and their checkpoints (safetensors + JSON)."""

from __future__ import annotations

import inspect
import json
from collections.abc import Sequence
from pathlib import Path

from torchrl_stitch.checkpoints import load_checkpoint, save_checkpoint

from .conv import ConvLongStitcher, ConvLSStitcher, ConvStitcher
from .policy import PolicyConvStitcher, PolicyStitcher
from .stitchers import (
    ChainStitcher,
    ConstantStitcher,
    DirectStitcher,
    LinearStitcher,
    ProcrustesStitcher,
    SpatialLinearStitcher,
    Stitcher,
)
from .unpaired import UNPAIRED

KIND = "stitcher"
"""The checkpoint kind of a stitcher."""

STITCHERS: dict[str, type[Stitcher]] = {
    cls.kind: cls
    for cls in (
        DirectStitcher,
        ConstantStitcher,
        LinearStitcher,
        ProcrustesStitcher,
        SpatialLinearStitcher,
        ConvStitcher,
        ConvLSStitcher,
        ConvLongStitcher,
        PolicyStitcher,
        PolicyConvStitcher,
        *UNPAIRED,
    )
}
"""Stitcher classes by kind."""


def stitcher_class(kind: str) -> type[Stitcher]:
    """The stitcher class of ``kind``; an unknown kind is refused, naming the valid ones."""
    if kind not in STITCHERS:
        raise ValueError(f"unknown stitcher {kind!r}; valid stitchers: {list(STITCHERS)}")
    return STITCHERS[kind]


def accepted_options(kind: str, options: dict) -> dict:
    """The entries of a config group's ``options`` that a ``kind`` stitcher takes (the
    conv group's ``align_weight`` is not an option of a stitcher trained on the decoder
    alone)."""
    taken = inspect.signature(stitcher_class(kind)).parameters
    return {k: v for k, v in options.items() if k in taken}


def not_applicable(
    kind: str, source_shape, target_shape, supervision: str | None = None
) -> str | None:
    """Why a ``kind`` stitcher does not apply between these latent shapes and to models of
    this ``supervision`` (``bev`` or ``detection``; ``None``: not known); ``None`` if it
    does."""
    cls = stitcher_class(kind)
    if (refusal := cls.shape_refusal(source_shape, target_shape)) is not None:
        return refusal
    if cls.pseudo_labels and supervision not in (None, "bev"):
        return f"{kind} is trained on decoded BEV pseudo-labels; these models decode {supervision}"
    return None


def make_stitcher(kind: str, source_shape, target_shape, **options) -> Stitcher:
    """A stitcher by name: ``direct``, ``constant`` (blind control), ``linear``, ``procrustes``,
    ``spatial_linear``, ``conv`` (the paper's), ``conv_ls`` (warm-started), ``conv_long``
    (trained to convergence), ``policy`` and ``policy_conv`` (fitted through the frozen
    downstream), and the unpaired ``moments``, ``decoder_label``, ``decoder_pseudo``,
    ``decoder_pseudo_dense``, ``moments_pseudo`` and ``world_model`` (:mod:`.unpaired`)."""
    return stitcher_class(kind)(source_shape, target_shape, **options)


def save_stitcher(path: str | Path, stitcher: Stitcher, **provenance) -> Path:
    """safetensors + JSON (kind, options, shapes, ``provenance`` such as the source and target
    checkpoints)."""
    if not stitcher.fitted:
        raise RuntimeError("refusing to save an unfitted stitcher")
    if isinstance(stitcher, ChainStitcher):
        raise ValueError("save each link of a chain; load_stitcher([...]) composes them again")
    meta = {
        "kind": KIND,
        "stitcher": stitcher.kind,
        "options": stitcher.options,
        "source_shape": list(stitcher.source_shape),
        "target_shape": list(stitcher.target_shape),
        **provenance,
    }
    json.dumps(meta)  # fail before writing anything if provenance is not JSON
    return save_checkpoint(path, stitcher.state_dict(), meta)


def load_stitcher(path: str | Path | Sequence[str | Path]) -> tuple[Stitcher, dict]:
    """A fitted stitcher (eval mode) and its checkpoint description; a sequence of checkpoints
    loads as their :class:`ChainStitcher` (applied in order), described by ``links``."""
    if not isinstance(path, (str, Path)):
        loaded = [load_stitcher(p) for p in path]
        chain = ChainStitcher([stitcher for stitcher, _ in loaded])
        return chain.eval(), {"stitcher": "chain", "links": [meta for _, meta in loaded]}
    state, meta = load_checkpoint(path, kind=KIND)
    stitcher = make_stitcher(
        meta["stitcher"], meta["source_shape"], meta["target_shape"], **meta["options"]
    )
    stitcher.load_state_dict(state)
    stitcher.fitted = True
    return stitcher.eval(), meta
