"""How long a stage graph takes on N CPUs, from its stages' times.

The *critical path* is the longest chain of stages, each needing the one before, by their
summed seconds: no number of CPUs finishes sooner. The *makespan* on N CPUs is what the Ray
executor takes there: it is simulated by the executor's own rule
(:func:`~torchrl_stitch.stages.next_to_start`: stages in their run order, each once the
stages it needs are done and its CPUs are free; a training holds two).
"""

from __future__ import annotations

import heapq
import itertools
import json
import re
import statistics
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path

from torchrl_stitch.stages import (
    Stage,
    cpu_share,
    earlier_seconds,
    finishing_order,
    next_to_start,
    order,
    plan,
    read_record,
)
from torchrl_stitch.stores import RECORD, entry_folder


def _needed_by(stages: Sequence[Stage]) -> dict[str, list[str]]:
    """Each stage's name -> the names of the stages that need it."""
    needed_by: dict[str, list[str]] = {s.name: [] for s in stages}
    for s in stages:
        for need in s.needs:
            needed_by[need].append(s.name)
    return needed_by


def _levels(stages: Sequence[Stage], seconds: Mapping[str, float]) -> dict[str, float]:
    """Each stage's seconds plus the longest chain of stages that need it, after it."""
    needed_by = _needed_by(stages)
    level: dict[str, float] = {}
    for s in reversed(order(stages)):
        level[s.name] = seconds[s.name] + max((level[n] for n in needed_by[s.name]), default=0.0)
    return level


def critical_path(stages: Sequence[Stage], seconds: Mapping[str, float]) -> tuple[float, list]:
    """The longest chain of the graph: its seconds and its stages' names, first to last."""
    level = _levels(stages, seconds)
    needed_by = _needed_by(stages)
    starts = [s.name for s in stages if not s.needs]
    name = max(starts, key=lambda n: level[n])
    path = [name]
    while needed_by[name]:
        name = max(needed_by[name], key=lambda n: level[n])
        path.append(name)
    return level[path[0]], path


def makespan(
    stages: Sequence[Stage],
    seconds: Mapping[str, float],
    cpus: int,
    done: Collection[str] = (),
) -> float:
    """Seconds until every stage not ``done`` has run on ``cpus`` CPUs, each started by
    :func:`~torchrl_stitch.stages.next_to_start` in :func:`~torchrl_stitch.stages.finishing_order`
    (the Ray executor's rule and order)."""
    if cpus < 1:
        raise ValueError(f"workers must be at least 1 (CPUs to schedule on), got {cpus}")
    finished = set(done)
    waiting = [s for s in finishing_order(stages) if s.name not in finished]
    running: list[tuple[float, int, Stage]] = []  # (finish time, start count, stage)
    started = itertools.count()
    now, busy = 0.0, 0.0
    while waiting or running:
        while (stage := next_to_start(waiting, finished, busy, cpus)) is not None:
            waiting.remove(stage)
            heapq.heappush(running, (now + seconds[stage.name], next(started), stage))
            busy += cpu_share(stage, cpus)
        now, _, stage = heapq.heappop(running)
        finished.add(stage.name)
        busy -= cpu_share(stage, cpus)
    return now


def stage_seconds(
    stages: Sequence[Stage], stores: Sequence[str | Path] = ()
) -> tuple[dict[str, float], int]:
    """Each stage's seconds: what its record says it took (in its folder, else in the first
    of ``stores`` holding it: the results ledger), else the median of the recorded stages of
    its closest kind (:func:`_kinds`; 0 where none is recorded); and how many are recorded."""
    recorded = {}
    for s in stages:
        record = read_record(s)
        for store in stores:
            if record is not None:
                break
            entry = entry_folder(store, s.name) / RECORD
            record = json.loads(entry.read_text()) if entry.exists() else None
        if record is not None:
            recorded[s.name] = float(record["seconds"])
    by_kind: dict[str, list[float]] = {}
    for name, seconds in recorded.items():
        for kind in _kinds(name):
            by_kind.setdefault(kind, []).append(seconds)
    medians = {k: statistics.median(v) for k, v in by_kind.items()}

    def estimate(name: str) -> float:
        return next((medians[k] for k in _kinds(name) if k in medians), 0.0)

    seconds = {s.name: recorded[s.name] if s.name in recorded else estimate(s.name) for s in stages}
    return seconds, len(recorded)


