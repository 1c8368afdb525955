"""Perception metrics: semantic-segmentation mIoU and single-class BEV detection AP.

Segmentation: a confusion matrix (rows = target class, columns = predicted class) and the
per-class ``IoU_c = TP / (TP + FP + FN)`` read from it; a class absent from both prediction and
target has no IoU (``None``) and stays out of the mean.

Detection ("vehicle" only): a box is a row ``x, y, length, width, heading`` in the BEV plane
(metres, radians; ``length`` lies along ``heading``). Predictions are ranked by score over the
whole data set, with equal scores kept in input order (earlier frame first, then lower box
index), and each is matched greedily to the best still-unmatched ground-truth box of its frame:

- ``criterion="iou"``: the largest rotated-box IoU, if ``IoU >= threshold``,
- ``criterion="distance"``: the nearest centre, if ``distance <= threshold`` metres (nuScenes).

A prediction left unmatched, a duplicate included, is a false positive. AP is the all-point
interpolated area under the precision-recall curve (VOC 2010+ / COCO): precision is made
non-increasing from the right and integrated over the recall steps. Unlike the nuScenes
devkit, no minimum recall or precision is clipped away.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

CRITERIA = ("iou", "distance")
DISTANCE_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
"""Centre-distance thresholds (metres) averaged into ``nds_map``, as in nuScenes."""
_INT_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)
_SIDE_EPS = 1e-9
"""Tolerance (m^2) on the side-of-edge test of the polygon clipping."""


def confusion_matrix(
    pred: torch.Tensor, target: torch.Tensor, num_classes: int, ignore_index: int | None = None
) -> torch.Tensor:
    """Int64 ``[num_classes, num_classes]`` counts, rows = target class, columns = predicted.

    ``pred`` and ``target`` are integer tensors of one shape (any, e.g. ``(B, H, W)``); pixels
    whose target equals ``ignore_index`` are skipped, whatever their prediction (which is then
    not range-checked either).
    """
    pred, target = torch.as_tensor(pred), torch.as_tensor(target)
    if pred.shape != target.shape:
        raise ValueError(
            f"pred and target must have the same shape, got {tuple(pred.shape)} "
            f"and {tuple(target.shape)}"
        )
    for name, x in (("pred", pred), ("target", target)):
        if x.dtype not in _INT_DTYPES:
            raise ValueError(f"{name} must be an integer tensor, got dtype {x.dtype}")
    is_int = isinstance(num_classes, int | np.integer) and not isinstance(num_classes, bool)
    if not is_int or num_classes < 1:
        raise ValueError(f"num_classes must be an int >= 1, got {num_classes!r}")
    num_classes = int(num_classes)
    pred, target = pred.reshape(-1).long(), target.reshape(-1).long()
    if ignore_index is not None:
        keep = target != ignore_index
        pred, target = pred[keep], target[keep]
    or_ignored = f" or equal ignore_index={ignore_index}" if ignore_index is not None else ""
    for name, x, allowed in (("target", target, or_ignored), ("pred", pred, "")):
        if ((x < 0) | (x >= num_classes)).any():
            raise ValueError(
                f"{name} values must be in [0, {num_classes - 1}]{allowed}, got values in "
                f"[{int(x.min())}, {int(x.max())}]"
            )
    counts = torch.bincount(target * num_classes + pred, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes)


def miou_from_confusion(cm: torch.Tensor | np.ndarray) -> dict:
    """Per-class IoU and their mean from a confusion matrix (e.g. summed over batches).

    Returns ``{"per_class": [iou or None, ...], "mean": float or None}``: a class with no
    pixel in either prediction or target gets ``None`` and is left out of the mean, which is
    ``None`` when no class has an IoU.
    """
    cm = torch.as_tensor(cm)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1] or cm.shape[0] == 0:
        raise ValueError(
            f"confusion matrix must be square [num_classes, num_classes], got {tuple(cm.shape)}"
        )
    cm = cm.double()
    if (cm < 0).any():
        raise ValueError("confusion matrix entries must be non-negative counts")
    tp = cm.diagonal()
    union = cm.sum(dim=0) + cm.sum(dim=1) - tp  # TP + FP + FN
    per_class = [t / u if u > 0 else None for t, u in zip(tp.tolist(), union.tolist(), strict=True)]
    present = [iou for iou in per_class if iou is not None]
    return {"per_class": per_class, "mean": sum(present) / len(present) if present else None}


def miou(
    pred: torch.Tensor, target: torch.Tensor, num_classes: int, ignore_index: int | None = None
) -> dict:
    """Per-class IoU and mean IoU of one prediction, see :func:`miou_from_confusion`."""
    return miou_from_confusion(confusion_matrix(pred, target, num_classes, ignore_index))


def _to_numpy(x: np.ndarray | torch.Tensor | Sequence) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _as_boxes(boxes: np.ndarray | torch.Tensor | Sequence, name: str) -> np.ndarray:
    arr = _to_numpy(boxes)
    if arr.size == 0:
        return arr.reshape(0, 5)
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise ValueError(
            f"{name} must have shape (N, 5) with rows x, y, length, width, heading, got {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    if (arr[:, 2:4] <= 0).any():
        raise ValueError(f"{name} length and width must be positive")
    return arr


def box_polygon(box: np.ndarray) -> np.ndarray:
    """The four corners (4, 2) of a box row ``x, y, length, width, heading``, counter-clockwise."""
    x, y, length, width, heading = box
    local = 0.5 * np.array([[length, width], [-length, width], [-length, -width], [length, -width]])
    c, s = np.cos(heading), np.sin(heading)
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _clip(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of polygon ``subject`` inside convex CCW polygon ``clip``."""
    out = subject
    for i in range(len(clip)):
        if len(out) == 0:
            break
        a, edge = clip[i], clip[(i + 1) % len(clip)] - clip[i]
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])
        kept = []
        for j in range(len(out)):
            p, q, sp, sq = out[j - 1], out[j], side[j - 1], side[j]
            p_in, q_in = sp >= -_SIDE_EPS, sq >= -_SIDE_EPS
            if p_in != q_in:
                kept.append(p + (q - p) * (sp / (sp - sq)))
            if q_in:
                kept.append(q)
        out = np.array(kept).reshape(-1, 2)
    return out


