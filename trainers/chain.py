"""Chained updates: stitch each step and compose, or stitch once from the newest encoder?

    python trainers/chain.py preset=quick "chain=[m4,m3,m2,m1]"
    python trainers/chain.py preset=quick "chain=[m6,m2,m1]"

Perception is updated again and again: with ``chain = [m4, m3, m2, m1]`` m2 replaced m1, m3
replaced m2 and m4 replaced m3, while m1's decoder and downstream stay frozen. For each
encoder k steps away from the frozen one, this fits one stitcher per link (m3 -> m2, m2 -> m1)
and composes them (a ``ChainStitcher``, one ``StitchTransform``), against one direct stitcher
(m3 -> m1) on the same pairs, and reports the target decoder's mIoU, ``d_A`` and the DS of both
pipelines against the chain length. Every fit and drive is a stage (:mod:`prerequisites`).
Writes ``chain.md`` and ``results.json`` to ``out_dir``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_stitch import prerequisites
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.reporting import markdown_table
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.stitching import load_stitcher
from torchrl_stitch.training.perception import encode, evaluate_latents, side_data
from torchrl_stitch.updates import resolve_update

register_resolvers()
OmegaConf.register_new_resolver("chain_name", lambda models: "-".join(models), replace=True)


def check_cfg(cfg: DictConfig) -> None:
    if len(cfg.chain) < 3:
        raise ValueError(
            f"chain needs at least three models (two updates), newest first, got {list(cfg.chain)}"
        )
    if len(set(cfg.chain)) != len(cfg.chain):
        raise ValueError(f"chain repeats a model: {list(cfg.chain)}")
    for newer, older in zip(cfg.chain, cfg.chain[1:], strict=False):
        resolve_update(newer, older)  # refuses a pair no dataset shows


def stitch(cfg: DictConfig, source: str, target: str):
    """The stage fitting ``source`` -> ``target``, in the chain's own folder (its ridge may
    not be the experiment's)."""
    name = resolve_update(source, target).name
    return prerequisites.stitch_stage(
        cfg,
        None,
        cfg.stitcher,
        cfg.seed,
        source=source,
        target=target,
        name=f"chain/{name}/{cfg.stitcher}",
        output=Path(cfg.out_dir) / "stitch" / f"{name}_{cfg.stitcher}",
    )


def make_stages(cfg: DictConfig) -> tuple[dict, dict]:
    """The link stitchers, the direct stitchers and, per distance k, the drives of the
    composed and of the direct pipeline."""
    frozen, out = cfg.chain[-1], Path(cfg.out_dir)
    links = [stitch(cfg, a, b) for a, b in zip(cfg.chain, cfg.chain[1:], strict=False)]
    stages = {("link", i): s for i, s in enumerate(links)}
    native = prerequisites.native_stage(cfg, frozen, cfg.seed)
    stages["native"] = native
    plans = {}
    for k in range(1, len(cfg.chain)):
        newest = cfg.chain[-1 - k]
        used = links[len(links) - k :]  # newest link first
        direct = stitch(cfg, newest, frozen)
        stages["direct_fit", k] = direct
        plans[k] = {
            "newest": newest,
            "composed": [s.output / "stitcher" for s in used],
            "direct": [direct.output / "stitcher"],
        }
        for way, needs in (("composed", used), ("direct", [direct])):
            stages[way, k] = prerequisites.downstream_stage(
                cfg,
                f"chain_eval/{way}/k{k}",
                "eval",
                "stitched",
                frozen,
                newest,
                cfg.stitcher,
                seed=cfg.seed,
                needs=[native.name, *dict.fromkeys(s.name for s in needs)],
                stitcher_checkpoint=plans[k][way],
                output=out / f"eval_{way}_k{k}_{newest}",
            )
    return stages, plans


