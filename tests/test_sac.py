"""The downstream stack and its trainer on tiny configs."""

import json
import shutil
import subprocess
import sys
import time
from functools import partial
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from torchrl_stitch.checkpoints import load_checkpoint, load_state, save_checkpoint
from torchrl_stitch.downstream import (
    TRANSITION_KEYS,
    Downstream,
    TrainSettings,
    WeightAverage,
    action_discrepancy,
    check_latent_shape,
    check_resumable,
    curve_target_ds,
    evaluate_downstream,
    load_averaged,
    load_downstream,
    load_selected,
    make_driving_env,
    parameter_hash,
    perception_weights,
    policy_outputs,
    save_downstream,
    train_downstream,
)
from torchrl_stitch.envs import EVAL_ROUTES, VALIDATION_ROUTES, DrivingEnv, action_spec_for
from torchrl_stitch.envs.driving_env import REWARD_SETTINGS
from torchrl_stitch.evaluation import RouteMismatch, drive_route
from torchrl_stitch.launcher import run_captured
from torchrl_stitch.models import PerceptionModel
from torchrl_stitch.models.downstream import DownstreamConfig
from torchrl_stitch.registry import MODELS

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = dict(
    total_frames=40,
    demo_frames=0,
    frames_per_batch=10,
    init_random_frames=10,
    batch_size=8,
    updates_per_frame=0.3,
    eval_every_frames=20,
    eval_routes=1,
    checkpoint_every_frames=20,
)


@pytest.fixture(scope="module")
def encoder_checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("perception")
    out = {}
    for name in ("m1", "m7"):
        torch.manual_seed(0)
        config = MODELS[name].config
        save_checkpoint(
            root / name,
            PerceptionModel(config).state_dict(),
            {"kind": "perception", "name": name, "config": config.to_dict()},
        )
        out[name] = root / name
    return out


def make(encoder, routes="train", **kwargs):
    return make_driving_env(encoder, None, context=2, routes=routes, **kwargs)


def downstream(env, action="discrete", compile=False):
    torch.manual_seed(0)
    config = DownstreamConfig(
        latent_shape=(32, 4, 4), action=action, context=2, d_model=16, layers=1, hidden=32
    )
    return Downstream(config, env.action_spec, compile=compile)


class KillAt:
    """A logger that kills the run once ``frames`` steps are logged."""

    def __init__(self, frames):
        self.frames = frames

    def log_scalar(self, name, value, step=None):
        if step is not None and step >= self.frames:
            raise KeyboardInterrupt


def killed_run(enc, eval_env, run_dir, settings, frames):
    """Train a fresh stack into ``run_dir`` and kill it once ``frames`` steps are logged."""
    with pytest.raises(KeyboardInterrupt):
        train_downstream(
            downstream(eval_env),
            lambda: make(enc),
            eval_env,
            run_dir,
            settings,
            {},
            logger=KillAt(frames),
        )


def test_train_resume_after_a_kill_and_reload(encoder_checkpoints, tmp_path):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    killed_run(enc, eval_env, tmp_path, TrainSettings(**SETTINGS), 30)
    ds = downstream(eval_env)
    entered = time.perf_counter()
    record = train_downstream(
        ds, lambda: make(enc), eval_env, tmp_path, TrainSettings(**SETTINGS), {}
    )
    this_process_s = time.perf_counter() - entered
    assert record["frames"] == 40 and record["updates"] > 0
    assert [p["frames"] for p in record["curve"]] == [20, 40]  # counters continued
    # the run's cost counts the killed process's work up to its checkpoint too
    parts = record["collect_s"] + record["train_s"] + record["eval_s"]
    assert record["run_s"] > this_process_s and record["run_s"] >= parts
    save_downstream(tmp_path / "downstream", ds, {"perception": str(enc)})
    loaded, meta = load_downstream(tmp_path / "downstream", eval_env.action_spec)
    assert parameter_hash(loaded) == parameter_hash(ds) and meta["perception"] == str(enc)


