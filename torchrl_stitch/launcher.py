"""Run a trainer script as its own process, started warm.

Every stage is a trainer script run as a process of its own (its memory, its crash, its exit
code). A cold Python start imports torch, TorchRL, highway-env and Hydra again: seconds of CPU,
often more than a small stage's work. :func:`run_script` forks each run instead from a server
process that has imported those libraries once and done nothing else (no thread started, no
tensor made), so a child starts where a cold start would be after its imports. The project's
own modules are not preloaded: a child imports them from the working tree, as a cold start
does.

A command runs cold, as a plain subprocess, where there is no ``fork`` (Windows), where it is
not a Python script of this interpreter, or where it is given an environment of its own (the
preloaded libraries read theirs, ``OMP_NUM_THREADS`` for one, when the server imports them; a
server whose environment is no longer this process's, but for :data:`UNREAD`, is restarted).

The server is ``python -m torchrl_stitch.launcher``: one request a line on its stdin (JSON:
``argv``, ``stdout``, ``stderr``, ``env``, ``cwd``); on its stdout a line with the forked
child's ``pid``, then one with its exit code ``rc``.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

PRELOAD = (
    "torch",
    "tensordict",
    "torchrl",
    "gymnasium",
    "highway_env",
    "hydra",
    "omegaconf",
    "matplotlib.pyplot",
)
"""What the server imports once: the third-party libraries the trainers load."""

UNREAD = ("PYTEST_CURRENT_TEST",)
"""Variables no preloaded library reads, which change while the server serves: a change of
only these keeps the server (each child still gets the whole environment). pytest names the
running test in ``PYTEST_CURRENT_TEST``."""


def _read_environment() -> dict:
    """This process's environment as the preloaded libraries read it."""
    return {k: v for k, v in os.environ.items() if k not in UNREAD}


class _Server:
    """The warm server this process talks to, started on first use."""

    def __init__(self) -> None:
        self.env = _read_environment()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "torchrl_stitch.launcher"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    def start(self, request: dict) -> int:
        """Send a request; the forked child's pid."""
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        return self.reply()["pid"]

    def reply(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the launcher's server ended (exit code {self.process.wait()})")
        return json.loads(line)

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


_server: _Server | None = None
_lock = threading.Lock()


def _warm_server() -> _Server:
    global _server
    if _server is not None and _server.env != _read_environment():
        _server.close()
        _server = None
    if _server is None:
        _server = _Server()
        atexit.register(_server.close)
    return _server


def forks(command: Sequence[str], env: Mapping[str, str] | None = None) -> bool:
    """Whether :func:`run_script` starts ``command`` warm: a ``.py`` script run by this
    interpreter in this process's environment, on a system with ``fork``."""
    return (
        env is None
        and hasattr(os, "fork")
        and len(command) >= 2
        and command[0] == sys.executable
        and command[1].endswith(".py")
    )


def run_script(
    command: Sequence[str],
    stdout: str | Path,
    stderr: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    cwd: str | Path | None = None,
) -> int:
    """Run ``command`` (``[sys.executable, script, *args]``) and return its exit code (minus
    the signal's number where a signal ended it, as :mod:`subprocess` does), its output
    appended to the file ``stdout`` (and its errors to ``stderr``; default: the same file).
    ``env`` is its environment (default: this process's; given, the command runs cold),
    ``cwd`` its working folder (default: this one's)."""
    if not forks(command, env):
        with open(stdout, "a") as out, open(stderr or stdout, "a") as err:
            return subprocess.call(list(command), stdout=out, stderr=err, env=env, cwd=cwd)
    return start_script(command, stdout, stderr, cwd).wait()


class Started:
    """A script the warm server forked: its ``pid`` (to signal it) and :meth:`wait`. The
    server runs one script at a time: until it is waited for, another start waits. As a
    context manager it is killed and waited for on leaving the block, if still running."""

    def __init__(self, server: _Server, pid: int) -> None:
        self.server, self.pid = server, pid
        self.returncode: int | None = None

    def __enter__(self) -> Started:
        return self

    def __exit__(self, *exc) -> None:
        if self.returncode is None:
            with contextlib.suppress(ProcessLookupError):  # it ended on its own
                os.kill(self.pid, signal.SIGKILL)
            self.wait()

    def wait(self) -> int:
        """Its exit code, once it ended (minus the signal's number where a signal ended it)."""
        if self.returncode is None:
            try:
                self.returncode = self.server.reply()["rc"]
            finally:
                _lock.release()
        return self.returncode


def start_script(
    command: Sequence[str],
    stdout: str | Path,
    stderr: str | Path | None = None,
    cwd: str | Path | None = None,
) -> Started:
    """Fork ``command`` (``[sys.executable, script, *args]``, in this process's environment)
    from the warm server and return at once; its output is appended to ``stdout`` and
    ``stderr`` as :func:`run_script` appends it (a FIFO reads it live). Refuses a command
    that :func:`forks` does not start warm."""
    if not forks(command):
        raise ValueError(f"start_script forks a .py script of {sys.executable}, not {command}")
    request = {
        "argv": list(command[1:]),
        "stdout": str(stdout),
        "stderr": str(stderr or stdout),
        "env": dict(os.environ),
        "cwd": str(cwd or os.getcwd()),
    }
    _lock.acquire()
    try:
        server = _warm_server()
        return Started(server, server.start(request))
    except BaseException:
        _lock.release()
        raise


def run_captured(
    command: Sequence[str], cwd: str | Path | None = None, check: bool = False
) -> subprocess.CompletedProcess:
    """:func:`run_script` with its output captured, as ``subprocess.run(command,
    capture_output=True, text=True, check=check)`` returns it."""
    with tempfile.TemporaryDirectory() as folder:
        out, err = Path(folder) / "stdout", Path(folder) / "stderr"
        rc = run_script(command, out, err, cwd=cwd)
        done = subprocess.CompletedProcess(list(command), rc, out.read_text(), err.read_text())
    if check:
        done.check_returncode()
    return done


def _child(request: dict, replies: int) -> None:
    """In the forked child: ``python <argv>``'s environment, folder, files and ``sys.argv``,
    the script as ``__main__``, then the exit handlers an interpreter runs at its end; leaves
    with the script's exit code."""
    import runpy
    import traceback

    os.close(replies)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    for fd, path in ((1, request["stdout"]), (2, request["stderr"])):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(target, fd)
        os.close(target)
    if "numpy" in sys.modules:  # a cold start seeds numpy's global generator afresh
        sys.modules["numpy"].random.seed()
    script = os.path.abspath(request["argv"][0])
    sys.argv = [script, *request["argv"][1:]]
    sys.path[0] = os.path.dirname(script)  # as `python script.py` puts its folder first
    code = 0
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as done:
        if isinstance(done.code, int) or done.code is None:
            code = done.code or 0
        else:
            print(done.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code)


def _serve() -> None:
    """The server: preload, then fork a child per request and reply with its pid, then its
    exit code."""
    import importlib

    for module in PRELOAD:
        importlib.import_module(module)
    requests = os.fdopen(os.dup(0), "r")
    replies = os.dup(1)
    null = os.open(os.devnull, os.O_RDWR)
    os.dup2(null, 0)
    os.dup2(null, 1)  # a stray print can not garble the replies
    for line in requests:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(request, replies)
        os.write(replies, (json.dumps({"pid": pid}) + "\n").encode())
        _, status = os.waitpid(pid, 0)
        os.write(replies, (json.dumps({"rc": os.waitstatus_to_exitcode(status)}) + "\n").encode())


if __name__ == "__main__":
    _serve()
