"""The experiment: does stitching keep a frozen driving stack working, and at what cost?

    python trainers/experiment.py preset=quick    # make demo: cases 1 and 5, one seed
    python trainers/experiment.py preset=full     # the paper's set: the preset's ``experiment``

Runs every stage the cases need through the other trainers: collect the paired datasets, train
the perception models, train the native downstream stack on each target, then per case drive
with the updated encoder as is (no action), stitched (each stitcher), retrained and fine-tuned,
and write ``results.json`` and ``REPORT.md`` (the paper's Tables 1-3, figures) to ``out_dir``.
Stages are cached by a hash of their config and inputs (:mod:`torchrl_stitch.stages`): a rerun
skips what is done, resumes what was interrupted and reruns what changed.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from datetime import datetime, timezone
from importlib.metadata import version
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from torchrl_stitch import prerequisites
from torchrl_stitch.downstream import curve_target_ds
from torchrl_stitch.evaluation import read_gif, write_gif
from torchrl_stitch.figures import adaptation_curves, fit_curves
from torchrl_stitch.layout import native_downstream_dir
from torchrl_stitch.ledger import default_stores
from torchrl_stitch.registry import MODELS, get_case
from torchrl_stitch.report import (
    alignment_table,
    build_results,
    driving_table,
    efficiency_table,
    render_report,
    unpaired_table,
)
from torchrl_stitch.report.paper import driving_beside_paper
from torchrl_stitch.reporting import write_json
from torchrl_stitch.reproduction import compare_with_stores, write_reproduced
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.schedule import describe_schedule, ends_by, parse_stop_by
from torchrl_stitch.stage_names import (
    NO_ACTION,
    blind_name,
    encode_name,
    method_stages,
    native_name,
    record_name,
    stitch_name,
)
from torchrl_stitch.stages import (
    Stage,
    StageFailed,
    commits,
    matching,
    restore_held,
    run_stages,
    select,
)
from torchrl_stitch.stitching import not_applicable, stitcher_class

register_resolvers()
VERSIONS = ("torch", "torchrl", "tensordict", "gymnasium", "highway-env", "torchrl-stitch")


def configured_kinds(cfg: DictConfig) -> list[str]:
    """Every stitcher kind the run is configured with: the paper's, then those beyond it."""
    return [*cfg.stitchers, *cfg.extra_stitchers, *cfg.unpaired_stitchers]


def case_stitchers(cfg: DictConfig, case: str) -> tuple[list[str], dict[str, str]]:
    """The configured stitchers that apply to ``case``, and why the others do not (a policy
    stitcher is fitted through the target's native stack: only where one is driven)."""
    spec = get_case(case)
    shapes = [MODELS[m].config.latent_shape for m in (spec.source, spec.target)]
    stacks = {get_case(c).target for c in cfg.cases}
    kinds, skipped = [], {}
    supervision = MODELS[spec.target].config.supervision
    for kind in configured_kinds(cfg):
        reason = not_applicable(kind, *shapes, supervision)
        if reason is None and stitcher_class(kind).reads_downstream and spec.target not in stacks:
            reason = f"{kind} is fitted through a native stack, and none is driven on {spec.target}"
        if reason is None:
            kinds.append(kind)
        else:
            skipped[kind] = reason
    return kinds, skipped


def case_baselines(cfg: DictConfig, case: str) -> list[str]:
    """The baselines (retrain, finetune) run for a driven ``case``: none outside
    ``baseline_cases``."""
    if cfg.baseline_cases is None or case in cfg.baseline_cases:
        return list(cfg.baselines)
    return []


