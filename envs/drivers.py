"""Reference drivers: the privileged experts and the perception-blind baselines.

They bound what a driving score means on our routes: the expert (IDM/MOBIL on the true state,
acting through the env's own action interface) should score high, and every blind driver low,
or the routes would not test perception. The blind drivers include open-loop overtakers (a
lane change at a fixed time, then speed or none), the kind of fixed plan a policy that cannot
see (a constant latent) can still learn.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import OneHot

from .experts import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, ExpertPolicy

IDLE_ACTION = IDLE  # index of IDLE in highway-env's DiscreteMetaAction
ACTION_SOURCES = ("expert", "idle", "random", "plan")


@dataclass(frozen=True)
class Driver:
    name: str
    ego: str
    """The env's ``ego`` argument (see ``EGO_DRIVERS``): ``agent`` acts through the actions."""
    actions: str
    """``expert`` (the privileged expert), ``idle`` (always IDLE / zero controls),
    ``random`` (uniform over the action spec) or ``plan`` (the meta-actions of ``plan``)."""
    blind: bool
    """True when the driver ignores the other cars."""
    description: str
    cruise_speed: float = 20.0
    plan: tuple[int, ...] = ()
    """For ``actions="plan"``: one meta-action a second, the last one repeated (discrete)."""

    @property
    def privileged(self) -> bool:
        """Whether it reads the env's privileged state (``make_env(privileged=True)``)."""
        return self.actions == "expert"


DRIVERS: dict[str, Driver] = {
    d.name: d
    for d in (
        Driver(
            "expert",
            "agent",
            "expert",
            False,
            "IDM/MOBIL on the true state, through the env's actions",
        ),
        Driver("idm", "idm", "idle", False, "highway-env's IDM/MOBIL controller drives the ego"),
        Driver("cruise10", "cruise", "idle", True, "keeps its lane at 10 m/s", 10.0),
        Driver("cruise15", "cruise", "idle", True, "keeps its lane at 15 m/s", 15.0),
        Driver("cruise20", "cruise", "idle", True, "keeps its lane at 20 m/s", 20.0),
        Driver("cruise25", "cruise", "idle", True, "keeps its lane at 25 m/s", 25.0),
        Driver("idle", "agent", "idle", True, "always IDLE: keeps its start speed and lane"),
        Driver("random", "agent", "random", True, "uniformly random actions"),
        Driver(
            "left_fast",
            "agent",
            "plan",
            True,
            "changes lane left at once, then speeds up",
            plan=(LANE_LEFT, FASTER, FASTER, IDLE),
        ),
        Driver(
            "right_fast",
            "agent",
            "plan",
            True,
            "changes lane right at once, then speeds up",
            plan=(LANE_RIGHT, FASTER, FASTER, IDLE),
        ),
        *(
            Driver(
                f"{side}_{when}",
                "agent",
                "plan",
                True,
                f"changes lane {side} {'at once' if wait == 0 else f'after {wait} s'}, "
                "then keeps its speed",
                plan=(IDLE,) * wait + (change, IDLE),
            )
            for side, change in (("left", LANE_LEFT), ("right", LANE_RIGHT))
            for wait, when in ((0, "now"), (1, "at_1s"), (2, "at_2s"))
        ),
    )
}
"""The reference drivers, by name."""


def get_driver(name: str) -> Driver:
    if name not in DRIVERS:
        raise ValueError(f"unknown driver {name!r}; valid drivers: {list(DRIVERS)}")
    return DRIVERS[name]


class ConstantActionPolicy:
    """A TorchRL policy writing the IDLE action (discrete) or zero controls (continuous)."""

    def __init__(self, action_spec):
        action = action_spec.zero()
        if isinstance(action_spec, OneHot):
            action[IDLE_ACTION] = 1
        self.action = action

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set("action", self.action.expand(*tensordict.shape, *self.action.shape))


class PlanPolicy:
    """A TorchRL policy playing a fixed sequence of meta-actions, one a second from the route's
    start (it counts the steps from ``("info", "time_s")``), the last one repeated."""

    def __init__(self, plan: tuple[int, ...], action_spec):
        if not isinstance(action_spec, OneHot):
            raise ValueError("a planned driver plays meta-actions: use action=discrete")
        self.plan = torch.tensor(plan)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        step = tensordict["info", "time_s"].round().long().clamp(max=len(self.plan) - 1)
        return tensordict.set("action", torch.nn.functional.one_hot(self.plan[step], 5).bool())


def driver_policy(driver: Driver, action_spec, noise: float = 0.0):
    """The TorchRL policy of ``driver`` (``None`` means random actions in ``env.rollout``);
    ``noise`` perturbs the expert per route (see :class:`ExpertPolicy`)."""
    if driver.actions == "random":
        return None
    if driver.actions == "expert":
        return ExpertPolicy.for_spec(action_spec, noise)
    if driver.actions == "plan":
        return PlanPolicy(driver.plan, action_spec)
    return ConstantActionPolicy(action_spec)
