"""``DrivingEnv``: a highway-env route as a TorchRL environment with multi-sensor observations.

Output keys (single view)::

    ("sensors", "cameras")   uint8 (n_cameras, frame_stack, H, W)   if the modality has cameras
    ("sensors", "lidar")     uint8 (1, G, G)                        if the modality has LiDAR
    ("labels", "bev")        uint8 (S, S) classes of ``BEV_CLASSES``  if labels are on
    ("labels", "boxes")      float32 (K, 7) ``BOX_FIELDS`` in the ego frame
    ("labels", "boxes_mask") bool (K,)
    ("info", ...)            route bookkeeping: route_seed, progress, collision, offroad, ...
    ("privileged", ...)      the true kinematics of the ego and its nearest cars, if
                             ``privileged`` (see :mod:`~torchrl_stitch.envs.privileged`)

With a pair (``pair_suite`` and/or ``pair_domain``) the same simulator state is rendered twice,
under ``("pair", "a", ...)`` (this env's suite and domain) and ``("pair", "b", ...)`` (the pair's),
each holding its own ``"sensors"`` and ``"labels"``: the paper's paired distribution ``D_pair``.

Reward (for learning, documented so that SAC neither spins nor stops):
``10 * (metres of route progress this step) / route_length`` - 5 on a collision - 5 on leaving
the road. A whole route is worth 10; standing still earns nothing; both infractions end the route.

Choosing the route: TorchRL's deterministic reset. The route being driven,
``("info", "route_seed")`` (:data:`ROUTE_KEY`), is the env's state (in ``state_spec`` as well as
in ``observation_spec``), so ``env.reset(route_state(r), set_state=True)`` drives route ``r``
through any stack of transforms (``TransformedEnv`` forwards state entries to the base env) and
in ``SerialEnv`` / ``ParallelEnv``. Without ``set_state=True``, and on every auto-reset of a
rollout or a collector, the entry is ignored, as TorchRL specifies: ``routes="train"`` draws a
fresh training route from the env's seed and ``routes="eval"`` cycles through
:data:`EVAL_ROUTES` in order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from .domains import get_domain
from .privileged import privileged_spec, privileged_state
from .raster import RoadRaster
from .scenarios import EVAL_ROUTES, ROUTES, TRAIN_ROUTE_LIMIT, get_scenario, make_simulator
from .sensors import LabelConfig, Scene, View
from .suites import check_modality, get_suite

ACTIONS = ("discrete", "continuous")
"""``discrete``: highway-env's meta-actions (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER), one
decision a second. ``continuous``: (acceleration, steering) in [-1, 1]^2 at 5 Hz, steering
limited to +-8 degrees."""
EGO_DRIVERS = ("agent", "idm", "cruise")
"""Who drives the ego: ``agent`` follows the actions; ``idm`` hands it to highway-env's IDM/MOBIL
controller (the scripted expert; actions are ignored); ``cruise`` keeps its lane at
``cruise_speed`` blind to other cars (actions are ignored)."""

PROGRESS_REWARD = 10.0
"""Reward of a whole route's progress (paid per metre driven along it)."""
OFFROAD_PENALTY = 5.0
"""Reward lost on leaving the road."""
TTC_HORIZON_S = 2.0
"""Time to collision below which ``DrivingEnv(ttc_penalty=...)`` charges for closing in."""
REWARD_SETTINGS = {"collision_penalty": 5.0, "ttc_penalty": 0.0}
"""The training reward's settings (``DrivingEnv`` arguments, ``preset.sac.env`` keys) and their
defaults: reward lost on a collision, and per second closing in on a car (see
``DrivingEnv``)."""
EXPERT_IDM = {
    "target_speed": 30.0,
    "TIME_WANTED": 1.0,
    "POLITENESS": 0.0,
    "LANE_CHANGE_MIN_ACC_GAIN": 0.1,
    "LANE_CHANGE_MAX_BRAKING_IMPOSED": 5.0,
}
"""IDM/MOBIL parameters of the scripted expert: highway-env's controller, set assertive."""
TRAFFIC_RADIUS_M = 50.0
"""Other vehicles this close count as the ego's surrounding traffic (minimum-speed metric)."""