def test_resume_restores_the_checkpoint_exactly_and_skips_an_incomplete_one(
    encoder_checkpoints, tmp_path
):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    ds = downstream(eval_env)
    settings = TrainSettings(**{**SETTINGS, "total_frames": 20})
    train_downstream(ds, lambda: make(enc), eval_env, tmp_path, settings, {})
    trained, moments = parameter_hash(ds), ds.optim_state()
    (tmp_path / "step-000000030").mkdir()  # a checkpoint killed while being written
    (tmp_path / "step-000000030" / "state.pt").write_bytes(b"truncated")
    resumed = downstream(eval_env)
    assert parameter_hash(resumed) != trained
    record = train_downstream(resumed, lambda: make(enc), eval_env, tmp_path, settings, {})
    assert record["frames"] == 20 and parameter_hash(resumed) == trained  # weights, not counters
    for a, b in zip(
        resumed.optim_state()["sac"]["state"].values(),
        moments["sac"]["state"].values(),
        strict=True,
    ):
        assert torch.equal(a["exp_avg"], b["exp_avg"])


def test_a_resume_with_other_settings_is_refused_naming_them(encoder_checkpoints, tmp_path):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")

    def run(settings, meta):
        return train_downstream(
            downstream(eval_env), lambda: make(enc), eval_env, tmp_path, settings, meta
        )

    meta = {"scenario": "merge", **REWARD_SETTINGS}
    run(TrainSettings(**{**SETTINGS, "total_frames": 20}), meta)
    with pytest.raises(ValueError, match="batch_size: 8 in the checkpoint, 4 now"):
        run(TrainSettings(**{**SETTINGS, "batch_size": 4}), meta)
    with pytest.raises(ValueError, match="scenario: 'merge' in the checkpoint, 'highway' now"):
        run(TrainSettings(**SETTINGS), {**meta, "scenario": "highway"})
    with pytest.raises(ValueError, match="collision_penalty: 5.0 in the checkpoint, 20.0 now"):
        run(TrainSettings(**SETTINGS), {**meta, "collision_penalty": 20.0})
    record = run(TrainSettings(**SETTINGS), meta)  # a longer budget resumes
    assert record["frames"] == SETTINGS["total_frames"] > 20


def test_a_moved_perception_resumes_and_other_weights_are_refused(encoder_checkpoints, tmp_path):
    """A run resumes where its encoder checkpoint moved (a cache under another root), not
    where the checkpoint holds other weights."""
    enc = encoder_checkpoints["m1"]
    moved = tmp_path / "elsewhere" / "m1"
    moved.parent.mkdir()
    for suffix in (".safetensors", ".json"):
        shutil.copy(enc.with_name(enc.name + suffix), moved.with_name(moved.name + suffix))
    other = tmp_path / "other" / "m1"
    save_checkpoint(
        other,
        {k: v + 1.0 for k, v in load_checkpoint(enc)[0].items()},
        load_checkpoint(enc)[1],
    )

    def meta(path):
        pipeline = {"encoder": str(path), "stitcher": None}
        return {"perception": pipeline, "perception_weights": perception_weights(pipeline)}

    assert meta(moved)["perception_weights"] == meta(enc)["perception_weights"]
    assert meta(other)["perception_weights"] != meta(enc)["perception_weights"]
    assert perception_weights({"encoder": "privileged", "stitcher": None})["encoder"] == (
        "privileged"
    )
    eval_env = make(enc, "eval")
    run = tmp_path / "run"
    short = TrainSettings(**{**SETTINGS, "total_frames": 20})
    train_downstream(downstream(eval_env), lambda: make(enc), eval_env, run, short, meta(enc))
    with pytest.raises(ValueError, match="perception_weights"):
        train_downstream(downstream(eval_env), lambda: make(enc), eval_env, run, short, meta(other))
    longer = TrainSettings(**SETTINGS)
    record = train_downstream(
        downstream(eval_env), lambda: make(moved), eval_env, run, longer, meta(moved)
    )
    assert record["frames"] == 40


