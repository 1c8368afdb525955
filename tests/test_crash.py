"""Crash-safe runs: a training process killed with SIGKILL anywhere, checkpoint writing
included, resumes and finishes with consistent counters and a loadable checkpoint; a damaged
file fails naming itself."""

import json
import sys

import pytest
import torch

from torchrl_stitch.checkpoints import load_checkpoint, save_checkpoint
from torchrl_stitch.launcher import run_captured

RUN = r"""
import json, os, signal, sys
import torch
import shutil
import torchrl_stitch.downstream as sac
import torchrl_stitch.downstream.loop as loop
import torchrl_stitch.downstream.run_checkpoints as checkpoints
from tensordict import TensorDict
from torchrl.data import ReplayBuffer
from torchrl_stitch.models.downstream import DownstreamConfig

run_dir, where, nth = sys.argv[1], sys.argv[2], int(sys.argv[3])
calls = {"n": 0}

def kill_after(owner, name, after=True):
    original = getattr(owner, name)
    def wrapped(*args, **kwargs):
        if not after:
            calls["n"] += 1
            if calls["n"] == nth:
                os.kill(os.getpid(), signal.SIGKILL)
        out = original(*args, **kwargs)
        if after:
            calls["n"] += 1
            if calls["n"] == nth:
                os.kill(os.getpid(), signal.SIGKILL)
        return out
    setattr(owner, name, wrapped)

targets = {  # (owner, function, kill after it returns): every step of a checkpoint's writing
    "demos": (TensorDict, "memmap", True),              # demonstrations written, not marked
    "update": (sac.Downstream, "update", True),         # between two checkpoints
    "buffer": (ReplayBuffer, "dumps", True),            # checkpoint: buffer only
    "state": (checkpoints, "save_state", True),         # checkpoint: buffer + state
    "weights": (checkpoints, "save_downstream", True),  # checkpoint: all but COMPLETE
    "cleanup": (shutil, "rmtree", False),               # new one complete, old being removed
    "evaluate": (loop, "evaluate_downstream", False),   # in an evaluation
}
if where != "none":
    kill_after(*targets[where])

def factory(**kwargs):
    return sac.make_driving_env("privileged", None, context=2, **kwargs)

eval_env = factory(routes="eval")
torch.manual_seed(0)
config = DownstreamConfig(latent_shape=(58,), action="discrete", context=2, d_model=16,
                          layers=1, hidden=32)
downstream = sac.Downstream(config, eval_env.action_spec, compile=False)
settings = sac.TrainSettings(total_frames=60, frames_per_batch=10, init_random_frames=10,
                             batch_size=8, updates_per_frame=0.5, demo_frames=10,
                             eval_every_frames=20, eval_routes=1, checkpoint_every_frames=20)
record = sac.train_downstream(downstream, factory, eval_env, run_dir, settings,
                              {"scenario": "merge"})
print(json.dumps({"frames": record["frames"], "updates": record["updates"],
                  "curve": [p["frames"] for p in record["curve"]],
                  "hash": sac.parameter_hash(downstream)}))
"""


def run(tmp_path, where, nth):
    script = tmp_path / "run.py"
    script.write_text(RUN)
    return run_captured([sys.executable, str(script), str(tmp_path / "run"), where, str(nth)])


def test_sigkill_anywhere_then_resume_finishes_consistently(tmp_path):
    kills = [
        ("demos", 1),
        ("update", 6),
        ("buffer", 1),
        ("state", 1),
        ("weights", 1),
        ("cleanup", 1),
        ("evaluate", 1),
    ]
    for where, nth in kills:
        proc = run(tmp_path, where, nth)
        assert proc.returncode == -9, (where, proc.stderr[-2000:])  # killed, not failed
    done = run(tmp_path, "none", 0)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads(done.stdout.strip().splitlines()[-1])
    assert record["frames"] == 60 and record["curve"] == [20, 40, 60]
    assert record["updates"] == 30  # 6 batches of 10 steps, 5 updates each: none lost or redone
    run_dir = tmp_path / "run"
    (checkpoint,) = run_dir.glob("step-*")  # one complete checkpoint left, no debris
    assert checkpoint.name == "step-000000060" and (checkpoint / "COMPLETE").exists()
    weights, meta = load_checkpoint(checkpoint / "downstream", kind="downstream")
    assert meta["scenario"] == "merge" and weights
    assert (run_dir / "demos" / "COMPLETE").exists()


def test_a_damaged_checkpoint_names_its_file(tmp_path):
    save_checkpoint(tmp_path / "model", {"w": torch.ones(3)}, {"kind": "perception"})
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])  # cut short, as by a killed copy
    with pytest.raises(ValueError, match=r"model\.safetensors is not a readable safetensors"):
        load_checkpoint(tmp_path / "model")
    (tmp_path / "model.json").write_text("{")
    with pytest.raises(ValueError, match=r"model\.json is not valid JSON"):
        load_checkpoint(tmp_path / "model")