def _area(polygon: np.ndarray) -> float:
    """Shoelace area of a simple polygon, shape (K, 2)."""
    if len(polygon) < 3:
        return 0.0
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def box_iou_bev(
    a: np.ndarray | torch.Tensor | Sequence, b: np.ndarray | torch.Tensor | Sequence
) -> np.ndarray:
    """Exact rotated-rectangle IoU matrix ``(len(a), len(b))`` of BEV boxes.

    Boxes are rows ``x, y, length, width, heading``; the intersection is the convex polygon
    found by Sutherland-Hodgman clipping, its area the shoelace formula.
    """
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    iou = np.zeros((len(a), len(b)))
    radius_a = 0.5 * np.hypot(a[:, 2], a[:, 3])
    radius_b = 0.5 * np.hypot(b[:, 2], b[:, 3])
    centre_dist = np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=-1)
    corners_b = [box_polygon(box) for box in b]
    # Boxes whose circumscribed circles do not meet cannot overlap.
    for i, j in zip(*np.nonzero(centre_dist < radius_a[:, None] + radius_b[None, :]), strict=True):
        inter = _area(_clip(box_polygon(a[i]), corners_b[j]))
        union = a[i, 2] * a[i, 3] + b[j, 2] * b[j, 3] - inter
        iou[i, j] = inter / union
    return iou


def _check_threshold(criterion: str, threshold: float) -> None:
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    if criterion == "iou" and not 0 < threshold <= 1:
        raise ValueError(f"IoU threshold must be in (0, 1], got {threshold}")
    if criterion == "distance" and not threshold > 0:
        raise ValueError(f"distance threshold must be > 0 metres, got {threshold}")