def test_expert_demonstrations_fill_their_own_buffer_once(encoder_checkpoints, tmp_path):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")

    def factory(**kwargs):
        return make(enc, **kwargs)

    settings = TrainSettings(**{**SETTINGS, "total_frames": 20, "demo_frames": 15})
    record = train_downstream(downstream(eval_env), factory, eval_env, tmp_path, settings, {})
    demos = TensorDict.load_memmap(tmp_path / "demos" / "data")
    assert record["demo_frames"] == 15 and demos.shape == (15,)
    assert set(demos.keys(True, True)) == set(TRANSITION_KEYS)
    # the expert's meta-actions: it speeds up and changes lanes, unlike a constant driver
    assert demos["action"].float().mean(0).max() < 1.0
    longer = TrainSettings(**{**settings.__dict__, "total_frames": 40})
    again = train_downstream(downstream(eval_env), factory, eval_env, tmp_path, longer, {})
    assert again["frames"] == 40 and again["demo_s"] == record["demo_s"]  # not collected twice
    # a process killed after the demonstrations, before its first checkpoint: the next one
    # loads them and still counts what collecting them cost
    for checkpoint in tmp_path.glob("step-*"):
        shutil.rmtree(checkpoint)
    resumed = train_downstream(downstream(eval_env), factory, eval_env, tmp_path, settings, {})
    assert resumed["demo_frames"] == 15 and resumed["demo_s"] == record["demo_s"] > 0


def test_n_step_targets_reach_sac_from_both_buffers_and_the_world_model_stays_one_step(
    encoder_checkpoints, tmp_path, monkeypatch
):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    seen = []
    update = Downstream.update

    def spy(self, batch, world_model=True, sac_batch=None):
        seen.append((batch, sac_batch))
        return update(self, batch, world_model, sac_batch)

    monkeypatch.setattr(Downstream, "update", spy)
    settings = TrainSettings(**{**SETTINGS, "total_frames": 20, "demo_frames": 15, "n_steps": 3})
    record = train_downstream(
        downstream(eval_env), lambda **kw: make(enc, **kw), eval_env, tmp_path, settings, {}
    )
    assert record["frames"] == 20 and record["updates"] == len(seen) > 0
    steps = torch.cat([view["steps_to_next_obs"] for _, view in seen]).flatten()
    n_demo = settings.batch_size // 2
    assert steps.max() == 3 and set(steps.tolist()) <= {1.0, 2.0, 3.0}
    for batch, view in seen:  # the same transitions, demonstrations first
        assert torch.equal(view["context"], batch["context"])
        assert torch.equal(view["action"], batch["action"])
        assert "steps_to_next_obs" not in batch.keys()  # the world model's: one step
        one = view["steps_to_next_obs"] == 1
        assert torch.equal(view["next", "z"][one.squeeze(-1)], batch["next", "z"][one.squeeze(-1)])
    assert any((view["steps_to_next_obs"][:n_demo] > 1).any() for _, view in seen)
    with pytest.raises(ValueError, match="n_steps must be an integer >= 1"):
        TrainSettings(total_frames=10, n_steps=0)
    with pytest.raises(ValueError, match="2 collector workers interleave"):
        TrainSettings(total_frames=10, n_steps=3, num_workers=2)
    with pytest.raises(ValueError, match="n_steps: 1 in the checkpoint, 3 now"):
        check_resumable({"n_steps": 1}, {"n_steps": 3}, tmp_path)


def test_a_finished_run_extends_with_its_replay_buffer(encoder_checkpoints, tmp_path):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    ds = downstream(eval_env)
    train_downstream(ds, lambda: make(enc), eval_env, tmp_path, TrainSettings(**SETTINGS), {})
    longer = TrainSettings(**{**SETTINGS, "total_frames": 60})
    record = train_downstream(
        downstream(eval_env), lambda: make(enc), eval_env, tmp_path, longer, {}
    )
    assert record["frames"] == 60 and record["buffer_capacity"] == 60
    assert [p["frames"] for p in record["curve"]] == [20, 40, 60]


@pytest.mark.parametrize(
    ("curve_ds", "selected", "kill_at"),
    [([50.0, 80.0, 30.0], 40, 50), ([50.0, 80.0, 80.0], 60, None)],
    ids=["best-then-worse-through-a-kill", "a-tie-keeps-the-later"],
)
def test_model_selection_keeps_the_best_validation_point(
    encoder_checkpoints, tmp_path, monkeypatch, curve_ds, selected, kill_at
):
    """The curve evaluations drive validation routes only; the run's result is the weights
    of the best one (a killed run resumes with the best kept by its checkpoint)."""
    import torchrl_stitch.downstream.loop as sac

    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    driven, weights = [], {}  # per curve point: the routes and the weights evaluated

    def scripted(ds, env, routes, desc="eval"):
        driven.append(list(routes))
        frames = 20 * len(driven)
        weights[frames] = parameter_hash(ds)
        return {"ds": {"mean": curve_ds[len(driven) - 1]}, "rc": {"mean": 100.0}}

    monkeypatch.setattr(sac, "evaluate_downstream", scripted)
    settings = TrainSettings(**{**SETTINGS, "total_frames": 60, "keep_best": True})
    if kill_at is not None:
        killed_run(enc, eval_env, tmp_path, settings, kill_at)
    ds = downstream(eval_env)
    record = train_downstream(ds, lambda: make(enc), eval_env, tmp_path, settings, {})
    last = parameter_hash(ds)
    assert driven == [list(VALIDATION_ROUTES[:1])] * 3
    assert record["selected"]["frames"] == selected == load_selected(ds, tmp_path)["frames"]
    assert parameter_hash(ds) == weights[selected]
    assert (parameter_hash(ds) == last) == (selected == 60)


