"""Reference drivers on fixed evaluation routes: the expert drives, blind drivers do not."""

import pytest

from torchrl_stitch.envs import EVAL_ROUTES, make_env
from torchrl_stitch.envs.drivers import DRIVERS, driver_policy, get_driver
from torchrl_stitch.evaluation import drive_route, evaluate_drivers


def test_expert_completes_a_route_a_fast_blind_driver_crashes():
    scores = evaluate_drivers(["expert", "cruise25"], EVAL_ROUTES[:1], scenario="merge")
    expert, blind = scores["expert"]["routes"][0], scores["cruise25"]["routes"][0]
    assert expert["rc"] == 100.0 and expert["collisions"] == 0
    assert blind["collisions"] == 1 and blind["ds"] < 60.0


def test_route_result_matches_the_rollout():
    driver = get_driver("cruise20")
    env = make_env(ego=driver.ego, cruise_speed=driver.cruise_speed, labels=False, modality="lidar")
    r = drive_route(env, driver_policy(driver, env.action_spec), EVAL_ROUTES[1])
    assert r.route_seed == EVAL_ROUTES[1]
    assert 0.0 < r.completed_m <= r.route_length_m == 300.0
    assert r.ego_speed == pytest.approx(20.0, abs=2.0)


def test_unknown_driver():
    with pytest.raises(ValueError, match="valid drivers"):
        get_driver("ghost")
    assert set(DRIVERS) >= {"expert", "idle", "random"}


def test_a_recorded_route_is_an_animated_gif_of_every_step(tmp_path):
    from PIL import Image

    from torchrl_stitch.evaluation import record_routes, route_frames, write_gif

    env = make_env(labels=False, modality="lidar", render=True)
    idle = driver_policy(get_driver("idle"), env.action_spec)
    frames, result = route_frames(env, idle, EVAL_ROUTES[0], "idle")
    steps = 1 + int(round(result.completed_m > 0))  # at least the reset and one step
    assert len(frames) >= steps and frames[0].ndim == 3 and frames[0].dtype.name == "uint8"
    gif = record_routes(tmp_path / "idle.gif", env, idle, [EVAL_ROUTES[0]], "idle")
    assert Image.open(gif).n_frames == len(frames)
    both = Image.open(write_gif(tmp_path / "two.gif", [frames, frames[:2]]))
    assert both.size == (frames[0].shape[1], 2 * frames[0].shape[0])
    with pytest.raises(RuntimeError, match="render=True"):
        make_env(labels=False, modality="lidar").render()


def test_a_lane_change_plan_changes_lane_at_its_second():
    from torchrl_stitch.envs.experts import IDLE, LANE_LEFT

    driver = get_driver("left_at_1s")
    assert driver.blind and driver.plan == (IDLE, LANE_LEFT, IDLE)
    env = make_env(labels=False, modality="lidar")
    target_lanes = []

    def on_step(e, td):
        target_lanes.append(e.simulator.vehicle.target_lane_index[2])

    drive_route(env, driver_policy(driver, env.action_spec), EVAL_ROUTES[2], on_step=on_step)
    start = target_lanes[0]
    # reset, then the first decision (IDLE) keeps the lane, the second changes it (or, from
    # the left lane, cannot), and it is kept from then on
    assert target_lanes[1] == start
    assert len(set(target_lanes[2:])) == 1 and target_lanes[2] == max(start - 1, 0)