ROUTE_KEY = ("info", "route_seed")
"""The route being driven: an observation, and the state a deterministic reset sets."""

INFO_DTYPES = {
    "route_seed": torch.int64,
    "progress_m": torch.float32,
    "progress": torch.float32,
    "time_s": torch.float32,
    "ego_speed": torch.float32,
    "traffic_speed": torch.float32,
    "collision": torch.bool,
    "static_collision": torch.bool,
    "offroad": torch.bool,
    "route_complete": torch.bool,
}
"""The ``("info", ...)`` entries of every step: route bookkeeping for the driving score."""


def action_spec_for(action: str, device: str | torch.device = "cpu"):
    """The action spec of the ``action`` interface: highway-env's five meta-actions (one-hot)
    or (acceleration, steering) in [-1, 1]."""
    _check("action", action, ACTIONS)
    if action == "discrete":
        return OneHot(5, device=device)
    return Bounded(-1.0, 1.0, shape=(2,), device=device)


def route_state(route_seed: int | Sequence[int]) -> TensorDict:
    """The reset input that picks a route (a list of seeds for a batched env):
    ``env.reset(route_state(r), set_state=True)``."""
    seed = torch.as_tensor(route_seed, dtype=torch.int64)
    return TensorDict({ROUTE_KEY: seed}, batch_size=seed.shape)


def _check(name: str, value, valid) -> None:
    if value not in valid:
        raise ValueError(f"unknown {name} {value!r}; valid {name}s: {list(valid)}")


