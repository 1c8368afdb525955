"""Driving scenarios on highway-env, with routes that test perception.

On plain ``merge-v0`` / ``highway-fast-v0`` a blind driver keeping its lane scores as well as
the scripted IDM/MOBIL driver, so a broken perception would cost nothing. Here every route puts
a slower leader in the ego's lane, surrounds it with flowing traffic in the other lanes (and
cars merging from the ramp), and gives it a time limit: a fixed-speed lane keeper either rear
-ends the leader or runs out of time, while a driver that sees the traffic overtakes.

Routes are seeds. ``eval`` routes are a fixed list disjoint from every training seed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.highway_env import HighwayEnvFast
from highway_env.envs.merge_env import MergeGenericEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from .domains import World

EVAL_ROUTES: tuple[int, ...] = tuple(range(1_000_000, 1_000_100))
"""The fixed evaluation routes (100 seeds) a stack's final DS is measured on; training routes
are drawn below ``TRAIN_ROUTE_LIMIT``."""
VALIDATION_ROUTES: tuple[int, ...] = tuple(range(1_000_100, 1_000_200))
"""The fixed validation routes (100 seeds, disjoint from the training and the evaluation
routes): learning curves drive their first ones (``preset.sac.train.eval_routes``), and model
selection picks a curve point by them, so it never sees a route the final DS is measured on."""
TRAIN_ROUTE_LIMIT = 1_000_000
ROUTES = ("train", "eval")
PRUNE_BEHIND_M = 60.0


@dataclass(frozen=True)
class Scenario:
    """A road, its traffic, and the route the ego must drive."""

    name: str
    lanes_count: int
    """Lanes of the main road (a domain may add some)."""
    route_length_m: float
    """Route completion is the distance driven along the road over this length."""
    time_limit_s: float
    """A route not completed by then ends as a timeout."""
    ego_start_m: float
    ego_speeds: tuple[float, ...]
    """Initial ego speed, drawn per route (m/s)."""
    traffic_gap_m: tuple[float, float]
    """Bumper-to-bumper gap between consecutive cars of a lane, drawn uniformly (at density 1)."""
    traffic_speed: tuple[float, float]
    """Desired speed of the flowing traffic (m/s)."""
    leader_ahead_m: tuple[float, float]
    """Where the slower leader in the ego's lane starts, ahead of the ego."""
    leader_speed: tuple[float, float]
    merging_vehicles: int
    """Cars entering from the ramp (merge only)."""
    simulation_frequency: int
    """Simulation steps a second (5 Hz, as ``highway-fast-v0``: twice the speed of 10 Hz, and
    the experts drive as well)."""
    traffic_lane_changes: bool = False
    """Whether the flowing traffic changes lanes (the ramp's cars always merge). highway-env's
    MOBIL misjudges a car alongside, so lane-changing traffic sideswipes a careful ego."""


SCENARIOS: dict[str, Scenario] = {
    "merge": Scenario(
        name="merge",
        lanes_count=2,
        route_length_m=300.0,
        time_limit_s=19.0,
        ego_start_m=40.0,
        ego_speeds=(20.0, 25.0),
        traffic_gap_m=(20.0, 50.0),
        traffic_speed=(22.0, 27.0),
        leader_ahead_m=(50.0, 100.0),
        leader_speed=(4.0, 7.0),
        merging_vehicles=2,
        simulation_frequency=5,
    ),
    "highway": Scenario(
        name="highway",
        lanes_count=3,
        route_length_m=400.0,
        time_limit_s=20.0,
        ego_start_m=100.0,
        ego_speeds=(20.0, 25.0),
        traffic_gap_m=(40.0, 80.0),
        traffic_speed=(22.0, 28.0),
        leader_ahead_m=(45.0, 120.0),
        leader_speed=(10.0, 15.0),
        merging_vehicles=0,
        simulation_frequency=5,
    ),
}
"""The scenarios, by name: ``merge`` is the headline (a ~300 m route with a merge into dense
traffic, as the paper's EnterActorFlow route), ``highway`` a multi-lane straight road.

On ``merge`` a lane keeper must follow a 4-7 m/s leader, and the lane it must change into
carries dense traffic, so no blind plan drives it well (``python
benchmarks/route_tightness.py`` measures that; the CHANGELOG says how the route was tuned)."""


def train_routes(seed: int, count: int) -> list[int]:
    """The first ``count`` training routes of the sequence seeded by ``seed``."""
    return np.random.default_rng(seed).integers(TRAIN_ROUTE_LIMIT, size=count).tolist()


def get_scenario(name: str | Scenario) -> Scenario:
    if isinstance(name, Scenario):
        return name
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {sorted(SCENARIOS)}")
    return SCENARIOS[name]


class _NoObservation(ObservationType):
    """highway-env computes an observation every step; ours are rendered elsewhere."""

    def space(self):
        return spaces.Discrete(1)

    def observe(self):
        return 0


