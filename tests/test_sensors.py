"""Sensors and labels on hand-placed scenes: pixels, boxes and LiDAR returns land where they
should."""

import numpy as np
import pytest
from highway_env.road.road import RoadNetwork

from torchrl_stitch.envs import DOMAINS, SUITES, LabelConfig
from torchrl_stitch.envs.raster import DRIVABLE, EGO, MARKING, VEHICLE, RoadRaster, cast_rays
from torchrl_stitch.envs.sensors import LIDAR_HIT, Scene, View, ego_to_grid


@pytest.fixture(scope="module")
def road():
    # two 4 m lanes along x: y in [-2, 2] and [2, 6], outer lines continuous, centre striped
    return RoadRaster(RoadNetwork.straight_road_network(2, length=400.0), (0.0, 400.0))


def scene(ego, cars=(), velocities=None):
    cars = np.array(cars, dtype=float).reshape(-1, 5)
    vel = np.zeros((len(cars), 2)) if velocities is None else np.asarray(velocities, float)
    return Scene(
        ego=np.array(ego, float),
        ego_velocity=np.zeros(2),
        vehicles=cars,
        velocities=vel,
        obstacles=np.zeros((0, 5)),
    )


def view(suite="suite1", modality="fused", domain="sim"):
    return View(
        SUITES[suite], modality, DOMAINS[domain].rendering, LabelConfig(), np.random.default_rng(0)
    )


def test_road_raster_classes(road):
    pts = np.array([[100.0, 0.0], [100.0, 4.0], [100.0, -2.0], [100.0, 20.0]])
    assert road.sample(pts).tolist() == [DRIVABLE, DRIVABLE, MARKING, 0]


@pytest.mark.parametrize("heading", [0.0, np.pi / 2, -2.0])
def test_car_at_known_offset_lands_on_its_bev_pixels_and_box(road, heading):
    c, s = np.cos(heading), np.sin(heading)
    ego_xy = np.array([100.0, 0.0])
    offset = np.array([10.0, 4.0])  # 10 m ahead, 4 m to the right, in the ego frame
    car_xy = ego_xy + offset[0] * np.array([c, s]) + offset[1] * np.array([-s, c])
    world_velocity = np.array([[3.0 * c, 3.0 * s]])  # 3 m/s along the ego heading
    td = view().observe(
        scene([*ego_xy, heading, 5.0, 2.0], [[*car_xy, heading, 5.0, 2.0]], world_velocity),
        road,
        reset=True,
    )
    bev = td["labels", "bev"].numpy()
    cfg = LabelConfig()
    row, col = ego_to_grid(offset, cfg.bev_size, cfg.bev_extent_m)
    assert bev[row, col] == VEHICLE
    r0, c0 = ego_to_grid(np.zeros(2), cfg.bev_size, cfg.bev_extent_m)
    assert bev[r0, c0] == EGO
    assert (bev == VEHICLE).sum() == pytest.approx(5.0 * 2.0 / (2 * 27.5 / 64) ** 2, rel=0.35)
    box = td["labels", "boxes"][0].numpy()
    np.testing.assert_allclose(box, [10.0, 4.0, 5.0, 2.0, 0.0, 3.0, 0.0], atol=1e-5)
    assert td["labels", "boxes_mask"].tolist() == [True] + [False] * 7


def test_boxes_are_the_nearest_vehicles(road):
    cars = [[100.0 + d, 0.0, 0.0, 5.0, 2.0] for d in (40.0, -15.0, 25.0)]
    td = view().observe(scene([100.0, 0.0, 0.0, 5.0, 2.0], cars), road, reset=True)
    assert td["labels", "boxes"][:3, 0].tolist() == [-15.0, 25.0, 40.0]


def test_cameras_see_only_inside_their_field_of_view(road):
    v = view()
    td = v.observe(scene([100.0, 0.0, 0.0, 5.0, 2.0], [[115.0, 0.0, 0.0, 5.0, 2.0]]), road, True)
    cams = td["sensors", "cameras"][:, 0].numpy()  # (4, H, W): front, left, right, back
    vehicle = DOMAINS["sim"].rendering.palette.vehicle
    assert (cams[0] == vehicle).any()
    assert not (cams[3] == vehicle).any()
    assert (cams[:, 0, 0] == 0).all()  # far corners lie outside a 120 degree view


def test_lidar_returns_the_distance_to_the_nearest_edge(road):
    dist = cast_rays(
        np.zeros(2), np.array([0.0, np.pi / 2, np.pi]), np.array([[10.0, 0.0, 0.0, 5.0, 2.0]]), 40.0
    )
    np.testing.assert_allclose(dist, [7.5, 40.0, 40.0])
    td = view(modality="lidar").observe(
        scene([100.0, 0.0, 0.0, 5.0, 2.0], [[110.0, 0.0, 0.0, 5.0, 2.0]]), road, True
    )
    grid = td["sensors", "lidar"][0].numpy()
    lidar = SUITES["suite1"].lidar
    row, col = ego_to_grid(np.array([7.6, 0.0]), lidar.grid, lidar.extent_m)
    assert grid[row, col] == LIDAR_HIT


def test_real_rendering_differs_but_keeps_shapes(road):
    s = scene([100.0, 0.0, 0.0, 5.0, 2.0], [[112.0, 4.0, 0.0, 5.0, 2.0]])
    sim = view(domain="sim").observe(s, road, True)
    real = view(domain="real").observe(s, road, True)
    for key in (("sensors", "cameras"), ("sensors", "lidar")):
        assert sim[key].shape == real[key].shape
        assert not np.array_equal(sim[key].numpy(), real[key].numpy())
    assert np.array_equal(sim["labels", "bev"].numpy(), real["labels", "bev"].numpy())
