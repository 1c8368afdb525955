"""Rendering a simulator state into sensor readings and labels, for one side of a pair.

A :class:`View` is a suite seen through a domain's rendering, plus the label configuration:
it precomputes every camera pixel and label cell in the ego frame once, so a frame costs one
rotation of those points, one lookup in the static road map and one box test per nearby car.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Composite, Unbounded

from .domains import Rendering
from .raster import (
    EGO,
    VEHICLE,
    RoadRaster,
    StaticPoints,
    cast_rays,
    rotation,
    to_ego_frame,
)
from .suites import Suite

BOX_FIELDS = ("x", "y", "length", "width", "heading", "vx", "vy")
"""Columns of a ``("labels", "boxes")`` row, in the ego frame (metres, radians, m/s)."""

LIDAR_HIT, LIDAR_FREE = 255, 64


@dataclass(frozen=True)
class LabelConfig:
    """BEV segmentation and box labels, both in the ego frame."""

    bev_size: int = 64
    """Cells per side of the square BEV label."""
    bev_extent_m: float = 27.5
    """The label covers ``+-bev_extent_m`` around the ego centre."""
    max_boxes: int = 8
    """The K nearest vehicles kept as boxes."""


@dataclass
class Scene:
    """One simulator state as arrays (world frame). Boxes are ``x, y, heading, length, width``."""

    ego: np.ndarray  # (5,)
    ego_velocity: np.ndarray  # (2,)
    vehicles: np.ndarray  # (M, 5), every vehicle but the ego
    velocities: np.ndarray  # (M, 2)
    obstacles: np.ndarray  # (K, 5), static objects


def bev_grid(size: int, extent_m: float) -> np.ndarray:
    """Ego-frame centres (size*size, 2) of a BEV grid: row 0 is the farthest ahead, column 0
    the farthest to the left (``y = -extent``)."""
    res = 2 * extent_m / size
    centres = -extent_m + (np.arange(size) + 0.5) * res
    x = centres[::-1]
    gx, gy = np.meshgrid(x, centres, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1)


def ego_to_grid(points: np.ndarray, size: int, extent_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of ego-frame points in a BEV grid (may fall outside ``[0, size)``)."""
    res = 2 * extent_m / size
    rows = np.floor((extent_m - points[..., 0]) / res).astype(np.int64)
    cols = np.floor((points[..., 1] + extent_m) / res).astype(np.int64)
    return rows, cols


def camera_rig(suite: Suite, range_scale: float = 1.0, stride: int = 1):
    """Ego-frame position of every camera pixel, and whether it lies in the field of view.

    Returns ``points`` of shape ``(n_cameras * H * W, 2)`` and ``visible`` ``(n_cameras * H * W,)``
    in the cameras' row-major pixel order. ``stride`` > 1 gives the centres of ``stride x stride``
    pixel blocks (the geometry a strided convolution sees); ``range_scale`` is a rendering's
    focal-length change.
    """
    if suite.camera_height % stride or suite.camera_width % stride:
        raise ValueError(f"stride {stride} does not divide {suite.name}'s camera resolution")
    h, w = suite.camera_height // stride, suite.camera_width // stride
    points, visible = [], []
    for cam in suite.cameras:
        reach = cam.range_m * range_scale
        half_fov = np.deg2rad(cam.fov_deg) / 2
        half_width = reach * np.sin(min(half_fov, np.pi / 2))
        fwd = reach * (1 - (np.arange(h) + 0.5) / h)
        lat = half_width * (2 * (np.arange(w) + 0.5) / w - 1)
        gf, gl = np.meshgrid(fwd, lat, indexing="ij")
        local = np.stack([gf.ravel(), gl.ravel()], -1)
        visible.append(
            (np.abs(np.arctan2(local[:, 1], local[:, 0])) <= half_fov)
            & (np.hypot(local[:, 0], local[:, 1]) <= reach)
        )
        points.append(local @ rotation(np.deg2rad(cam.yaw_deg)) + [cam.x, cam.y])
    return np.concatenate(points), np.concatenate(visible)


