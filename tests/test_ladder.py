"""The perception ladder's table and figure, from fixed per-route scores."""

from pathlib import Path

import experiment  # trainers/experiment.py (pytest's pythonpath)
import ladder  # trainers/ladder.py
import pytest
from hydra import compose, initialize_config_dir


def run(ds: list[float], rc: list[float], minutes: float = 0.0) -> dict:
    """A downstream run's metrics.json, as much as the ladder reads."""
    routes = [
        {"route_seed": 1_000_000 + i, "ds": d, "rc": r}
        for i, (d, r) in enumerate(zip(ds, rc, strict=True))
    ]
    curve = [{"frames": 1000 * (i + 1), "ds": d, "rc": d} for i, d in enumerate(ds)]
    return {
        "driving": {"routes": routes, "ds": {"mean": sum(ds) / len(ds)}},
        "training_time_s": 60 * minutes,
        "learning_curve": curve,
        "curve_routes": [1_000_000, 1_000_001],
    }


@pytest.fixture()
def runs():
    return {
        "native": {
            0: run([80, 90, 100], [90, 95, 100], 20),
            1: run([70, 90, 80], [80, 90, 85], 22),
        },
        "privileged": {
            0: run([90, 100, 100], [95, 100, 100], 21),
            1: run([100, 100, 90], [100, 100, 95], 19),
        },
    }


def test_table_gives_means_per_seed_and_the_paired_difference_on_the_same_units(runs):
    table, figures = ladder.ladder_table(runs)
    native, privileged = figures["native"], figures["privileged"]
    assert native["ds"]["mean"] == pytest.approx(85.0)  # (80+90+100+70+90+80) / 6
    assert privileged["ds"]["mean"] == pytest.approx(580 / 6)
    assert native["ds_by_seed"] == {0: 90.0, 1: 80.0}
    assert native["rc_mean"] == pytest.approx(540 / 6)
    # per (seed, route): +10, +10, 0, +30, +10, +10 -> mean 70 / 6
    assert privileged["paired_to_native"]["mean"] == pytest.approx(70 / 6)
    diff = privileged["paired_to_native"]
    assert diff["ci_low"] <= 70 / 6 <= diff["ci_high"]
    assert native["paired_to_native"] is None
    assert privileged["training_min"] == [21.0, 19.0]
    assert "| (a) privileged state" in table and "+11.7 [" in table and "| 22 |" in table


def test_learning_curves_figure_is_written(runs, tmp_path):
    assert ladder.routes_curve(runs) == 2
    assert ladder.ladder_curves(tmp_path / "ladder.png", runs).stat().st_size > 1000


def test_the_last_weights_are_paired_with_the_selected_ones(runs):
    native = runs["native"]
    assert ladder.last_weights(native) is None  # no model selection: nothing to compare
    last = run([60, 90, 100], [70, 95, 100])
    native[0] |= {"selected": {"frames": 2000, "ds": 95.0}, "driving_last": last["driving"]}
    native[1] |= {"selected": {"frames": 3000, "ds": 85.0}, "driving_last": None}  # the last
    runs["native_last"] = ladder.last_weights(native)
    assert runs["native_last"][0]["driving"] is last["driving"]
    assert runs["native_last"][1]["driving"] is native[1]["driving"]
    _, figures = ladder.ladder_table(runs)
    # seed 0's first route drove 20 points lower with the last weights; nothing else moved
    assert figures["native_last"]["paired_to_native"]["mean"] == pytest.approx(-20 / 6)


def test_averaged_weights_are_paired_with_the_last_ones(runs):
    native = runs["native"]
    last = [run([60, 90, 100], [70, 95, 100]), run([70, 80, 80], [80, 90, 85])]
    for seed, m in native.items():
        m |= {
            "selected": None,
            "driving_last": last[seed]["driving"],
            "config": {"preset": {"sac": {"train": {"ema_decay": 0.9995}}}},
        }
    runs["native_last"] = ladder.last_weights(native)
    _, figures = ladder.ladder_table(runs)
    # seed 0's first route 20 lower, seed 1's second 10 lower with the last weights
    assert figures["native_last"]["paired_to_native"]["mean"] == pytest.approx(-30 / 6)
    assert "running average of its weights (Polyak factor 0.9995" in ladder.deployed(native)
    native[0]["config"]["preset"]["sac"]["train"]["ema_decay"] = None  # model selection's sentence
    native[0]["selected"] = native[1]["selected"] = {"frames": 2000, "ds": 95.0}
    assert "seed 0: 2,000 steps (validation DS 95.0)" in ladder.deployed(native)


def test_the_native_stacks_and_their_blind_drives_are_the_experiments_stages():
    """One name, one key, one folder: the ladder's native and blind rungs are the stages
    the experiment builds (a second name for one folder would move each other aside)."""
    configs = Path(__file__).resolve().parents[1] / "trainers" / "config"
    with initialize_config_dir(str(configs), version_base="1.3"):
        built = experiment.make_stages(
            compose("experiment", ["preset=tiny", "seeds=[0,1]"]), ["case1"], ["case1"]
        )
        rungs = ladder.make_stages(compose("ladder", ["preset=tiny", "seeds=[0,1]"]))
    by_name = {stage.name: stage for stage in built}
    for (rung, seed), stage in rungs.items():
        if rung in ("native", "blind"):
            assert stage == by_name[stage.name], stage.name
        else:
            assert stage.name == (rung if seed == 0 else f"{rung}/s{seed}")
    assert {rungs["blind", 1].name, rungs["native", 1].name} == {"blind/m1/s1", "native/m1/s1"}
