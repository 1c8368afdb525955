"""Will a stitcher be enough? Offline signals of a fitted stitcher, and how well each ranks the
driving score it keeps.

Each signal is measured on paired test states, with no rollout: ``cka`` (linear CKA between the
stitched and the target latents), ``relative_residual`` (the held-out residual against the
target latents' spread), ``d_A`` (the action discrepancy to the native pipeline) and ``miou``
(the frozen target decoder on the stitched latents). Calibrated on the closed-loop rows the
project has driven (DS kept = stitched DS / native DS, same seed and routes), the signal with
the strongest rank correlation predicts, by a least-squares line, the DS a new stitcher keeps.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SIGNALS = {"cka": +1, "relative_residual": -1, "d_A": -1, "miou": +1}
"""Each offline signal and the sign of its expected relation to DS kept (+1: higher is
better)."""


def ranks(values: Sequence[float]) -> np.ndarray:
    """Ranks 1..n, ties sharing the mean of the ranks they span."""
    x = np.asarray(values, dtype=float)
    order = np.argsort(x, kind="mergesort")
    out = np.empty(len(x))
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and x[order[j + 1]] == x[order[i]]:
            j += 1
        out[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return out


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation: Pearson's correlation of the ranks (ties averaged)."""
    if len(x) != len(y):
        raise ValueError(f"spearman needs paired values, got {len(x)} and {len(y)}")
    if len(x) < 3:
        raise ValueError(f"spearman needs at least 3 pairs, got {len(x)}")
    rx, ry = ranks(x), ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denominator = np.sqrt((rx**2).sum() * (ry**2).sum())
    if denominator == 0:
        raise ValueError("spearman is undefined when one side is constant")
    return float((rx * ry).sum() / denominator)


def calibrate(rows: Sequence[dict]) -> dict:
    """Per signal, the Spearman correlation with ``ds_kept`` over the rows that have it; the
    best signal (largest |rho|) and the least-squares line ``ds_kept = a * signal + b`` on it."""
    correlations = {}
    for signal in SIGNALS:
        have = [r for r in rows if r.get(signal) is not None]
        if len(have) >= 3:
            correlations[signal] = {
                "spearman": spearman([r[signal] for r in have], [r["ds_kept"] for r in have]),
                "rows": len(have),
            }
    if not correlations:
        raise ValueError("calibration needs at least 3 driven rows with an offline signal")
    best = max(correlations, key=lambda s: abs(correlations[s]["spearman"]))
    have = [r for r in rows if r.get(best) is not None]
    slope, intercept = np.polyfit([r[best] for r in have], [r["ds_kept"] for r in have], 1)
    kinds = sorted({r["stitcher"] for r in rows if "stitcher" in r})
    by_stitcher = {
        k: {
            "ds_kept": float(np.mean([r["ds_kept"] for r in rows if r.get("stitcher") == k])),
            "rows": sum(r.get("stitcher") == k for r in rows),
        }
        for k in kinds
    }
    return {
        "correlations": correlations,
        "best": best,
        "line": {"slope": float(slope), "intercept": float(intercept)},
        "rows": len(rows),
        "by_stitcher": by_stitcher,
    }


def predict(calibration: dict, signals: dict) -> float:
    """The DS kept that ``calibration``'s line predicts from ``signals``, clipped to [0, 1.2]."""
    line, value = calibration["line"], signals[calibration["best"]]
    return float(np.clip(line["slope"] * value + line["intercept"], 0.0, 1.2))


def verdict(
    kept: float,
    by_stitcher: dict | None = None,
    stitcher: str = "linear",
    enough: float = 0.9,
    min_rows: int = 5,
    margin: float = 0.05,
) -> str:
    """One line: what ``stitcher`` keeps and, below ``enough``, the stitcher that kept clearly
    more DS over the calibration's rows (``by_stitcher``: kind -> mean DS kept and rows; at
    least ``min_rows`` rows and ``margin`` above ``stitcher``'s own mean)."""
    said = f"{stitcher} keeps ≈ {100 * kept:.0f} % of the native DS (predicted)"
    if kept >= enough:
        return f"{said}: {stitcher} is enough"
    by_stitcher = by_stitcher or {}
    own = by_stitcher.get(stitcher, {}).get("ds_kept", 0.0)
    better = {
        k: v
        for k, v in by_stitcher.items()
        if k != stitcher and v["rows"] >= min_rows and v["ds_kept"] >= own + margin
    }
    if not better:
        return (
            f"{said}: below {100 * enough:.0f} %, but no stitcher kept clearly more over the "
            f"calibration's rows (>= {min_rows} rows, {100 * margin:.0f} points above "
            f"{stitcher}'s {100 * own:.0f} %): {stitcher} is the cheapest repair measured"
        )
    best = max(better, key=lambda k: better[k]["ds_kept"])
    return (
        f"{said}: below {100 * enough:.0f} %; {best} recommended (it kept "
        f"{100 * better[best]['ds_kept']:.0f} % on average over the calibration's "
        f"{better[best]['rows']} rows, {stitcher} {100 * own:.0f} %)"
    )
