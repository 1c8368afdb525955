"""Results as files: atomic JSON, Markdown tables, loggers."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

LOGGER_BACKENDS = ("csv", "wandb", "none")


def write_json(path: str | Path, payload: dict) -> None:
    """Write ``payload`` to ``path`` atomically (a reader sees the old or the new file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


MEASURED = ("_s", "_gb", "_pct_of_retrain")
"""Endings of the fields that measure the machine (seconds, memory), not the experiment."""
NOT_FIGURES = ("config", "restored")
"""Fields that say how a run was made, not what it measured: the resolved config (the stage
key covers what of it decides the figures, and a later commit's config may add fields) and
whether a row was restored from a store (a fresh clone restores every one)."""


def differing_figures(ours, theirs) -> tuple[int, list[tuple[str, object, object]]]:
    """How many figures two results trees (``metrics.json``, ``results.json``) hold, and those
    that differ, as ``(path, ours, theirs)``: every leaf but the machine's measurements
    (:data:`MEASURED`), how the run was made (:data:`NOT_FIGURES`) and the absolute paths
    (they hold the run's root). A field that only one tree holds differs (``None`` on the
    other side)."""
    leaves = list(_leaves(ours, theirs, ""))
    return len(leaves), [(path, a, b) for path, a, b in leaves if a != b]


def _leaves(ours, theirs, path: str):
    if isinstance(ours, dict) and isinstance(theirs, dict):
        for k in sorted(set(ours) | set(theirs), key=str):
            if not str(k).endswith(MEASURED) and k not in NOT_FIGURES:
                yield from _leaves(ours.get(k), theirs.get(k), f"{path}.{k}" if path else str(k))
    elif isinstance(ours, list) and isinstance(theirs, list) and len(ours) == len(theirs):
        for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
            yield from _leaves(a, b, f"{path}[{i}]")
    elif not (isinstance(ours, str) and isinstance(theirs, str) and _paths(ours, theirs)):
        yield path, ours, theirs


def _paths(*texts: str) -> bool:
    return all(os.path.isabs(t) for t in texts)


def end_to_end(parts: Mapping[str, float]) -> dict:
    """A method's end-to-end cost: its seconds by part and their ``total_s``."""
    return {**parts, "total_s": sum(parts.values())}


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def mean_std(stat: dict, digits: int = 1) -> str:
    """``mean ± std`` of a :func:`~torchrl_stitch.metrics.summarize` result."""
    if stat["std"] is None:
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def paired_interval(diff: Mapping | None) -> str:
    """A paired difference with its 95 % interval, ``+1.2 [-0.3, +2.7]`` (``-`` for none)."""
    if diff is None:
        return "-"
    return f"{diff['mean']:+.1f} [{diff['ci_low']:+.1f}, {diff['ci_high']:+.1f}]"


def make_logger(backend: str, run_dir: str | Path, name: str, project: str = "torchrl-stitch"):
    """A ``torchrl.record.loggers`` logger writing under ``run_dir`` (``None`` for ``none``).

    wandb runs offline unless the user has logged in (``WANDB_MODE`` is respected)."""
    if backend not in LOGGER_BACKENDS:
        raise ValueError(f"unknown logger backend {backend!r}; valid: {list(LOGGER_BACKENDS)}")
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if backend == "csv":
        return get_logger("csv", logger_name=str(run_dir / "logs"), experiment_name=name)
    os.environ.setdefault("WANDB_MODE", "online" if _wandb_logged_in() else "offline")
    return get_logger(
        "wandb",
        logger_name=str(run_dir),
        experiment_name=name,
        wandb_kwargs={"project": project, "dir": str(run_dir)},
    )


def _wandb_logged_in() -> bool:
    return (
        bool(os.environ.get("WANDB_API_KEY"))
        or Path("~/.netrc").expanduser().exists()
        and ("api.wandb.ai" in Path("~/.netrc").expanduser().read_text())
    )
