"""Whether this checkout reproduces the stores' figures: stages run again here (the
experiment's ``rerun=``), each compared with its entry in the ledger or the shipped weights.

The stores hold stages made at several commits (a long run spans sessions, each step from its
pinned checkout); a stage rerun at one commit that gives its entry's figures to the last digit
shows that the commits in between compute it alike. Trainings with an asynchronous collector
are not bit-for-bit repeatable, so the deterministic kinds (a drive, a fit, an encode) are the
ones this can check.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from torchrl_stitch.reporting import differing_figures, markdown_table, write_json
from torchrl_stitch.stages import Outcome, Stage
from torchrl_stitch.stores import RECORD, store_entries

METRICS = "metrics.json"


def compare_with_stores(
    stages: Sequence[Stage], outcomes: Sequence[Outcome], stores: Sequence[str | Path]
) -> list[dict]:
    """A row per stage of ``stages`` that ran in ``outcomes``: the commit its store entry was
    made at and the one it ran at here, how many figures of its ``metrics.json`` the two
    hold (:func:`~torchrl_stitch.reporting.differing_figures`) and those that differ."""
    ran = {o.name: o for o in outcomes if o.status == "ran"}
    rows = []
    for stage in stages:
        if stage.name not in ran:
            continue
        outcome = ran[stage.name]
        row = {"stage": stage.name, "key": outcome.key, "rerun_at": outcome.commit}
        entries = store_entries(stores, stage.name, outcome.key)
        if not entries or not (entries[0] / METRICS).exists():
            rows.append({**row, "recorded_at": None, "figures": 0, "differing": None})
            continue
        recorded = json.loads((entries[0] / RECORD).read_text())
        ours = json.loads((Path(stage.output) / METRICS).read_text())
        count, differ = differing_figures(ours, json.loads((entries[0] / METRICS).read_text()))
        rows.append(
            {
                **row,
                "recorded_at": recorded.get("commit"),
                "figures": count,
                "differing": [{"figure": p, "rerun": a, "recorded": b} for p, a, b in differ],
            }
        )
    return rows


def _largest(differing: list[dict]) -> str:
    """The differing figure of the largest absolute difference (a number), else the first."""
    numeric = [
        d
        for d in differing
        if isinstance(d["rerun"], (int, float)) and isinstance(d["recorded"], (int, float))
    ]
    if not numeric:
        d = differing[0]
        return f"`{d['figure']}`: {d['rerun']!r} vs {d['recorded']!r}"
    d = max(numeric, key=lambda d: abs(d["rerun"] - d["recorded"]))
    return f"`{d['figure']}`: {d['rerun']:.6g} vs {d['recorded']:.6g}"


def reproduced_markdown(rows: Sequence[dict], command: str) -> str:
    """The rows as a table, with what was compared and the command that made it."""
    table = markdown_table(
        ["stage", "recorded at", "rerun at", "figures", "differing", "largest difference"],
        [
            [
                f"`{r['stage']}`",
                (r["recorded_at"] or "-")[:10],
                (r["rerun_at"] or "-")[:10],
                r["figures"],
                "no entry to compare" if r["differing"] is None else len(r["differing"]),
                _largest(r["differing"]) if r["differing"] else "-",
            ]
            for r in rows
        ],
    )
    return (
        "Stages run again at one commit, each against its entry in the stores (the ledger, "
        "`pretrained/`): every field of `metrics.json` compared for equality but the "
        "machine's measurements (seconds, memory) and file paths.\n\n"
        f"{table}\n\nMade by `{command}`.\n"
    )


def write_reproduced(out: str | Path, rows: Sequence[dict], command: str) -> str:
    """``out/reproduced.md`` and ``out/reproduced.json``; returns the Markdown."""
    out = Path(out)
    text = reproduced_markdown(rows, command)
    out.mkdir(parents=True, exist_ok=True)
    (out / "reproduced.md").write_text(text)
    write_json(out / "reproduced.json", {"command": command, "stages": list(rows)})
    return text
