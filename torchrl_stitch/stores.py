"""Stores of stage results: a folder per stage, named by the stage, holding its record
(:data:`RECORD`) and the files of its output a store keeps (:mod:`torchrl_stitch.ledger`)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

RECORD = "stage.json"
"""The file in a stage's folder that says which key produced it."""


def entry_folder(store: str | Path, name: str) -> Path:
    """Where a store keeps the stage ``name`` (``native/m1/s1`` -> ``native__m1__s1``)."""
    return Path(store) / name.replace("/", "__")


def store_entries(stores: Sequence[str | Path], name: str, key: str) -> list[Path]:
    """The entries of ``stores`` that hold the stage ``name`` made with ``key``."""
    found = []
    for store in stores:
        folder = entry_folder(store, name)
        record = folder / RECORD
        if record.exists() and json.loads(record.read_text())["key"] == key:
            found.append(folder)
    return found


def is_complete(record: dict) -> bool:
    """Whether a stage's folder holds every output it made (a folder restored from a store
    that ships only its record and figures does not)."""
    return record.get("complete", True)


def ships_all(entries: Sequence[Path]) -> bool:
    """Whether one of a stage's store entries ships every output its readers need."""
    return any(is_complete(json.loads((e / RECORD).read_text())) for e in entries)
