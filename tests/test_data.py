"""Paired datasets: round trip, splits, resume after a kill, bad input."""

import json
from functools import partial

import pytest
import torch

from torchrl_stitch.data import collect, is_test_route, load_dataset, load_manifest
from torchrl_stitch.envs import make_env
from torchrl_stitch.envs.drivers import DRIVERS, driver_policy

ENV = partial(make_env, pair_suite="suite2", pair_domain="real", privileged=True)
DESCRIPTION = {"scenario": "merge", "pair": "suite1/sim-suite2/real"}


def policy():
    return driver_policy(DRIVERS["expert"], ENV().action_spec, noise=0.5)


def test_round_trip(tmp_path):
    manifest = collect(tmp_path, ENV, policy(), steps=30, seed=0, description=DESCRIPTION)
    data = load_dataset(tmp_path)
    assert data.shape == (30,) and manifest["written"] == 30 and manifest["complete"]
    assert data["pair", "a", "sensors", "cameras"].shape == (30, 4, 1, 48, 64)
    assert data["pair", "b", "sensors", "cameras"].shape == (30, 6, 2, 36, 64)
    assert data["pair", "a", "labels", "bev"].dtype == torch.uint8
    episodes = manifest["episodes"]
    assert [e["start"] for e in episodes] == [0] + [
        sum(e["length"] for e in episodes[:i]) for i in range(1, len(episodes))
    ]
    assert int(data["next", "done"].sum()) == len(episodes)  # every route ends with a done
    for ep in episodes:
        seeds = data["info", "route_seed"][ep["start"] : ep["start"] + ep["length"]]
        assert (seeds == ep["route_seed"]).all()
        assert ep["split"] == ("test" if is_test_route(ep["route_seed"], 0.2) else "train")
    # the rows hold what drove the car: the expert's own meta-actions, replayable from its
    # privileged state (not a placeholder IDLE)
    replay = policy()(data.select("privileged", "info").clone())["action"]
    assert torch.equal(replay, data["action"])
    assert data["action"].float().mean(0).max() < 1.0  # more than one action is recorded
    n_test = sum(e["length"] for e in episodes if e["split"] == "test")
    assert load_dataset(tmp_path, "test").shape == (n_test,)
    assert load_dataset(tmp_path, "train").shape == (30 - n_test,)


class Killed(Exception):
    pass


class KillAfter:
    """A policy that dies after ``calls`` actions, as a killed process would."""

    def __init__(self, inner, calls):
        self.inner, self.calls = inner, calls

    def __call__(self, td):
        self.calls -= 1
        if self.calls < 0:
            raise Killed
        return self.inner(td)


def test_resume_after_a_kill_equals_an_uninterrupted_run(tmp_path):
    full = tmp_path / "full"
    collect(full, ENV, policy(), steps=40, seed=1, description=DESCRIPTION)
    part = tmp_path / "part"
    with pytest.raises(Killed):
        collect(part, ENV, KillAfter(policy(), 25), steps=40, seed=1, description=DESCRIPTION)
    interrupted = load_manifest(part)
    assert 0 < interrupted["written"] < 40 and not interrupted["complete"]
    with pytest.raises(RuntimeError, match="incomplete"):
        load_dataset(part)
    collect(part, ENV, policy(), steps=40, seed=1, description=DESCRIPTION)
    assert load_manifest(part)["episodes"] == load_manifest(full)["episodes"]
    assert (load_dataset(part) == load_dataset(full)).all()


def test_complete_dataset_is_not_recollected(tmp_path):
    collect(tmp_path, ENV, policy(), steps=10, seed=0, description=DESCRIPTION)
    stamp = (tmp_path / "manifest.json").stat().st_mtime_ns
    collect(
        tmp_path,
        lambda: pytest.fail("no env needed"),
        None,
        steps=10,
        seed=0,
        description=DESCRIPTION,
    )
    assert (tmp_path / "manifest.json").stat().st_mtime_ns == stamp


def test_bad_input(tmp_path):
    for steps in (0, -5):
        with pytest.raises(ValueError, match="steps must be a positive"):
            collect(tmp_path, ENV, None, steps=steps, seed=0, description=DESCRIPTION)
    with pytest.raises(ValueError, match="test_fraction"):
        collect(tmp_path, ENV, None, steps=5, seed=0, description=DESCRIPTION, test_fraction=1.5)
    collect(tmp_path, ENV, policy(), steps=5, seed=0, description=DESCRIPTION)
    with pytest.raises(ValueError, match=r"differs in \['seed'\]"):
        collect(tmp_path, ENV, None, steps=5, seed=9, description=DESCRIPTION)
    with pytest.raises(FileNotFoundError, match="manifest"):
        load_dataset(tmp_path / "nothing")
    with pytest.raises(ValueError, match="valid splits"):
        load_dataset(tmp_path, "val")
    assert json.loads((tmp_path / "manifest.json").read_text())["complete"]
