"""Will linear be enough? A verdict from offline signals, before any rollout.

    python trainers/diagnose.py source=m6 target=m1          # signals and verdict, in seconds
    python trainers/diagnose.py source=path/to/my/model target=m1
    python trainers/diagnose.py calibrate=true               # refit the calibration

Fits the closed-form linear stitcher on the update's pairs and measures, on the paired test
states, the signals of :mod:`torchrl_stitch.diagnosis` (CKA, held-out residual, ``d_A``
through the frozen native stack, the target decoder's mIoU); the committed calibration (the
signal whose rank correlation with the DS kept was strongest over every case x stitcher row
driven, and its line) turns them into a predicted share of the native DS. ``calibrate=true``
recomputes that calibration from the driven rows under ``root`` (every stitched evaluation
beside its stitcher's metrics and its native stack) and writes it with a Markdown table.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_stitch import prerequisites
from torchrl_stitch.diagnosis import SIGNALS, calibrate, predict, verdict
from torchrl_stitch.downstream import load_downstream, pipeline_discrepancy
from torchrl_stitch.layout import native_downstream_dir
from torchrl_stitch.registry import get_case
from torchrl_stitch.reporting import markdown_table, write_json
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.stages import STALE
from torchrl_stitch.training.stitch import stitch_case
from torchrl_stitch.updates import resolve_update

register_resolvers()


def driven_rows(root: Path) -> list[dict]:
    """Every stitched evaluation under ``root`` whose stitcher's metrics and native stack are
    there too: its offline signals and the share of the native DS it kept (same seed and
    routes). A folder moved aside as stale (``<folder>.stale-<key>``: made by another config,
    its stitcher's folder since rewritten) is not read."""
    rows = []
    for path in sorted(root.rglob("metrics.json")):
        if any(STALE in part for part in path.relative_to(root).parts):
            continue
        m = json.loads(path.read_text())
        if m.get("transform") != "stitched" or m.get("mode") != "eval" or not m.get("d_A"):
            continue
        stitcher = (m.get("perception") or {}).get("stitcher")
        fit_path = Path(stitcher).parent / "metrics.json" if stitcher else None
        c = m["config"]
        native_path = (
            native_downstream_dir(
                c["sac_root"],
                c["native"],
                c["preset"]["name"],
                c["env"]["action"],
                c["env"]["seed"],
            )
            / "metrics.json"
        )
        if fit_path is None or not fit_path.exists() or not native_path.exists():
            continue
        fit, native = json.loads(fit_path.read_text()), json.loads(native_path.read_text())
        routes = [r["route_seed"] for r in m["driving"]["routes"]]
        if routes != [r["route_seed"] for r in native["driving"]["routes"]]:
            continue
        rows.append(
            {
                "run": str(path.parent),
                "case": fit["case"],
                "stitcher": fit["stitcher"],
                "pairs": fit["n_pairs"],
                "ds": m["driving"]["ds"]["mean"],
                "ds_native": native["driving"]["ds"]["mean"],
                "ds_kept": m["driving"]["ds"]["mean"] / native["driving"]["ds"]["mean"],
                "cka": fit["alignment"]["cka_stitched"],
                "relative_residual": fit["alignment"].get("relative_residual"),
                "d_A": m["d_A"]["total_variation"],
                "miou": fit["alignment_table"]["stitched"],
            }
        )
    return rows


def write_calibration(cfg: DictConfig) -> None:
    rows = driven_rows(Path(cfg.root))
    result = calibrate(rows)
    path = Path(cfg.calibration)
    command = shlex.join(["python", "trainers/diagnose.py", *HydraConfig.get().overrides.task])
    write_json(path, {**result, "table": rows, "command": command})
    table = markdown_table(
        ["signal", "Spearman rho with DS kept", "rows"],
        [[s, f"{v['spearman']:+.2f}", str(v["rows"])] for s, v in result["correlations"].items()],
    )
    kinds = markdown_table(
        ["stitcher", "mean DS kept", "rows"],
        [
            [k, f"{100 * v['ds_kept']:.0f} %", str(v["rows"])]
            for k, v in result["by_stitcher"].items()
        ],
    )
    line = result["line"]
    text = (
        f"Offline signals against the DS a stitcher kept, over {len(rows)} driven case x "
        f"stitcher rows under `{cfg.root}` (DS kept = stitched DS / native DS on the same "
        f"seed and routes).\n\n{table}\n\nBest: `{result['best']}`; DS kept ≈ "
        f"{line['slope']:.3f} x {result['best']} + {line['intercept']:.3f}.\n\n{kinds}\n\n"
        f"Made by `{command}`.\n"
    )
    path.with_suffix(".md").write_text(text)
    print(text)


def signals_of(cfg: DictConfig) -> tuple[dict, object]:
    """The linear stitcher's offline signals on the update's pairs."""
    spec = get_case(cfg.case)
    update = resolve_update(cfg.source or spec.source, cfg.target or spec.target)
    if update.target_ref.model is None:
        raise ValueError("diagnose needs the target's native stack: give a registry target")
    target = update.target_ref.model
    stages = [
        prerequisites.perception_stage(cfg, r.model)
        for r in dict.fromkeys((update.source_ref, update.target_ref))
        if r.model is not None
    ]
    stages.append(prerequisites.native_stage(cfg, target, cfg.seed))
    prerequisites.build_inputs(cfg, stages, Path(cfg.out_dir) / "logs")
    roots, preset = prerequisites.roots_of(cfg), cfg.preset.name
    source_ckpt = update.source_ref.checkpoint(roots["perception_root"], preset)
    target_ckpt = update.target_ref.checkpoint(roots["perception_root"], preset)
    dataset = update.dataset.path(roots["data_root"], preset)
    run_dir = Path(cfg.out_dir) / f"{update.name}_linear"
    fit = stitch_case(
        update,
        "linear",
        {"ridge": cfg.ridge},
        source_ckpt,
        target_ckpt,
        dataset,
        run_dir,
        n_pairs=cfg.n_pairs,
        seed=cfg.seed,
        figures=False,
    )
    native = load_downstream(prerequisites.native_checkpoint(cfg, target, cfg.seed, "discrete"))[0]
    d_a = pipeline_discrepancy(
        dataset,
        target_ckpt,
        update.target_side,
        source_ckpt,
        update.source_side,
        run_dir / "stitcher",
        native,
        native,
    )
    return {
        "cka": fit["alignment"]["cka_stitched"],
        "relative_residual": fit["alignment"]["relative_residual"],
        "d_A": d_a["total_variation"],
        "miou": fit["alignment_table"]["stitched"],
    }, update


@hydra.main(config_path="config", config_name="diagnose", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.calibrate:
        write_calibration(cfg)
        return
    path = Path(cfg.calibration)
    if not path.exists():
        raise FileNotFoundError(
            f"no calibration at {path}: run python trainers/diagnose.py calibrate=true after "
            "driving stitched pipelines (make demo, trainers/pairs.py)"
        )
    calibration = json.loads(path.read_text())
    signals, update = signals_of(cfg)
    kept = predict(calibration, signals)
    rho = calibration["correlations"][calibration["best"]]["spearman"]
    table = markdown_table(
        ["signal", "linear", "Spearman rho with DS kept (calibration)"],
        [
            [s, f"{signals[s]:.3f}", f"{calibration['correlations'][s]['spearman']:+.2f}"]
            for s in SIGNALS
            if s in calibration["correlations"]
        ],
    )
    print(
        f"\n{update.name}: {update.source} -> {update.target}, linear stitcher (ridge "
        f"{cfg.ridge}) on the paired test states\n\n{table}\n\n"
        f"{verdict(kept, calibration.get('by_stitcher'))} [from {calibration['best']}, "
        f"rho {rho:+.2f} over "
        f"{calibration['rows']} driven rows]"
    )
    write_json(
        Path(cfg.out_dir) / f"{update.name}_verdict.json", {"signals": signals, "kept": kept}
    )


if __name__ == "__main__":
    main()
