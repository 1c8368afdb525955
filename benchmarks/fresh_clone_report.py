"""A committed report made again from a fresh clone: every stage restored, none trained.

    python benchmarks/fresh_clone_report.py docs/results/beyond/unpaired_s0 [--workdir DIR]

Clones this checkout's HEAD into ``DIR`` (a new temporary folder by default), runs ``make
setup`` there, then the experiment with the overrides of the report's own run (its
``results.json`` records them, the root and out_dir replaced by the clone's), and compares the
clone's ``results.json`` with the committed one figure by figure
(:func:`~torchrl_stitch.reporting.differing_figures`: the seconds, the memory, the settings,
whether a row was restored and the absolute paths apart). Prints the set-up and report wall
times, what the run did with its stages, every differing figure and how many lines of the
REPORT.md below its provenance differ (the commands' own output goes to
``DIR/fresh_clone.log``); exits 1 if any differs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from torchrl_stitch.reporting import differing_figures

REPO = Path(__file__).resolve().parents[1]
PLACES = ("root", "out_dir")
"""The report's overrides that name where it ran, replaced by the clone's."""


def report_overrides(results: dict) -> list[str]:
    """The overrides of the run that wrote ``results`` (``meta.overrides``), less where it ran
    (:data:`PLACES`)."""
    task = results["meta"].get("overrides")
    if task is None:
        raise SystemExit(
            "this results.json records no overrides (meta.overrides: an experiment made before "
            "it recorded them); pass them after -- instead"
        )
    return [o for o in task if o.split("=", 1)[0].lstrip("+") not in PLACES]


def timed(command: list[str], cwd: Path, log: Path) -> float:
    """Seconds ``command`` took in ``cwd``, its output appended to ``log``."""
    start = time.perf_counter()
    with open(log, "a") as out:
        subprocess.run(command, cwd=cwd, check=True, stdout=out, stderr=subprocess.STDOUT)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path, help="a committed report's folder (results.json)")
    parser.add_argument("--workdir", type=Path, default=None, help="where to clone (a new one)")
    parser.add_argument("overrides", nargs="*", help="the report's overrides, after --")
    args = parser.parse_intermixed_args()
    committed = json.loads((REPO / args.report / "results.json").read_text())
    overrides = args.overrides or report_overrides(committed)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="fresh-clone-"))
    clone = work / "repo"
    subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
    log = work / "fresh_clone.log"
    setup_s = timed(["make", "setup"], clone, log)
    out = work / "report"
    run = [str(clone / ".venv" / "bin" / "python"), "trainers/experiment.py", *overrides]
    report_s = timed([*run, f"root={work / 'runs'}", f"out_dir={out}"], clone, log)
    made = json.loads((out / "results.json").read_text())
    statuses = dict(Counter(stage["status"] for stage in made["meta"]["stages"]))
    made.pop("meta")
    committed.pop("meta")
    count, differing = differing_figures(made, committed)
    print(f"clone of {REPO} at {work} (their output: {log}): make setup {setup_s:.0f} s")
    print(f"python trainers/experiment.py {' '.join(overrides)}: {report_s:.0f} s")
    print(f"its stages: {statuses}")
    print(f"{count} figures compared with {args.report}/results.json: {len(differing)} differ")
    for figure, ours, theirs in differing:
        print(f"  {figure}: {ours!r} (clone) vs {theirs!r} (committed)")
    ours, theirs = body(out / "REPORT.md"), body(REPO / args.report / "REPORT.md")
    changed = sum(a != b for a, b in zip(ours, theirs, strict=False)) + abs(len(ours) - len(theirs))
    print(f"REPORT.md below its provenance: {changed} of {len(theirs)} lines differ")
    sys.exit(1 if differing or changed else 0)


def body(report: Path) -> list[str]:
    """A REPORT.md's lines from its first section on (the lines above say when, where and
    how it was made)."""
    text = report.read_text()
    return text[text.index("\n## ") :].splitlines()


if __name__ == "__main__":
    main()
