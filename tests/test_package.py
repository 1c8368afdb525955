"""The package installs as designed: envs/ and transforms/ become torchrl_stitch subpackages."""

import subprocess
import sys
import zipfile
from pathlib import Path

import torchrl_stitch.envs
import torchrl_stitch.transforms

ROOT = Path(__file__).resolve().parents[1]


def test_subpackages_import_from_the_repository_folders():
    assert Path(torchrl_stitch.envs.__file__).parent == ROOT / "envs"
    assert Path(torchrl_stitch.transforms.__file__).parent == ROOT / "transforms"


def test_wheel_has_no_top_level_envs_or_transforms(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
    )
    (wheel,) = tmp_path.glob("torchrl_stitch-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top_level == {"torchrl_stitch"}
    assert "torchrl_stitch/envs/driving_env.py" in names
    assert "torchrl_stitch/transforms/__init__.py" in names


def test_the_transforms_and_stitchers_import_no_simulator_pygame_or_hydra():
    code = (
        "import sys, torchrl_stitch.transforms, torchrl_stitch.stitching; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & "
        "{'highway_env', 'pygame', 'hydra', 'omegaconf'}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=ROOT
    )
    assert out.stdout.strip() == "[]"
