"""How many pairs a stitcher takes, and what the alignment weight does.

    python trainers/pairs.py preset=quick
    python trainers/pairs.py preset=full "pairs=[64,128,256,512,1024,2048,null]"

For every case and stitcher, fits on m = ``pairs`` training pairs (the same seed samples them)
and reports the target decoder's mIoU, ``d_A`` (the action discrepancy to the native pipeline
on paired test states) and the DS of the stitched pipeline driven on the eval routes; and, for
the conv stitcher (plain start) on every pair, the same against lambda = ``align_weights``,
where lambda = 0 is the decoder's task loss alone: no pairs, only the new sensor's labels.
Every fit and drive is a stage (:mod:`prerequisites`: cached, resumable). Writes ``pairs.md``
(the tables and, per case and stitcher, the smallest m keeping 95 % of the full-pair mIoU and
DS), ``pairs.png`` and ``results.json`` to ``out_dir``.
"""

from __future__ import annotations

import json
import shlex
import time
from dataclasses import dataclass
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_stitch import prerequisites
from torchrl_stitch.figures import grid_styles, metric_panels
from torchrl_stitch.registry import get_case
from torchrl_stitch.reporting import markdown_table
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.stage_names import native_name
from torchrl_stitch.stitching.kinds import STITCHERS

register_resolvers()


@dataclass(frozen=True)
class Point:
    """One fit of the sweep: ``kind`` on ``pairs`` pairs (``None``: all) of ``case``, with the
    alignment weight ``align_weight`` (``None``: the conv group's)."""

    case: str
    kind: str
    pairs: int | None
    align_weight: float | None = None

    @property
    def tag(self) -> str:
        m = "all" if self.pairs is None else str(self.pairs)
        return f"m{m}" if self.align_weight is None else f"m{m}_lambda{self.align_weight:g}"


def points(cfg: DictConfig) -> list[Point]:
    out = [Point(c, k, m) for c in cfg.cases for k in cfg.stitchers for m in cfg.pairs]
    out += [Point(c, "conv", None, float(w)) for c in cfg.cases for w in cfg.align_weights]
    return out


def make_stages(cfg: DictConfig) -> dict:
    """Per point a stitch stage (figures off) and, with ``drive``, an eval of the stitched
    pipeline on that stitcher; both write under ``out_dir/points``."""
    out, stages = Path(cfg.out_dir) / "points", {}
    for point in points(cfg):
        overrides = {"figures": False}
        if point.align_weight is not None:
            overrides["conv.align_weight"] = point.align_weight
        stitch = prerequisites.stitch_stage(
            cfg,
            point.case,
            point.kind,
            cfg.seed,
            n_pairs=point.pairs,
            overrides=overrides,
            name=f"pairs/{point.case}/{point.kind}/{point.tag}",
            output=out / f"{point.case}_{point.kind}_{point.tag}",
        )
        stages[point, "stitch"] = stitch
        if cfg.drive:
            case = get_case(point.case)
            stages[point, "eval"] = prerequisites.downstream_stage(
                cfg,
                f"pairs_eval/{point.case}/{point.kind}/{point.tag}",
                "eval",
                "stitched",
                case.target,
                case.source,
                point.kind,
                seed=cfg.seed,
                needs=[native_name(case.target, cfg.seed), stitch.name],
                stitcher_checkpoint=stitch.output / "stitcher",
                output=out / f"eval_{point.case}_{point.kind}_{point.tag}",
            )
    natives = {get_case(c).target for c in cfg.cases} if cfg.drive else set()
    for target in sorted(natives):
        stages[target, "native"] = prerequisites.native_stage(cfg, target, cfg.seed)
    return stages


def point_rows(cfg: DictConfig, stages: dict) -> list[dict]:
    """Every point's figures, read from its stages' ``metrics.json``."""
    rows = []
    for point in points(cfg):
        fit = json.loads((stages[point, "stitch"].output / "metrics.json").read_text())
        row = {
            "case": point.case,
            "stitcher": point.kind,
            "pairs": fit["n_pairs"],
            "all_pairs": point.pairs is None,
            "align_weight": point.align_weight,
            "miou": fit["alignment_table"]["stitched"],
            "fit_time_s": fit["fit_time_s"],
        }
        if cfg.drive:
            drive = json.loads((stages[point, "eval"].output / "metrics.json").read_text())
            native = json.loads(
                (stages[get_case(point.case).target, "native"].output / "metrics.json").read_text()
            )
            row["ds"] = drive["driving"]["ds"]["mean"]
            row["ds_native"] = native["driving"]["ds"]["mean"]
            row["d_A"] = drive["d_A"]["total_variation"]
        rows.append(row)
    return rows


