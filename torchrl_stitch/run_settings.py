"""What a run folder was made with: every setting of a trainer's resolved config.

A trainer claims its folder before it writes anything (:func:`claim_run_dir`): a new folder
records the run's settings in ``settings.json``; a folder that already holds a run is resumed
(or its finished result reused) only when every setting is the same, apart from the keys the
trainer lets a resumed run change. Any other difference is refused, naming each key and both
values, or, for a trainer that recomputes its whole result, the old folder is moved aside
(nothing written is deleted) and the run starts afresh. Every key of the config is covered,
so a setting added later is covered without anyone listing it.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path

from torchrl_stitch.reporting import write_json

SETTINGS = "settings.json"
"""The file in a run folder that holds the settings it was made with."""

BOOKKEEPING = (
    "root",
    "*_root",
    "run_dir",
    "out_dir",
    "build_logs",
    "logger.*",
    "threads",
    "device",
)
"""Keys that say where things are, where a run logs and what it runs on: every trainer lets a
resumed run change them (the stage graph does not hash them either)."""

HYDRA_OUTPUT = "hydra"
"""The subfolder Hydra writes its log into before a trainer starts (not the run's content)."""


def run_settings(cfg) -> dict[str, object]:
    """A Hydra config resolved and flattened to dotted keys (``preset.sac.learning.gamma``);
    lists and scalars are the values."""
    from omegaconf import OmegaConf

    return dict(_flatten(OmegaConf.to_container(cfg, resolve=True)))


def _flatten(tree: Mapping, prefix: str = "") -> Iterable[tuple[str, object]]:
    for key, value in tree.items():
        if isinstance(value, Mapping) and value:
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def may_change(key: str, patterns: Iterable[str]) -> bool:
    """Whether ``key`` matches one of ``patterns`` (``fnmatch``: ``logger.*``, ``*_root``)."""
    return any(fnmatch.fnmatchcase(key, p) for p in patterns)


def differences(
    saved: Mapping[str, object], now: Mapping[str, object], resumable: Iterable[str] = ()
) -> dict[str, tuple[object, object]]:
    """Each key whose value differs between ``saved`` and ``now`` (a missing key reads as
    absent) and that no pattern of :data:`BOOKKEEPING` or ``resumable`` lets change:
    ``{key: (saved value, value now)}``."""
    allowed = (*BOOKKEEPING, *resumable)
    missing = "<absent>"
    return {
        k: (saved.get(k, missing), now.get(k, missing))
        for k in sorted(saved.keys() | now.keys())
        if not may_change(k, allowed) and saved.get(k, missing) != now.get(k, missing)
    }


def describe(differ: Mapping[str, tuple[object, object]], held: str = "in the folder") -> str:
    """``differ`` (:func:`differences`) as text: ``key: <saved> in the folder, <now> now``."""
    return ", ".join(f"{k}: {a!r} {held}, {b!r} now" for k, (a, b) in differ.items())


def _content(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.name != HYDRA_OUTPUT] if folder.is_dir() else []


def claim_run_dir(
    folder: str | Path,
    settings: Mapping[str, object],
    resumable: Iterable[str] = (),
    rebuild: bool = False,
    printer=print,
) -> str:
    """Claim ``folder`` for a run with ``settings`` (:func:`run_settings`) before writing in it.

    Returns ``new`` (nothing there: the settings are recorded), ``same`` (it holds a run with
    these settings, apart from ``resumable`` keys and :data:`BOOKKEEPING`, whose new values
    are recorded) or ``rebuilt`` (``rebuild`` and it held other settings: moved aside to
    ``<folder>.stale-<hash of its settings>``, and the run starts in an empty folder).
    Without ``rebuild``, a folder holding other settings is refused with an error naming
    each differing key and both values. A folder with files but no ``settings.json`` was
    not made by a trainer that records them: refused (or moved aside with ``rebuild``)."""
    folder = Path(folder)
    settings = json.loads(json.dumps(dict(settings)))  # as the file will read back
    path = folder / SETTINGS
    saved = json.loads(path.read_text()) if path.exists() else None
    if saved is None and not _content(folder):
        write_json(path, settings)
        return "new"
    differ = differences(saved, settings, resumable) if saved is not None else None
    if differ == {}:
        write_json(path, settings)
        return "same"
    reason = (
        f"holds a run made with other settings ({describe(differ)})"
        if differ
        else f"holds files but no {SETTINGS} (not a run of a trainer that records them)"
    )
    if not rebuild:
        raise ValueError(
            f"{folder} {reason}; resume it with its own settings, or run into another folder"
        )
    digest = hashlib.sha256(json.dumps(saved, sort_keys=True).encode()).hexdigest()[:8]
    aside = folder.with_name(f"{folder.name}.stale-{digest}")
    while aside.exists():
        aside = aside.with_name(aside.name + "+")
    aside.mkdir(parents=True)
    for item in _content(folder):
        item.rename(aside / item.name)
    write_json(path, settings)
    printer(f"{folder} {reason}: moved them aside to {aside}; this run starts afresh")
    return "rebuilt"