def test_weight_average_moves_towards_the_live_weights_and_deploys_in_a_block():
    ds = downstream(SimpleNamespace(action_spec=action_spec_for("discrete")))
    average = WeightAverage(ds, decay=0.5)
    start = {k: v.clone() for k, v in ds.state_dict().items()}
    with torch.no_grad():  # an "update": every live float moves by 1
        for v in ds.state_dict().values():
            v.add_(1.0)
    live = parameter_hash(ds)
    average.update()
    step = 1 - min(0.5, 2 / 11)  # the warm-up's factor after one update
    for k, v in average.average.items():
        assert torch.allclose(v - start[k], torch.full_like(v, step)), k
    with average.deployed(ds):
        assert all(torch.equal(v, average.average[k]) for k, v in ds.state_dict().items())
    assert parameter_hash(ds) == live
    with pytest.raises(ValueError, match=r"ema_decay must be in \(0, 1\)"):
        WeightAverage(ds, decay=1.0)
    with pytest.raises(ValueError, match="set one of them"):
        TrainSettings(**{**SETTINGS, "keep_best": True, "ema_decay": 0.9})


def test_weight_averaging_drives_the_curve_and_resumes_with_the_run(
    encoder_checkpoints, tmp_path, monkeypatch
):
    """The curve points drive the averaged weights; a killed run resumes its average (its
    update count is the run's), and load_averaged deploys what the last point drove."""
    import torchrl_stitch.downstream.loop as sac

    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    driven = []
    real_evaluate = sac.evaluate_downstream

    def hashing(ds, env, routes, desc="eval"):
        driven.append(parameter_hash(ds))
        return real_evaluate(ds, env, routes, desc)

    monkeypatch.setattr(sac, "evaluate_downstream", hashing)
    settings = TrainSettings(**{**SETTINGS, "ema_decay": 0.9})
    killed_run(enc, eval_env, tmp_path, settings, 30)
    ds = downstream(eval_env)
    record = train_downstream(ds, lambda: make(enc), eval_env, tmp_path, settings, {})
    last = parameter_hash(ds)
    state = load_state(sorted(tmp_path.glob("step-*"))[-1] / "state.pt")
    assert state["average"]["updates"] == record["updates"] > 0
    load_averaged(ds, tmp_path)
    assert parameter_hash(ds) == driven[-1] != last
    with pytest.raises(FileNotFoundError, match="train it with ema_decay"):
        load_averaged(ds, tmp_path / "elsewhere")


def test_model_selection_cannot_start_half_way(encoder_checkpoints, tmp_path):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    ds = downstream(eval_env)
    train_downstream(ds, lambda: make(enc), eval_env, tmp_path, TrainSettings(**SETTINGS), {})
    with pytest.raises(FileNotFoundError, match="keep_best=True"):
        load_selected(ds, tmp_path)
    longer = TrainSettings(**{**SETTINGS, "total_frames": 60, "keep_best": True})
    with pytest.raises(ValueError, match="trained without keep_best"):
        train_downstream(ds, lambda: make(enc), eval_env, tmp_path, longer, {})


def test_model_selection_switched_off_on_resume_selects_nothing(encoder_checkpoints, tmp_path):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    selecting = TrainSettings(**{**SETTINGS, "keep_best": True})
    first = train_downstream(
        downstream(eval_env), lambda: make(enc), eval_env, tmp_path, selecting, {}
    )
    assert first["selected"] is not None
    again = train_downstream(
        downstream(eval_env), lambda: make(enc), eval_env, tmp_path, TrainSettings(**SETTINGS), {}
    )
    assert again["frames"] == 40 and again["selected"] is None