def make_stages(cfg: DictConfig, driven: list[str], aligned: list[str]) -> list[Stage]:
    """Every stage the cases need for every seed (:mod:`prerequisites`), each naming the stages
    it reads: per env seed a native stack, its blind control, a stitcher fitted on the pairs
    that seed samples, and every driven pipeline and baseline. The baselines (the long
    trainings) come last, seed by seed, so an interrupted run has every stitched row first."""
    cases = [get_case(c) for c in dict.fromkeys([*driven, *aligned])]
    stages = [
        prerequisites.stitch_stage(cfg, case.name, kind, seed=seed)
        for seed in cfg.seeds
        for case in cases
        for kind in case_stitchers(cfg, case.name)[0]
    ]
    for seed in cfg.seeds:
        stages += seed_stages(cfg, driven, seed, video=seed == cfg.seeds[0])
    for seed in baseline_seeds(cfg):
        stages += baseline_stages(cfg, driven, seed)
    return prerequisites.with_prerequisites(cfg, stages, cfg.action)


def baseline_names(cfg: DictConfig, case: str, mode: str) -> list[str]:
    """The stages of one case's retrain or finetune, one per baseline seed."""
    return [method_stages(case, [], [mode], seed)[mode] for seed in baseline_seeds(cfg)]


def baseline_seeds(cfg: DictConfig) -> list[int]:
    """The env seeds whose retrain / finetune run: ``baseline_seeds``, or every seed."""
    return list(cfg.seeds if cfg.baseline_seeds is None else cfg.baseline_seeds)


def seed_stages(cfg: DictConfig, driven: list[str], seed: int, video: bool) -> list[Stage]:
    """The native stacks and driven pipelines of one env seed (with the videos of
    ``record_routes`` if ``video``)."""
    routes = list(cfg.record_routes) if video else []

    def downstream(name, mode, transform, native, updated=None, stitcher=None, needs=(), rec=()):
        return prerequisites.downstream_stage(
            cfg,
            name,
            mode,
            transform,
            native,
            updated,
            stitcher,
            seed=seed,
            action=cfg.action,
            needs=needs,
            record_routes=rec,
        )

    stages = []
    for t in dict.fromkeys(get_case(c).target for c in driven):
        native = [native_name(t, seed)]
        stages.append(downstream(native[0], "train", "native", t))
        if cfg.blind:
            stages.append(downstream(blind_name(t, seed), "eval", "blind", t, needs=native))
        if routes:
            stages.append(
                downstream(record_name(t, seed), "eval", "native", t, needs=native, rec=routes)
            )
    for name in driven:
        case = get_case(name)
        s, t = case.source, case.target
        kinds = case_stitchers(cfg, name)[0]
        names = method_stages(name, kinds, [], seed)
        native = [native_name(t, seed)]
        stages.append(
            downstream(names[NO_ACTION], "eval", "direct", t, s, needs=native, rec=routes)
        )
        for kind in kinds:
            needs = [*native, stitch_name(name, kind, seed)]
            stages.append(
                downstream(names[kind], "eval", "stitched", t, s, kind, needs=needs, rec=routes)
            )
    return stages


def baseline_stages(cfg: DictConfig, driven: list[str], seed: int) -> list[Stage]:
    """The retrain / finetune runs of one env seed, for the cases that have them."""
    stages = []
    for name in driven:
        case, modes = get_case(name), case_baselines(cfg, name)
        names = method_stages(name, [], modes, seed)
        for mode in modes:
            stages.append(
                prerequisites.downstream_stage(
                    cfg,
                    names[mode],
                    mode,
                    "direct",
                    case.target,
                    case.source,
                    seed=seed,
                    action=cfg.action,
                    needs=[native_name(case.target, seed)],
                )
            )
    return stages


