"""The perception ladder: is the native stack limited by what it sees, or by how it learns?

    python trainers/ladder.py preset=full seeds=[0,1,2]

Trains the same downstream (trainer, budget, routes, seeds) on inputs in place of the learned
latent, truest first: ``privileged`` (the true kinematics of the nearest cars), ``bev_label``
(the true BEV label pooled to 5x8x8) and ``native`` (m1's latent); drives each native stack on
a constant latent (the perception-blind control). Every run is a stage of
:mod:`torchrl_stitch.stages` (cached, resumable). Writes ``ladder.md``, ``ladder.png`` (the
learning curves) and ``results.json`` to ``out_dir``: DS / RC mean and std over seeds x
routes, a two-level bootstrap 95 % interval, and each rung's paired difference to the native
rung on the same seeds and routes.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_stitch import prerequisites
from torchrl_stitch.figures import seed_curves
from torchrl_stitch.metrics import bootstrap_mean, paired_difference, seed_route_scores
from torchrl_stitch.reporting import markdown_table, paired_interval
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.stage_names import blind_name, native_name, seeded
from torchrl_stitch.stages import Stage
from torchrl_stitch.transforms import ORACLES

register_resolvers()
RUNGS = (*ORACLES, "native")
LABELS = {
    "privileged": "(a) privileged state (true kinematics, 10 nearest cars)",
    "bev_label": "(b) true BEV label, pooled to 5x8x8",
    "native": "(c) m1's latent (the native stack)",
    "blind": "native stack, constant latent (perception-blind control)",
    "native_last": "(c) m1's latent, the last weights (not the deployed ones)",
}


def make_stages(cfg: DictConfig) -> dict[tuple[str, int], Stage]:
    """One stage per rung and seed (the native stacks first), with the data and perception
    they need (:mod:`prerequisites`). The native stacks and their blind drives are the
    experiment's stages (``native/m1``, ``blind/m1/s1``: one name, one key, one folder); the
    oracle rungs are ``privileged``, ``bev_label/s1``, ..."""
    stages = {}
    order = [
        r for r in ("native", "blind", *ORACLES) if r in cfg.rungs or (r == "blind" and cfg.blind)
    ]
    names = {"native": native_name, "blind": blind_name}  # the experiment's stages
    for rung in order:
        for seed in cfg.seeds:
            needs = [native_name(cfg.native, seed)] if rung == "blind" else []
            stages[rung, seed] = prerequisites.downstream_stage(
                cfg,
                names[rung](cfg.native, seed) if rung in names else seeded(rung, seed),
                "eval" if rung == "blind" else "train",
                rung,
                cfg.native,
                seed=seed,
                action=cfg.action,
                needs=needs,
            )
    return stages


def check_cfg(cfg: DictConfig) -> None:
    unknown = set(cfg.rungs) - set(RUNGS)
    if unknown:
        raise ValueError(f"unknown rungs {sorted(unknown)}; valid rungs: {list(RUNGS)}")
    if cfg.blind and "native" not in cfg.rungs:
        raise ValueError("blind=true drives the native stacks blind: add native to rungs")
    if not cfg.seeds:
        raise ValueError("seeds must list at least one env seed, e.g. [0,1,2]")


def ladder_table(runs: dict[str, dict[int, dict]], reference: str = "native") -> tuple[str, dict]:
    """The ladder's Markdown table and its figures: per rung, DS and RC over seeds x routes,
    the bootstrap interval, each seed's DS, and the paired difference to ``reference``."""
    scores = {
        rung: seed_route_scores({s: m["driving"]["routes"] for s, m in by_seed.items()})
        for rung, by_seed in runs.items()
    }
    rows, figures = [], {}
    for rung, by_seed in runs.items():
        ds = bootstrap_mean(_grid(scores[rung]))
        rc = [r["rc"] for m in by_seed.values() for r in m["driving"]["routes"]]
        dss = list(scores[rung].values())
        diff = (
            paired_difference(scores[rung], scores[reference])
            if reference in scores and rung != reference
            else None
        )
        seeds = {s: m["driving"]["ds"]["mean"] for s, m in by_seed.items()}
        minutes = [m["training_time_s"] / 60 for m in by_seed.values() if m["training_time_s"]]
        figures[rung] = {
            "ds": ds,
            "ds_std": _std(dss),
            "rc_mean": sum(rc) / len(rc),
            "rc_std": _std(rc),
            "ds_by_seed": seeds,
            "paired_to_native": diff,
            "training_min": minutes,
        }
        rows.append(
            [
                LABELS[rung],
                f"{sum(rc) / len(rc):.1f} ± {_std(rc):.1f}",
                f"{ds['mean']:.1f} ± {_std(dss):.1f}",
                f"[{ds['ci_low']:.1f}, {ds['ci_high']:.1f}]",
                ", ".join(f"{v:.1f}" for v in seeds.values()),
                paired_interval(diff),
                f"{max(minutes):.0f}" if minutes else "-",
            ]
        )
    headers = [
        "input to the downstream",
        "RC",
        "DS",
        "DS 95% CI",
        "DS per seed",
        f"DS - {reference} (paired, 95% CI)",
        "training min (max over seeds)",
    ]
    return markdown_table(headers, rows), figures


