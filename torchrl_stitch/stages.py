"""Stages of a long experiment, cached by a hash of their config and inputs.

A :class:`Stage` is one trainer command (``python trainers/<script> key=value ...``) that writes
one folder. When it succeeds, the runner writes ``stage.json`` into that folder: the stage's
*key*, a hash of its script's name (not its code), its config overrides and the keys of the
stages it reads, and the commit of the code it ran at. A rerun skips a stage whose folder holds
the same key; a folder without a record (a stage interrupted, or a trainer run by hand) is
handed to the trainer, which resumes from its own checkpoints; a stage whose config or inputs
changed reruns after its stale folder is moved aside (nothing written is deleted).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Container, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_stitch.launcher import run_script
from torchrl_stitch.reporting import write_json
from torchrl_stitch.stores import RECORD, is_complete, ships_all, store_entries


@dataclass(frozen=True)
class Stage:
    name: str
    """Unique id, e.g. ``perception/m1`` (also names the stage's log)."""
    script: str | Path
    """The trainer, a path to a Python script."""
    config: Mapping[str, object]
    """Hydra overrides that define what the stage computes (hashed into its key)."""
    output: Path
    """The folder the stage writes, where its record lives."""
    paths: Mapping[str, object] = field(default_factory=dict)
    """Overrides that only say where things are (passed, not hashed: moving ``runs/`` keeps
    the cache valid)."""
    needs: Sequence[str] = ()
    """Names of the stages whose outputs this one reads."""
    files: Sequence[str | Path] = ()
    """Files outside the graph that it reads (a user's checkpoint): their contents join its
    key, so a changed file makes the stage stale."""
    definitions: Mapping[str, str] = field(default_factory=dict)
    """Digests of definitions in code that decide what it computes (the routes it drives):
    they join its key, and are never passed to its command."""
    cpus: int = 1
    """CPUs it keeps busy (a training: its learner and its collector), for a parallel
    executor; not hashed."""
    gpus: float = 0.0
    """GPUs it runs on (``device=cuda``), for a parallel executor; not hashed."""

    def command(self) -> list[str]:
        overrides = {**self.config, **self.paths}
        return [
            sys.executable,
            str(self.script),
            *(f"{k}={_override(v)}" for k, v in overrides.items()),
        ]


def preset_overrides(cfg, *sections: str) -> dict:
    """A runner's preset values for ``sections`` as overrides, one per setting
    (``preset.sac.learning.gamma``; ``cfg`` a Hydra config with a ``preset``): every stage runs
    with exactly the runner's preset and hashes only the sections it uses."""
    from omegaconf import OmegaConf

    def flat(prefix: str, values) -> dict:
        if not isinstance(values, dict):
            return {prefix: values}
        return {
            k: v for key, sub in values.items() for k, v in flat(f"{prefix}.{key}", sub).items()
        }

    out = {"preset": cfg.preset.name}
    for section in sections:
        out |= flat(f"preset.{section}", OmegaConf.to_container(cfg.preset[section]))
    return out


def _override(value) -> str:
    """A Hydra override value: ``null``, lists as ``[a,b]``, strings quoted when needed."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_override(v) for v in value) + "]"
    text = str(value)
    if isinstance(value, str) and any(c in text for c in " ,[]{}()=:'\"\\"):
        return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"
    return text


def stage_key(stage: Stage, upstream: Mapping[str, str]) -> str:
    """The hash of what a stage computes: its script's name, config, inputs' keys, the
    contents of its outside files and its definitions' digests."""
    payload = {
        "script": Path(stage.script).name,
        "config": {k: _override(v) for k, v in sorted(stage.config.items())},
        "needs": {name: upstream[name] for name in sorted(stage.needs)},
    }
    if stage.files:  # (a stage without files keeps the key it always had)
        payload["files"] = sorted(file_digest(f) for f in stage.files)
    if stage.definitions:
        payload["definitions"] = dict(sorted(stage.definitions.items()))
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def file_digest(path: str | Path) -> str:
    """A hash of the file's contents (the same wherever the file lives)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def code_commit(where: str | Path) -> str | None:
    """The commit of the git checkout holding ``where``, ``+dirty`` appended when its tracked
    files differ from it; ``None`` outside a checkout (or without git)."""
    folder = Path(where).resolve()
    folder = folder if folder.is_dir() else folder.parent

    def git(*args: str) -> str:
        out = subprocess.run(["git", *args], cwd=folder, capture_output=True, text=True)
        if out.returncode != 0:
            raise OSError(out.stderr.strip())
        return out.stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except OSError:
        return None
    return commit + ("+dirty" if dirty else "")


def read_record(stage: Stage) -> dict | None:
    path = Path(stage.output) / RECORD
    return json.loads(path.read_text()) if path.exists() else None


def order(stages: Sequence[Stage]) -> list[Stage]:
    """``stages`` with every stage after the stages it needs (their order kept otherwise)."""
    by_name = {s.name: s for s in stages}
    if len(by_name) != len(stages):
        raise ValueError("stage names must be unique")
    done, ordered = set(), []

    def visit(stage: Stage, chain: tuple[str, ...]) -> None:
        if stage.name in done:
            return
        if stage.name in chain:
            raise ValueError(f"stages depend on each other in a cycle: {' -> '.join(chain)}")
        for need in stage.needs:
            if need not in by_name:
                raise ValueError(f"stage {stage.name!r} needs unknown stage {need!r}")
            visit(by_name[need], (*chain, stage.name))
        done.add(stage.name)
        ordered.append(stage)

    for stage in stages:
        visit(stage, ())
    return ordered


def finishing_order(stages: Sequence[Stage]) -> list[Stage]:
    """:func:`order` with each stage that no other needs (a drive, a table's last input) right
    after the stages it needs, in ``stages``' order: a run stopped part-way leaves whole chains
    done (a fit and its drive), not every fit begun and no drive. A fitted stitcher or a
    dataset is not shipped, so on another machine a fit whose drive never ran is made again."""
    ordered = order(stages)
    needed = {name for stage in ordered for name in stage.needs}
    return order(
        [s for s in ordered if s.name not in needed] + [s for s in ordered if s.name in needed]
    )


def cpu_share(stage: Stage, cpus: float) -> float:
    """The CPUs ``stage`` holds on a machine (or cluster) of ``cpus``: those it asks for, or
    all of them where it asks for more (it runs alone, slower, rather than never)."""
    return min(float(stage.cpus), cpus)


def next_to_start(
    waiting: Sequence[Stage], finished: Container[str], busy: float, cpus: float
) -> Stage | None:
    """The stage a parallel executor starts next, or ``None`` to wait for a running one to
    end: the first of ``waiting`` (in run order) whose needs are all ``finished``, if its
    :func:`cpu_share` fits beside the ``busy`` CPUs of ``cpus`` (or none is busy). A ready
    stage that does not fit waits and none after it goes first, so the run order holds. The
    Ray executor and the schedule's simulation (:func:`torchrl_stitch.schedule.makespan`)
    both start stages by this rule."""
    for stage in waiting:
        if all(need in finished for need in stage.needs):
            return stage if not busy or busy + cpu_share(stage, cpus) <= cpus else None
    return None


def matching(stages: Sequence[Stage], patterns: Sequence[str]) -> list[str]:
    """The names of ``stages`` that match one of ``patterns`` (``fnmatch``: ``native/*``,
    ``retrain/case1*``), in ``stages``' order. A pattern that matches no stage is refused,
    naming the kinds of stage there are."""
    from fnmatch import fnmatchcase

    names = [s.name for s in stages]
    unmatched = [p for p in patterns if not any(fnmatchcase(n, p) for n in names)]
    if unmatched:
        kinds = sorted({n.split("/")[0] + "/*" for n in names})
        raise ValueError(f"no stage matches {unmatched}; the stages are {kinds}")
    return [n for n in names if any(fnmatchcase(n, p) for p in patterns)]


def select(stages: Sequence[Stage], patterns: Sequence[str]) -> list[Stage]:
    """The stages :func:`matching` ``patterns`` and every stage they need, in ``stages``'
    order."""
    by_name = {s.name: s for s in stages}
    wanted: set[str] = set()

    def visit(name: str) -> None:
        if name not in wanted:
            wanted.add(name)
            for need in by_name[name].needs:
                visit(need)

    for name in matching(stages, patterns):
        visit(name)
    return [s for s in stages if s.name in wanted]


class StageFailed(RuntimeError):
    """A stage's command exited with an error; the message names the stage and its log."""


@dataclass
class Outcome:
    name: str
    key: str
    status: str
    """``ran`` (its trainer ran now), ``cached`` (its record holds the same key),
    ``restored`` (copied from a store whose entry holds the same key) or ``left`` (not
    started: :func:`run_stages`' ``may_start`` refused it or a stage it needs)."""
    seconds: float
    output: str
    log: str | None
    commit: str | None = None
    """The code's commit the stage ran at (:func:`code_commit`; ``None``: not recorded)."""


def _keyed(stages: Sequence[Stage]):
    """Each stage in :func:`finishing_order` with its key and its record (read as it is
    reached, so after the stages before it ran)."""
    keys: dict[str, str] = {}
    for stage in finishing_order(stages):
        key = keys[stage.name] = stage_key(stage, keys)
        yield stage, key, read_record(stage)


def commits(outcomes: Sequence[Outcome]) -> dict[str | None, list[str]]:
    """The stages of ``outcomes`` by the commit they ran at (``None``: not recorded)."""
    by_commit: dict[str | None, list[str]] = {}
    for o in outcomes:
        by_commit.setdefault(o.commit, []).append(o.name)
    return by_commit


RUNS = ("resume", "stale", "new", "rebuild", "rerun")
"""The actions of :func:`decide` under which a stage's trainer runs."""


def decide(
    stages: Sequence[Stage],
    stores: Sequence[str | Path] = (),
    reads: Sequence[str] = (),
    rerun: Sequence[str] = (),
):
    """What a run does with each stage, in :func:`finishing_order`: ``(stage, key, record, action,
    entries)``, the action ``cached`` (its folder's record holds its key), ``partial`` (the
    same, but the folder lacks outputs: a restored record), ``restore`` (a store's entries
    hold its key: copied from them), ``resume`` (a folder without a record: handed to its
    trainer), ``stale`` (made by another config or inputs: moved aside and rerun), ``new``, or
    ``rebuild``: a stage that holds only its record where a stage that runs reads its outputs
    (a dataset, a fitted stitcher), or the caller itself does (``reads``: the stages a trainer
    loads once its prerequisites are built), run again. Only what is read is rebuilt. A stage
    named in ``rerun`` is ``rerun``: run here whatever holds its key (a cached folder moved
    aside), its store entries kept to compare with."""
    rows = []
    for stage, key, record in _keyed(stages):
        entries = []
        if stage.name in rerun:
            action, entries = "rerun", store_entries(stores, stage.name, key)
        elif record is not None and record["key"] == key:
            action = "cached" if is_complete(record) else "partial"
        elif entries := store_entries(stores, stage.name, key):
            action = "restore"
        elif record is not None:
            action = "stale"
        else:
            action = "resume" if Path(stage.output).exists() else "new"
        rows.append([stage, key, record, action, entries])
    by_name = {row[0].name: row for row in rows}

    def read(name: str) -> None:  # a stage whose outputs are read: made whole if not held
        row = by_name[name]
        if row[3] == "partial" or (row[3] == "restore" and not ships_all(row[4])):
            row[3] = "rebuild"

    for name in reads:
        read(name)
    for stage, _, _, action, _ in reversed(rows):  # a stage before the stages it needs
        if action in RUNS:
            for need in stage.needs:
                read(need)
    return [tuple(row) for row in rows]


def plan(
    stages: Sequence[Stage], stores: Sequence[str | Path] = (), rerun: Sequence[str] = ()
) -> list[tuple[Stage, str, float | None]]:
    """What :func:`run_stages` would do with each stage, in its order, without running any:
    ``(stage, action, seconds)`` with :func:`decide`'s actions (``partial`` counted as
    ``cached``) and, for a stage cached or restored, the seconds its record says it took."""
    planned = []
    for stage, _, record, action, entries in decide(stages, stores, rerun=rerun):
        if action == "restore":
            seconds = json.loads((entries[0] / RECORD).read_text())["seconds"]
        else:
            seconds = record["seconds"] if action in ("cached", "partial") else None
        planned.append((stage, "cached" if action == "partial" else action, seconds))
    return planned


STALE = ".stale-"
"""What names a folder moved aside: ``<folder>.stale-<its record's key>``."""


def _move_aside(stage: Stage, record: dict) -> None:
    """A stage's folder made by another config or other inputs: kept, aside."""
    output = Path(stage.output)
    stale = output.with_name(f"{output.name}{STALE}{record['key']}")
    while stale.exists():
        stale = stale.with_name(stale.name + "+")
    output.rename(stale)


def restore(stage: Stage, entries: Sequence[Path]) -> Outcome:
    """Copy a stage's store entries into its folder (the record last, marked ``complete``
    where one of them ships every output the stage's readers need)."""
    output = Path(stage.output)
    output.mkdir(parents=True, exist_ok=True)
    for entry in entries:
        for file in entry.iterdir():
            if file.is_file() and file.name != RECORD:
                shutil.copyfile(file, output / file.name)
    record = json.loads((entries[0] / RECORD).read_text())
    record |= {"complete": ships_all(entries), "restored_from": [str(e) for e in entries]}
    write_json(output / RECORD, record)
    return Outcome(
        stage.name, record["key"], "restored", 0.0, str(output), None, record.get("commit")
    )


def restore_held(stages: Sequence[Stage], stores: Sequence[str | Path]) -> list[Outcome]:
    """Restore into its folder every stage of ``stages`` that ``stores`` hold and its folder
    does not, running none: a root made ready on a new machine for the runs that continue
    from it (a pinned checkout's, whose own ledger is older)."""
    return [
        restore(stage, entries)
        for stage, _, _, action, entries in decide(stages, stores)
        if action == "restore"
    ]


ELAPSED_EVERY_S = 30.0
"""How often a running stage writes the seconds it has run so far beside its folder."""


def elapsed_file(stage: Stage) -> Path:
    """Where a stage's attempts keep the seconds they ran (beside its folder, hidden), so that
    a stage resumed after a kill records the time of every attempt, not its last one's."""
    output = Path(stage.output)
    return output.with_name(f".{output.name}.elapsed")


def earlier_seconds(stage: Stage) -> float:
    """The seconds a stage's interrupted attempts ran, where its folder is there to resume
    (0 otherwise: a stage started afresh)."""
    path = elapsed_file(stage)
    resumes = path.exists() and Path(stage.output).exists()
    return float(path.read_text()) if resumes else 0.0


@contextmanager
def attempt_clock(stage: Stage, every_s: float = ELAPSED_EVERY_S) -> Iterator[Callable[[], float]]:
    """Yield a function giving the seconds the stage has run over its attempts: those written
    by an interrupted attempt whose folder is still there to resume, plus this attempt's,
    written to :func:`elapsed_file` every ``every_s`` seconds and when it ends."""
    path = elapsed_file(stage)
    earlier = earlier_seconds(stage)
    start = time.perf_counter()

    def total() -> float:
        return earlier + time.perf_counter() - start

    def write() -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(repr(total()))
        os.replace(tmp, path)

    done = threading.Event()

    def keep() -> None:
        while not done.wait(every_s):
            write()

    writer = threading.Thread(target=keep, daemon=True)
    writer.start()
    try:
        yield total
    finally:
        done.set()
        writer.join()
        write()


def run_stage(stage: Stage, key: str, log_dir: str | Path) -> Outcome:
    """Run one stage's command (in this process's environment, started warm), its output
    into ``log_dir/<stage>.log``, and write its record (:data:`RECORD`; its ``seconds`` count
    every attempt, :func:`attempt_clock`); raises :class:`StageFailed` naming the stage and
    its log's last lines."""
    log = Path(log_dir) / (stage.name.replace("/", "__") + ".log")
    log.parent.mkdir(parents=True, exist_ok=True)
    commit = code_commit(stage.script)
    with open(log, "a") as f:
        f.write(f"$ {' '.join(stage.command())}\n")
    with attempt_clock(stage) as elapsed:
        rc = run_script(stage.command(), log)
        seconds = elapsed()
    if rc != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-15:])
        raise StageFailed(f"stage {stage.name} failed (exit code {rc}); its log: {log}\n{tail}")
    record = {
        "key": key,
        "stage": stage.name,
        "seconds": seconds,
        "command": stage.command(),
        "needs": list(stage.needs),
        "commit": commit,
    }
    write_json(Path(stage.output) / RECORD, record)
    elapsed_file(stage).unlink()
    return Outcome(stage.name, key, "ran", seconds, str(stage.output), str(log), commit)


def _cached(stage: Stage, key: str, record: dict) -> Outcome:
    return Outcome(stage.name, key, "cached", 0.0, str(stage.output), None, record.get("commit"))


def settle(stage, key, record, action, entries, progress) -> Outcome | None:
    """A stage's outcome without running it (cached, or restored from a store), or ``None``
    once its folder is ready for its trainer (a stale or partial one moved aside)."""
    if action in ("cached", "partial"):
        outcome = _cached(stage, key, record)
    elif action == "restore":
        outcome = restore(stage, entries)
    else:
        if record is not None:
            _move_aside(stage, record)
        return None
    if progress:
        progress(stage, outcome.status)
    return outcome


def run_stages(
    stages: Sequence[Stage],
    log_dir: str | Path,
    progress=None,
    executor: str = "serial",
    address: str | None = None,
    stores: Sequence[str | Path] = (),
    may_start: Callable[[Stage], bool] | None = None,
    reads: Sequence[str] = (),
    rerun: Sequence[str] = (),
) -> list[Outcome]:
    """Run ``stages`` in :func:`finishing_order`, skipping those whose record holds their key and
    restoring those a store holds (:func:`decide`); each command's output goes to
    ``log_dir/<stage>.log``.

    ``stores`` are folders of stage entries (:func:`entry_folder`: the shipped weights, the
    results ledger), searched in order. ``executor="serial"`` runs the stages one after the
    other; ``"ray"`` runs each as a Ray task (``ray.init(address)``: this machine by default,
    a cluster's address otherwise) that needs the CPUs and GPUs its stage asks for and starts
    once the stages it needs are done; every task shares the stages' folders (one file
    system). ``reads`` names the stages the caller loads itself afterwards, ``rerun`` those it
    runs here whatever holds their key (:func:`decide`).
    ``may_start(stage)``, asked as a stage would start (e.g. whether it ends before a
    deadline: :func:`torchrl_stitch.schedule.ends_by`), may leave it for a later run: it and
    the stages that need it are ``left``, the others go on. ``progress(stage, status)`` is
    called before (``running``) and after (``ran``, ``cached``, ``restored``, ``left``) each
    stage. Raises :class:`StageFailed` on a failing stage (Ray: once the tasks already started
    end)."""
    if executor not in ("serial", "ray"):
        raise ValueError(f"unknown executor {executor!r}; valid: ['serial', 'ray']")
    decided = decide(stages, stores, reads, rerun)
    if executor == "ray":
        return _run_on_ray(decided, log_dir, progress, address, may_start)
    outcomes: dict[str, Outcome] = {}
    for stage, key, record, action, entries in decided:
        outcome = settle(stage, key, record, action, entries, progress)
        if outcome is None and _left(stage, outcomes, may_start):
            outcome = _leave(stage, key, progress)
        elif outcome is None:
            if progress:
                progress(stage, "running")
            outcome = run_stage(stage, key, log_dir)
            if progress:
                progress(stage, "ran")
        outcomes[stage.name] = outcome
    return list(outcomes.values())


def _left(stage: Stage, outcomes: Mapping[str, Outcome], may_start) -> bool:
    """Whether a stage due to run is left for a later run: a stage it needs was, or
    ``may_start`` refuses it."""
    if any(outcomes[need].status == "left" for need in stage.needs):
        return True
    return may_start is not None and not may_start(stage)


def _leave(stage: Stage, key: str, progress) -> Outcome:
    if progress:
        progress(stage, "left")
    return Outcome(stage.name, key, "left", 0.0, str(stage.output), None)


def _run_on_ray(decided, log_dir, progress, address, may_start=None) -> list[Outcome]:
    """Run :func:`decide`'s stages as Ray tasks, each needing its stage's CPUs and GPUs; a
    stage cached or restored is settled here, in the driver. A stage is handed to Ray by
    :func:`next_to_start`: once the stages it needs are done, the first ready one in
    :func:`finishing_order` first, while the running ones leave CPUs of the cluster free for
    it (Ray itself would start the ready tasks in the order they were given: every fit before
    any drive). ``ray.init(address)``: this machine by default, a cluster's address
    otherwise."""
    import ray  # the optional extra: pip install torchrl-stitch[ray]

    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    cpus = ray.cluster_resources().get("CPU", 1.0)

    threads = os.environ.get("OMP_NUM_THREADS")  # Ray sets a task's: a stage keeps the driver's

    @ray.remote
    def task(stage: Stage, key: str, log_dir: str) -> Outcome:
        if threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = threads
        # started warm, from this Ray worker's own launcher server (a worker runs many tasks)
        return run_stage(stage, key, log_dir)

    outcomes, waiting = {}, {}  # waiting: name -> (stage, key), in run order
    for stage, key, record, action, entries in decided:
        outcome = settle(stage, key, record, action, entries, progress)
        if outcome is None:
            waiting[stage.name] = (stage, key)
        else:
            outcomes[stage.name] = outcome
    running, busy = {}, 0.0
    while waiting or running:
        ready = [stage for stage, _ in waiting.values()]
        while (stage := next_to_start(ready, outcomes, busy, cpus)) is not None:
            ready.remove(stage)
            _, key = waiting.pop(stage.name)
            if _left(stage, outcomes, may_start):
                outcomes[stage.name] = _leave(stage, key, progress)
                continue
            share = cpu_share(stage, cpus)
            resources = {"num_cpus": share, "num_gpus": stage.gpus}
            running[task.options(**resources).remote(stage, key, str(log_dir))] = stage
            busy += share
            if progress:
                progress(stage, "running")
        if not running:  # every stage still waiting was left
            continue
        (done,), _ = ray.wait(list(running), num_returns=1)
        stage = running.pop(done)
        busy -= cpu_share(stage, cpus)
        try:
            outcomes[stage.name] = ray.get(done)
        except ray.exceptions.RayTaskError as error:
            ray.wait(list(running), num_returns=len(running))  # let the running ones end
            raise StageFailed(str(error.cause)) from None
        if progress:
            progress(stage, "ran")
    return [outcomes[row[0].name] for row in decided]
