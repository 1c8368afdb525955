"""A trainer's start, cold (a new interpreter) against warm (forked by the launcher's server).

    python benchmarks/launch_speed.py [--repeats 3]

Times ``trainers/sac.py --cfg job`` (imports, config, no work) both ways, alternately; the
warm figures leave out the server's own start (its first run). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from torchrl_stitch.launcher import run_script
from torchrl_stitch.reporting import markdown_table

COMMAND = [sys.executable, str(Path(__file__).resolve().parents[1] / "trainers" / "sac.py")]


def seconds(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    command = [*COMMAND, "--cfg", "job"]
    server_start = seconds(lambda: run_script(command, "/dev/null"))
    cold, warm = [], []
    for _ in range(args.repeats):
        cold.append(seconds(lambda: subprocess.run(command, capture_output=True, check=True)))
        warm.append(seconds(lambda: run_script(command, "/dev/null")))
    rows = [
        ["cold (python trainers/sac.py)", f"{min(cold):.2f}", f"{max(cold):.2f}"],
        ["warm (launcher)", f"{min(warm):.2f}", f"{max(warm):.2f}"],
    ]
    print(markdown_table(["start", "best s", "worst s"], rows))
    print(f"\nthe server's own start, once per process that launches: {server_start:.2f} s")


if __name__ == "__main__":
    main()