def check_cfg(cfg: DictConfig) -> None:
    for name in [*cfg.cases, *(cfg.alignment_cases or [])]:
        kinds, skipped = case_stitchers(cfg, name)
        if not kinds:
            raise ValueError(f"no configured stitcher applies to {name}: {skipped}")
    if not cfg.seeds or len(set(cfg.seeds)) != len(cfg.seeds):
        raise ValueError(f"seeds must list distinct env seeds, e.g. [0,1,2]; got {list(cfg.seeds)}")
    if not cfg.stitchers:
        raise ValueError("stitchers must name at least one stitcher (e.g. [linear, conv])")
    if cfg.baselines_from not in ("run", "ledger"):
        raise ValueError(f"unknown baselines_from {cfg.baselines_from!r}; valid: ['run', 'ledger']")
    unknown = set(cfg.baselines) - {"retrain", "finetune"}
    if unknown:
        raise ValueError(f"unknown baselines {sorted(unknown)}; valid: ['retrain', 'finetune']")
    chosen = baseline_seeds(cfg)
    if not chosen or len(set(chosen)) != len(chosen) or not set(chosen) <= set(cfg.seeds):
        raise ValueError(
            f"baseline_seeds must list distinct seeds out of seeds {list(cfg.seeds)} (or be "
            f"null: every seed); got {chosen}"
        )
    undriven = set(cfg.baseline_cases or []) - set(cfg.cases)
    if undriven:
        raise ValueError(
            f"baseline_cases {sorted(undriven)} are not driven: every baseline case must be in "
            f"cases {list(cfg.cases)}"
        )
    if cfg.restore_only and not cfg.restore:
        raise ValueError("restore_only=true copies what the stores hold: it needs restore=true")
    if cfg.rerun is not None and not cfg.restore:
        raise ValueError("rerun= compares stages with what the stores hold: it needs restore=true")


def marked_restored(outcomes: list) -> set[str]:
    """The stages whose rows the tables mark as restored from a store: those restored where
    others ran or were cached here; none where every stage was (a fresh clone's report, whose
    header says so), so it reads as the report it restores."""
    restored = {o.name for o in outcomes if o.status == "restored"}
    return set() if len(restored) == len(outcomes) else restored


def video_clips(cfg: DictConfig, case: str, target: str, kinds: list[str], seed: int) -> dict:
    """The recordings a case's video stacks, one above the other (label -> stage): the native
    stack, the update fed as it is, and the paper's stitchers (``stitchers``) of ``kinds``;
    every other kind's drive keeps its own recording."""
    names = method_stages(case, kinds, [], seed)
    clips = {"native": record_name(target, seed), NO_ACTION: names[NO_ACTION]}
    return clips | {kind: names[kind] for kind in kinds if kind in cfg.stitchers}


def copy_figures(cfg: DictConfig, results: dict, metrics: dict, stages: dict, out: Path) -> dict:
    """The run's figures, copied into ``out/figures`` (label -> relative path)."""
    figures_dir = out / "figures"
    figures_dir.mkdir(parents=True, exist_ok=True)
    figures = {}

    def take(label, src: Path, name: str):
        if src.exists():
            shutil.copyfile(src, figures_dir / name)
            figures[label] = f"figures/{name}"

    seed = cfg.seeds[0]  # the figures show the first seed's runs
    for case, entry in results["cases"].items():
        kinds = case_stitchers(cfg, case)[0]
        encoded = stages[encode_name(case)].output
        take(f"{case}: layer-wise CKA", encoded / "cka.png", f"{case}_cka.png")
        take(f"{case}: t-SNE of both latents", encoded / "tsne.png", f"{case}_tsne.png")
        for kind in kinds:
            take(
                f"{case}: decoded BEV / detections, {kind}",
                stages[stitch_name(case, kind, seed)].output / "comparison.png",
                f"{case}_{kind}_comparison.png",
            )
        if entry["fit_curves"]:
            name = f"{case}_fit_steps.png"
            fit_curves(
                figures_dir / name,
                {k: by_seed[str(seed)] for k, by_seed in entry["fit_curves"].items()},
                entry["alignment"]["metric"],
                title=f"{case}: trained stitchers against optimiser steps (seed {seed})",
            )
            figures[f"{case}: target decoder metric against the stitchers' optimiser steps"] = (
                f"figures/{name}"
            )
        if "driving" in entry:
            modes = [m for m in cfg.baselines if m in entry["driving"]]  # those it holds
            clips = video_clips(cfg, case, entry["target"], kinds, seed)
            videos = [stages[s].output / "drive.gif" for s in clips.values() if s in stages]
            if cfg.record_routes and all(v.exists() for v in videos):
                name = f"{case}_drive.gif"
                write_gif(figures_dir / name, [read_gif(v) for v in videos])
                figures[f"{case}: {' / '.join(clips)} on the same route, one above the other"] = (
                    f"figures/{name}"
                )
            if modes:
                first = baseline_seeds(cfg)[0]  # the first seed the baselines ran on
                trained = method_stages(case, [], modes, first)
                curves = {mode: metrics[trained[mode]]["learning_curve"] for mode in modes}
                native = metrics[native_name(entry["target"], first)]
                name = f"{case}_adaptation.png"
                adaptation_curves(
                    figures_dir / name,
                    {"native": native["learning_curve"], **curves},
                    curve_target_ds(native),
                    title=f"{case}: retraining and fine-tuning (seed {first})",
                )
                figures[f"{case}: learning curves of retraining and fine-tuning"] = (
                    f"figures/{name}"
                )
    return figures