class View:
    """The sensors of ``suite`` (restricted to ``modality``) and the labels, rendered with
    ``rendering``."""

    def __init__(
        self,
        suite: Suite,
        modality: str,
        rendering: Rendering,
        labels: LabelConfig | None,
        rng: np.random.Generator,
    ):
        self.suite, self.modality, self.rendering, self.labels = suite, modality, rendering, labels
        self.rng = rng
        keys = suite.sensor_keys(modality)
        self.has_cameras, self.has_lidar = "cameras" in keys, "lidar" in keys
        points, self._camera_visible = camera_rig(suite, rendering.camera_range_scale)
        self._camera_points = StaticPoints(points[self._camera_visible])
        self._reach = max(c.range_m for c in suite.cameras) * rendering.camera_range_scale + 10
        if labels is not None:
            self._label_points = StaticPoints(bev_grid(labels.bev_size, labels.bev_extent_m))
        self._frames = None
        palette = rendering.palette
        self._lut = np.array(
            [palette.background, palette.road, palette.marking, palette.vehicle], dtype=np.uint8
        )

    # ------------------------------------------------------------------ specs
    def spec(self) -> Composite:
        suite = self.suite
        sensors = {}
        if self.has_cameras:
            sensors["cameras"] = Bounded(0, 255, shape=suite.camera_shape, dtype=torch.uint8)
        if self.has_lidar:
            sensors["lidar"] = Bounded(0, 255, shape=suite.lidar_shape, dtype=torch.uint8)
        out = {"sensors": Composite(sensors)}
        if self.labels is not None:
            n, k = self.labels.bev_size, self.labels.max_boxes
            out["labels"] = Composite(
                bev=Bounded(0, EGO, shape=(n, n), dtype=torch.uint8),
                boxes=Unbounded(shape=(k, len(BOX_FIELDS)), dtype=torch.float32),
                boxes_mask=Binary(n=k, shape=(k,), dtype=torch.bool),
            )
        return Composite(out)

    # -------------------------------------------------------------- rendering
    def observe(self, scene: Scene, road: RoadRaster, reset: bool) -> TensorDict:
        out = {}
        if self.has_cameras:
            frame = self._render_cameras(scene, road)
            if reset or self._frames is None:
                self._frames = np.repeat(frame[:, None], self.suite.frame_stack, axis=1)
            else:
                self._frames = np.concatenate([self._frames[:, 1:], frame[:, None]], axis=1)
            out["cameras"] = torch.from_numpy(self._frames.copy())
        if self.has_lidar:
            out["lidar"] = torch.from_numpy(self._render_lidar(scene))
        td = {"sensors": out}
        if self.labels is not None:
            bev, boxes, mask = self._render_labels(scene, road)
            td["labels"] = {
                "bev": torch.from_numpy(bev),
                "boxes": torch.from_numpy(boxes),
                "boxes_mask": torch.from_numpy(mask),
            }
        return TensorDict(td)

    def _nearby(self, scene: Scene, reach: float) -> np.ndarray:
        dist = np.hypot(*(scene.vehicles[:, :2] - scene.ego[:2]).T)
        return scene.vehicles[dist <= reach]

    def _render_cameras(self, scene: Scene, road: RoadRaster) -> np.ndarray:
        cams = self._camera_points
        classes = road.sample(scene.ego[:2] + cams.points @ rotation(scene.ego[2]))
        cars = to_ego_frame(self._nearby(scene, self._reach), scene.ego)
        classes[cams.covering_box(cars) >= 0] = VEHICLE
        seen = self._lut[classes]
        if self.rendering.pixel_noise_std > 0:
            noise = self.rng.standard_normal(seen.shape, dtype=np.float32)
            seen = np.clip(seen + self.rendering.pixel_noise_std * noise, 0, 255).astype(np.uint8)
        image = np.zeros(self._camera_visible.shape, dtype=np.uint8)
        image[self._camera_visible] = seen
        s = self.suite
        return image.reshape(len(s.cameras), s.camera_height, s.camera_width)

    def _render_lidar(self, scene: Scene) -> np.ndarray:
        lidar, r = self.suite.lidar, self.rendering
        heading = scene.ego[2]
        origin = scene.ego[:2] + np.array([lidar.x, lidar.y]) @ rotation(heading)
        rel_angles = 2 * np.pi * np.arange(lidar.beams) / lidar.beams
        obstacles = np.concatenate([self._nearby(scene, lidar.range_m + 10), scene.obstacles])
        dist = cast_rays(origin, heading + rel_angles, obstacles, lidar.range_m)
        if r.lidar_range_noise_m > 0:
            dist = dist + self.rng.normal(0.0, r.lidar_range_noise_m, dist.shape)
        hit = dist < lidar.range_m
        if r.lidar_dropout > 0:
            hit &= self.rng.random(dist.shape) >= r.lidar_dropout
        dist = np.clip(np.where(hit, dist, lidar.range_m), 0.0, lidar.range_m)
        grid = np.zeros((lidar.grid, lidar.grid), dtype=np.uint8)
        direction = np.stack([np.cos(rel_angles), np.sin(rel_angles)], -1)
        step = lidar.extent_m / lidar.grid
        t = np.arange(0.0, min(lidar.range_m, lidar.extent_m * np.sqrt(2)), step)
        free = (t[None, :] < dist[:, None]).ravel()
        pts = np.array([lidar.x, lidar.y]) + (t[None, :, None] * direction[:, None, :])
        self._splat(grid, pts.reshape(-1, 2)[free], LIDAR_FREE)
        hits = np.array([lidar.x, lidar.y]) + dist[hit, None] * direction[hit]
        self._splat(grid, hits, LIDAR_HIT)
        return grid[None]

    def _splat(self, grid: np.ndarray, points: np.ndarray, value: int) -> None:
        lidar = self.suite.lidar
        rows, cols = ego_to_grid(points, lidar.grid, lidar.extent_m)
        ok = (rows >= 0) & (rows < lidar.grid) & (cols >= 0) & (cols < lidar.grid)
        grid[rows[ok], cols[ok]] = value

    def _render_labels(self, scene: Scene, road: RoadRaster):
        cfg = self.labels
        rot = rotation(scene.ego[2])
        cells = self._label_points
        bev = road.sample(scene.ego[:2] + cells.points @ rot)
        reach = cfg.bev_extent_m * np.sqrt(2) + 5
        bev[cells.covering_box(to_ego_frame(self._nearby(scene, reach), scene.ego)) >= 0] = VEHICLE
        bev[cells.covering_box(to_ego_frame(scene.ego[None], scene.ego)) >= 0] = EGO
        bev = bev.reshape(cfg.bev_size, cfg.bev_size)

        k = cfg.max_boxes
        boxes = np.zeros((k, len(BOX_FIELDS)), dtype=np.float32)
        mask = np.zeros(k, dtype=bool)
        rel = scene.vehicles[:, :2] - scene.ego[:2]
        order = np.argsort(np.hypot(*rel.T))[:k]
        n = len(order)
        if n:
            local = rel[order] @ rot.T
            vel = scene.velocities[order] @ rot.T
            heading = np.mod(scene.vehicles[order, 2] - scene.ego[2] + np.pi, 2 * np.pi) - np.pi
            boxes[:n] = np.column_stack(
                [local, scene.vehicles[order, 3], scene.vehicles[order, 4], heading, vel]
            )
            mask[:n] = True
        return bev, boxes, mask


__all__ = [
    "BOX_FIELDS",
    "LabelConfig",
    "Scene",
    "View",
    "bev_grid",
    "camera_rig",
    "ego_to_grid",
]