def test_curves_are_measured_against_the_native_curve_point_not_its_final_ds():
    curve = [{"frames": 10, "ds": 40.0}, {"frames": 20, "ds": 70.0}, {"frames": 30, "ds": 60.0}]
    native = {"driving": {"ds": {"mean": 90.0}}, "learning_curve": curve, "selected": None}
    assert curve_target_ds(native) == 60.0  # the last point, not the eval routes' 90
    assert curve_target_ds({**native, "selected": curve[1]}) == 70.0


def test_a_pipeline_drives_the_routes_it_names_in_any_order(encoder_checkpoints):
    """Through the encoder and context transforms, the requested route is the one driven, and
    the same weights score the same on a route whatever was driven before."""
    env = make(encoder_checkpoints["m1"], "eval")
    ds = downstream(env)
    routes = [EVAL_ROUTES[3], EVAL_ROUTES[1]]
    first = evaluate_downstream(ds, env, routes)["routes"]
    second = evaluate_downstream(ds, env, routes[::-1])["routes"]
    assert [r["route_seed"] for r in first] == routes
    assert [r["route_seed"] for r in second] == routes[::-1]
    by_route = {r["route_seed"]: r["ds"] for r in second}
    assert all(r["ds"] == by_route[r["route_seed"]] for r in first)


def test_drive_route_refuses_a_route_it_did_not_drive():
    class Forgetful(DrivingEnv):  # ignores the requested route
        def _reset(self, tensordict=None, set_state=False, **kwargs):
            return super()._reset(tensordict, set_state=False)

    env = Forgetful(routes="eval", labels=False, modality="lidar")
    with pytest.raises(RouteMismatch, match=f"asked for route {EVAL_ROUTES[5]}"):
        drive_route(env, None, EVAL_ROUTES[5])


def test_updates_change_weights_and_eval_does_not(encoder_checkpoints):
    env = make(encoder_checkpoints["m1"], "eval")
    ds = downstream(env)
    before = parameter_hash(ds)
    evaluate_downstream(ds, env, EVAL_ROUTES[:1])
    assert parameter_hash(ds) == before
    batch = env.rollout(6, ds.policy(deterministic=False), break_when_any_done=False)
    ds.update(batch)
    assert parameter_hash(ds) != before


def test_an_update_without_the_world_model_changes_only_sac(encoder_checkpoints):
    env = make(encoder_checkpoints["m1"], "eval")
    ds = downstream(env)
    batch = env.rollout(6, ds.policy(deterministic=False), break_when_any_done=False)
    wm_before = [p.detach().clone() for p in ds.world_model.parameters()]
    sac_before = [p.detach().clone() for p in ds.sac_loss.parameters()]
    losses = ds.update(batch, world_model=False)
    assert "loss_wm" not in losses and "loss_qvalue" in losses
    assert all(
        torch.equal(a, b) for a, b in zip(wm_before, ds.world_model.parameters(), strict=True)
    )
    assert not all(
        torch.equal(a, b) for a, b in zip(sac_before, ds.sac_loss.parameters(), strict=True)
    )
    assert "loss_wm" in ds.update(batch)


def test_a_compiled_update_is_the_eager_update(encoder_checkpoints):
    """The same losses and weights, to float rounding, update after update (a compiled graph
    that read stale weights, or skipped the world model's step, would drift apart)."""
    env = make(encoder_checkpoints["m1"], "eval")
    eager, compiled = downstream(env), downstream(env, compile=True)
    batch = env.rollout(8, eager.policy(deterministic=False), break_when_any_done=False)
    batch = batch.select(*TRANSITION_KEYS).contiguous()
    for i, world_model in enumerate((True, False, True)):
        torch.manual_seed(i)
        expected = eager.update(batch.clone(), world_model)
        torch.manual_seed(i)
        got = compiled.update(batch.clone(), world_model)
        assert expected.keys() == got.keys()
        for k in expected:
            assert torch.allclose(got[k], expected[k], rtol=1e-4, atol=1e-5), k
    weights = compiled.state_dict()
    diffs = torch.cat(
        [(weights[k].float() - v.float()).abs().flatten() for k, v in eager.state_dict().items()]
    )
    # all but a few weights agree to 1e-6; those few (the attention's key bias, whose exact
    # gradient is 0) follow float noise, which Adam scales up to at most ~lr a step
    assert (diffs > 1e-6).float().mean() < 1e-3
    lr, updates = 3e-4, 3  # Downstream's default learning rate, the updates above
    assert diffs.max() <= 2 * lr * updates
    assert parameter_hash(compiled) != parameter_hash(downstream(env))  # it did learn
    # weights changed in place (as SoftUpdate and Adam change them) reach the compiled graph
    # (called with gradients on, as in an update: the graph compiled above, not a new one)
    losses = []
    for ds in (eager, compiled):
        with torch.no_grad():
            for p in ds.sac_loss.target_qvalue_network_params.values(True, True):
                p.mul_(3.0)
        out = ds._sac_loss(ds.summarize(batch.clone()))
        losses.append(out["loss_qvalue"].detach())
    assert torch.allclose(losses[1], losses[0], rtol=1e-4)


