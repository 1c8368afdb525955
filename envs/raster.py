"""Vectorised numpy geometry shared by the cameras, the LiDAR and the BEV labels.

Nothing here knows about suites or domains: it rasterises a highway-env road network into a
static class map once, then answers "what class is at these world points" for any number of
points, paints oriented boxes, and casts rays against boxes. Only the road raster touches
highway-env (imported when a road is rasterised), so perception models import this for free.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from highway_env.road.road import RoadNetwork

BACKGROUND, DRIVABLE, MARKING, VEHICLE, EGO = 0, 1, 2, 3, 4
BEV_CLASSES = ("background", "drivable", "lane_marking", "vehicle", "ego")
"""Semantic classes of the BEV label, in index order."""

STRIPE_PERIOD_M = 4.33  # highway-env's LaneGraphics.STRIPE_SPACING
STRIPE_LENGTH_M = 3.0  # highway-env's LaneGraphics.STRIPE_LENGTH


def _lane_local(lane, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal and lateral coordinates of ``points`` (N, 2) in ``lane``'s frame."""
    from highway_env.road.lane import SineLane, StraightLane

    if not isinstance(lane, StraightLane):
        raise NotImplementedError(f"lane type {type(lane).__name__} is not rasterised")
    delta = points - lane.start
    longitudinal = delta @ lane.direction
    lateral = delta @ lane.direction_lateral
    if isinstance(lane, SineLane):
        lateral = lateral - lane.amplitude * np.sin(lane.pulsation * longitudinal + lane.phase)
    return longitudinal, lateral


class RoadRaster:
    """A static class map (background / drivable / lane marking) of a road network.

    Lane markings are drawn ``marking_width_m`` wide so that views whose pixels are about that
    size see them as one-pixel lines; striped lines follow highway-env's stripe pattern.
    """

    def __init__(
        self,
        network: RoadNetwork,
        x_range: tuple[float, float],
        resolution_m: float = 0.25,
        marking_width_m: float = 0.9,
        margin_m: float = 40.0,
    ):
        from highway_env.road.lane import LineType

        lanes = network.lanes_list()
        ys = np.concatenate([[lane.start[1], lane.end[1]] for lane in lanes])
        self.x0, x1 = x_range[0] - margin_m, x_range[1] + margin_m
        self.y0, y1 = ys.min() - margin_m, ys.max() + margin_m
        self.resolution = resolution_m
        nx = int(np.ceil((x1 - self.x0) / resolution_m))
        ny = int(np.ceil((y1 - self.y0) / resolution_m))
        self.classes = np.zeros((nx, ny), dtype=np.uint8)
        xs = self.x0 + (np.arange(nx) + 0.5) * resolution_m
        yc = self.y0 + (np.arange(ny) + 0.5) * resolution_m
        drivable = np.zeros_like(self.classes, dtype=bool)
        marking = np.zeros_like(drivable)
        for lane in lanes:
            half = lane.width / 2 + marking_width_m
            lo = np.minimum(lane.start, lane.end) - half - getattr(lane, "amplitude", 0.0)
            hi = np.maximum(lane.start, lane.end) + half + getattr(lane, "amplitude", 0.0)
            ix = np.nonzero((xs >= lo[0]) & (xs <= hi[0]))[0]
            iy = np.nonzero((yc >= lo[1]) & (yc <= hi[1]))[0]
            if not len(ix) or not len(iy):
                continue
            gx, gy = np.meshgrid(xs[ix], yc[iy], indexing="ij")
            pts = np.stack([gx.ravel(), gy.ravel()], -1)
            lon, lat = _lane_local(lane, pts)
            along = (lon >= 0) & (lon <= lane.length)
            sub = np.ix_(ix, iy)
            drivable[sub] |= (along & (np.abs(lat) <= lane.width / 2)).reshape(gx.shape)
            for side, line_type in zip((-1, 1), lane.line_types, strict=True):
                if line_type == LineType.NONE:
                    continue
                on_line = along & (np.abs(lat - side * lane.width / 2) <= marking_width_m / 2)
                if line_type == LineType.STRIPED:
                    on_line &= np.mod(lon, STRIPE_PERIOD_M) < STRIPE_LENGTH_M
                marking[sub] |= on_line.reshape(gx.shape)
        self.classes[drivable] = DRIVABLE
        self.classes[marking] = MARKING

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Class at each world point of ``points`` (..., 2); background off the map."""
        ix = np.floor((points[..., 0] - self.x0) / self.resolution).astype(np.int64)
        iy = np.floor((points[..., 1] - self.y0) / self.resolution).astype(np.int64)
        inside = (ix >= 0) & (ix < self.classes.shape[0]) & (iy >= 0) & (iy < self.classes.shape[1])
        out = np.zeros(points.shape[:-1], dtype=np.uint8)
        out[inside] = self.classes[ix[inside], iy[inside]]
        return out


def rotation(heading: float) -> np.ndarray:
    """2x2 matrix taking ego-frame vectors to the world frame (row-vector convention)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, s], [-s, c]], dtype=np.float64)


