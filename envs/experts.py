"""The privileged experts: IDM/MOBIL decisions from the true state, sent as the env's actions.

Both experts read ``("privileged", "ego" | "vehicles")`` (see :mod:`.privileged`) and write
``"action"`` in the env's own action space, so what a dataset or a demonstration records is
exactly what drove the car:

- discrete: one of highway-env's meta-actions a second (LANE_LEFT, IDLE, LANE_RIGHT, FASTER,
  SLOWER), chosen as MOBIL (lane) and IDM (speed) would, then mapped onto the target speed the
  meta-action sets;
- continuous: (acceleration, steering) at 5 Hz, the same speed command as the discrete
  expert's (highway-env's speed controller towards where IDM would be in two seconds) and
  highway-env's lane-keeping cascade (lateral position -> heading -> steering).

The Intelligent Driver Model and MOBIL follow highway-env's ``IDMVehicle`` (same formulas and
constants, set assertive); distances are between car centres, so the minimum gap ``s0``
includes a car length.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import OneHot

from .privileged import EGO_FEATURES, LANE_WIDTH_M, VEHICLE_FEATURES
from .scenarios import ACCELERATION_RANGE_MS2, STEERING_RANGE_RAD, TARGET_SPEEDS_MS

E = {name: i for i, name in enumerate(EGO_FEATURES)}
V = {name: i for i, name in enumerate(VEHICLE_FEATURES)}
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
"""highway-env's ``DiscreteMetaAction`` indices."""
OCCUPY_M = 3.0
"""A car whose centre is closer than this to a lane's centre line occupies that lane (a car
changing lanes occupies both)."""


@dataclass(frozen=True)
class ExpertParams:
    """IDM / MOBIL parameters (highway-env's names in brackets)."""

    desired_speed: float = 33.0
    """Free-road speed [target_speed], m/s."""
    time_gap_s: float = 0.8
    """Desired time headway [TIME_WANTED]."""
    min_gap_m: float = 10.0
    """Desired centre-to-centre distance at standstill [DISTANCE_WANTED]."""
    acc_max: float = 4.0
    """[COMFORT_ACC_MAX], m/s^2."""
    dec_comfort: float = 5.0
    """[-COMFORT_ACC_MIN], m/s^2."""
    delta: float = 4.0
    """Free-road exponent [DELTA]."""
    politeness: float = 0.0
    """[POLITENESS]: weight of the followers' gain in the lane-change incentive."""
    min_gain: float = 0.1
    """Acceleration gain a lane change must bring [LANE_CHANGE_MIN_ACC_GAIN], m/s^2."""
    max_braking_imposed: float = 4.0
    """A lane change is unsafe if it makes the new follower, or the ego, brake harder than
    this [LANE_CHANGE_MAX_BRAKING_IMPOSED], m/s^2."""
    others_time_gap_s: float = 1.5
    """The headway assumed for the other cars (highway-env's default IDM), to predict how a
    new follower reacts."""
    speed_horizon_s: float = 2.0
    """Both experts steer the speed towards where IDM would take it in this long (the discrete
    one picks the nearest target speed)."""

    def perturbed(self, rng: np.random.Generator, noise: float) -> ExpertParams:
        """A less ideal driver (lower speed, other headway, some politeness), ``noise`` in
        [0, 1] scaling how far from this one."""
        return replace(
            self,
            desired_speed=self.desired_speed - rng.uniform(0.0, 8.0 * noise),
            time_gap_s=self.time_gap_s * rng.uniform(1.0 - 0.3 * noise, 1.0 + noise),
            politeness=rng.uniform(0.0, noise),
            min_gain=self.min_gain + rng.uniform(0.0, noise),
        )


def idm_acceleration(
    speed: float, desired_speed: float, front: tuple[float, float] | None, p: ExpertParams
) -> float:
    """IDM acceleration at ``speed`` behind ``front`` = (distance, speed), or on a free road."""
    acc = p.acc_max * (1.0 - (max(speed, 0.0) / max(desired_speed, 1e-3)) ** p.delta)
    if front is not None:
        distance, front_speed = front
        gap = (
            p.min_gap_m
            + speed * p.time_gap_s
            + speed * (speed - front_speed) / (2.0 * np.sqrt(p.acc_max * p.dec_comfort))
        )
        acc -= p.acc_max * (max(gap, 0.0) / max(distance, 1e-3)) ** 2
    return float(acc)