def adam_steps(optim) -> int:
    """How many steps an Adam optimiser has taken."""
    return int(next(iter(optim.state.values()))["step"])


def test_the_world_model_updates_every_nth_update_across_a_resume(encoder_checkpoints, tmp_path):
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    settings = TrainSettings(
        **{
            **SETTINGS,
            "total_frames": 50,
            "init_random_frames": 20,
            "checkpoint_every_frames": 10,
            "wm_update_every": 2,
        }
    )
    killed_run(enc, eval_env, tmp_path, settings, 30)  # resumes after 3 updates (an odd count)
    ds = downstream(eval_env)
    record = train_downstream(ds, lambda: make(enc), eval_env, tmp_path, settings, {})
    # 3 updates a round, 4 rounds: the world model stepped on the run's updates 0, 2, ... 10
    # (counting this process's updates from 0 would have stepped it 7 times)
    assert record["updates"] == 12
    assert adam_steps(ds.optim_wm) == 6
    assert adam_steps(ds.optim_sac) == 12
    for bad in (0, 1.5):
        with pytest.raises(ValueError, match="wm_update_every must be an integer >= 1"):
            TrainSettings(**{**SETTINGS, "wm_update_every": bad})


def test_continuous_stack_updates(encoder_checkpoints):
    env = make_driving_env(encoder_checkpoints["m1"], None, context=2, action="continuous")
    ds = downstream(env, action="continuous")
    batch = env.rollout(5, ds.policy(deterministic=False), break_when_any_done=False)
    assert batch["action"].shape == (5, 2)
    losses = ds.update(batch)
    assert all(torch.isfinite(torch.tensor(v)) for v in losses.values())


def test_ray_collector_backend(encoder_checkpoints, tmp_path):
    ray = pytest.importorskip("ray")  # the [ray] extra (installed by make test)
    enc = encoder_checkpoints["m1"]
    eval_env = make(enc, "eval")
    settings = TrainSettings(
        **{**SETTINGS, "total_frames": 20, "collector_backend": "ray", "num_workers": 1}
    )
    try:
        factory = partial(make_driving_env, enc, None, 2)  # importable by the Ray workers
        record = train_downstream(downstream(eval_env), factory, eval_env, tmp_path, settings, {})
    finally:
        ray.shutdown()
    assert record["frames"] == 20 and record["updates"] > 0


def test_identical_pipelines_have_zero_action_discrepancy(encoder_checkpoints):
    env = make(encoder_checkpoints["m1"], "eval")
    ds = downstream(env)
    z = torch.randn(7, 32, 4, 4)
    actions = torch.nn.functional.one_hot(torch.randint(0, 5, (7,)), 5)
    native = policy_outputs(ds, z, actions, [0, 4])
    assert action_discrepancy(native, native, "discrete") == {
        "total_variation": 0.0,
        "greedy_disagreement": 0.0,
    }
    other = policy_outputs(ds, z + 3 * torch.randn_like(z), actions, [0, 4])
    assert action_discrepancy(native, other, "discrete")["total_variation"] > 0


def test_mismatched_latent_shape_names_both(encoder_checkpoints):
    ds = downstream(make(encoder_checkpoints["m1"]))
    with pytest.raises(ValueError, match=r"reads \(32, 4, 4\) latents .* writes .*16, 16"):
        check_latent_shape(ds, make(encoder_checkpoints["m7"]))


