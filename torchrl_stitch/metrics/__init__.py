"""Metrics of torchrl-stitch, one definition each."""

from .driving import RouteResult, driving_score, route_score, summarize, t_quantile_975

__all__ = ["RouteResult", "driving_score", "route_score", "summarize", "t_quantile_975"]
