"""The results tables of the README and the docs, rendered from committed result files.

A table lives in a Markdown page between two markers naming it::

    <!-- table: native_full -->
    ...
    <!-- /table: native_full -->

and :data:`TABLES` says how each is written from the files under ``docs/results/``. Re-render
every page with ``python -m torchrl_stitch.doc_tables`` (``--check`` only reports a page whose
tables differ from their files; the tests run it), so no quoted figure can drift from its file.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

from torchrl_stitch.ledger import MANIFEST, ledger_dir, pretrained_dir
from torchrl_stitch.metrics.rescore import rescored
from torchrl_stitch.registry import MODELS
from torchrl_stitch.report import driving_table, unpaired_table
from torchrl_stitch.report.paper import alignment_beside_paper, driving_beside_paper
from torchrl_stitch.reporting import markdown_table

ROOT = Path(__file__).resolve().parents[1]
"""The repository: its ``docs/results/`` holds the files, its pages the tables."""

PAGES = ("README.md", "docs/*.md")
"""The pages whose tables are rendered (``docs/results/archive/`` keeps superseded reports
as they were written)."""

NATIVE_SETS = ("native_36k_tightened", "native_36k_tightened_set2")
"""The full preset's native trainings at today's recipe: two sets of three env seeds."""


def _read(root: Path, path: str) -> dict:
    return json.loads((root / path).read_text())


def _scored(metrics: dict) -> list[dict]:
    """A record's routes scored by today's rules (:mod:`torchrl_stitch.metrics.rescore`)."""
    return rescored(metrics["driving"]["routes"])


def _mean(routes: list[dict], key: str) -> float:
    return sum(r[key] for r in routes) / len(routes)


def native_full(root: Path) -> str:
    """The native stack at the full preset: every training of :data:`NATIVE_SETS` with its
    blind control (the same stack on a constant latent), then the mean of all of them; every
    route scored by today's rules from its record."""
    rows, totals = [], {"ds": [], "rc": [], "blind": [], "collisions": 0, "timeouts": 0}
    for folder in NATIVE_SETS:
        for seed in (0, 1, 2):
            native = _read(root, f"docs/results/{folder}/s{seed}_native_metrics.json")
            blind = _read(root, f"docs/results/{folder}/s{seed}_blind_metrics.json")
            routes = _scored(native)
            ds, rc = _mean(routes, "ds"), _mean(routes, "rc")
            collisions = sum(r["collisions"] + r.get("static_collisions", 0) > 0 for r in routes)
            timeouts = sum(bool(r["timed_out"]) for r in routes)
            blind_ds = _mean(_scored(blind), "ds")
            rows.append(
                [
                    f"`{folder}` s{seed}",
                    f"{ds:.1f}",
                    f"{rc:.1f}",
                    f"{collisions} / {timeouts}",
                    f"{blind_ds:.1f}",
                    f"{native['training_time_s'] / 60:.1f}",
                ]
            )
            totals["ds"].append(ds)
            totals["rc"].append(rc)
            totals["blind"].append(blind_ds)
            totals["collisions"] += collisions
            totals["timeouts"] += timeouts
    n = len(totals["ds"])
    rows.append(
        [
            f"**mean of {n}**",
            f"**{sum(totals['ds']) / n:.1f}**",
            f"**{sum(totals['rc']) / n:.1f}**",
            f"{totals['collisions']} / {totals['timeouts']}",
            f"**{sum(totals['blind']) / n:.1f}**",
            "",
        ]
    )
    headers = [
        "training (folder, env seed)",
        "DS",
        "RC",
        "collided / timed out (of 100)",
        "blind DS",
        "training (min)",
    ]
    return markdown_table(headers, rows)


DEMO = "docs/results/demo/results.json"
"""``make demo``'s results as it wrote them (``runs/experiment/demo/results.json``, copied)."""


def demo(root: Path) -> str:
    """Table 1 of the committed demo run, as ``make demo`` prints it."""
    return driving_table(_read(root, DEMO))