class _RouteTraffic:
    """Mixin: our own spawning, no highway-env reward, observation or termination (the
    :class:`~torchrl_stitch.envs.DrivingEnv` defines those). It also sidesteps highway-env's
    ``action in [0, 2]`` reward term that crashes ``merge`` on continuous actions. As in
    ``highway-fast-v0``, only the ego checks collisions."""

    config: dict
    road: Road

    def define_spaces(self) -> None:
        self.observation_type = _NoObservation(self)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def _reward(self, action) -> float:
        return 0.0

    def _rewards(self, action) -> dict:
        return {}

    def _info(self, obs, action=None) -> dict:
        return {}

    def _is_terminated(self) -> bool:
        return False

    def _is_truncated(self) -> bool:
        return False

    def prune_behind(self, distance_m: float = PRUNE_BEHIND_M) -> None:
        """Drop cars so far behind the ego that they can no longer reach it: the simulation
        cost grows with the square of the number of cars."""
        x = self.vehicle.position[0] - distance_m
        self.road.vehicles = [v for v in self.road.vehicles if v.position[0] >= x]

    def _new_car(self, lane, x: float, speed: float, kind: type = IDMVehicle) -> IDMVehicle:
        cfg = self.config
        car = kind(
            self.road, lane.position(x, 0.0), lane.heading_at(x), speed=speed, target_speed=speed
        )
        car.randomize_behavior()
        car.TIME_WANTED = cfg["time_wanted_s"]
        car.POLITENESS = cfg["politeness"]
        car.LENGTH, car.WIDTH = cfg["vehicle_size"]
        car.DISTANCE_WANTED = 5.0 + car.LENGTH
        car.diagonal = float(np.hypot(car.LENGTH, car.WIDTH))
        car.check_collisions = cfg["others_collide"]
        car.enable_lane_change = cfg["traffic_lane_changes"]
        self.road.vehicles.append(car)
        return car

    def _spawn_route_traffic(self, lanes: list) -> None:
        """Ego, flowing traffic in every lane, and a slower leader ahead in the ego's lane with
        nothing in between."""
        cfg, rng = self.config, self.np_random
        density = cfg["density"]
        ego_lane_id = int(rng.integers(len(lanes)))
        ego_x = cfg["ego_start_m"]
        ego_lane = lanes[ego_lane_id]
        ego = self.action_type.vehicle_class(
            self.road,
            ego_lane.position(ego_x, 0.0),
            ego_lane.heading_at(ego_x),
            speed=float(rng.choice(cfg["ego_speeds"])),
        )
        self.road.vehicles.append(ego)
        self.vehicle = ego
        speed_lo, speed_hi = np.add(cfg["traffic_speed"], cfg["speed_offset"])
        gap_lo, gap_hi = np.divide(cfg["traffic_gap_m"], density)
        x_end = ego_x + cfg["route_length_m"] + 40.0
        leader_x = ego_x + rng.uniform(*cfg["leader_ahead_m"])
        for lane_id, lane in enumerate(lanes):
            x = ego_x - 40.0 + rng.uniform(0, gap_hi)
            while x < x_end:
                # the ego's lane is free from 20 m behind it to past the leader: traffic
                # braking hard for the leader would rear-end-trap anyone behind it
                if lane_id != ego_lane_id or not ego_x - 20.0 < x < leader_x + 15.0:
                    self._new_car(lane, x, rng.uniform(speed_lo, speed_hi))
                x += cfg["vehicle_size"][0] + rng.uniform(gap_lo, gap_hi)
        self._new_car(ego_lane, leader_x, rng.uniform(*cfg["leader_speed"]))


TARGET_SPEEDS_MS = tuple(float(v) for v in range(0, 31, 5))
"""The discrete action space: highway-env's meta-actions move between these target speeds."""
ACCELERATION_RANGE_MS2 = (-5.0, 5.0)
"""The continuous action space's acceleration, m/s^2 (highway-env's default is +-5)."""
STEERING_RANGE_RAD = float(np.deg2rad(8.0))
"""The continuous action space's steering bound (either side), rad."""
SPEED_RANGE_MS = (0.0, 32.0)
"""The continuous action space's speed limits, m/s."""


def routes_digest() -> str:
    """A hash of what a route seed drives: every scenario's definition, every domain's world
    and the eval / validation route lists. It joins the keys of the stages that drive routes
    (datasets, downstream runs; the rest read their outputs), so tightening a route makes the
    cached datasets and everything built on them stale. Code is not hashed: the spawning code,
    nor the action spaces (``TARGET_SPEEDS_MS``, ``ACCELERATION_RANGE_MS2``, ...)."""
    from .domains import DOMAINS

    payload = {
        "scenarios": {name: dataclasses.asdict(s) for name, s in sorted(SCENARIOS.items())},
        "worlds": {name: dataclasses.asdict(d.world) for name, d in sorted(DOMAINS.items())},
        "eval": list(EVAL_ROUTES),
        "validation": list(VALIDATION_ROUTES),
        "train_limit": TRAIN_ROUTE_LIMIT,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def vary_scenario(scenario: str | Scenario, overrides: dict) -> Scenario:
    """``scenario`` with some of its fields replaced (a tighter route to try, for example
    ``{"leader_speed": (4.0, 7.0)}``); it keeps its name, so its road is the same. Lists
    become tuples, as the fields' ranges are."""
    base = get_scenario(scenario)
    fields = {f.name for f in dataclasses.fields(Scenario)} - {"name"}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown scenario field(s) {unknown} for {base.name!r}; valid fields: {sorted(fields)}"
        )
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return dataclasses.replace(base, **values)


