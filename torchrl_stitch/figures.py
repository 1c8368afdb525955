"""PNG figures: BEV segmentation and detection samples side by side."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from torchrl_stitch.envs import BEV_CLASSES  # noqa: E402
from torchrl_stitch.metrics.perception import box_polygon  # noqa: E402

BEV_COLOURS = np.array(
    [[30, 30, 30], [120, 120, 120], [250, 250, 250], [40, 120, 230], [230, 70, 50]],
    dtype=np.uint8,
)
"""RGB of each BEV class, in ``BEV_CLASSES`` order."""


def save_figure(fig, path: str | Path, dpi: int = 90, rect=(0, 0, 1, 1)) -> Path:
    """Lay out within ``rect``, write (creating parent folders) and close ``fig``."""
    fig.tight_layout(rect=rect)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def colourize(bev: np.ndarray) -> np.ndarray:
    return BEV_COLOURS[np.asarray(bev, dtype=np.int64)]


def bev_comparison(path: str | Path, panels: Mapping[str, np.ndarray], title: str = "") -> Path:
    """One row per sample, one column per panel (e.g. ground truth, predictions): each panel
    is a (N, H, W) array of BEV classes."""
    names = list(panels)
    n = len(next(iter(panels.values())))
    fig, axes = plt.subplots(n, len(names), figsize=(2.2 * len(names), 2.2 * n), squeeze=False)
    for j, name in enumerate(names):
        for i in range(n):
            ax = axes[i, j]
            ax.imshow(colourize(panels[name][i]), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(name, fontsize=9)
    handles = [
        plt.Rectangle((0, 0), 1, 1, color=BEV_COLOURS[k] / 255) for k in range(len(BEV_CLASSES))
    ]
    fig.legend(handles, BEV_CLASSES, loc="lower center", ncol=len(BEV_CLASSES), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path, rect=(0, 0.05, 1, 0.97))


def detection_comparison(
    path: str | Path,
    bev: np.ndarray,
    truth: Sequence[np.ndarray],
    panels: Mapping[str, Sequence[np.ndarray]],
    extent_m: float,
    title: str = "",
) -> Path:
    """Boxes (rows ``x, y, length, width, heading``, ego frame) over the BEV label: ground truth
    in green, each panel's predictions in red; one row per sample."""
    names = list(panels)
    n = len(bev)
    fig, axes = plt.subplots(n, len(names), figsize=(2.4 * len(names), 2.4 * n), squeeze=False)
    size = bev.shape[-1]
    scale = size / (2 * extent_m)
    for j, name in enumerate(names):
        for i in range(n):
            ax = axes[i, j]
            ax.imshow(colourize(bev[i]), interpolation="nearest", alpha=0.6)
            for boxes, colour in ((truth[i], "lime"), (panels[name][i], "red")):
                for box in np.asarray(boxes).reshape(-1, 5):
                    corners = box_polygon(box)
                    # ego frame -> image: column along +y, row along -x
                    xy = np.stack(
                        [
                            (corners[:, 1] + extent_m) * scale - 0.5,
                            (extent_m - corners[:, 0]) * scale - 0.5,
                        ],
                        -1,
                    )
                    ax.add_patch(Polygon(xy, fill=False, edgecolor=colour, linewidth=1.0))
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def _finish_plot(
    fig, ax, path, xlabel: str, ylabel: str, title: str, score_axis: bool = False
) -> Path:
    """Label, title and legend a curve plot (``score_axis``: a 0-100 score on y), then save it."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if score_axis:
        ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return save_figure(fig, path, dpi=100)


def learning_curve(path: str | Path, curve: Sequence[Mapping], title: str = "") -> Path:
    """DS and RC of the evaluations during training (on the validation routes), against
    environment steps."""
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([p["frames"] for p in curve], [p["ds"] for p in curve], "o-", label="DS")
    ax.plot([p["frames"] for p in curve], [p["rc"] for p in curve], "s--", label="RC")
    return _finish_plot(
        fig, ax, path, "environment steps", "score (validation routes)", title, score_axis=True
    )


def adaptation_curves(
    path: str | Path, curves: Mapping[str, Sequence[Mapping]], native_ds: float, title: str = ""
) -> Path:
    """DS on the validation routes against environment steps of several training runs
    (native, retrain, finetune), with ``native_ds``, the native DS on those same routes
    (:func:`~torchrl_stitch.downstream.curve_target_ds`), and the 90 % line that counts as
    recovered."""
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for label, curve in curves.items():
        ax.plot([p["frames"] for p in curve], [p["ds"] for p in curve], "o-", label=label)
    ax.axhline(native_ds, color="k", lw=0.8, label="native DS (its curve point)")
    ax.axhline(0.9 * native_ds, color="k", lw=0.8, ls=":", label="90 % of native")
    return _finish_plot(
        fig, ax, path, "environment steps", "DS (validation routes)", title, score_axis=True
    )


def seed_curves(
    path: str | Path, curves: Mapping[str, Mapping[int, Sequence[Mapping]]], title: str = ""
) -> Path:
    """DS against environment steps of several inputs (one line each: the mean over seeds,
    shaded between the lowest and highest seed), e.g. the rungs of the perception ladder."""
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for label, by_seed in curves.items():
        runs = [c for c in by_seed.values() if c]
        if not runs:
            continue
        frames = [p["frames"] for p in runs[0]]
        ds = np.array([[p["ds"] for p in c[: len(frames)]] for c in runs])
        (line,) = ax.plot(frames, ds.mean(0), "o-", ms=3, label=f"{label} ({len(runs)} seeds)")
        ax.fill_between(frames, ds.min(0), ds.max(0), color=line.get_color(), alpha=0.15)
    return _finish_plot(
        fig, ax, path, "environment steps", "DS (curve routes)", title, score_axis=True
    )


def grid_styles(colour_by: Sequence[str], style_by: Sequence[str]) -> dict[str, dict]:
    """Plot options of the lines named ``"<a> <b>"``: a colour per ``a`` of ``colour_by``, a
    line style per ``b`` of ``style_by``, so twelve lines stay told apart."""
    colours, dashes = plt.get_cmap("tab10").colors, ("-", "--", ":", "-.")
    return {
        f"{a} {b}": {"color": colours[i % len(colours)], "linestyle": dashes[j % len(dashes)]}
        for i, a in enumerate(colour_by)
        for j, b in enumerate(style_by)
    }


def metric_panels(
    path: str | Path,
    lines: Mapping[str, Sequence[tuple[float, Mapping]]],
    panels: Sequence[tuple[str, str]],
    xlabel: str,
    title: str = "",
    styles: Mapping[str, Mapping] | None = None,
) -> Path:
    """One panel per ``(key, label)`` of ``panels``, one line per entry of ``lines`` (label ->
    points ``(x, {key: value})``; a point without ``key`` is left out), x on a log2 scale;
    ``styles`` gives a line's plot options (its colour, its line style) by label. With more
    than six lines the legend stands beside the panels, not over the first."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.8 * len(panels), 3.4), squeeze=False)
    for ax, (key, label) in zip(axes[0], panels, strict=True):
        for name, points in lines.items():
            kept = [(x, values[key]) for x, values in points if key in values]
            style = {"marker": "o", "ms": 3, **(styles or {}).get(name, {})}
            ax.plot([x for x, _ in kept], [y for _, y in kept], label=name, **style)
        ax.set_xscale("log", base=2)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
    rect = (0, 0, 1, 1)
    if len(lines) > 6:
        fig.legend(*axes[0][0].get_legend_handles_labels(), loc="center right", fontsize=7)
        rect = (0, 0, 0.86, 1)
    else:
        axes[0][0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    return save_figure(fig, path, dpi=100, rect=rect)


def fit_curves(
    path: str | Path, curves: Mapping[str, Sequence[Mapping]], metric: str, title: str = ""
) -> Path:
    """A trained stitcher's target-decoder metric against optimiser steps (log scale; step 0,
    the start, drawn at 0.5), one line per stitcher; beside it ``d_A`` through the native
    stack, when the points carry it."""
    panels = [(metric, f"target decoder {metric} (test pairs)")]
    if any("d_A" in p for curve in curves.values() for p in curve):
        panels.append(("d_A", "d_A through the native stack (test pairs)"))
    lines = {k: [(max(p["step"], 0.5), p) for p in curve] for k, curve in curves.items()}
    return metric_panels(path, lines, panels, "optimiser steps (0 drawn at 0.5)", title)