UNPAIRED = "docs/results/beyond/unpaired/results.json"
"""The unpaired stitchers beside paired ``linear`` at the full preset, env seeds 0-2 (an
experiment's ``results.json``, copied)."""


def unpaired(root: Path) -> str:
    """The table of the stitchers fitted without pairs, as the experiment prints it."""
    return unpaired_table(_read(root, UNPAIRED))


BESIDE_PAPER = "docs/results/beyond/unpaired_s0/results.json"
"""The env seed 0 report of the unpaired stitchers, whose no shift, no action and paired
``linear`` rows sit beside retrain and finetune of cases 1, 5 and 6 read from the ledger."""


def beside_paper(root: Path) -> str:
    """Tables 1 and 3 of the full preset's runs so far beside the paper's (env seed 0: no
    shift, no action and paired ``linear`` on cases 1-6, retrain and finetune of cases 1, 5
    and 6)."""
    results = _read(root, BESIDE_PAPER)
    return f"{driving_beside_paper(results)}\n\n{alignment_beside_paper(results)}"


UNPAIRED_FRAMES = "docs/results/beyond/unpaired_frames/results.json"
"""The pairs sweep of the unpaired stitchers on cases 1-6 (``trainers/pairs.py``'s
``results.json``, copied)."""


def unpaired_frames(root: Path) -> str:
    """Each unpaired stitcher's DS / target mIoU against its new-side frames m: a row per
    case and stitcher, a column per m of the sweep, the last every frame (its count given)."""
    points = [p for p in _read(root, UNPAIRED_FRAMES)["points"] if p["align_weight"] is None]
    frames = sorted({p["pairs"] for p in points if not p["all_pairs"]})
    rows = []
    for case, kind in dict.fromkeys((p["case"], p["stitcher"]) for p in points):
        group = {p["pairs"]: p for p in points if (p["case"], p["stitcher"]) == (case, kind)}
        every = next(p for p in group.values() if p["all_pairs"])
        cells = [
            f"{group[m]['ds']:.1f} / {group[m]['miou']:.3f}" if m in group else "-" for m in frames
        ]
        cells.append(f"{every['ds']:.1f} / {every['miou']:.3f} ({every['pairs']:,})")
        rows.append([case, kind, *cells])
    headers = ["case", "stitcher", *(f"m = {m:,}" for m in frames), "every frame (m)"]
    return markdown_table(headers, rows)


ZOO_PRESET = "full"
"""The preset whose shipped weights the model zoo lists."""

METRIC_NAMES = {"miou": "mIoU", "map50": "mAP@50"}


def _stage_metrics(root: Path, stage: str) -> dict | None:
    """A stage's ``metrics.json`` in the ledger (``None`` where it holds none)."""
    path = ledger_dir(ZOO_PRESET, root) / stage.replace("/", "__") / "metrics.json"
    return json.loads(path.read_text()) if path.exists() else None


def model_zoo(root: Path) -> str:
    """The shipped weights: each perception model (what it is, its test metric) and native
    stack (its DS and its blind control's on the 100 eval routes), with the size of its
    files and the commit that trained it; then the total size."""
    manifest = json.loads((pretrained_dir(ZOO_PRESET, root) / MANIFEST).read_text())
    rows, total = [], 0
    for stage in sorted(manifest, key=lambda s: (not s.startswith("perception/"), s)):
        kind, model, *seed = stage.split("/")
        metrics = _stage_metrics(root, stage)
        if kind == "perception":
            spec = MODELS[model]
            what = f"{spec.representation} {spec.modality}, {spec.suite} {spec.domain}, "
            what += spec.supervision
            metric = spec.config.metric
            score = f"{METRIC_NAMES[metric]} {metrics['test'][metric]:.3f}"
        else:
            what = f"world model + SAC on {model}'s latent, env seed {seed[0][1:] if seed else 0}"
            score = f"DS {metrics['driving']['ds']['mean']:.1f}"
            blind = _stage_metrics(root, stage.replace("native/", "blind/", 1))
            if blind is not None:
                score += f" (blind {blind['driving']['ds']['mean']:.1f})"
        size = sum(f["bytes"] for f in manifest[stage]["files"].values())
        total += size
        commit = f"`{manifest[stage]['commit'][:7]}`"
        rows.append([f"`{stage}`", what, score, f"{size / 1e6:.1f}", commit])
    rows.append([f"**{len(manifest)} stages**", "", "", f"**{total / 1e6:.1f}**", ""])
    return markdown_table(["stage", "what it is", "test metric / DS", "MB", "commit"], rows)


