"""A run folder is never labelled with settings it was not made with: every key of a trainer's
resolved config is checked before it writes (``torchrl_stitch.run_settings``)."""

import contextlib
import json
import os
import random
import signal
import sys
from pathlib import Path

import pytest
import sac as script  # trainers/sac.py (pytest's pythonpath)
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_stitch.checkpoints import load_state
from torchrl_stitch.launcher import run_captured, start_script
from torchrl_stitch.run_settings import SETTINGS, claim_run_dir, differences, may_change

ROOT = Path(__file__).resolve().parents[1]

PRESETS = ("tiny", "quick", "full")
# the oracle rung trains on the true kinematics: a real run of the trainer with no perception
# (synchronous: no collector process to start)
ORACLE = [
    "env.transform=privileged",
    "mode=train",
    "preset=tiny",
    "logger.backend=none",
    "collector.backend=direct",
]


def test_a_new_folder_records_its_settings_and_the_same_ones_resume(tmp_path):
    run = tmp_path / "run"
    assert claim_run_dir(run, {"a": 1, "b.c": [1, 2]}) == "new"
    assert json.loads((run / SETTINGS).read_text()) == {"a": 1, "b.c": [1, 2]}
    assert claim_run_dir(run, {"a": 1, "b.c": [1, 2], "logger.backend": "none"}) == "same"


def test_other_settings_are_refused_naming_each_key_and_both_values(tmp_path):
    run = tmp_path / "run"
    claim_run_dir(run, {"a": 1, "b": 2.0, "gone": True})
    (run / "weights").write_text("kept")
    message = "a: 1 in the folder, 3 now, gone: True in the folder, '<absent>' now"
    with pytest.raises(ValueError, match=message):
        claim_run_dir(run, {"a": 3, "b": 2.0})
    assert (run / "weights").read_text() == "kept"  # nothing touched
    assert json.loads((run / SETTINGS).read_text())["a"] == 1


def test_a_resumable_key_resumes_and_the_folder_records_its_new_value(tmp_path):
    run = tmp_path / "run"
    claim_run_dir(run, {"budget": 10, "lr": 0.1})
    assert claim_run_dir(run, {"budget": 20, "lr": 0.1}, resumable=["budget"]) == "same"
    assert json.loads((run / SETTINGS).read_text())["budget"] == 20
    assert differences({"x.y": 1, "z": 1}, {"x.y": 2, "z": 1}, ["x.*"]) == {}


def test_a_rebuilt_folder_moves_the_old_run_aside_and_loses_nothing(tmp_path):
    run = tmp_path / "run"
    claim_run_dir(run, {"a": 1})
    (run / "metrics.json").write_text("old")
    (run / "hydra").mkdir()  # Hydra's log of this very invocation stays
    assert claim_run_dir(run, {"a": 2}, rebuild=True, printer=lambda _: None) == "rebuilt"
    (aside,) = tmp_path.glob("run.stale-*")
    assert (aside / "metrics.json").read_text() == "old"
    assert json.loads((aside / SETTINGS).read_text()) == {"a": 1}
    assert sorted(p.name for p in run.iterdir()) == ["hydra", SETTINGS]


def test_a_folder_with_files_but_no_settings_is_refused(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "downstream.safetensors").write_text("?")
    with pytest.raises(ValueError, match="holds files but no settings.json"):
        claim_run_dir(tmp_path / "run", {"a": 1})