def to_ego_frame(boxes: np.ndarray, ego: np.ndarray) -> np.ndarray:
    """World-frame boxes (M, 5) expressed in the frame of the ``ego`` box."""
    out = boxes.copy()
    out[:, :2] = (boxes[:, :2] - ego[:2]) @ rotation(ego[2]).T
    out[:, 2] = boxes[:, 2] - ego[2]
    return out


class StaticPoints:
    """Points fixed in the ego frame (camera pixels, label cells), sorted along ``x`` so that a
    box only tests the points of its own ``x`` band."""

    def __init__(self, points: np.ndarray):
        self.points = points
        self._order = np.argsort(points[:, 0], kind="stable")
        self._sorted = points[self._order]
        self._xs = self._sorted[:, 0]

    def __len__(self) -> int:
        return len(self.points)

    def covering_box(self, boxes: np.ndarray) -> np.ndarray:
        """Index of the last ego-frame box (M, 5: ``x, y, heading, length, width``) covering
        each point, or -1."""
        hit = np.full(len(self.points), -1, dtype=np.int64)
        radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
        lows = np.searchsorted(self._xs, boxes[:, 0] - radius)
        highs = np.searchsorted(self._xs, boxes[:, 0] + radius)
        for i in np.nonzero(highs > lows)[0]:
            x, y, heading, length, width = boxes[i]
            lo, hi = lows[i], highs[i]
            d = self._sorted[lo:hi] - (x, y)
            c, s = np.cos(heading), np.sin(heading)
            inside = (np.abs(d[:, 0] * c + d[:, 1] * s) <= length / 2) & (
                np.abs(d[:, 1] * c - d[:, 0] * s) <= width / 2
            )
            hit[self._order[lo:hi][inside]] = i
        return hit


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (M, 4, 2) of boxes (M, 5), counter-clockwise from rear-left."""
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    local = np.stack(
        [
            np.stack([-hl, -hw], -1),
            np.stack([hl, -hw], -1),
            np.stack([hl, hw], -1),
            np.stack([-hl, hw], -1),
        ],
        1,
    )
    world_x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    world_y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([world_x, world_y], -1) + boxes[:, None, :2]


def cast_rays(
    origin: np.ndarray, angles: np.ndarray, boxes: np.ndarray, max_range: float
) -> np.ndarray:
    """Distance from ``origin`` along each world-frame ray angle to the nearest box edge,
    ``max_range`` where nothing is hit (the semantics of highway-env's ``LidarObservation``)."""
    distance = np.full(angles.shape, max_range, dtype=np.float64)
    if not len(boxes):
        return distance
    corners = box_corners(boxes)
    p = corners.reshape(-1, 2)
    e = np.roll(corners, -1, axis=1).reshape(-1, 2) - p
    d = np.stack([np.cos(angles), np.sin(angles)], -1)
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = p - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / denom
        u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / denom
    valid = (np.abs(denom) > 1e-12) & (t >= 0) & (u >= 0) & (u <= 1)
    t = np.where(valid, t, np.inf).min(1)
    return np.minimum(distance, t)
