"""The paired comparison of two committed sets of runs."""

import json
from pathlib import Path

import pytest

from torchrl_stitch.metrics import paired_difference, seed_route_scores
from torchrl_stitch.metrics.paired import main, paired_runs

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
PROBE = str(RESULTS / "native_ttc4_tightened" / "s{seed}_native_metrics.json")
REFERENCE = str(RESULTS / "native_gamma90_tightened" / "s{seed}_native_metrics.json")


def write(path, routes):
    path.write_text(json.dumps({"driving": {"routes": routes}}))


def test_the_cli_prints_the_paired_differences_of_committed_runs(capsys):
    result = main(["--tested", PROBE, "--reference", REFERENCE, "--seeds", "0", "1"])
    printed = capsys.readouterr().out
    assert "DS: tested 89.0, reference 89.1, paired -0.0 [-7.9, +8.0] on 2 seeds x 100" in printed
    assert "RC: tested 93.1, reference 92.7, paired +0.4 [-5.3, +6.1]" in printed
    # the library's statistic on the same files, not a copy of it
    routes = {s: json.load(open(PROBE.format(seed=s)))["driving"]["routes"] for s in (0, 1)}
    ref = {s: json.load(open(REFERENCE.format(seed=s)))["driving"]["routes"] for s in (0, 1)}
    want = paired_difference(seed_route_scores(routes, "rc"), seed_route_scores(ref, "rc"))
    assert result["rc"]["difference"] == want


def test_pairs_on_the_reference_routes_and_refuses_what_it_cannot_pair(tmp_path):
    write(tmp_path / "a0.json", [{"route_seed": 1, "ds": 50.0, "rc": 60.0}])
    write(tmp_path / "b0.json", [{"route_seed": 1, "ds": 40.0, "rc": 70.0}])
    a, b = str(tmp_path / "a{seed}.json"), str(tmp_path / "b{seed}.json")
    out = paired_runs([a], [str(tmp_path / "b0.json")], [0])  # a pattern, or a path a seed
    assert out["ds"]["difference"]["mean"] == 10.0 and out["rc"]["difference"]["mean"] == -10.0
    assert out["ds"]["tested"] == 50.0 and out["ds"]["reference"] == 40.0
    with pytest.raises(FileNotFoundError, match="no metrics file for seed 1"):
        paired_runs([a], [b], [0, 1])
    with pytest.raises(ValueError, match="one path for 2 seeds must hold"):
        paired_runs([str(tmp_path / "a0.json")], [b], [0, 1])
    with pytest.raises(ValueError, match="2 paths for the 1 seeds"):
        paired_runs([a, a], [b], [0])
    write(tmp_path / "b0.json", [{"route_seed": 2, "ds": 40.0, "rc": 70.0}])
    with pytest.raises(ValueError, match="missing for \\(seed, route\\) pairs"):
        paired_runs([a], [b], [0])
    (tmp_path / "c0.json").write_text("{}")
    with pytest.raises(ValueError, match="no per-route driving results"):
        paired_runs([str(tmp_path / "c{seed}.json")], [b], [0])
