"""Every trainer takes a device: the argument reaches the models, and a GPU that is not there
is refused with the way out (the tests run on the CPU)."""

import sys
from pathlib import Path

import pytest
import torch

from torchrl_stitch.devices import resolve_device
from torchrl_stitch.launcher import run_captured

ROOT = Path(__file__).resolve().parents[1]
NO_GPU = not torch.cuda.is_available()


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        resolve_device("tpu")


@pytest.mark.skipif(not NO_GPU, reason="a GPU is visible: device=cuda is accepted")
def test_a_missing_gpu_is_refused_with_the_way_out():
    with pytest.raises(ValueError, match="sees no CUDA device: use device=cpu"):
        resolve_device("cuda")


@pytest.mark.skipif(not NO_GPU, reason="a GPU is visible: device=cuda is accepted")
@pytest.mark.parametrize("script", ["perception.py", "stitch.py", "sac.py"])
def test_every_trainer_takes_device(script, tmp_path):
    roots = {
        "perception.py": ["run_dir"],
        "stitch.py": ["perception_root", "run_dir"],
        "sac.py": ["perception_root", "stitch_root", "sac_root"],
    }[script]
    roots = [f"data_root={tmp_path}/data", *(f"{r}={tmp_path}/{r}" for r in roots)]
    proc = run_captured(
        [
            sys.executable,
            str(ROOT / "trainers" / script),
            "preset=tiny",
            "device=cuda",
            "logger.backend=none",
            *roots,
        ],
        cwd=ROOT,
    )
    assert proc.returncode != 0 and "device=cuda but this torch" in proc.stderr