def smallest_keeping(rows: list[dict], metric: str, share: float = 0.95) -> int | None:
    """The smallest pair count whose ``metric`` keeps ``share`` of the all-pairs one (``rows``
    of one case and stitcher): at least ``share`` times it, or for ``d_A`` (lower is better)
    at most ``1 / share`` times it."""
    full = next(r[metric] for r in rows if r["all_pairs"])
    if metric == "d_A":
        kept = [r["pairs"] for r in rows if r[metric] <= full / share]
    else:
        kept = [r["pairs"] for r in rows if r[metric] >= share * full]
    return min(kept) if kept else None


def tables(cfg: DictConfig, rows: list[dict]) -> tuple[str, dict]:
    drive = cfg.drive
    metrics = ["miou", *(["d_A", "ds"] if drive else [])]
    sweep = [r for r in rows if r["align_weight"] is None]
    headers = ["case", "stitcher", "pairs m", "target mIoU", *(["d_A", "DS"] if drive else [])]
    body = [
        [r["case"], r["stitcher"], str(r["pairs"]), *(f"{r[k]:.3f}" for k in metrics[:2])]
        + ([f"{r['ds']:.1f}"] if drive else [])
        for r in sweep
    ]
    smallest = {}
    for case in cfg.cases:
        for kind in cfg.stitchers:
            group = [r for r in sweep if (r["case"], r["stitcher"]) == (case, kind)]
            smallest[f"{case}/{kind}"] = {
                k: smallest_keeping(group, k) for k in ("miou", *(["d_A", "ds"] if drive else []))
            }
    lam = [r for r in rows if r["align_weight"] is not None]
    lam_table = markdown_table(
        ["case", "lambda", "target mIoU", *(["d_A", "DS"] if drive else [])],
        [
            [r["case"], f"{r['align_weight']:g}", f"{r['miou']:.3f}"]
            + ([f"{r['d_A']:.3f}", f"{r['ds']:.1f}"] if drive else [])
            for r in lam
        ],
    )
    keep = markdown_table(
        [
            "case / stitcher",
            "smallest m keeping 95 % of the all-pair mIoU",
            *(["... d_A (at most all-pair / 0.95)", "... DS"] if drive else []),
        ],
        [
            [k, str(v["miou"]), *([str(v["d_A"]), str(v["ds"])] if drive else [])]
            for k, v in smallest.items()
        ],
    )
    unpaired = [k for k in cfg.stitchers if STITCHERS[k].unpaired]
    note = (
        f"For the stitchers fitted without pairs ({', '.join(unpaired)}), m counts their "
        "new-side frames; the old side, where one is read, stays the other half of the train "
        "routes.\n\n"
        if unpaired
        else ""
    )
    text = f"## Against the number of pairs\n\n{markdown_table(headers, body)}\n\n{note}{keep}\n"
    if lam:
        text += f"\n## conv (plain start, all pairs) against lambda\n\n{lam_table}\n"
    return text, smallest


def figure(path: Path, cfg: DictConfig, rows: list[dict]) -> Path:
    """mIoU (and, driven, ``d_A`` and DS) against the pairs, a line per case and stitcher."""
    panels = [("miou", "target mIoU")]
    if cfg.drive:
        panels += [("d_A", "d_A (total variation)"), ("ds", "DS")]
    lines = {
        f"{case} {kind}": [
            (r["pairs"], r)
            for r in rows
            if (r["case"], r["stitcher"]) == (case, kind) and r["align_weight"] is None
        ]
        for case in cfg.cases
        for kind in cfg.stitchers
    }
    title = f"stitchers against the number of pairs (preset {cfg.preset.name})"
    styles = grid_styles(cfg.cases, cfg.stitchers)  # a colour per case, a style per stitcher
    return metric_panels(path, lines, panels, "training pairs m", title, styles)


@hydra.main(config_path="config", config_name="pairs", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if not cfg.pairs or None not in cfg.pairs:
        raise ValueError("pairs must include null (every pair): the 95 % figures need it")
    start = time.perf_counter()
    out = Path(cfg.out_dir)
    stages = make_stages(cfg)
    everything = prerequisites.with_prerequisites(cfg, stages.values())
    outcomes = prerequisites.run_graph(everything, out / "logs", "pairs", cfg.restore, cfg.stop_by)
    if prerequisites.left_for_later(outcomes, cfg.stop_by):
        return
    rows = point_rows(cfg, stages)
    text, smallest = tables(cfg, rows)
    command = shlex.join(["python", "trainers/pairs.py", *HydraConfig.get().overrides.task])
    (out / "pairs.md").write_text(
        f"Stitchers against the pairs they are fitted on, preset `{cfg.preset.name}`, env seed "
        f"{cfg.seed}; DS on {cfg.preset.sac.run.final_eval_routes} eval routes, `d_A` on the "
        f"paired test states.\n\n{text}\n![pairs](pairs.png)\n\nMade by `{command}`.\n"
    )
    figure(out / "pairs.png", cfg, rows)
    prerequisites.write_results(
        out / "results.json",
        {"points": rows, "smallest_m_95pct": smallest},
        start,
        outcomes,
        cfg,
    )
    print(f"\n{text}\n-> {out}")


if __name__ == "__main__":
    main()
