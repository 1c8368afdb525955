"""Metrics of torchrl-stitch, one definition each."""

from .driving import (
    RouteResult,
    bootstrap_mean,
    driving_score,
    paired_difference,
    route_score,
    seed_route_scores,
    summarize,
    t_quantile_975,
)
from .perception import (
    average_precision,
    box_iou_bev,
    confusion_matrix,
    mean_average_precision,
    miou,
    miou_from_confusion,
)

__all__ = [
    "RouteResult",
    "average_precision",
    "bootstrap_mean",
    "box_iou_bev",
    "confusion_matrix",
    "driving_score",
    "mean_average_precision",
    "miou",
    "miou_from_confusion",
    "paired_difference",
    "route_score",
    "seed_route_scores",
    "summarize",
    "t_quantile_975",
]
