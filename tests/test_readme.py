"""The README's library example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_use_it_in_your_own_project_example_runs(capsys):
    section = README.read_text().split("## Use it in your own TorchRL project", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    gap = float(re.search(r"old encoder's: ([0-9.]+)", capsys.readouterr().out).group(1))
    assert gap < 0.05  # the stitched latent is the old encoder's, nearly
    assert namespace["td"]["latent"].shape[-1] == 16