class DrivingEnv(EnvBase):
    """One route at a time of a highway-env scenario, observed by a sensor suite.

    Args:
        scenario: ``"merge"`` or ``"highway"`` (see :data:`SCENARIOS`).
        suite: sensor suite name (see :data:`SUITES`).
        modality: ``"fused"``, ``"camera"`` or ``"lidar"``.
        domain: ``"sim"`` or ``"real"`` (see :data:`DOMAINS`): the world and the rendering.
        action: ``"discrete"`` or ``"continuous"``.
        routes: ``"train"`` (random training routes) or ``"eval"`` (the fixed evaluation list).
        seed: seeds the route draws (and the order of eval routes).
        pair_suite / pair_domain / pair_modality: render a second side ``b`` of every state.
        labels: a :class:`LabelConfig`, ``True`` for the default one, ``False`` for none.
        privileged: also emit the true state (``("privileged", "ego" | "vehicles")``).
        render: make :meth:`render` return highway-env's top view (for videos).
        ego: who drives (see :data:`EGO_DRIVERS`); ``cruise_speed`` for ``ego="cruise"``.
        expert_noise: in [0, 1], for ``ego="idm"``: each route draws a less ideal expert (lower
            desired speed, other time gap, some politeness), a behaviour policy for datasets.
        collision_penalty: reward lost on a collision (the route's whole progress is worth
            :data:`PROGRESS_REWARD`); a training recipe's choice, the metrics ignore it.
        ttc_penalty: reward lost per second spent closing in on a car at a time to collision
            of 0 (:func:`time_to_collision`), falling linearly to none at
            :data:`TTC_HORIZON_S`; 0 (the default) charges nothing. A recipe's choice too.
        device: where the output tensors live.
    """

    batch_locked = True
    _supports_set_state = True  # reset(route_state(r), set_state=True) drives route r

    def __init__(
        self,
        scenario: str = "merge",
        suite: str = "suite1",
        modality: str = "fused",
        domain: str = "sim",
        action: str = "discrete",
        routes: str = "train",
        seed: int | None = None,
        pair_suite: str | None = None,
        pair_domain: str | None = None,
        pair_modality: str | None = None,
        labels: LabelConfig | bool = True,
        privileged: bool = False,
        render: bool = False,
        ego: str = "agent",
        cruise_speed: float = 20.0,
        expert_noise: float = 0.0,
        collision_penalty: float = REWARD_SETTINGS["collision_penalty"],
        ttc_penalty: float = REWARD_SETTINGS["ttc_penalty"],
        device: str | torch.device = "cpu",
    ):
        self.scenario = get_scenario(scenario)
        self.domain = get_domain(domain)
        _check("action", action, ACTIONS)
        _check("routes value", routes, ROUTES)
        _check("ego driver", ego, EGO_DRIVERS)
        if cruise_speed <= 0:
            raise ValueError(f"cruise_speed must be positive, got {cruise_speed}")
        if not 0.0 <= expert_noise <= 1.0:
            raise ValueError(f"expert_noise must be in [0, 1], got {expert_noise}")
        for name, value in (("collision_penalty", collision_penalty), ("ttc_penalty", ttc_penalty)):
            if value < 0:
                raise ValueError(f"{name} is reward lost, >= 0; got {value}")
        check_modality(modality)
        label_cfg = LabelConfig() if labels is True else (labels or None)
        super().__init__(device=device, batch_size=())
        self.action_kind, self.routes, self.ego_driver = action, routes, ego
        self.privileged = bool(privileged)
        self.cruise_speed, self.expert_noise = float(cruise_speed), float(expert_noise)
        self.collision_penalty, self.ttc_penalty = float(collision_penalty), float(ttc_penalty)
        self._sim = make_simulator(self.scenario, self.domain.world, action, render=render)
        self._road_raster: RoadRaster | None = None
        self._view_rng = np.random.default_rng(0)
        views = {
            "a": View(get_suite(suite), modality, self.domain.rendering, label_cfg, self._view_rng)
        }
        self.paired = pair_suite is not None or pair_domain is not None
        if self.paired:
            views["b"] = View(
                get_suite(pair_suite or suite),
                check_modality(pair_modality or modality),
                get_domain(pair_domain or domain).rendering,
                label_cfg,
                self._view_rng,
            )
        elif pair_modality is not None:
            raise ValueError("pair_modality needs pair_suite or pair_domain")
        self._views = views
        self._make_specs()
        self._rng = np.random.default_rng(seed)
        self._eval_cursor = 0 if seed is None else int(seed) % len(EVAL_ROUTES)
        self._route_seed = -1
        self._progress_m = 0.0

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        if self.paired:
            obs = Composite(pair=Composite({k: v.spec() for k, v in self._views.items()}))
        else:
            obs = self._views["a"].spec()
        if self.privileged:
            obs["privileged"] = privileged_spec()
        obs["info"] = Composite(
            {
                k: Categorical(2, shape=(), dtype=dt)
                if dt == torch.bool
                else Unbounded(shape=(), dtype=dt)
                for k, dt in INFO_DTYPES.items()
            }
        )
        self.observation_spec = obs.to(self.device)
        self.action_spec = action_spec_for(self.action_kind, self.device)
        self.state_spec = Composite(
            info=Composite(route_seed=Unbounded(shape=(), dtype=torch.int64)), device=self.device
        )
        self.reward_spec = Unbounded(shape=(1,), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        ).to(self.device)

    @property
    def simulator(self):
        """highway-env's env underneath, to read the true state (stepping it is the env's job)."""
        return self._sim

    @property
    def max_route_steps(self) -> int:
        """Env steps a route can last (its time limit at the decision frequency), plus one."""
        return int(round(self.scenario.time_limit_s * self._sim.config["policy_frequency"])) + 1

    # -------------------------------------------------------------- TorchRL API
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._eval_cursor = 0 if seed is None else int(seed) % len(EVAL_ROUTES)

    def _next_route(self) -> int:
        if self.routes == "eval":
            seed = EVAL_ROUTES[self._eval_cursor % len(EVAL_ROUTES)]
            self._eval_cursor += 1
            return seed
        return int(self._rng.integers(TRAIN_ROUTE_LIMIT))

    def _reset(
        self, tensordict: TensorDictBase | None = None, set_state: bool = False, **kwargs
    ) -> TensorDictBase:
        if set_state and tensordict is not None and ROUTE_KEY in tensordict.keys(True):
            route_seed = int(tensordict[ROUTE_KEY])
        else:
            route_seed = self._next_route()
        self._route_seed = route_seed
        self._sim.reset(seed=route_seed)
        self._take_over_ego()
        self._x_start = float(self._sim.vehicle.position[0])
        self._progress_m = 0.0
        if self._road_raster is None:  # the road is the same for every route of this env
            x_end = self._x_start + self.scenario.route_length_m
            self._road_raster = RoadRaster(self._sim.road.network, (0.0, x_end))
        self._view_rng.bit_generator.state = np.random.default_rng(route_seed).bit_generator.state
        out = self._observe(reset=True)
        out.update(self._info(collision=False, offroad=False, complete=False, static=False))
        return out.to(self.device) if self.device != torch.device("cpu") else out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"]
        crashed_before = {id(o) for o in self._sim.road.objects if o.crashed}
        if self.action_kind == "discrete":
            self._sim.step(int(action.long().argmax()))
        else:
            self._sim.step(action.detach().cpu().numpy().astype(np.float64))
        self._sim.prune_behind()
        ego = self._sim.vehicle
        length = self.scenario.route_length_m
        progress_m = float(np.clip(ego.position[0] - self._x_start, 0.0, length))
        collision, offroad = bool(ego.crashed), not ego.on_road
        # a crash into the static layout: an object of the road crashed in this very step (an
        # obstacle the ego runs into is marked crashed with it, highway-env's RoadObject)
        static = collision and any(
            o.crashed and id(o) not in crashed_before for o in self._sim.road.objects
        )
        complete = progress_m >= length
        reward = PROGRESS_REWARD * (progress_m - self._progress_m) / length
        reward -= self.collision_penalty * collision + OFFROAD_PENALTY * offroad
        self._progress_m = progress_m
        terminated = collision or offroad or complete
        truncated = not terminated and self._sim.time >= self.scenario.time_limit_s - 1e-6
        out = self._observe(reset=False)
        if self.ttc_penalty and not collision:
            closeness = max(0.0, 1.0 - time_to_collision(self._last_scene) / TTC_HORIZON_S)
            reward -= self.ttc_penalty * closeness / self._sim.config["policy_frequency"]
        out.update(self._info(collision, offroad, complete, static))
        out["reward"] = torch.tensor([reward], dtype=torch.float32)
        out["terminated"] = torch.tensor([terminated])
        out["truncated"] = torch.tensor([truncated])
        out["done"] = torch.tensor([terminated or truncated])
        return out.to(self.device) if self.device != torch.device("cpu") else out

    def render(self) -> np.ndarray:
        """highway-env's top view of the current state, (H, W, 3) uint8 (``render=True``)."""
        if self._sim.render_mode is None:
            raise RuntimeError("make the env with render=True to render it")
        return self._sim.render()

    # -------------------------------------------------------------- internals
    def _take_over_ego(self) -> None:
        if self.ego_driver == "agent":
            return
        sim, old = self._sim, self._sim.vehicle
        if self.ego_driver == "idm":
            new = IDMVehicle(
                old.road,
                old.position,
                old.heading,
                old.speed,
                target_lane_index=old.lane_index,
                route=getattr(old, "route", None),
            )
            for name, value in EXPERT_IDM.items():
                setattr(new, name, value)
            if self.expert_noise > 0:
                rng, noise = np.random.default_rng([self._route_seed, 1]), self.expert_noise
                new.target_speed -= rng.uniform(0.0, 10.0 * noise)
                new.TIME_WANTED *= rng.uniform(1.0 - 0.4 * noise, 1.0 + noise)
                new.POLITENESS = rng.uniform(0.0, noise)
        else:
            new = CruiseVehicle(
                old.road, old.position, old.heading, old.speed, target_speed=self.cruise_speed
            )
        sim.road.vehicles[sim.road.vehicles.index(old)] = new
        sim.vehicle = new
        sim.controlled_vehicles = [new]

    def _scene(self) -> Scene:
        road, ego = self._sim.road, self._sim.vehicle
        others = [v for v in road.vehicles if v is not ego]

        def boxes(objs):
            return np.array(
                [[o.position[0], o.position[1], o.heading, o.LENGTH, o.WIDTH] for o in objs],
                dtype=np.float64,
            ).reshape(-1, 5)

        return Scene(
            ego=boxes([ego])[0],
            ego_velocity=np.asarray(ego.velocity, dtype=np.float64),
            vehicles=boxes(others),
            velocities=np.array([v.velocity for v in others], dtype=np.float64).reshape(-1, 2),
            obstacles=boxes([o for o in road.objects if o.solid]),
        )

    def _observe(self, reset: bool) -> TensorDict:
        scene = self._scene()
        self._last_scene = scene
        rendered = {k: v.observe(scene, self._road_raster, reset) for k, v in self._views.items()}
        out = TensorDict({"pair": rendered}) if self.paired else rendered["a"]
        if self.privileged:
            out["privileged"] = privileged_state(self._sim, self._sim.config["lanes_count"])
        return out

    def _info(self, collision: bool, offroad: bool, complete: bool, static: bool) -> TensorDict:
        scene, ego = self._last_scene, self._sim.vehicle
        near = np.hypot(*(scene.vehicles[:, :2] - scene.ego[:2]).T) <= TRAFFIC_RADIUS_M
        speeds = np.hypot(*scene.velocities[near].T)
        traffic = float(speeds.mean()) if len(speeds) else float(ego.speed)
        values = {
            "route_seed": self._route_seed,
            "progress_m": self._progress_m,
            "progress": self._progress_m / self.scenario.route_length_m,
            "time_s": float(self._sim.time),
            "ego_speed": float(ego.speed),
            "traffic_speed": traffic,
            "collision": collision,
            "static_collision": static,
            "offroad": offroad,
            "route_complete": complete,
        }
        return TensorDict(
            {"info": {k: torch.tensor(values[k], dtype=dt) for k, dt in INFO_DTYPES.items()}}
        )


