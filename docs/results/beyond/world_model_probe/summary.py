"""The probe's drives beside the same seed's no action, paired ``linear`` and the unpaired
kinds of the results ledger, paired on the same routes (a Markdown table, README.md's).

    python docs/results/beyond/world_model_probe/summary.py
"""

from __future__ import annotations

import json
from pathlib import Path

from torchrl_stitch.metrics.driving import paired_difference
from torchrl_stitch.reporting import markdown_table, paired_interval

HERE = Path(__file__).parent
LEDGER = HERE.parents[1] / "full"
UNPAIRED = ("moments", "decoder_label", "decoder_pseudo", "decoder_pseudo_dense", "moments_pseudo")


def scores(metrics_path: Path) -> dict[int, float]:
    routes = json.loads(metrics_path.read_text())["driving"]["routes"]
    return {int(r["route_seed"]): float(r["ds"]) for r in routes}


def mean(s: dict) -> float:
    return sum(s.values()) / len(s)


def paired(tested: dict, reference: dict) -> str:
    """``tested - reference`` on the same routes (one seed: the units are its routes)."""
    tested, reference = ({(0, r): ds for r, ds in s.items()} for s in (tested, reference))
    return paired_interval(paired_difference(tested, reference))


rows = []
for path in sorted(HERE.glob("case*_s*.json")):
    if path.stem.endswith("_drive"):
        continue
    result = json.loads(path.read_text())
    case, seed = result["case"], result["seed"]
    probe = scores(HERE / f"{path.stem}_drive.json")
    folders = {k: LEDGER / f"eval__{case}__{k}__s{seed}" for k in ("direct", "linear", *UNPAIRED)}
    if missing := [k for k, folder in folders.items() if not folder.exists()]:
        print(f"{path.stem}: not in the ledger yet at env seed {seed}: {missing}\n")
        continue
    ledger = {kind: scores(folder / "metrics.json") for kind, folder in folders.items()}
    best = max(UNPAIRED, key=lambda kind: mean(ledger[kind]))
    rows.append(
        [
            case,
            str(seed),
            f"{result['decoder_weight']:g}",
            f"{result['world_model_weight']:g}",
            f"{mean(probe):.1f}",
            f"{result['d_A']:.3f}",
            f"{mean(ledger['direct']):.1f}",
            f"{mean(ledger['linear']):.1f}",
            paired(probe, ledger["linear"]),
            f"{best} {mean(ledger[best]):.1f}",
            paired(probe, ledger[best]),
            paired(probe, ledger["moments_pseudo"]),
        ]
    )
print(
    markdown_table(
        [
            "case",
            "seed",
            "decoder term",
            "world model terms",
            "DS (probe)",
            "d_A",
            "no action",
            "linear (paired)",
            "probe - linear",
            "best unpaired kind",
            "probe - best unpaired",
            "probe - moments_pseudo",
        ],
        rows,
    )
)
