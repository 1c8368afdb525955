"""The Hydra entry points run end to end on tiny settings."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_stitch.launcher import run_captured

ROOT = Path(__file__).resolve().parents[1]


def run(script, *overrides):
    return run_captured(
        [sys.executable, str(ROOT / "trainers" / script), *overrides],
        check=True,
        cwd=ROOT,
    )


def test_collect_then_drive(tmp_path):
    data = tmp_path / "data"
    out = run(
        "collect.py",
        "steps=12",
        f"out_dir={data}",
        "env.scenario=highway",
        "pair.suite=suite2",
        "pair.domain=real",
        "logger.backend=none",
    )
    assert "12 steps" in out.stdout
    manifest = json.loads((data / "manifest.json").read_text())
    env = manifest["identity"]["env"]
    assert (env["scenario"], env["pair_suite"], env["pair_domain"]) == ("highway", "suite2", "real")

    drive = tmp_path / "drive"
    out = run("drive.py", "drivers=[expert,idle]", "n_routes=2", f"out_dir={drive}", "record=true")
    assert "| expert | no |" in out.stdout and "| idle | yes |" in out.stdout
    metrics = json.loads((drive / "metrics.json").read_text())
    assert len(metrics["drivers"]["expert"]["routes"]) == 2
    assert (drive / "drivers.md").read_text().startswith("Reference drivers on 2 eval routes")
    assert list((drive / "logs").rglob("*.csv"))
    assert (drive / "drivers.gif").stat().st_size > 0  # both drivers, one above the other

    # a folder holding other settings: the dataset is refused, the scores are measured again
    with pytest.raises(subprocess.CalledProcessError) as err:
        run("collect.py", "steps=12", f"out_dir={data}", "env.scenario=highway",
            "pair.suite=suite2", "pair.domain=real", "expert_noise=0.1")  # fmt: skip
    assert "holds another dataset (differs in ['expert_noise'])" in err.value.stderr
    again = run("drive.py", "drivers=[idle]", "n_routes=1", f"out_dir={drive}")
    assert "drivers: ['expert', 'idle'] in the folder, ['idle'] now" in again.stdout
    assert list(json.loads((drive / "metrics.json").read_text())["drivers"]) == ["idle"]
    (aside,) = tmp_path.glob("drive.stale-*")
    assert list(json.loads((aside / "metrics.json").read_text())["drivers"]) == ["expert", "idle"]