SYNCHRONOUS = "collector.backend=direct"
"""For the trainer tests that do not test the collector: no worker process to start."""


def run_sac(tmp_path, *overrides):
    roots = [
        f"data_root={tmp_path}/data",
        f"perception_root={tmp_path}/perception",
        f"stitch_root={tmp_path}/stitch",
        f"sac_root={tmp_path}/sac",
    ]
    return run_captured(
        [
            sys.executable,
            str(ROOT / "trainers" / "sac.py"),
            "preset=tiny",
            "logger.backend=none",
            *roots,
            *overrides,
        ],
        cwd=ROOT,
        check=True,
    )


def test_the_card_command_builds_what_is_missing_through_the_graph(tiny_root):
    """The card command on a root holding the dataset and m1 but not m6: it builds m6 and
    every stage after it, and finds the dataset and m1 current (their building is the session
    fixture's, through the same graph)."""
    tmp_path = tiny_root
    shutil.rmtree(tmp_path / "perception" / "m6_tiny")
    # the defaults: case 5 (m6 -> m1), linear (a ridge: the tiny preset has 73 pairs)
    out = run_sac(tmp_path, "env.transform=stitched", "ridge=1.0")
    for stage in ("perception/m6", "encode/case5", "stitch/case5/linear", "native/m1"):
        assert f"building {stage}" in out.stdout
    assert "building collect/sim" not in out.stdout and "building perception/m1" not in out.stdout
    assert "eval env.transform=stitched" in out.stdout
    sac = tmp_path / "sac"
    native = json.loads(next(sac.glob("m1_tiny_train_native_s0/metrics.json")).read_text())
    stitched = json.loads(
        next(sac.glob("m1_tiny_eval_stitched_m6_linear_s0/metrics.json")).read_text()
    )
    assert stitched["parameter_hash"] == native["parameter_hash"]
    assert stitched["parameters_updated"] == 0 and stitched["d_A"]["states"] > 0
    again = run_sac(tmp_path, "env.transform=direct")
    assert "building" not in again.stdout  # every prerequisite is current: nothing rebuilt
    stale = run_sac(tmp_path, "env.transform=stitched", "ridge=2.0")
    assert "building stitch/case5/linear" in stale.stdout  # the prerequisite that changed,
    assert "building native/m1" not in stale.stdout  # not the ones it does not touch
    assert list(tmp_path.glob("stitch/case5_linear_tiny_s0.stale-*"))  # the old one kept, aside
    # the evaluation's own folder held the ridge-1 run: measured again, the old one aside
    assert "ridge: 1.0 in the folder, 2.0 now" in stale.stdout
    assert list(tmp_path.glob("sac/m1_tiny_eval_stitched_m6_linear_s0.stale-*/metrics.json"))


@pytest.mark.usefixtures("tiny_root")  # copies of the session's tiny dataset and models
def test_no_trainer_relabels_a_folder_made_with_other_settings(tmp_path):
    """The issue's two commands: the second is refused, naming the key and both values; the
    perception trainer refuses too, and the stitch trainer, which fits whole, refits aside."""
    run_sac(tmp_path, "env.transform=native", "mode=train", SYNCHRONOUS)
    run = next((tmp_path / "sac").glob("m1_tiny_train_native_s0"))
    before = (run / "metrics.json").read_text()
    with pytest.raises(subprocess.CalledProcessError) as err:
        run_sac(
            tmp_path, "env.transform=native", "mode=train", "preset.sac.learning.alpha_init=0.5"
        )
    assert "preset.sac.learning.alpha_init: 0.1 in the folder, 0.5 now" in err.value.stderr
    assert (run / "metrics.json").read_text() == before
    longer = run_sac(
        tmp_path, "env.transform=native", "preset.sac.run.total_frames=70", SYNCHRONOUS
    )
    assert "70 env steps" in longer.stdout  # a longer budget resumes the same run
    with pytest.raises(subprocess.CalledProcessError) as err:
        run_sac(tmp_path, "env.transform=native", "preset.sac.run.total_frames=60")
    assert "holds 70 environment steps, more than total_frames=60" in err.value.stderr
    roots = [f"data_root={tmp_path}/data", "logger.backend=none", "preset=tiny"]
    trainer = [sys.executable, str(ROOT / "trainers" / "perception.py"), *roots, "model=m1"]
    trainer.append(f"run_dir={tmp_path}/perception/m1_tiny")
    refused = run_captured([*trainer, "preset.perception.lr=0.1"])
    assert refused.returncode != 0
    assert "preset.perception.lr: 0.002 in the folder, 0.1 now" in refused.stderr
    stitch = [
        sys.executable,
        str(ROOT / "trainers" / "stitch.py"),
        *roots,
        f"perception_root={tmp_path}/perception",
        f"run_dir={tmp_path}/stitch/mine",
        "figures=false",
        "case=case1",
    ]
    run_captured([*stitch, "ridge=1.0"], cwd=ROOT, check=True)
    again = run_captured([*stitch, "ridge=2.0"], check=True)
    assert "ridge: 1.0 in the folder, 2.0 now" in again.stdout
    (aside,) = (tmp_path / "stitch").glob("mine.stale-*")
    assert json.loads((aside / "settings.json").read_text())["ridge"] == 1.0
    assert json.loads((tmp_path / "stitch" / "mine" / "settings.json").read_text())["ridge"] == 2.0