def _route_config(scenario: Scenario, world: World, action: str) -> dict:
    if action == "discrete":
        action_cfg = {"type": "DiscreteMetaAction", "target_speeds": list(TARGET_SPEEDS_MS)}
        policy_frequency = 1
    else:
        action_cfg = {
            "type": "ContinuousAction",
            "acceleration_range": list(ACCELERATION_RANGE_MS2),
            "steering_range": [-STEERING_RANGE_RAD, STEERING_RANGE_RAD],
            "speed_range": list(SPEED_RANGE_MS),
        }
        policy_frequency = 5
    return {
        "action": action_cfg,
        "simulation_frequency": scenario.simulation_frequency,
        "policy_frequency": policy_frequency,
        "lanes_count": scenario.lanes_count + world.extra_lanes,
        "ego_start_m": scenario.ego_start_m,
        "ego_speeds": scenario.ego_speeds,
        "route_length_m": scenario.route_length_m,
        "traffic_gap_m": scenario.traffic_gap_m,
        "traffic_speed": scenario.traffic_speed,
        "leader_ahead_m": scenario.leader_ahead_m,
        "leader_speed": scenario.leader_speed,
        "merging_vehicles": scenario.merging_vehicles,
        "density": world.density,
        "speed_offset": world.speed_offset,
        "time_wanted_s": world.time_wanted_s,
        "politeness": world.politeness,
        "vehicle_size": (world.vehicle_length_m, world.vehicle_width_m),
        "others_collide": False,
        "traffic_lane_changes": scenario.traffic_lane_changes,
    }


class RampVehicle(IDMVehicle):
    """A car from the ramp: it changes lanes (MOBIL) only to leave the merge lane, then keeps
    to the main road's right lane like the rest of the traffic."""

    def act(self, action=None):
        _, _, lane_id = self.lane_index
        self.enable_lane_change = lane_id >= self.road.network.lanes_count_main
        super().act(action)


class RouteMergeEnv(_RouteTraffic, MergeGenericEnv):
    """``merge-v0`` geometry (via highway-env's generic merge) with a route and dense traffic."""

    def _make_vehicles(self) -> None:
        network = self.road.network
        network.lanes_count_main = self.config["lanes_count"]
        self._spawn_route_traffic(
            [network.get_lane(("a", "b", i)) for i in range(self.config["lanes_count"])]
        )
        rng, cfg = self.np_random, self.config
        ramp = self.road.network.get_lane(("j", "k", 0))
        x = rng.uniform(40.0, 70.0)
        for _ in range(cfg["merging_vehicles"]):
            car = self._new_car(ramp, x, rng.uniform(18.0, 24.0), kind=RampVehicle)
            car.target_speed = 26.0 + cfg["speed_offset"]
            x += cfg["vehicle_size"][0] + rng.uniform(12.0, 30.0)


class RouteHighwayEnv(_RouteTraffic, HighwayEnvFast):
    """``highway-fast-v0`` (5 Hz simulation) with a route and a slower leader."""

    def _create_road(self) -> None:
        cfg = self.config
        length = cfg["ego_start_m"] + cfg["route_length_m"] + 400.0
        self.road = Road(
            network=RoadNetwork.straight_road_network(
                cfg["lanes_count"], length=length, speed_limit=30
            ),
            np_random=self.np_random,
            record_history=False,
        )

    def _create_vehicles(self) -> None:
        self._spawn_route_traffic(
            [self.road.network.get_lane(("0", "1", i)) for i in range(self.config["lanes_count"])]
        )
        self.controlled_vehicles = [self.vehicle]


def make_simulator(scenario: Scenario, world: World, action: str, render: bool = False):
    """The highway-env simulator of ``scenario`` in ``world`` for ``action`` control
    (``render``: highway-env's own top view, offscreen, for videos)."""
    config = _route_config(scenario, world, action)
    mode = "rgb_array" if render else None
    if render:  # a view wide enough to see the merge ahead, the ego a third from the left
        config.update(
            screen_width=900, screen_height=220, scaling=4.0, centering_position=[0.3, 0.5]
        )
    if scenario.name == "merge":
        before, converge, parallel, after = world.merge_lengths
        config.update(
            before_merge_length=before,
            converge_merge_length=converge,
            parallel_merge_length=parallel,
            after_merge_length=after,
        )
        sim = RouteMergeEnv(config=config, render_mode=mode)
    else:
        sim = RouteHighwayEnv(config=config, render_mode=mode)
    utils.update_config(sim.config, config)
    return sim
