"""Checkpoints: safetensors weights beside a JSON description, written atomically, loaded safely.

A checkpoint ``<dir>/<name>`` is ``<name>.safetensors`` (tensors only, no pickle) and
``<name>.json`` (what the weights are: kind, architecture config, latent shape, provenance).
Training state that is not weights (optimizer moments, counters) goes through
:func:`save_state` / :func:`load_state`, read back with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from torchrl_stitch.reporting import write_json
from torchrl_stitch.stages import file_digest


def save_checkpoint(path: str | Path, state_dict: dict, meta: dict) -> Path:
    """Write ``path.safetensors`` and ``path.json`` atomically; return ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    tmp = path.with_name(path.name + ".safetensors.tmp")
    save_file(tensors, str(tmp))
    os.replace(tmp, path.with_name(path.name + ".safetensors"))
    write_json(path.with_name(path.name + ".json"), meta)
    return path


def checkpoint_exists(path: str | Path) -> bool:
    path = Path(path)
    return (
        path.with_name(path.name + ".safetensors").exists()
        and path.with_name(path.name + ".json").exists()
    )


def weights_digest(path: str | Path) -> str:
    """A hash of the checkpoint's weights file: the same for the same weights wherever the
    checkpoint lives (a moved cache), different for any other weights."""
    path = Path(path)
    return file_digest(path.with_name(path.name + ".safetensors"))


def read_description(path: str | Path, kind: str | None = None) -> dict:
    """The JSON description of the checkpoint at ``path`` (no weights are read); ``kind``
    checks what it holds."""
    path = Path(path)
    if path.suffix in (".safetensors", ".json"):
        path = path.with_suffix("")
    description = path.with_name(path.name + ".json")
    if not description.exists():
        raise FileNotFoundError(f"no checkpoint at {path}: expected {description}")
    meta = json.loads(description.read_text())
    if kind is not None and meta.get("kind") != kind:
        raise ValueError(f"{path} holds a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    return meta


def load_checkpoint(path: str | Path, kind: str | None = None) -> tuple[dict, dict]:
    """``(state_dict, meta)`` of the checkpoint at ``path`` (with or without extension).

    ``kind`` checks ``meta["kind"]`` so that, say, a stitcher is never loaded as an encoder.
    """
    path = Path(path)
    if path.suffix in (".safetensors", ".json"):
        path = path.with_suffix("")
    if not checkpoint_exists(path):
        raise FileNotFoundError(
            f"no checkpoint at {path}: expected {path.name}.safetensors and {path.name}.json"
        )
    description = path.with_name(path.name + ".json")
    try:
        meta = json.loads(description.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{description} is not valid JSON ({err}): a checkpoint description "
            f"was expected; delete the checkpoint and rebuild it"
        ) from err
    if kind is not None and meta.get("kind") != kind:
        raise ValueError(f"{path} holds a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    weights = path.with_name(path.name + ".safetensors")
    try:
        return load_file(str(weights)), meta
    except Exception as err:  # safetensors raises its own error types
        raise ValueError(
            f"{weights} is not a readable safetensors file ({err}); it may have "
            f"been cut short: delete the checkpoint and rebuild it"
        ) from err


def save_state(path: str | Path, state: dict) -> None:
    """Atomically save non-weight training state (optimizer, counters) for resuming."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_state(path: str | Path) -> dict:
    """Training state saved by :func:`save_state` (``weights_only``: no pickled code runs)."""
    try:
        return torch.load(path, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:
        raise ValueError(
            f"{path} is not a readable training state ({err}): expected a "
            "torch.save'd dict of tensors and counters"
        ) from err
