"""The warm launcher runs a script as `python script.py` would: its argv, folder, environment,
output, exit code and exit handlers."""

import json
import os
import signal
import sys

import pytest

from torchrl_stitch import launcher
from torchrl_stitch.launcher import forks, run_captured, start_script

SCRIPT = """
import atexit, json, os, sys
atexit.register(lambda: print("exit handler ran"))
print(json.dumps({"argv": sys.argv[1:], "cwd": os.getcwd(), "path0": sys.path[0],
                  "probe": os.environ.get("LAUNCHER_PROBE"), "main": __name__}))
print("to stderr", file=sys.stderr)
if "--fail" in sys.argv:
    raise ValueError("the script failed")
if "--kill" in sys.argv:
    os.kill(os.getpid(), {signal})
sys.exit(int(sys.argv[1]))
"""


def script(tmp_path):
    path = tmp_path / "probe.py"
    path.write_text(SCRIPT.replace("{signal}", str(int(signal.SIGKILL))))
    return [sys.executable, str(path)]


def test_a_warm_run_is_the_cold_run(tmp_path, monkeypatch):
    monkeypatch.setenv("LAUNCHER_PROBE", "seen")  # a changed environment: a fresh server
    command = [*script(tmp_path), "3", "a b"]
    assert forks(command) and not forks(command, env={})
    work = tmp_path / "work"
    work.mkdir()
    done = run_captured(command, cwd=work)
    assert done.returncode == 3
    first, handler = done.stdout.splitlines()
    assert handler == "exit handler ran"
    assert json.loads(first) == {
        "argv": ["3", "a b"],
        "cwd": str(work),
        "path0": str(tmp_path),
        "probe": "seen",
        "main": "__main__",
    }
    assert done.stderr == "to stderr\n"


def test_a_failure_and_a_signal_are_exit_codes(tmp_path):
    failed = run_captured([*script(tmp_path), "0", "--fail"])
    assert failed.returncode == 1 and "ValueError: the script failed" in failed.stderr
    killed = run_captured([*script(tmp_path), "0", "--kill"])
    assert killed.returncode == -signal.SIGKILL
    assert run_captured([*script(tmp_path), "0"]).returncode == 0


def test_a_command_that_is_not_a_script_of_this_python_runs_cold(tmp_path, monkeypatch):
    monkeypatch.setenv("LAUNCHER_PROBE", "cold")  # its environment is the caller's
    command = ["sh", "-c", 'echo "$LAUNCHER_PROBE"; pwd; exit 4']
    assert not forks(command)
    done = run_captured(command, cwd=tmp_path)
    assert (done.returncode, done.stdout) == (4, f"cold\n{tmp_path}\n")


def test_the_server_lives_until_a_variable_it_reads_changes(tmp_path, monkeypatch):
    """pytest renames the running test in the environment at every step: the server stays
    (the child still sees the new name); any other change starts a fresh one."""
    probe = [*script(tmp_path), "0"]
    run_captured(probe)
    server = launcher._server.process.pid
    monkeypatch.setenv("PYTEST_CURRENT_TEST", "another test")
    run_captured(probe)
    assert launcher._server.process.pid == server
    monkeypatch.setenv("LAUNCHER_PROBE", "changed")
    assert json.loads(run_captured(probe).stdout.splitlines()[0])["probe"] == "changed"
    assert launcher._server.process.pid != server


def test_a_started_script_is_read_live_and_signalled_by_its_pid(tmp_path):
    """start_script returns while the script runs: its output read through a FIFO as it is
    written, its pid killed, its exit code the signal's."""
    path = tmp_path / "slow.py"
    path.write_text(
        "import signal, sys\nprint('ready', file=sys.stderr, flush=True)\nsignal.pause()\n"
    )
    fifo = tmp_path / "stderr"
    os.mkfifo(fifo)
    with start_script([sys.executable, str(path)], os.devnull, fifo) as run:
        with open(fifo, "rb") as errors:
            assert errors.readline() == b"ready\n"  # it runs, waiting for a signal
            os.kill(run.pid, signal.SIGKILL)
        assert run.wait() == -signal.SIGKILL == run.returncode
    with start_script([sys.executable, str(path)], os.devnull, os.devnull) as run:
        pass  # left running: killed on leaving the block, and the server serves again
    assert run.returncode == -signal.SIGKILL
    assert run_captured([*script(tmp_path), "0"]).returncode == 0
    with pytest.raises(ValueError, match="start_script forks a .py script of"):
        start_script(["sh", "-c", "true"], os.devnull)