@pytest.mark.usefixtures("tiny_root")  # copies of the session's tiny dataset and models
def test_trainer_train_then_eval_native_direct_stitched(tmp_path):
    """The first evaluation trains the native stack it drives (a prerequisite, through the
    graph); the second finds it current; both drive the trained weights, frozen."""
    for transform in ("direct", "stitched"):
        out = run_sac(
            tmp_path,
            "mode=eval",
            f"env.transform={transform}",
            "updated=m2",
            "stitcher=spatial_linear",
            "record=true",
            "record_routes=[1000001]",
            SYNCHRONOUS,
        )
        assert ("building native/m1" in out.stdout) == (transform == "direct")
        train = json.loads(next((tmp_path / "sac").glob("*train_native*/metrics.json")).read_text())
        assert train["interaction_steps"] == 60 and train["parameters_updated_pct"] == 100.0
        assert train["d_A"]["total_variation"] == 0.0
        assert f"eval env.transform={transform}" in out.stdout
        run = next((tmp_path / "sac").glob(f"*eval_{transform}_m2*/metrics.json"))
        metrics = json.loads(run.read_text())
        assert metrics["parameters_updated"] == 0 and metrics["interaction_steps"] == 0
        assert metrics["parameter_hash"] == train["parameter_hash"]
        assert metrics["driving"]["ds"]["n"] == 2
        assert Path(metrics["video"]).name == "drive.gif" and Path(metrics["video"]).exists()


@pytest.mark.usefixtures("tiny_root")  # copies of the session's tiny dataset and models
def test_a_clocked_stack_trains_and_drives_blind_through_the_trainer(tmp_path):
    """``preset.sac.env.clock=true``: the stack reads the time left (19 decisions on merge), its
    d_A contexts are rebuilt with it, and an eval through the same pipeline (the blind
    control) loads it; an env without the clock refuses the clocked stack."""
    # the blind control's prerequisite: the clocked native stack, trained through the graph
    out = run_sac(tmp_path, "env.transform=blind", "preset.sac.env.clock=true", SYNCHRONOUS)
    assert "building native/m1" in out.stdout and "eval env.transform=blind" in out.stdout
    run = next((tmp_path / "sac").glob("*train_native*"))
    train = json.loads((run / "metrics.json").read_text())
    assert train["d_A"]["total_variation"] == 0.0
    stack, _ = load_downstream(run / "downstream")
    assert stack.config.clock_steps == 19
    with pytest.raises(subprocess.CalledProcessError) as err:
        run_sac(tmp_path, "mode=eval", "env.transform=native", f"downstream={run / 'downstream'}")
    assert "(a clock of 19 decisions) but the env's pipeline writes" in err.value.stderr


def test_trainer_refuses_runs_that_do_not_exist(tmp_path):
    with pytest.raises(subprocess.CalledProcessError) as err:
        run_sac(tmp_path, "mode=train", "env.transform=stitched")
    assert "env.transform=stitched runs in mode eval, not mode=train" in err.value.stderr
    with pytest.raises(subprocess.CalledProcessError) as err:
        run_sac(tmp_path, "env.transform=telepathy")
    assert "unknown env.transform 'telepathy'; valid: ['native'" in err.value.stderr