def _kinds(name: str) -> tuple[str, ...]:
    """What a stage's time is estimated by, the closest first: for a fit or a drive its
    stitcher's (``stitch/conv``, ``eval/world_model``: a trained fit takes minutes where a
    closed form takes seconds), then its name's first part (``native``, ``retrain``,
    ``stitch``)."""
    parts = name.split("/")
    if parts[0] in ("stitch", "eval") and len(parts) > 2:
        return (f"{parts[0]}/{parts[2]}", parts[0])
    return (parts[0],)


def ends_by(
    stages: Sequence[Stage],
    deadline: float,
    stores: Sequence[str | Path] = (),
    clock: Callable[[], float] = time.time,
) -> Callable[[Stage], bool]:
    """Whether a stage started now ends by ``deadline`` (a ``time.time()``), by its
    :func:`stage_seconds` estimate less the seconds its earlier attempts ran (a stage resumed
    from its folder): :func:`~torchrl_stitch.stages.run_stages`' ``may_start``."""
    seconds, _ = stage_seconds(stages, stores)

    def ends(stage: Stage) -> bool:
        return clock() + max(seconds[stage.name] - earlier_seconds(stage), 0.0) <= deadline

    return ends


_DURATION = re.compile(r"(?:(\d+)h)?(?:(\d+)m)?(?:(\d+)s)?")


def parse_stop_by(text: str, now: float | None = None) -> float:
    """A deadline as a ``time.time()``: a duration from ``now`` (``2h30m``, ``45m``, ``90s``)
    or a time (ISO 8601, ``YYYY-MM-DDTHH:MM``; UTC unless it names a zone)."""
    now = time.time() if now is None else now
    text = str(text).strip()
    duration = _DURATION.fullmatch(text)
    if text and duration:
        h, m, s = (int(g or 0) for g in duration.groups())
        return now + 3600 * h + 60 * m + s
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(
            f"stop_by={text!r} is neither a duration (e.g. 2h30m, 45m, 90s) nor a time "
            "(ISO 8601: YYYY-MM-DDTHH:MM, UTC, or YYYY-MM-DDTHH:MM+01:00)"
        ) from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return when.timestamp()


def describe_schedule(
    stages: Sequence[Stage], workers: Sequence[int], stores: Sequence[str | Path] = ()
) -> str:
    """The critical path and the makespan on each of ``workers`` CPUs, from
    :func:`stage_seconds`: of the whole graph, then of what is left to run (the stages neither
    cached here nor held by ``stores``)."""
    seconds, known = stage_seconds(stages, stores)
    if known == 0:
        return "no stage of this graph has a recorded time yet: nothing to schedule from"
    total, path = critical_path(stages, seconds)
    lines = [
        f"times: {known} of {len(stages)} stages recorded, the others at their kind's median",
        f"critical path {total / 3600:.2f} h: " + " -> ".join(path),
    ]
    lines += [
        f"on {n} CPU{'s' if n > 1 else ''}: makespan {makespan(stages, seconds, n) / 3600:.2f} h"
        for n in workers
    ]
    done = {s.name for s, action, _ in plan(stages, stores) if action in ("cached", "restore")}
    left = sum(t for n, t in seconds.items() if n not in done)
    lines.append(
        f"left to run: {len(stages) - len(done)} stages, {left / 3600:.2f} h of stage time; "
        "makespan "
        + ", ".join(f"{makespan(stages, seconds, n, done) / 3600:.2f} h on {n}" for n in workers)
    )
    return "\n".join(lines)
