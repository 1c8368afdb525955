"""Reference drivers: the scripted expert and the perception-blind baselines.

They bound what a driving score means on our routes: the expert (highway-env's IDM/MOBIL
controller, which reads the true state) should score high, and every blind driver low, or the
routes would not test perception.
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDictBase
from torchrl.data import OneHot

IDLE_ACTION = 1  # index of IDLE in highway-env's DiscreteMetaAction


@dataclass(frozen=True)
class Driver:
    name: str
    ego: str
    """The env's ``ego`` argument (see ``EGO_DRIVERS``)."""
    actions: str
    """``idle`` (always IDLE / zero controls) or ``random`` (uniform over the action spec)."""
    blind: bool
    """True when the driver ignores the other cars."""
    description: str
    cruise_speed: float = 20.0


DRIVERS: dict[str, Driver] = {
    "expert": Driver("expert", "idm", "idle", False, "highway-env IDM/MOBIL controls the ego"),
    "cruise15": Driver("cruise15", "cruise", "idle", True, "keeps its lane at 15 m/s", 15.0),
    "cruise20": Driver("cruise20", "cruise", "idle", True, "keeps its lane at 20 m/s", 20.0),
    "cruise25": Driver("cruise25", "cruise", "idle", True, "keeps its lane at 25 m/s", 25.0),
    "idle": Driver("idle", "agent", "idle", True, "always IDLE: keeps its start speed and lane"),
    "random": Driver("random", "agent", "random", True, "uniformly random actions"),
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


def driver_policy(driver: Driver, action_spec):
    """The TorchRL policy of ``driver`` (``None`` means random actions in ``env.rollout``)."""
    return None if driver.actions == "random" else ConstantActionPolicy(action_spec)