def _lane_neighbours(ego: np.ndarray, cars: np.ndarray, offset: int):
    """(front, rear) of lane ``lane + offset`` as (distance, speed) pairs (``None`` if free);
    ``cars`` are the present vehicle rows."""
    centre = offset * LANE_WIDTH_M - ego[E["lateral_m"]]
    inside = np.abs(cars[:, V["dy"]] - centre) < OCCUPY_M
    ahead, behind = inside & (cars[:, V["dx"]] >= 0), inside & (cars[:, V["dx"]] < 0)
    front = rear = None
    if ahead.any():
        i = np.flatnonzero(ahead)[np.argmin(cars[ahead, V["dx"]])]
        front = (float(cars[i, V["dx"]]), float(cars[i, V["vx"]]))
    if behind.any():
        i = np.flatnonzero(behind)[np.argmax(cars[behind, V["dx"]])]
        rear = (float(-cars[i, V["dx"]]), float(cars[i, V["vx"]]))
    return front, rear


def expert_decision(ego: np.ndarray, vehicles: np.ndarray, p: ExpertParams) -> tuple[int, float]:
    """MOBIL's lane (offset -1, 0 or +1) and IDM's acceleration in it, from the true state."""
    cars = vehicles[vehicles[:, V["present"]] > 0.5]
    speed = float(ego[E["speed"]])
    front, rear = _lane_neighbours(ego, cars, 0)
    acc_here = idm_acceleration(speed, p.desired_speed, front, p)
    best, best_gain, best_acc = 0, p.min_gain, acc_here
    heading_to = int(ego[E["target_lane"]] - ego[E["lane"]])
    lateral = float(ego[E["lateral_m"]])
    drift = int(np.sign(lateral))
    room = ego[E["lanes_right"]] if drift > 0 else ego[E["lanes_left"]]
    if heading_to == 0 and abs(lateral) > 1.0 and lateral * ego[E["heading"]] > 0 and room >= 1:
        heading_to = drift  # drifting away from its lane towards another: a change under way
    if heading_to != 0 or abs(lateral) > 1.0:  # changing lanes: finish first
        front_there, _ = _lane_neighbours(ego, cars, heading_to or int(np.sign(lateral)))
        acc_there = idm_acceleration(speed, p.desired_speed, front_there, p)
        return heading_to, min(acc_here, acc_there)
    for offset, room in ((-1, ego[E["lanes_left"]]), (1, ego[E["lanes_right"]])):
        if room < 1:
            continue
        new_front, new_rear = _lane_neighbours(ego, cars, offset)
        acc_there = idm_acceleration(speed, p.desired_speed, new_front, p)
        if acc_there < -p.max_braking_imposed:
            continue
        follower_gain = 0.0
        if new_rear is not None:  # the new follower, behind the ego: free term ~ 0
            distance, rear_speed = new_rear
            follower_acc = idm_acceleration(
                rear_speed,
                rear_speed,
                (distance, speed),
                replace(p, time_gap_s=p.others_time_gap_s),
            )
            if follower_acc < -p.max_braking_imposed:
                continue
            follower_gain = follower_acc
        gain = acc_there - acc_here + p.politeness * follower_gain
        if gain > best_gain:
            best, best_gain, best_acc = offset, gain, acc_there
    if best != 0:
        # never leave the lane faster than the new lane allows
        best_acc = min(best_acc, acc_here)
    return best, best_acc


def discrete_expert_action(ego: np.ndarray, vehicles: np.ndarray, p: ExpertParams) -> int:
    """The meta-action for this second: a lane change if MOBIL wants one, else the speed
    action whose target speed is nearest to where IDM wants to be in one second."""
    lane, acc = expert_decision(ego, vehicles, p)
    if lane != 0 and ego[E["target_lane"]] == ego[E["lane"]]:
        return LANE_LEFT if lane < 0 else LANE_RIGHT
    speed, target = float(ego[E["speed"]]), float(ego[E["target_speed"]])
    speeds, step = TARGET_SPEEDS_MS, TARGET_SPEEDS_MS[1] - TARGET_SPEEDS_MS[0]
    wanted = float(np.clip(speed + acc * p.speed_horizon_s, speeds[0], speeds[-1]))
    index = int(np.clip(np.round((speed - speeds[0]) / step), 0, len(speeds) - 1))
    options = {
        IDLE: target,
        FASTER: speeds[min(index + 1, len(speeds) - 1)],
        SLOWER: speeds[max(index - 1, 0)],
    }
    return min(options, key=lambda a: (abs(options[a] - wanted), a != IDLE))


