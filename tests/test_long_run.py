"""The full preset's long run (`trainers/long_run.sh`): each command it would run composes
with this checkout's configs and passes the runner's checks, and with its pinned commit's."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import experiment as runner  # trainers/experiment.py
import pytest
from hydra import compose, initialize_config_dir

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "trainers" / "long_run.sh"
CONFIGS = {"trainers/experiment.py": "experiment", "trainers/pairs.py": "pairs"}
CONFIGS["trainers/ladder.py"] = "ladder"


def dry_run(tmp_path, **env) -> subprocess.CompletedProcess:
    env = {**os.environ, "DRY_RUN": "1", "ROOT": str(tmp_path), "PYTHON": sys.executable, **env}
    return subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True)


def commands(out: str) -> list[tuple[str, str, list[str]]]:
    """(worktree, script, overrides) of each ``=== <time> [<worktree>] python ...`` line."""
    found = []
    for line in out.splitlines():
        if "] python " in line:
            tree = line.split("[", 1)[1].split("]", 1)[0]
            script, *overrides = shlex.split(line.split("] python ", 1)[1])
            found.append((tree, script, overrides))
    return found


def test_every_step_composes_and_passes_the_runner_checks(tmp_path):
    done = dry_run(tmp_path, STOP_BY="2h")
    assert done.returncode == 0, done.stderr
    steps = commands(done.stdout)
    trees = {tree for tree, _, _ in steps}
    assert len(steps) > 20 and trees == {"run-full", "run-p4", "run-wm", "run-rest", "run-ladder"}
    with initialize_config_dir(str(REPO / "trainers" / "config"), version_base="1.3"):
        for _, script, overrides in steps:
            assert f"root={tmp_path}" in overrides
            cfg = compose(CONFIGS[script], overrides=overrides)
            if script == "trainers/experiment.py":
                runner.check_cfg(cfg)
    tree, script, overrides = steps[-1]
    assert (tree, script) == ("run-ladder", "trainers/ladder.py")  # after every stack it reads
    stopping = [o for tree, _, o in steps if tree in ("run-rest", "run-ladder")]
    assert len(stopping) == 3 and all(o[-1].startswith("stop_by=20") for o in stopping)
    assert not [o for tree, _, o in steps if o not in stopping and "stop_by" in " ".join(o)]


def test_from_starts_at_a_named_step_and_an_unknown_one_is_refused(tmp_path):
    everything = commands(dry_run(tmp_path).stdout)
    later = commands(dry_run(tmp_path, FROM="baselines").stdout)
    assert later == everything[-len(later) :] and len(later) == 3
    refused = dry_run(tmp_path, FROM="tables")
    assert refused.returncode == 2
    assert "unknown FROM=tables; valid steps: hub frames seeds" in refused.stderr


def pins() -> dict[str, str]:
    """The script's ``PIN`` table: worktree -> commit."""
    return dict(re.findall(r"\[(run-[\w-]+)\]=([0-9a-f]{7,40})", SCRIPT.read_text()))


def test_every_step_composes_with_the_configs_of_the_commit_it_runs_at(tmp_path):
    """A step runs its pinned checkout's trainer: its overrides must name fields that commit's
    configs hold (an override the pin predates is refused there, not here)."""
    for commit in pins().values():
        found = subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", f"{commit}^{{commit}}"])
        if found.returncode != 0:
            pytest.skip(f"this clone lacks the pinned commit {commit} (a shallow clone)")
    done = dry_run(tmp_path, STOP_BY="2h")
    assert done.returncode == 0, done.stderr
    steps = commands(done.stdout)
    assert set(pins()) == {tree for tree, _, _ in steps} and len(pins()) == 5
    for tree, commit in pins().items():
        configs = tmp_path / tree
        configs.mkdir()
        archive = subprocess.run(
            ["git", "-C", str(REPO), "archive", commit, "trainers/config"],
            capture_output=True,
            check=True,
        )
        subprocess.run(["tar", "-x", "-C", str(configs)], input=archive.stdout, check=True)
        with initialize_config_dir(str(configs / "trainers" / "config"), version_base="1.3"):
            for _, script, overrides in [s for s in steps if s[0] == tree]:
                compose(CONFIGS[script], overrides=overrides)