@torch.no_grad()
def decoder_mious(cfg: DictConfig, newest: str, maps: dict[str, list[Path]]) -> dict[str, float]:
    """The frozen decoder's mIoU on the newest encoder's test latents (encoded once) through
    each of ``maps`` (name -> stitcher checkpoints, applied in order)."""
    update = resolve_update(newest, cfg.chain[-1])
    roots, preset = prerequisites.roots_of(cfg), cfg.preset.name
    source, _ = load_perception(update.source_ref.checkpoint(roots["perception_root"], preset))
    target, _ = load_perception(update.target_ref.checkpoint(roots["perception_root"], preset))
    dataset = update.dataset.path(roots["data_root"], preset)
    src = side_data(dataset, update.source_side, "test", source.config.sensor_keys)
    labels = side_data(dataset, update.target_side, "test", target.config.sensor_keys)["labels"]
    z = encode(source.encoder, src["sensors"], source.config.sensor_keys)
    extent = target.config.bev_extent_m
    return {
        name: evaluate_latents(target.decoder, load_stitcher(paths)[0](z), labels, "bev", extent)[
            "miou"
        ]
        for name, paths in maps.items()
    }


def read_metrics(stage) -> dict:
    return json.loads((stage.output / "metrics.json").read_text())


@hydra.main(config_path="config", config_name="chain", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_cfg(cfg)
    start = time.perf_counter()
    out = Path(cfg.out_dir)
    stages, plans = make_stages(cfg)
    unique = {s.name: s for s in stages.values()}  # the one-step direct map is the last link
    everything = prerequisites.with_prerequisites(cfg, unique.values())
    outcomes = prerequisites.run_graph(everything, out / "logs", "chain", cfg.restore, cfg.stop_by)
    if prerequisites.left_for_later(outcomes, cfg.stop_by):
        return
    native_ds = read_metrics(stages["native"])["driving"]["ds"]["mean"]
    rows = []
    for k, plan in plans.items():
        row = {"k": k, "newest": plan["newest"]}
        mious = decoder_mious(cfg, plan["newest"], {w: plan[w] for w in ("composed", "direct")})
        for way in ("composed", "direct"):
            drive = read_metrics(stages[way, k])
            row[way] = {
                "miou": mious[way],
                "d_A": drive["d_A"]["total_variation"],
                "ds": drive["driving"]["ds"]["mean"],
            }
        rows.append(row)
    frozen = cfg.chain[-1]
    table = markdown_table(
        [
            "chain length k",
            "newest encoder",
            "mIoU composed",
            "mIoU direct",
            "d_A composed",
            "d_A direct",
            "DS composed",
            "DS direct",
        ],
        [
            [
                str(r["k"]),
                f"{r['newest']} -> ... -> {frozen}" if r["k"] > 1 else f"{r['newest']} -> {frozen}",
                *(f"{r[w]['miou']:.3f}" for w in ("composed", "direct")),
                *(f"{r[w]['d_A']:.3f}" for w in ("composed", "direct")),
                *(f"{r[w]['ds']:.1f}" for w in ("composed", "direct")),
            ]
            for r in rows
        ],
    )
    chain = ",".join(cfg.chain)
    command = (
        f'python trainers/chain.py preset={cfg.preset.name} "chain=[{chain}]" '
        f"stitcher={cfg.stitcher}"
    )
    header = (
        f"Chained updates {' -> '.join(reversed(list(cfg.chain)))} (newest last), "
        f"{cfg.stitcher} stitchers, preset `{cfg.preset.name}`, env seed {cfg.seed}: the "
        f"composed links against one direct stitcher; native DS {native_ds:.1f} on "
        f"{cfg.preset.sac.run.final_eval_routes} eval routes."
    )
    (out / "chain.md").write_text(f"{header}\n\n{table}\n\nMade by `{command}`.\n")
    prerequisites.write_results(
        out / "results.json", {"rows": rows, "native_ds": native_ds}, start, outcomes, cfg
    )
    print(f"\n{header}\n\n{table}\n\n-> {out}")


if __name__ == "__main__":
    main()
