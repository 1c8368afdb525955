"""What each trainer's output needs, as stages of one graph: the only way prerequisites get built.

A dataset, a perception model, a stitcher and a downstream run are each a
:class:`~torchrl_stitch.stages.Stage` (a trainer command and the folder it writes) whose key
hashes its trainer, the config it reads and the keys of the stages it reads. The experiment
runner, the perception ladder and every trainer run alone build from these same constructors,
through :func:`build`: a prerequisite whose folder holds its key is reused, a missing or
unfinished one is built (or resumed) by its trainer, a stale one (made with another config or
other inputs) is moved aside and rebuilt; nothing stale is reused silently.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from torchrl_stitch.envs import routes_digest
from torchrl_stitch.layout import (
    HEADLINE_SCENARIO,
    dataset_dir,
    encoded_dir,
    native_downstream_dir,
    perception_dir,
    sac_dir,
    stitch_dir,
)
from torchrl_stitch.ledger import SHIPPED, default_stores
from torchrl_stitch.pipelines import get_pipeline
from torchrl_stitch.registry import CASE_DOMAIN, MODELS, get_case
from torchrl_stitch.reporting import write_json
from torchrl_stitch.schedule import ends_by, parse_stop_by
from torchrl_stitch.stage_names import (
    dataset_name,
    encode_name,
    native_name,
    perception_name,
    stitch_name,
)
from torchrl_stitch.stages import Stage, plan, preset_overrides, run_stages
from torchrl_stitch.stitching import accepted_options, stitcher_class
from torchrl_stitch.updates import case_update, resolve_update

TRAINERS = Path(__file__).resolve().parents[1] / "trainers"
"""The trainer scripts each stage runs (the repository's ``trainers/``)."""


def roots_of(cfg: DictConfig) -> dict[str, Path]:
    """Where the stages write: a runner's ``<root>/{data,perception,stitch,sac}``, or a
    trainer's own ``data_root``, ``perception_root``, ``stitch_root`` and ``sac_root``."""
    if "root" in cfg:
        root = Path(cfg.root)
        return {
            "data_root": root / "data",
            "perception_root": root / "perception",
            "stitch_root": root / "stitch",
            "sac_root": root / "sac",
        }
    return {
        k: Path(cfg[k])
        for k in ("data_root", "perception_root", "stitch_root", "sac_root")
        if k in cfg
    }


def scenario_of(cfg: DictConfig) -> str:
    """The scenario a trainer's downstream runs drive (the runners drive the headline one)."""
    return cfg.env.scenario if "env" in cfg else HEADLINE_SCENARIO


def _gpus(cfg: DictConfig) -> float:
    """The GPUs a stage of this run's device asks a parallel executor for."""
    return 1.0 if str(cfg.get("device", "cpu")).startswith("cuda") else 0.0


def _logger(cfg: DictConfig) -> dict:
    """Where a stage logs, and the device its trainer uses: passed, not hashed (a model
    trained on a GPU is the same stage as one trained on the CPU)."""
    out = {"logger.backend": cfg.logger.backend, "logger.project": cfg.logger.project}
    if "device" in cfg:
        out["device"] = cfg.device
    return out


def pairs_steps(cfg: DictConfig) -> int | None:
    """The rows of the paired dataset of the downstream's world that this run reads past the
    perception models (a stitcher's pairs, the blind control's mean latent, a frozen
    evaluation's ``d_A`` states): ``cfg.pairs_steps``, ``None`` where that is the preset's own
    dataset (unset, or the preset's size) and for a training (it reads the preset's)."""
    steps = cfg.get("pairs_steps")
    if steps is None or steps == cfg.preset.data.steps or cfg.get("mode", "eval") != "eval":
        return None
    if steps < 2:
        raise ValueError(f"pairs_steps={steps}: a paired dataset needs 2 rows or more (or null)")
    return int(steps)


def _pairs(cfg: DictConfig) -> tuple[str, dict]:
    """The paired dataset's stage name and the override that names it to a trainer."""
    steps = pairs_steps(cfg)
    return pairs_dataset(cfg), {} if steps is None else {"pairs_steps": steps}


def pairs_dataset(cfg: DictConfig, action: str = "discrete") -> str:
    """The stage of the downstream's paired dataset this run reads (:func:`pairs_steps`)."""
    return dataset_name(CASE_DOMAIN, action, pairs_steps(cfg))


def dataset_stage(
    cfg: DictConfig, dataset: str, action: str = "discrete", steps: int | None = None
) -> Stage:
    """A registry dataset at the preset's size (or of ``steps`` rows), the expert acting in
    ``action``'s space (perception trains on the discrete one; a continuous stack's ``d_A``
    reads its own)."""
    out = dataset_dir(roots_of(cfg)["data_root"], dataset, cfg.preset.name, action, steps)
    logger = {k: v for k, v in _logger(cfg).items() if k != "device"}  # collection: the CPU
    rows = cfg.preset.data.steps if steps is None else steps
    return Stage(
        dataset_name(dataset, action, steps),
        TRAINERS / "collect.py",
        {"dataset": dataset, "steps": rows, "env.seed": 0, "env.action": action},
        out,
        paths={"out_dir": out, **logger},
        definitions={"routes": routes_digest()},
    )


def perception_stage(cfg: DictConfig, model: str) -> Stage:
    """A registry perception model trained with the preset, on its own dataset."""
    roots = roots_of(cfg)
    out = perception_dir(roots["perception_root"], model, cfg.preset.name)
    return Stage(
        perception_name(model),
        TRAINERS / "perception.py",
        {"model": model, **preset_overrides(cfg, "data", "perception")},
        out,
        paths={"data_root": roots["data_root"], "run_dir": out, **_logger(cfg)},
        needs=[dataset_name(MODELS[model].dataset.name)],
        gpus=_gpus(cfg),
    )


def configured_options(cfg: DictConfig, kind: str) -> tuple[str | None, dict]:
    """A ``kind`` stitcher's options as ``cfg`` holds them, and the group that holds them: the
    entries of its ``options_group`` it takes (``trainers/config/conv/``, ``policy/``,
    ``world_model/``), or, with no group, the top-level ones (the closed forms' ``ridge``)."""
    group = stitcher_class(kind).options_group
    options = {"ridge": cfg.ridge} if group is None else OmegaConf.to_container(cfg[group])
    return group, accepted_options(kind, options)


def stitcher_options(cfg: DictConfig, kind: str) -> dict:
    """The overrides that define a ``kind`` stitcher: its configured options, each named as a
    trainer's Hydra override (``conv.lr``, ``ridge``)."""
    group, options = configured_options(cfg, kind)
    return {(k if group is None else f"{group}.{k}"): v for k, v in options.items()}


def _update_of(case: str | None, source: str | None, target: str | None):
    """The update ``case`` names, or ``source`` -> ``target`` (each defaulting to the case's),
    and the overrides that name it to a trainer."""
    if source is None and target is None:
        return case_update(case), {"case": case}
    spec = get_case(case) if case is not None else None
    source, target = source or spec.source, target or spec.target
    return resolve_update(source, target), {"source": source, "target": target}


def _perception_inputs(update) -> tuple[list[str], list[Path]]:
    """The perception stages an update reads (registry models) and the files (checkpoints of
    a user's own) whose contents join a stage's key."""
    refs = (update.source_ref, update.target_ref)
    needs = [perception_name(r.model) for r in dict.fromkeys(refs) if r.model is not None]
    files = [r.path.with_name(r.path.name + ".safetensors") for r in refs if r.model is None]
    return needs, files


def encode_stage(
    cfg: DictConfig, case: str | None, source: str | None = None, target: str | None = None
) -> Stage:
    """Both encoders of an update on both splits of its paired dataset, the native decoders
    scored and the representation figures drawn, once for all its stitchers."""
    roots = roots_of(cfg)
    update, config = _update_of(case, source, target)
    needs, files = _perception_inputs(update)
    out = encoded_dir(roots["stitch_root"], update.name, cfg.preset.name)
    pairs, named = _pairs(cfg)
    return Stage(
        encode_name(update.name),
        TRAINERS / "encode.py",
        {**config, **named, **preset_overrides(cfg, "data", "perception")},
        out,
        paths={
            "data_root": roots["data_root"],
            "perception_root": roots["perception_root"],
            "run_dir": out,
            **_logger(cfg),
        },
        needs=[*needs, pairs],
        files=files,
        gpus=_gpus(cfg),
    )


def stitch_stage(
    cfg: DictConfig,
    case: str | None,
    kind: str,
    seed: int = 0,
    source: str | None = None,
    target: str | None = None,
    n_pairs: int | None = None,
    overrides: dict | None = None,
    name: str | None = None,
    output: Path | None = None,
) -> Stage:
    """A ``kind`` stitcher fitted on the pairs of ``case``, or of ``source`` -> ``target``
    (registry ids or perception checkpoints: :func:`~torchrl_stitch.updates.resolve_update`),
    on ``n_pairs`` pairs (``None``: the trainer's default) with ``overrides`` of its options;
    ``name`` and ``output`` replace its stage name and folder (a sweep's points). It reads the
    update's encode stage (:func:`encode_stage`); a stitcher fitted through the downstream
    (policy, world_model) also the target's native stack of ``seed``."""
    roots = roots_of(cfg)
    update, config = _update_of(case, source, target)
    out = output or stitch_dir(roots["stitch_root"], update.name, kind, cfg.preset.name, seed)
    config.update({"stitcher": kind, "seed": seed, **stitcher_options(cfg, kind)})
    if n_pairs is not None:
        config["n_pairs"] = n_pairs
    config.update(overrides or {})
    pairs, named = _pairs(cfg)
    config.update({**named, **preset_overrides(cfg, "data", "perception")})
    needs, files = _perception_inputs(update)
    needs.append(encode_name(update.name))
    paths = {
        "data_root": roots["data_root"],
        "perception_root": roots["perception_root"],
        "stitch_root": roots["stitch_root"],
        "run_dir": out,
        **_logger(cfg),
    }
    if stitcher_class(kind).reads_downstream:  # fitted through the target's native stack
        if update.target_ref.model is None:
            raise ValueError(
                f"a {kind} stitcher onto the checkpoint {update.target} needs its downstream: "
                "run trainers/stitch.py with downstream=<its native stack checkpoint>"
            )
        needs.append(native_name(update.target_ref.model, seed))
        paths["sac_root"] = roots["sac_root"]
    return Stage(
        name or stitch_name(update.name, kind, seed),
        TRAINERS / "stitch.py",
        config,
        out,
        paths=paths,
        needs=[*dict.fromkeys(needs), pairs],
        files=files,
        gpus=_gpus(cfg),
    )


def downstream_stage(
    cfg: DictConfig,
    name: str,
    mode: str,
    transform: str,
    native: str,
    updated: str | None = None,
    stitcher: str | None = None,
    seed: int = 0,
    action: str = "discrete",
    needs: Sequence[str] = (),
    record_routes: Sequence[int] = (),
    stitcher_checkpoint: str | Path | Sequence[str | Path] | None = None,
    output: Path | None = None,
) -> Stage:
    """A run of ``trainers/sac.py``: train / retrain / finetune / eval of a downstream stack.
    Its datasets and, for a learned perception, its perception models are needed; ``needs``
    adds the stages it reads besides (the native stack, a stitcher). With ``record_routes``
    the run also writes ``drive.gif``, those routes driven again in highway-env's top view.
    ``stitcher_checkpoint`` (one, or a chain) is the stitcher to drive with, made by a stage
    in ``needs`` (its key stands for it), and ``output`` replaces the run's usual folder."""
    roots, scenario = roots_of(cfg), scenario_of(cfg)
    out = output or sac_dir(
        roots["sac_root"],
        native,
        cfg.preset.name,
        mode,
        transform,
        updated,
        stitcher,
        action,
        seed,
        scenario,
    )
    steps = pairs_steps(cfg) if mode == "eval" else None  # a training reads the preset's
    datasets = [
        dataset_name(CASE_DOMAIN, steps=steps),
        *([] if action == "discrete" else [dataset_name(CASE_DOMAIN, action, steps)]),
    ]
    models = (
        []
        if get_pipeline(transform).oracle
        else [perception_name(native), *([perception_name(updated)] if updated else [])]
    )
    collector = {  # (a stitch trainer building a native stack has no collector group)
        f"collector.{k}": v
        for k, v in (OmegaConf.to_container(cfg.collector) if "collector" in cfg else {}).items()
    }
    config = {
        "mode": mode,
        "env.transform": transform,
        "native": native,
        "env.seed": seed,
        "env.action": action,
        **preset_overrides(cfg, "data", "perception", "sac"),
    }
    if steps is not None:
        config["pairs_steps"] = steps
    if updated is not None:
        config["updated"] = updated
    if stitcher is not None:
        config.update({"stitcher": stitcher, **stitcher_options(cfg, stitcher)})
    if scenario != HEADLINE_SCENARIO:
        config["env.scenario"] = scenario
    if record_routes:
        config.update({"record": True, "record_routes": list(record_routes)})
    paths = {**{k: v for k, v in roots.items()}, "run_dir": out, **collector, **_logger(cfg)}
    if stitcher_checkpoint is not None:
        paths["stitcher_checkpoint"] = (
            str(stitcher_checkpoint)
            if isinstance(stitcher_checkpoint, (str, Path))
            else [str(p) for p in stitcher_checkpoint]
        )
    return Stage(
        name,
        TRAINERS / "sac.py",
        config,
        out,
        paths=paths,
        needs=[*datasets, *dict.fromkeys(models), *needs],
        definitions={"routes": routes_digest()},
        cpus=1 if mode == "eval" else 2,  # a training: its learner and its collector
        gpus=_gpus(cfg),
    )


def native_stage(cfg: DictConfig, native: str, seed: int = 0, action: str = "discrete") -> Stage:
    """The native stack: world model + SAC trained on ``native``'s latent."""
    return downstream_stage(
        cfg, native_name(native, seed), "train", "native", native, seed=seed, action=action
    )


def native_checkpoint(cfg: DictConfig, native: str, seed: int, action: str) -> Path:
    return (
        native_downstream_dir(
            roots_of(cfg)["sac_root"], native, cfg.preset.name, action, seed, scenario_of(cfg)
        )
        / "downstream"
    )


def with_prerequisites(
    cfg: DictConfig, stages: Iterable[Stage], action: str = "discrete"
) -> list[Stage]:
    """``stages`` and every dataset and perception stage they need, in dependency order."""
    stages = list(stages)
    wanted = {n for s in stages for n in s.needs}
    models = {n.split("/", 1)[1] for n in wanted if n.startswith("perception/")}
    models |= {s.config["model"] for s in stages if s.name.startswith("perception/")}
    models |= {get_case(s.config["case"]).source for s in stages if "case" in s.config}
    models |= {get_case(s.config["case"]).target for s in stages if "case" in s.config}
    encodes = {}  # the encode stage each stitch stage reads, by name
    for s in stages:
        for need in s.needs:
            if need.startswith("encode/") and need not in encodes:
                names = ("case", "source", "target")
                encodes[need] = encode_stage(cfg, *(s.config.get(k) for k in names))
    datasets = {MODELS[m].dataset.name for m in models} | {CASE_DOMAIN}
    base = [dataset_stage(cfg, d) for d in sorted(datasets)]
    if action != "discrete":
        base.append(dataset_stage(cfg, CASE_DOMAIN, action))
    steps = pairs_steps(cfg)  # the downstream's paired dataset at a size of its own, if read
    for kind in dict.fromkeys(("discrete", action)) if steps is not None else ():
        if dataset_name(CASE_DOMAIN, kind, steps) in wanted:
            base.append(dataset_stage(cfg, CASE_DOMAIN, kind, steps))
    base += [perception_stage(cfg, m) for m in sorted(models)]
    base += encodes.values()
    have = {s.name for s in stages}
    return [*(s for s in base if s.name not in have), *stages]


def stores_of(stages: Sequence[Stage]) -> list[Path]:
    """The stores the stages of a run restore from: the shipped weights and the results ledger
    of their presets (:func:`torchrl_stitch.ledger.default_stores`)."""
    presets = {s.config.get("preset") for s in stages} - {None}
    return [store for p in sorted(presets) for store in default_stores(p)]


def run_graph(
    stages: Sequence[Stage],
    log_dir: str | Path,
    desc: str,
    restore: bool = True,
    stop_by: str | None = None,
) -> list:
    """Run a runner's stages (cached, resumable; with ``restore``, what the shipped weights or
    the ledger hold is restored, :func:`stores_of`) under one progress bar; return the
    outcomes. With ``stop_by`` (a runner's, :func:`~torchrl_stitch.schedule.parse_stop_by`),
    no stage starts that its estimated time would carry past it
    (:func:`~torchrl_stitch.schedule.ends_by`): it and what needs it are ``left``."""
    stores = stores_of(stages) if restore else []
    deadline = None if stop_by is None else parse_stop_by(stop_by)
    may_start = None if deadline is None else ends_by(stages, deadline, stores)
    bar = tqdm(total=len(stages), desc=desc, unit="stage")

    def progress(stage: Stage, status: str) -> None:
        bar.set_postfix_str(f"{stage.name}: {status}")
        if status != "running":
            bar.update(1)

    try:
        return run_stages(stages, log_dir, progress, stores=stores, may_start=may_start)
    finally:
        bar.close()


def left_for_later(outcomes: Sequence, stop_by: str | None) -> bool:
    """Whether ``stop_by`` left stages of a run for a later one, which continues them; where it
    did, says which (the runner then writes no report)."""
    left = [o.name for o in outcomes if o.status == "left"]
    if left:
        print(
            f"stop_by={stop_by}: {len(left)} stages left for a later run, which continues "
            f"them ({', '.join(left[:3])}{', ...' if len(left) > 3 else ''}); no report"
        )
    return bool(left)


def build_inputs(
    cfg: DictConfig,
    stages: Sequence[Stage],
    log_dir: str | Path,
    action: str = "discrete",
    pairs: bool = True,
) -> dict[str, Path]:
    """Build what a trainer loads itself: ``stages`` and every stage they need
    (:func:`with_prerequisites`), each of ``stages`` and, with ``pairs``, the paired dataset
    (:func:`pairs_dataset`) made whole where a store holds only their record
    (:func:`build`'s ``reads``)."""
    reads = [s.name for s in stages] + ([pairs_dataset(cfg, action)] if pairs else [])
    return build(with_prerequisites(cfg, stages, action), log_dir, reads=reads)


PLAN_STATUSES = ("cached", "restore", "rebuild", "rerun", "resume", "stale", "new")
"""What a run does with a stage (:func:`torchrl_stitch.stages.decide`), in the plan's order."""


HELD = ("cached", "restore")
"""The plan's actions of a stage that does not run here: its folder holds its key, or a store
(the shipped weights, the ledger) does."""


def without_unheld(
    stages: Sequence[Stage], names: Iterable[str], stores: Sequence[str | Path] = ()
) -> tuple[list[Stage], list[str]]:
    """``stages`` less those of ``names`` that would run here (no store holds their key and
    no folder caches it), and those names: what a run that only reads ``names`` keeps."""
    names = set(names)
    unheld = [
        stage.name
        for stage, action, _ in plan(stages, stores)
        if stage.name in names and action not in HELD
    ]
    return [s for s in stages if s.name not in unheld], unheld


def hubs_to_train(stages: Sequence[Stage], stores: Sequence[str | Path] = ()) -> list[str]:
    """The hub stages (every perception model, every native stack: what the model zoo ships,
    :data:`~torchrl_stitch.ledger.SHIPPED`) that a run of ``stages`` would train here rather
    than restore or find cached."""
    return [
        stage.name
        for stage, action, _ in plan(stages, stores)
        if stage.name.split("/")[0] in SHIPPED and action not in HELD
    ]


def describe_plan(
    stages: Sequence[Stage], stores: Sequence[str | Path] = (), rerun: Sequence[str] = ()
) -> str:
    """What running ``stages`` would do (:func:`torchrl_stitch.stages.plan`), as text: each
    stage and its status, then the counts and the recorded time of the cached and restored
    ones."""
    planned = plan(stages, stores, rerun)
    lines = [
        f"{status:7s} {stage.name}" + (f"  ({seconds / 60:.1f} min)" if seconds else "")
        for stage, status, seconds in planned
    ]
    counts = Counter(status for _, status, _ in planned)
    cached_s = sum(seconds or 0.0 for _, _, seconds in planned)
    lines.append(
        f"{len(planned)} stages: "
        + ", ".join(f"{counts[s]} {s}" for s in PLAN_STATUSES if counts[s])
        + f"; the cached and restored ones took {cached_s / 60:.1f} min"
    )
    return "\n".join(lines)


def write_results(path: str | Path, body: dict, start: float, outcomes, cfg: DictConfig) -> None:
    """A runner's ``results.json``: its figures, then its wall time, every stage's outcome and
    the resolved config."""
    write_json(
        path,
        {
            **body,
            "wall_time_s": time.perf_counter() - start,
            "stages": [vars(o) for o in outcomes],
            "config": OmegaConf.to_container(cfg, resolve=True),
        },
    )


def build(
    stages: Sequence[Stage],
    log_dir: str | Path,
    printer=print,
    stores: Sequence | None = None,
    reads: Sequence[str] = (),
) -> dict[str, Path]:
    """Build what is missing or stale among ``stages`` (skipping what is current, restoring
    what ``stores`` hold: by default the shipped weights and the results ledger of the
    stages' preset, :func:`torchrl_stitch.ledger.default_stores`), each by its trainer with its
    log in ``log_dir``; return every stage's output folder by name. ``reads``: the stages the
    caller loads itself, made whole where a store holds only their record (a dataset, the
    encoded pairs, a fitted stitcher)."""
    started: dict[str, float] = {}

    def progress(stage: Stage, status: str) -> None:
        if status == "running":
            started[stage.name] = time.perf_counter()
            printer(
                f"building {stage.name} -> {stage.output} (log: {log_dir}/"
                f"{stage.name.replace('/', '__')}.log)"
            )
        elif status == "ran":
            printer(f"built {stage.name} in {time.perf_counter() - started[stage.name]:.0f} s")

    stores = stores_of(stages) if stores is None else stores
    outcomes = run_stages(stages, log_dir, progress, stores=stores, reads=reads)
    return {o.name: Path(o.output) for o in outcomes}
