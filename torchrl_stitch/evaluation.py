"""Closed-loop evaluation: drive routes with a policy and score them."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from torchrl_stitch.envs import EVAL_ROUTES, ROUTE_KEY, make_env, route_state
from torchrl_stitch.envs.drivers import driver_policy, get_driver
from torchrl_stitch.metrics import RouteResult, driving_score


class RouteMismatch(RuntimeError):
    """The env drove another route than the one requested."""


def drive_route(env: EnvBase, policy: Callable | None, route_seed: int) -> RouteResult:
    """Drive one route (``env`` may be a ``TransformedEnv`` over a ``DrivingEnv``).

    Raises :class:`RouteMismatch` if the route the env reports driving is not ``route_seed``:
    a result is only ever labelled with the route that produced it."""
    scenario, max_steps = env.scenario, env.max_route_steps
    start = env.reset(route_state(route_seed), set_state=True)
    driven = int(start[ROUTE_KEY])
    if driven != route_seed:
        raise RouteMismatch(f"asked for route {route_seed}, the env drove route {driven}: the "
                            f"reset's {ROUTE_KEY} did not reach the simulator through {env}")
    with torch.no_grad():
        rollout = env.rollout(
            max_steps, policy, tensordict=start, auto_reset=False, break_when_any_done=True
        )
    info = rollout["next", "info"]
    progress = torch.cat([start["info", "progress_m"].reshape(1), info["progress_m"]])
    advance = progress.diff()
    return RouteResult(
        route_seed=route_seed,
        route_length_m=scenario.route_length_m,
        completed_m=float(progress[-1]),
        collisions=int(info["collision"].any()),
        timed_out=bool(rollout["next", "truncated"][-1]),
        outside_lane_m=float(advance[info["offroad"]].sum()),
        ego_speed=float(info["ego_speed"].mean()),
        traffic_speed=float(info["traffic_speed"].mean()),
    )


def evaluate_routes(
    env: EnvBase,
    policy: Callable | None,
    route_seeds: Sequence[int] = EVAL_ROUTES,
    desc: str = "routes",
) -> list[RouteResult]:
    """Drive every route of ``route_seeds`` in order."""
    return [drive_route(env, policy, s) for s in tqdm(route_seeds, desc=desc, leave=False)]


def evaluate_drivers(
    names: Sequence[str],
    route_seeds: Sequence[int] = EVAL_ROUTES,
    seed: int = 0,
    **env_kwargs,
) -> dict[str, dict]:
    """Driving score of each reference driver on ``route_seeds``.

    ``env_kwargs`` go to :func:`make_env` (scenario, action, ...); sensors are switched off
    because no reference driver reads them.
    """
    drivers = [get_driver(n) for n in names]
    scores = {}
    for driver in drivers:
        torch.manual_seed(seed)
        env = make_env(
            **env_kwargs, labels=False, modality="lidar", ego=driver.ego,
            cruise_speed=driver.cruise_speed, privileged=driver.privileged,
        )
        env.set_seed(seed)
        results = evaluate_routes(env, driver_policy(driver, env.action_spec), route_seeds,
                                  desc=driver.name)
        scores[driver.name] = driving_score(results)
        env.close()
    return scores
