"""The privileged experts: IDM / MOBIL decisions on hand-made states, and whole routes."""

import numpy as np
import pytest
import torch

from torchrl_stitch.envs import EVAL_ROUTES, make_env
from torchrl_stitch.envs.experts import (
    FASTER,
    IDLE,
    LANE_LEFT,
    LANE_RIGHT,
    SLOWER,
    ExpertParams,
    ExpertPolicy,
    continuous_expert_action,
    discrete_expert_action,
    expert_decision,
    idm_acceleration,
)
from torchrl_stitch.envs.privileged import EGO_FEATURES, NEIGHBOURS, VEHICLE_FEATURES
from torchrl_stitch.envs.scenarios import ACCELERATION_RANGE_MS2
from torchrl_stitch.evaluation import evaluate_routes
from torchrl_stitch.metrics import driving_score

P = ExpertParams()


def ego(speed=20.0, target=20.0, lane=1, lanes=2, lateral=0.0, heading=0.0, target_lane=None):
    values = {
        "speed": speed,
        "target_speed": target,
        "lane": lane,
        "target_lane": lane if target_lane is None else target_lane,
        "lateral_m": lateral,
        "heading": heading,
        "lanes_left": lane,
        "lanes_right": lanes - 1 - lane,
    }
    return np.array([values[f] for f in EGO_FEATURES], dtype=np.float32)


def cars(*rows):
    """Rows of (dx, dy, vx): cars relative to the ego, padded to NEIGHBOURS."""
    out = np.zeros((NEIGHBOURS, len(VEHICLE_FEATURES)), dtype=np.float32)
    for i, (dx, dy, vx) in enumerate(rows):
        out[i] = (1.0, dx, dy, vx, 0.0)
    return out


def test_idm_speeds_up_on_a_free_road_and_brakes_behind_a_slow_car():
    assert idm_acceleration(20.0, 30.0, None, P) > 0
    assert idm_acceleration(30.0, 30.0, None, P) == pytest.approx(0.0)
    assert idm_acceleration(20.0, 30.0, (15.0, 8.0), P) < -P.dec_comfort
    far = idm_acceleration(20.0, 30.0, (200.0, 20.0), P)
    assert far == pytest.approx(idm_acceleration(20.0, 30.0, None, P), abs=0.1)


def test_mobil_overtakes_a_slow_leader_through_a_free_lane():
    state = ego(lane=1), cars((30.0, 0.0, 8.0))  # slow leader ahead, left lane free
    assert expert_decision(*state, P)[0] == -1
    assert discrete_expert_action(*state, P) == LANE_LEFT
    right = ego(lane=0), cars((30.0, 0.0, 8.0))
    assert discrete_expert_action(*right, P) == LANE_RIGHT


def test_mobil_waits_when_the_target_lane_is_unsafe():
    blocked = cars((30.0, 0.0, 8.0), (-5.0, -4.0, 25.0))  # a fast car just behind, left
    lane, acc = expert_decision(ego(lane=1), blocked, P)
    assert lane == 0 and acc < 0
    assert discrete_expert_action(ego(lane=1), blocked, P) == SLOWER


def test_speed_actions_follow_idm():
    assert discrete_expert_action(ego(speed=20.0, target=20.0), cars(), P) == FASTER
    cruising = ego(speed=30.0, target=30.0)
    assert discrete_expert_action(cruising, cars(), P) == IDLE
    # mid lane change: no new lane decision, speed only
    changing = ego(lane=1, target_lane=0)
    assert discrete_expert_action(changing, cars((30.0, 0.0, 8.0)), P) not in (
        LANE_LEFT,
        LANE_RIGHT,
    )


def test_an_overshoot_past_the_last_lane_steers_back_not_on():
    # in the right lane, 1.5 m right of its centre and heading further right: no lane there
    overshot = ego(lane=1, lateral=1.5, heading=0.1), cars()
    assert expert_decision(*overshot, P)[0] == 0
    assert continuous_expert_action(*overshot, P)[1] < 0  # steers left, back to the centre
    # the same drift with a lane to the right is a change under way: it goes on
    changing = ego(lane=0, lateral=1.5, heading=0.1), cars()
    assert expert_decision(*changing, P)[0] == 1


def test_the_continuous_expert_commands_the_discrete_experts_speed():
    # near its desired speed on a free road IDM accelerates gently; both experts aim at
    # speed + acc * horizon, the continuous one through highway-env's speed gain (1 / 0.6 s)
    free = ego(speed=31.0, target=30.0), cars()
    acc = expert_decision(*free, P)[1]
    low, high = ACCELERATION_RANGE_MS2
    command = low + (continuous_expert_action(*free, P)[0] + 1.0) / 2.0 * (high - low)
    assert 0.0 < command < high
    assert command == pytest.approx(acc * P.speed_horizon_s / 0.6, rel=1e-5)


@pytest.mark.parametrize("action", ["discrete", "continuous"])
def test_the_expert_drives_routes_through_the_env_actions(action):
    env = make_env(scenario="merge", action=action, labels=False, modality="lidar", privileged=True)
    score = driving_score(evaluate_routes(env, ExpertPolicy(action), EVAL_ROUTES[:3]))
    assert score["rc"]["mean"] > 95.0 and sum(r["collisions"] for r in score["routes"]) == 0


def test_expert_noise_draws_one_driver_per_route_and_needs_the_privileged_state():
    policy = ExpertPolicy("discrete", noise=1.0)
    assert policy._params(3) == policy._params(3) != policy._params(4)
    with pytest.raises(KeyError, match="privileged=True"):
        policy(make_env(labels=False, modality="lidar").reset())
    with pytest.raises(ValueError, match="noise"):
        ExpertPolicy("discrete", noise=2.0)


def test_the_expert_acts_on_a_batch():
    env = make_env(labels=False, modality="lidar", privileged=True)
    td = torch.stack([env.reset(), env.reset()])
    out = ExpertPolicy("discrete")(td)
    assert out["action"].shape == (2, 5) and out["action"].sum(-1).eq(1).all()
