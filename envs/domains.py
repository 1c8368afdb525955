"""Domains: the simulated world (``sim``) and a second one standing for nuScenes (``real``).

A domain has two halves. Its :class:`World` changes the simulation itself (road geometry,
traffic density, driver behaviour, car footprints); its :class:`Rendering` changes only how
sensors see a state (palette, camera intrinsics, sensor noise). A paired observation renders
one simulator state through two renderings, so a model trained in ``real`` can be fed ``sim``
observations of the same shapes, as in the paper's real -> sim cases.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Palette:
    """Grayscale intensity (0-255) of each thing a camera sees."""

    background: int
    road: int
    marking: int
    vehicle: int


@dataclass(frozen=True)
class Rendering:
    palette: Palette
    camera_range_scale: float
    """Focal-length change: the metres a camera covers, relative to the suite's ``range_m``."""
    pixel_noise_std: float
    """Gaussian noise added to camera pixels, in intensity units."""
    lidar_range_noise_m: float
    """Gaussian noise on each LiDAR return, in metres."""
    lidar_dropout: float
    """Probability that a LiDAR beam returns nothing."""


@dataclass(frozen=True)
class World:
    extra_lanes: int
    """Lanes added to the scenario's main road."""
    merge_lengths: tuple[float, float, float, float]
    """Merge road sections (before, converging, parallel, after), in metres."""
    density: float
    """Traffic density multiplier on the scenario's vehicle counts."""
    speed_offset: float
    """Added to the desired speed of every other vehicle, m/s."""
    time_wanted_s: float
    """IDM desired time gap of other drivers."""
    politeness: float
    """MOBIL politeness of other drivers."""
    vehicle_length_m: float
    """Footprint of the other vehicles (highway-env's default car is 5 x 2 m)."""
    vehicle_width_m: float


@dataclass(frozen=True)
class Domain:
    name: str
    world: World
    rendering: Rendering


DOMAINS: dict[str, Domain] = {
    "sim": Domain(
        name="sim",
        world=World(
            extra_lanes=0,
            merge_lengths=(150.0, 80.0, 80.0, 150.0),
            density=1.0,
            speed_offset=0.0,
            time_wanted_s=1.5,
            politeness=0.0,
            vehicle_length_m=5.0,
            vehicle_width_m=2.0,
        ),
        rendering=Rendering(
            palette=Palette(background=0, road=96, marking=255, vehicle=176),
            camera_range_scale=1.0,
            pixel_noise_std=0.0,
            lidar_range_noise_m=0.02,
            lidar_dropout=0.0,
        ),
    ),
    "real": Domain(
        name="real",
        world=World(
            extra_lanes=1,
            merge_lengths=(120.0, 60.0, 70.0, 200.0),
            density=1.3,
            speed_offset=-3.0,
            time_wanted_s=1.1,
            politeness=0.3,
            vehicle_length_m=5.6,
            vehicle_width_m=2.2,
        ),
        rendering=Rendering(
            palette=Palette(background=40, road=128, marking=200, vehicle=240),
            camera_range_scale=0.85,
            pixel_noise_std=12.0,
            lidar_range_noise_m=0.3,
            lidar_dropout=0.1,
        ),
    ),
}
"""The domains, by name."""


def get_domain(name: str | Domain) -> Domain:
    """The domain called ``name`` (a :class:`Domain` passes through)."""
    if isinstance(name, Domain):
        return name
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; valid domains: {sorted(DOMAINS)}")
    return DOMAINS[name]