def machine() -> str:
    return (
        f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}"
    )


def run_fallback(cfg: DictConfig, untrained: list[str]) -> int:
    """Run this experiment again with ``cfg.fallback``'s overrides (replacing this run's
    overrides of those keys) and no fallback, saying first why; returns its exit code."""
    fallback = list(cfg.fallback)
    replaced = {o.split("=", 1)[0] for o in fallback} | {"fallback"}
    hydra_cfg = HydraConfig.get()
    kept = [o for o in hydra_cfg.overrides.task if o.split("=", 1)[0] not in replaced]
    print(
        f"No shipped model matches this recipe ({', '.join(untrained)} would train here): "
        f"running {' '.join(fallback)} instead, every stage trained here; its table is that "
        "preset's, and noisy.",
        flush=True,
    )
    command = [sys.executable, __file__, "--config-name", hydra_cfg.job.config_name, *kept]
    return subprocess.call([*command, *fallback, "fallback=null"])


@hydra.main(config_path="config", config_name="experiment", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_cfg(cfg)
    start = time.perf_counter()
    deadline = None if cfg.stop_by is None else parse_stop_by(cfg.stop_by)
    driven = list(cfg.cases)
    aligned = list(cfg.alignment_cases or driven)
    out = Path(cfg.out_dir)
    stages = make_stages(cfg, driven, aligned)
    if cfg.only is not None:
        stages = select(stages, list(cfg.only))
    rerun = [] if cfg.rerun is None else matching(stages, list(cfg.rerun))
    if rerun:
        stages = select(stages, rerun)
    stores = default_stores(cfg.preset.name) if cfg.restore else []
    if cfg.restore_only:
        restored = restore_held(stages, stores)
        print(f"{len(restored)} of {len(stages)} stages restored into {cfg.root}; none ran")
        return
    baselines = {c: case_baselines(cfg, c) for c in driven}
    unheld = []
    if cfg.baselines_from == "ledger":  # read where held, never trained here
        wanted = [
            n for c, modes in baselines.items() for m in modes for n in baseline_names(cfg, c, m)
        ]
        stages, unheld = prerequisites.without_unheld(stages, wanted, stores)
        baselines = {
            c: [m for m in modes if not set(baseline_names(cfg, c, m)) & set(unheld)]
            for c, modes in baselines.items()
        }
    untrained = [] if cfg.fallback is None else prerequisites.hubs_to_train(stages, stores)
    if untrained and not cfg.plan:  # (its first line says so: before any other)
        sys.exit(run_fallback(cfg, untrained))
    if unheld:
        print(f"Not in the results ledger, left out: {', '.join(unheld)}", flush=True)
    if cfg.plan:
        print(prerequisites.describe_plan(stages, stores, rerun))
        if cfg.workers is not None:
            workers = [cfg.workers] if isinstance(cfg.workers, int) else list(cfg.workers)
            print(describe_schedule(stages, workers, stores))
        return
    bar = tqdm(total=len(stages), desc="experiment", unit="stage")

    def progress(stage, status):
        if status == "running":
            bar.set_postfix_str(stage.name)
            return
        bar.update(1)
        bar.write(f"{stage.name}: {status}")

    may_start = None if deadline is None else ends_by(stages, deadline, stores)
    try:
        outcomes = run_stages(
            stages,
            out / "logs",
            progress,
            cfg.executor.name,
            cfg.executor.address,
            stores,
            may_start,
            rerun=rerun,
        )
    except StageFailed as error:
        bar.close()
        raise SystemExit(str(error)) from None
    bar.close()
    if prerequisites.left_for_later(outcomes, cfg.stop_by):
        return
    overrides = list(HydraConfig.get().overrides.task)
    command = shlex.join(["python", "trainers/experiment.py", *overrides])
    if rerun:
        rows = compare_with_stores([s for s in stages if s.name in rerun], outcomes, stores)
        print(write_reproduced(out, rows, command), f"-> {out / 'reproduced.md'}", sep="\n")
        return
    if cfg.only is not None:
        ran = sum(o.status == "ran" for o in outcomes)
        print(f"{ran} of the {len(outcomes)} stages matching only={list(cfg.only)} ran; no report")
        return
    by_commit = commits(outcomes)
    if len(by_commit) > 1 and not cfg.allow_mixed:
        detail = "; ".join(f"{c or 'unrecorded'}: {', '.join(n[:3])}" for c, n in by_commit.items())
        raise SystemExit(
            f"the report would mix the results of {len(by_commit)} versions of the code "
            f"({detail}{', ...' if any(len(n) > 3 for n in by_commit.values()) else ''}): move "
            "the older stages' folders aside to rerun them, or pass allow_mixed=true to report "
            "them together (REPORT.md then lists the commits)"
        )
    by_name = {s.name: s for s in stages}
    metrics = {
        s.name: json.loads((s.output / "metrics.json").read_text())
        for s in stages
        if (s.output / "metrics.json").exists()
    }
    kinds = configured_kinds(cfg)
    applicable = {c: case_stitchers(cfg, c) for c in dict.fromkeys([*driven, *aligned])}
    results = build_results(
        metrics,
        driven,
        aligned,
        {c: a[0] for c, a in applicable.items()},
        {c: a[1] for c, a in applicable.items() if a[1]},
        baselines,
        cfg.blind,
        list(cfg.seeds),
        baseline_seeds(cfg),
        marked_restored(outcomes),
    )
    roots = prerequisites.roots_of(cfg)
    meta = {
        "preset": cfg.preset.name,
        "cases": driven,
        "alignment_cases": aligned,
        "seeds": list(cfg.seeds),
        "baseline_seeds": baseline_seeds(cfg),
        "machine": machine(),
        "wall_time_s": time.perf_counter() - start,
        "finished": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "versions": {p: version(p) for p in VERSIONS},
        "stages_ran": sum(o.status == "ran" for o in outcomes),
        "stages_cached": sum(o.status == "cached" for o in outcomes),
        "stages_restored": sum(o.status == "restored" for o in outcomes),
        "stages": [vars(o) for o in outcomes],
        "commits": {c: len(n) for c, n in by_commit.items()},
        "action": cfg.action,
        "native_runs": {
            t: [
                str(native_downstream_dir(roots["sac_root"], t, cfg.preset.name, cfg.action, seed))
                for seed in cfg.seeds
            ]
            for t in results["native"]
        },
        "command": command,
        "overrides": overrides,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    figures = copy_figures(cfg, results, metrics, by_name, out)
    write_json(out / "results.json", {"meta": meta, **results, "figures": figures})
    (out / "REPORT.md").write_text(render_report(results, kinds, figures, meta))
    print("\nTable 1: driving\n\n" + driving_table(results))
    print("\nTable 2: update efficiency\n\n" + efficiency_table(results))
    print("\nTable 3: alignment\n\n" + alignment_table(results, kinds))
    if beside := driving_beside_paper(results):
        print("\nTable 1 beside the paper's (ours / paper)\n\n" + beside)
    if unpaired := unpaired_table(results):
        print("\nBeyond the paper: stitching without pairs\n\n" + unpaired)
    print(
        f"\n{meta['stages_ran']} stages ran, {meta['stages_cached']} cached, "
        f"{meta['stages_restored']} restored; "
        f"{meta['wall_time_s'] / 60:.1f} min -> {out / 'REPORT.md'}"
    )


if __name__ == "__main__":
    main()