FIT_CURVE_STEPS = (256, 512, 1024, 2000)
"""The optimiser steps of a trained stitcher's fit curve the fit tables show."""


def fit_curve(root: Path, kind: str) -> str:
    """A trained unpaired ``kind``'s fit in the ledger, a row per case and env seed: ``d_A``
    (action TV to the native pipeline) and the target decoder's metric at each of
    :data:`FIT_CURVE_STEPS` (the fit's snapshots, measured by its stitch and eval stages),
    beside the DS it drives at with the fitted map (its last step)."""
    rows = []
    for folder in ledger_dir(ZOO_PRESET, root).glob(f"eval__case*__{kind}*"):
        _, case, held_kind, *seed = folder.name.split("__")
        if held_kind != kind:
            continue
        stage = folder.name.replace("__", "/")
        drive = _stage_metrics(root, stage)
        fit = _stage_metrics(root, stage.replace("eval/", "stitch/", 1))
        if drive is None or fit is None:
            continue
        tv = {p["step"]: p["total_variation"] for p in drive["d_A"]["fit_curve"]}
        metric = {p["step"]: p[fit["decoder_metric"]] for p in fit["fit_curve"]}
        cells = [f"{tv[s]:.3f} / {metric[s]:.3f}" if s in tv and s in metric else "-"
                 for s in FIT_CURVE_STEPS]  # fmt: skip
        seed = seed[0][1:] if seed else "0"
        rows.append([case, seed, *cells, f"{drive['driving']['ds']['mean']:.1f}"])
    rows.sort(key=lambda r: (r[0], int(r[1])))
    headers = ["case", "env seed", *(f"step {s:,}" for s in FIT_CURVE_STEPS), "DS"]
    return markdown_table(headers, rows)


TABLES: dict[str, Callable[[Path], str]] = {
    "native_full": native_full,
    "demo": demo,
    "unpaired": unpaired,
    "unpaired_frames": unpaired_frames,
    "model_zoo": model_zoo,
    "beside_paper": beside_paper,
    "world_model_fit": lambda root: fit_curve(root, "world_model"),
}
"""Every rendered table, by the name its markers give."""

_BLOCK = re.compile(r"(<!-- table: (\w+) -->\n)(.*?)(<!-- /table: \2 -->)", re.S)


def render(text: str, root: Path = ROOT) -> str:
    """``text`` with every marked table written anew from its files."""

    def fill(match: re.Match) -> str:
        name = match.group(2)
        if name not in TABLES:
            raise ValueError(f"a page marks an unknown table {name!r}; known: {sorted(TABLES)}")
        return f"{match.group(1)}{TABLES[name](root).rstrip()}\n{match.group(4)}"

    return _BLOCK.sub(fill, text)


def pages(root: Path = ROOT) -> list[Path]:
    return sorted(p for pattern in PAGES for p in root.glob(pattern))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="report stale pages, write none")
    args = parser.parse_args(argv)
    stale = []
    for page in pages():
        text = page.read_text()
        fresh = render(text)
        if fresh != text:
            stale.append(page.relative_to(ROOT))
            if not args.check:
                page.write_text(fresh)
    verb = "differ from their files" if args.check else "re-rendered"
    print(f"{len(stale)} page(s) {verb}: {[str(p) for p in stale]}" if stale else "tables current")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