def average_precision(
    predictions: Sequence[tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor]],
    ground_truths: Sequence[np.ndarray | torch.Tensor],
    criterion: str = "iou",
    threshold: float = 0.5,
) -> float | None:
    """All-point interpolated AP of single-class BEV detections over a data set.

    ``predictions`` holds one ``(boxes (N, 5), scores (N,))`` pair per frame and
    ``ground_truths`` one ``(M, 5)`` box array per frame. Equal scores are ranked in input
    order: the earlier frame first, then the lower box index. Returns ``None`` when there is
    no ground-truth box at all (AP undefined), ``0.0`` when there are some but no prediction.
    """
    _check_threshold(criterion, threshold)
    if len(predictions) != len(ground_truths):
        raise ValueError(
            f"predictions and ground_truths must have one entry per frame, got "
            f"{len(predictions)} and {len(ground_truths)} frames"
        )
    gts = [_as_boxes(g, f"ground_truths[{f}]") for f, g in enumerate(ground_truths)]
    frames = []
    for f, entry in enumerate(predictions):
        if len(entry) != 2:
            raise ValueError(f"predictions[{f}] must be a (boxes, scores) pair")
        boxes = _as_boxes(entry[0], f"predictions[{f}] boxes")
        scores = _to_numpy(entry[1]).reshape(-1)
        if len(scores) != len(boxes):
            raise ValueError(f"predictions[{f}] has {len(boxes)} boxes but {len(scores)} scores")
        if not np.isfinite(scores).all():
            raise ValueError(f"predictions[{f}] scores must be finite")
        frames.append((boxes, scores))
    n_gt = sum(len(g) for g in gts)
    if n_gt == 0:
        return None
    frame_of = np.concatenate([np.full(len(s), f) for f, (_, s) in enumerate(frames)])
    box_of = np.concatenate([np.arange(len(s)) for _, s in frames])
    all_scores = np.concatenate([s for _, s in frames])
    if len(all_scores) == 0:
        return 0.0
    if criterion == "iou":
        similarity = [box_iou_bev(p, g) for (p, _), g in zip(frames, gts, strict=True)]
    else:  # negated centre distance, so that larger is better for both criteria
        similarity = [
            -np.linalg.norm(p[:, None, :2] - g[None, :, :2], axis=-1)
            for (p, _), g in zip(frames, gts, strict=True)
        ]
    bound = threshold if criterion == "iou" else -threshold
    matched = [np.zeros(len(g), dtype=bool) for g in gts]
    order = np.argsort(-all_scores, kind="stable")
    tp = np.zeros(len(order))
    for rank, k in enumerate(order):
        f, i = int(frame_of[k]), int(box_of[k])
        candidates = np.where(~matched[f] & (similarity[f][i] >= bound), similarity[f][i], -np.inf)
        if len(candidates) and np.isfinite(candidates.max()):
            matched[f][int(np.argmax(candidates))] = True
            tp[rank] = 1.0
    cum_tp = np.cumsum(tp)
    recall = cum_tp / n_gt
    precision = cum_tp / np.arange(1, len(order) + 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


def mean_average_precision(
    predictions: Sequence[tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor]],
    ground_truths: Sequence[np.ndarray | torch.Tensor],
) -> dict:
    """AP at IoU 0.5 and the nuScenes-style mean of centre-distance AP.

    Returns ``{"map50": float | None, "nds_map": float | None, "ap_distance": {threshold:
    float | None}}`` with ``nds_map`` the mean over :data:`DISTANCE_THRESHOLDS`, ``None`` if
    any of those APs is ``None`` (no ground-truth box).
    """
    ap_distance = {
        t: average_precision(predictions, ground_truths, "distance", t) for t in DISTANCE_THRESHOLDS
    }
    values = list(ap_distance.values())
    return {
        "map50": average_precision(predictions, ground_truths, "iou", 0.5),
        "nds_map": None if None in values else sum(values) / len(values),
        "ap_distance": ap_distance,
    }
