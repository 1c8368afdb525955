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

RESULT_FILES = ("metrics.json", "manifest.json")
"""The files of a stage entry compared: a trainer's figures, a dataset's episodes."""


def compare_with_stores(
    stages: Sequence[Stage], outcomes: Sequence[Outcome], stores: Sequence[str | Path]
) -> list[dict]:
    """A row per stage of ``stages`` that ran in ``outcomes``: the commit its store entry was
    made at and the one it ran at here, how many figures of its :data:`RESULT_FILES` the two
    hold (:func:`~torchrl_stitch.reporting.differing_figures`; a figure of ``manifest.json``
    named ``manifest.json:<field>``) and those that differ."""
    ran = {o.name: o for o in outcomes if o.status == "ran"}
    rows = []
    for stage in stages:
        if stage.name not in ran:
            continue
        outcome = ran[stage.name]
        row = {"stage": stage.name, "key": outcome.key, "rerun_at": outcome.commit}
        entries = store_entries(stores, stage.name, outcome.key)
        files = [f for f in RESULT_FILES if entries and (entries[0] / f).exists()]
        if not files:
            rows.append({**row, "recorded_at": None, "figures": 0, "differing": None})
            continue
        count, differing = 0, []
        for name in files:
            n, differ = differing_figures(
                json.loads((Path(stage.output) / name).read_text()),
                json.loads((entries[0] / name).read_text()),
            )
            prefix = "" if name == RESULT_FILES[0] else f"{name}:"
            count += n
            differing += [{"figure": prefix + f, "rerun": a, "recorded": b} for f, a, b in differ]
        recorded = json.loads((entries[0] / RECORD).read_text())
        rows.append(
            {**row, "recorded_at": recorded.get("commit"), "figures": count, "differing": differing}
        )
    return rows


REL_TOL = 1e-4
"""A difference below this, relative to the larger of the two figures, is a float's rounding
(a sum over CPU threads in another order), not other code: a drive that one route scores
otherwise moves its mean by more."""


def relative_difference(difference: dict) -> float:
    """``|rerun - recorded|`` over the larger magnitude, for two numbers; ``inf`` for any other
    pair that differs (a string, a missing field)."""
    a, b = difference["rerun"], difference["recorded"]
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b)):
        return float("inf")
    return abs(a - b) / max(abs(a), abs(b))


def _largest(differing: list[dict]) -> str:
    d = max(differing, key=relative_difference)
    rel = relative_difference(d)
    if rel == float("inf"):
        return f"`{d['figure']}`: {d['rerun']!r} vs {d['recorded']!r}"
    return f"`{d['figure']}`: {d['rerun']:.7g} vs {d['recorded']:.7g} ({rel:.1e})"


def reproduced_markdown(rows: Sequence[dict], command: str) -> str:
    """The rows as a table, with what was compared and the command that made it."""
    headers = ["stage", "recorded at", "rerun at", "figures", "differing"]
    headers += [f"beyond {REL_TOL:.0e}", "largest relative difference"]
    table = markdown_table(
        headers,
        [
            [
                f"`{r['stage']}`",
                (r["recorded_at"] or "-")[:10],
                (r["rerun_at"] or "-")[:10],
                r["figures"],
                *(
                    ["no entry to compare", "-", "-"]
                    if r["differing"] is None
                    else [
                        len(r["differing"]),
                        sum(relative_difference(d) > REL_TOL for d in r["differing"]),
                        _largest(r["differing"]) if r["differing"] else "-",
                    ]
                ),
            ]
            for r in rows
        ],
    )
    return (
        "Stages run again at one commit, each against its entry in the stores (the ledger, "
        "`pretrained/`): every field of its `metrics.json` (a dataset's `manifest.json`) "
        "compared for equality but the machine's measurements (seconds, memory), the resolved "
        "config and file paths; "
        f"`beyond {REL_TOL:.0e}` counts those that differ by more than a float's rounding "
        "(relative to the larger figure).\n\n"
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