KP_A, KP_LATERAL, KP_HEADING, HALF_LENGTH_M = 1 / 0.6, 1 / 0.6, 1 / 0.2, 2.5
"""highway-env's ``ControlledVehicle`` speed and steering gains and half car length."""


def continuous_expert_action(ego: np.ndarray, vehicles: np.ndarray, p: ExpertParams) -> np.ndarray:
    """(acceleration, steering) in [-1, 1]^2: the discrete expert's speed command made
    continuous (highway-env's speed controller ``KP_A`` towards where IDM would be in
    ``speed_horizon_s``), and highway-env's steering cascade towards the centre of MOBIL's
    lane."""
    lane, idm_acc = expert_decision(ego, vehicles, p)
    acc = KP_A * idm_acc * p.speed_horizon_s
    speed = max(float(ego[E["speed"]]), 1.0)
    lateral = float(ego[E["lateral_m"]]) - lane * LANE_WIDTH_M  # offset from the target lane
    heading_cmd = np.arcsin(np.clip(-KP_LATERAL * lateral / speed, -1.0, 1.0))
    heading_ref = np.clip(heading_cmd, -np.pi / 4, np.pi / 4)
    yaw_rate = KP_HEADING * (heading_ref - float(ego[E["heading"]]))
    slip = np.arcsin(np.clip(HALF_LENGTH_M / speed * yaw_rate, -1.0, 1.0))
    steering = np.arctan(2 * np.tan(slip))
    low, high = ACCELERATION_RANGE_MS2
    return np.array(
        [
            np.clip(2.0 * (acc - low) / (high - low) - 1.0, -1.0, 1.0),
            np.clip(steering / STEERING_RANGE_RAD, -1.0, 1.0),
        ],
        dtype=np.float32,
    )


class ExpertPolicy:
    """A TorchRL policy: the privileged expert acting in the env's action space.

    Args:
        action: ``"discrete"`` (writes a one-hot meta-action) or ``"continuous"``.
        noise: in [0, 1]; each route (``("info", "route_seed")``) draws a less ideal driver
            (:meth:`ExpertParams.perturbed`), a behaviour policy for datasets. 0: the expert.
        params: the unperturbed driver.

    Reads ``("privileged", "ego" | "vehicles")``: build the env with ``privileged=True``.
    """

    def __init__(self, action: str, noise: float = 0.0, params: ExpertParams | None = None):
        if action not in ("discrete", "continuous"):
            raise ValueError(f"unknown action {action!r}; valid: ['discrete', 'continuous']")
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise must be in [0, 1], got {noise}")
        self.action, self.noise, self.params = action, float(noise), params or ExpertParams()
        self._route_params: dict[int, ExpertParams] = {}

    @classmethod
    def for_spec(cls, action_spec, noise: float = 0.0) -> ExpertPolicy:
        """The expert for an env's action spec (one-hot: discrete, else continuous)."""
        return cls("discrete" if isinstance(action_spec, OneHot) else "continuous", noise)

    def _params(self, route_seed: int) -> ExpertParams:
        if self.noise == 0.0:
            return self.params
        if route_seed not in self._route_params:
            rng = np.random.default_rng([route_seed, 2])
            self._route_params = {route_seed: self.params.perturbed(rng, self.noise)}
        return self._route_params[route_seed]

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if ("privileged", "ego") not in tensordict.keys(True):
            raise KeyError(
                "ExpertPolicy reads ('privileged', 'ego'/'vehicles'): make the env "
                "with privileged=True"
            )
        ego = tensordict["privileged", "ego"].reshape(-1, len(EGO_FEATURES)).cpu().numpy()
        vehicles = tensordict["privileged", "vehicles"]
        vehicles = vehicles.reshape(-1, *vehicles.shape[-2:]).cpu().numpy()
        routes = tensordict["info", "route_seed"].reshape(-1).tolist()
        if self.action == "discrete":
            index = [
                discrete_expert_action(e, v, self._params(r))
                for e, v, r in zip(ego, vehicles, routes, strict=True)
            ]
            out = torch.nn.functional.one_hot(torch.tensor(index), 5).bool()
        else:
            out = torch.from_numpy(
                np.stack(
                    [
                        continuous_expert_action(e, v, self._params(r))
                        for e, v, r in zip(ego, vehicles, routes, strict=True)
                    ]
                )
            )
        return tensordict.set(
            "action", out.reshape(*tensordict.shape, -1).to(tensordict["privileged", "ego"].device)
        )
