"""Sensor suites: the cameras and the LiDAR a perception model reads, defined once.

Coordinates follow highway-env (and CARLA): in the ego frame ``x`` points forward, ``y`` points
to the right, and a positive yaw turns right. Poses are metres and degrees relative to the
centre of the ego vehicle.

``suite1`` mirrors the paper's CARLA 1 rig (4 cameras of 120 degrees + LiDAR, Table 7) and
``suite2`` its CARLA 2 / nuScenes-like rig (6 cameras of 70 / 110 degrees at other poses + LiDAR,
Table 8). A camera here is a rendered top-down grayscale view of what lies inside its field of
view; the LiDAR is a ray-cast scan rasterised into an ego-centred BEV grid.
"""

from __future__ import annotations

from dataclasses import dataclass

MODALITIES = ("fused", "camera", "lidar")
"""What a suite emits: both sensor kinds, the cameras only, or the LiDAR only."""


@dataclass(frozen=True)
class Camera:
    """One top-down camera.

    The image covers ``[0, range_m]`` ahead of the camera (top row farthest) and
    ``range_m * sin(min(fov/2, 90 deg))`` to either side; pixels outside the angular field of
    view or beyond ``range_m`` are black.
    """

    name: str
    x: float
    y: float
    yaw_deg: float
    fov_deg: float
    range_m: float


@dataclass(frozen=True)
class Lidar:
    """A 360 degree scan of ``beams`` rays returning the distance to the nearest vehicle or
    obstacle (as highway-env's ``LidarObservation``), rasterised in an ego-centred BEV grid of
    ``grid x grid`` cells over ``+-extent_m`` (hit cells 255, observed free space 64, unseen 0)."""

    x: float
    y: float
    beams: int
    range_m: float
    grid: int = 64
    extent_m: float = 27.5


@dataclass(frozen=True)
class Suite:
    """A named sensor rig. All cameras of a suite share one resolution and frame stack, so they
    are emitted as one ``uint8`` tensor of shape ``(n_cameras, frame_stack, height, width)``."""

    name: str
    cameras: tuple[Camera, ...]
    camera_height: int
    camera_width: int
    frame_stack: int
    lidar: Lidar

    def __post_init__(self):
        if not self.cameras:
            raise ValueError(f"suite {self.name!r} has no camera")
        for field in ("camera_height", "camera_width", "frame_stack"):
            if getattr(self, field) <= 0:
                raise ValueError(f"suite {self.name!r}: {field} must be positive")
        if self.lidar.beams <= 0 or self.lidar.range_m <= 0:
            raise ValueError(f"suite {self.name!r}: LiDAR beams and range must be positive")

    @property
    def camera_shape(self) -> tuple[int, int, int, int]:
        return (len(self.cameras), self.frame_stack, self.camera_height, self.camera_width)

    @property
    def lidar_shape(self) -> tuple[int, int, int]:
        return (1, self.lidar.grid, self.lidar.grid)

    def sensor_keys(self, modality: str) -> tuple[str, ...]:
        """The keys under ``"sensors"`` that this suite emits for ``modality``."""
        check_modality(modality)
        return {"fused": ("cameras", "lidar"), "camera": ("cameras",), "lidar": ("lidar",)}[
            modality
        ]


SUITES: dict[str, Suite] = {
    "suite1": Suite(
        name="suite1",
        cameras=(
            Camera("front", 0.2, 0.0, 0.0, 120.0, 30.0),
            Camera("left", -0.1, -0.4, -90.0, 120.0, 30.0),
            Camera("right", -0.1, 0.4, 90.0, 120.0, 30.0),
            Camera("back", -0.5, 0.0, 180.0, 120.0, 30.0),
        ),
        camera_height=48,  # 4:3, as CARLA 1's 640x480
        camera_width=64,
        frame_stack=1,
        lidar=Lidar(x=0.0, y=0.0, beams=128, range_m=40.0),
    ),
    "suite2": Suite(
        name="suite2",
        cameras=(
            Camera("front", 1.45, 0.0, 0.0, 70.0, 35.0),
            Camera("front_left", 1.20, -0.55, -55.0, 70.0, 35.0),
            Camera("front_right", 1.20, 0.55, 55.0, 70.0, 35.0),
            Camera("back_left", -1.10, -0.55, -110.0, 70.0, 35.0),
            Camera("back_right", -1.10, 0.55, 110.0, 70.0, 35.0),
            Camera("back", -1.35, 0.0, 180.0, 110.0, 35.0),
        ),
        camera_height=36,  # 16:9, as CARLA 2's 800x450
        camera_width=64,
        frame_stack=2,
        lidar=Lidar(x=0.0, y=0.0, beams=96, range_m=50.0),
    ),
}
"""The sensor suites, by name."""


def check_modality(modality: str) -> str:
    if modality not in MODALITIES:
        raise ValueError(f"unknown modality {modality!r}; valid modalities: {list(MODALITIES)}")
    return modality


def get_suite(name: str | Suite) -> Suite:
    """The suite called ``name`` (a :class:`Suite` passes through)."""
    if isinstance(name, Suite):
        return name
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; valid suites: {sorted(SUITES)}")
    return SUITES[name]