def oracle(sac_root, *overrides) -> list[str]:
    """The command of a tiny training of the oracle rung into ``sac_root``."""
    trainer = [sys.executable, str(ROOT / "trainers" / "sac.py"), *ORACLE]
    return [*trainer, f"sac_root={sac_root}", *overrides]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A tiny training run of the trainer, finished."""
    sac_root = tmp_path_factory.mktemp("finished") / "sac"
    done = run_captured(oracle(sac_root), cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return sac_root


def sac_keys() -> list[str]:
    keys = set()
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        for preset in PRESETS:
            sac = compose("sac", overrides=[f"preset={preset}"]).preset.sac
            keys |= {f"{group}.{key}" for group in sac for key in sac[group]}
    return sorted(keys)


def another(value):
    """A value of the same kind as ``value`` that differs from it."""
    if isinstance(value, bool):
        return not value
    if value is None:
        return 0.5
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value / 2 if value else 0.5
    raise TypeError(f"no other value for {value!r}")


@pytest.mark.xdist_group("finished_run")  # one worker runs them all: the run is made once
@pytest.mark.parametrize("key", sac_keys())
def test_a_finished_run_with_any_preset_key_changed_is_refused_or_resumes(finished_run, key):
    with initialize_config_dir(str(ROOT / "trainers" / "config"), version_base="1.3"):
        base = compose("sac", overrides=[*ORACLE, f"sac_root={finished_run}"])
        value = OmegaConf.select(base.preset.sac, key)
        changed = another(value)
        cfg = compose(
            "sac",
            overrides=[*ORACLE, f"sac_root={finished_run}", f"preset.sac.{key}={changed}"],
        )
    if may_change(f"preset.sac.{key}", script.RESUMABLE_SETTINGS):
        assert script.claim(cfg) == "same"
        saved = json.loads((Path(cfg.run_dir) / SETTINGS).read_text())
        assert saved[f"preset.sac.{key}"] == changed
        OmegaConf.update(cfg.preset.sac, key, value)  # the next case finds the folder as it was
        script.claim(cfg)
    else:
        with pytest.raises(ValueError) as err:
            script.claim(cfg)
        assert f"preset.sac.{key}: {value!r} in the folder, {changed!r} now" in str(err.value)


def test_the_allow_list_is_the_bookkeeping_and_the_budget():
    resumable = {k for k in sac_keys() if may_change(f"preset.sac.{k}", script.RESUMABLE_SETTINGS)}
    assert resumable == {
        "run.total_frames",
        "run.retrain_frames",
        "run.finetune_frames",
        "run.final_eval_routes",
        "train.eval_every_frames",
        "train.checkpoint_every_frames",
        "train.keep_best",
    }


KILLED = ["preset.sac.train.checkpoint_every_frames=10"]


def test_a_run_killed_at_random_moments_ends_as_one_uninterrupted_run(tmp_path):
    """SIGKILL a tiny training at seeded random moments (after a random share of its output)
    three times, resuming each time: it ends with the counters, curve and replay size of a
    run never killed."""
    assert run_captured(oracle(tmp_path / "whole", *KILLED), cwd=ROOT).returncode == 0
    rng = random.Random(0)
    killed = 0
    for i in range(3):
        output = tmp_path / f"stderr_{i}"  # read as the run writes it
        os.mkfifo(output)
        with start_script(oracle(tmp_path / "killed", *KILLED), os.devnull, output, ROOT) as run:
            with open(output, "rb", buffering=0) as errors:
                for _ in range(rng.randint(1, 40)):  # tqdm's refreshes, the trainer's lines...
                    if not errors.read(64):
                        break
                with contextlib.suppress(ProcessLookupError):  # (it may finish before its kill)
                    os.kill(run.pid, signal.SIGKILL)
            killed += run.wait() == -signal.SIGKILL
    assert killed >= 2
    assert run_captured(oracle(tmp_path / "killed", *KILLED), cwd=ROOT).returncode == 0

    def end(sac_root):
        (run_dir,) = sac_root.glob("oracle_*")
        (last,) = run_dir.glob("step-*")
        record = load_state(last / "state.pt")["record"]
        metrics = json.loads((run_dir / "metrics.json").read_text())
        buffer = ReplayBuffer(storage=LazyTensorStorage(record["buffer_capacity"]))
        buffer.loads(last / "buffer")
        return {
            "frames": record["frames"],
            "updates": record["updates"],
            "curve": [p["frames"] for p in record["curve"]],
            "buffer": len(buffer),
            "demo_frames": record["demo_frames"],
            "interaction_steps": metrics["interaction_steps"],
        }

    assert end(tmp_path / "killed") == end(tmp_path / "whole")
    assert end(tmp_path / "whole")["frames"] == 60