def time_to_collision(scene: Scene) -> float:
    """Seconds until the ego's box meets the nearest car ahead or behind that overlaps it
    sideways, at the current longitudinal speeds (``inf`` when no such car closes in)."""
    ego, others = scene.ego, scene.vehicles
    dx, dy = others[:, 0] - ego[0], others[:, 1] - ego[1]
    in_line = np.abs(dy) < (ego[4] + others[:, 4]) / 2
    gap = np.abs(dx) - (ego[3] + others[:, 3]) / 2
    closing = (scene.ego_velocity[0] - scene.velocities[:, 0]) * np.sign(dx)
    closing_in = in_line & (closing > 0)
    if not closing_in.any():
        return float("inf")
    return float((np.maximum(gap[closing_in], 0.0) / closing[closing_in]).min())


class CruiseVehicle(ControlledVehicle):
    """Keeps its lane and its target speed, blind to everything else (and to the actions)."""

    def act(self, action=None):
        super().act(None)


def make_env(
    scenario: str = "merge",
    suite: str = "suite1",
    modality: str = "fused",
    domain: str = "sim",
    seed: int | None = None,
    device: str | torch.device = "cpu",
    **kwargs,
) -> DrivingEnv:
    """A TorchRL environment of ``scenario`` observed by ``suite`` / ``modality`` in ``domain``.

    Extra keyword arguments go to :class:`DrivingEnv` (``action``, ``routes``, ``pair_suite``,
    ``pair_domain``, ``pair_modality``, ``labels``, ``privileged``, ``render``, ``ego``,
    ``cruise_speed``, ``expert_noise``, ``collision_penalty``, ``ttc_penalty``).
    """
    return DrivingEnv(
        scenario=scenario,
        suite=suite,
        modality=modality,
        domain=domain,
        seed=seed,
        device=device,
        **kwargs,
    )