def last_weights(by_seed: dict[int, dict]) -> dict[int, dict] | None:
    """Runs that deploy other weights than their last (model selection's curve point, or the
    running average of ``ema_decay``), scored with their last weights instead (the same
    routes; where the selected point is the last one, its own score): what the choice
    changed. ``None`` for runs that deploy their last weights."""
    if not all(m.get("selected") or m.get("driving_last") for m in by_seed.values()):
        return None
    return {s: {**m, "driving": m["driving_last"] or m["driving"]} for s, m in by_seed.items()}


def deployed(by_seed: dict[int, dict]) -> str:
    """The report's sentence on what runs that do not deploy their last weights deploy."""
    decays = {m["config"]["preset"]["sac"]["train"]["ema_decay"] for m in by_seed.values()}
    if None not in decays:
        return (
            " Each run's result is the running average of its weights (Polyak factor "
            f"{', '.join(map(str, sorted(decays)))}, `preset.sac.train.ema_decay`), driven beside "
            "its last weights."
        )
    chosen = ", ".join(
        f"seed {s}: {m['selected']['frames']:,} steps (validation DS {m['selected']['ds']:.1f})"
        for s, m in by_seed.items()
    )
    return (
        " Each run's result is its curve point with the best DS on the validation routes "
        f"(disjoint from the eval routes): {chosen}."
    )


def ladder_curves(path: Path, runs: dict[str, dict[int, dict]]) -> Path:
    """The trained rungs' learning curves (DS on the curve routes, mean and range over seeds)."""
    return seed_curves(
        path,
        {
            rung: {s: m["learning_curve"] for s, m in by_seed.items()}
            for rung, by_seed in runs.items()
            if rung not in ("blind", "native_last")
        },
        f"learning curves, {routes_curve(runs)} routes per evaluation",
    )


def routes_curve(runs: dict[str, dict[int, dict]]) -> int:
    """Routes of each evaluation during training (the same for every rung and seed)."""
    return next(
        len(m["curve_routes"])
        for by_seed in runs.values()
        for m in by_seed.values()
        if m.get("curve_routes")
    )


def _grid(scores: dict) -> list[list[float]]:
    seeds = sorted({s for s, _ in scores})
    routes = sorted({r for _, r in scores})
    return [[scores[s, r] for r in routes] for s in seeds]


def _std(values) -> float:
    m = sum(values) / len(values)
    return (sum((v - m) ** 2 for v in values) / max(1, len(values) - 1)) ** 0.5


@hydra.main(config_path="config", config_name="ladder", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_cfg(cfg)
    start = time.perf_counter()
    out = Path(cfg.out_dir)
    stages = make_stages(cfg)
    everything = prerequisites.with_prerequisites(cfg, stages.values(), cfg.action)
    outcomes = prerequisites.run_graph(everything, out / "logs", "ladder", cfg.restore, cfg.stop_by)
    if prerequisites.left_for_later(outcomes, cfg.stop_by):
        return
    runs = {
        rung: {
            seed: json.loads((Path(stages[rung, seed].output) / "metrics.json").read_text())
            for seed in cfg.seeds
        }
        for rung in [*cfg.rungs, *(["blind"] if cfg.blind else [])]
    }
    last = last_weights(runs["native"]) if "native" in runs else None
    if last is not None:
        runs["native_last"] = last
    table, figures = ladder_table(runs)
    routes = len(runs[cfg.rungs[0]][cfg.seeds[0]]["driving"]["routes"])
    header = (
        f"Perception ladder, preset `{cfg.preset.name}`, {cfg.action} actions: "
        f"{len(cfg.seeds)} seeds ({', '.join(map(str, cfg.seeds))}) x {routes} eval "
        f"routes, the same trainer and budget on every rung. DS and RC: mean ± std over "
        f"seeds x routes; the 95 % intervals are two-level bootstraps (seeds and routes "
        f"resampled together), the difference paired on the same seeds and routes."
    )
    if last is not None:
        header += deployed(runs["native"])
    command = "python trainers/ladder.py " + " ".join(
        f'"{o}"' if any(c in o for c in "[], ") else o for o in HydraConfig.get().overrides.task
    )
    (out / "ladder.md").write_text(
        f"{header}\n\n{table}\n\n![learning curves](ladder.png)\n\nMade by `{command}`.\n"
    )
    ladder_curves(out / "ladder.png", runs)
    prerequisites.write_results(
        out / "results.json",
        {"rungs": figures, "seeds": list(cfg.seeds), "routes": routes},
        start,
        outcomes,
        cfg,
    )
    print(f"\n{header}\n\n{table}\n\n-> {out}")


if __name__ == "__main__":
    main()
