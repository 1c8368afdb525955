"""The README and the docs: the library example runs as written, every table is its
files', the README stays an entry."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_the_use_it_in_your_own_project_example_runs(capsys):
    section = README.read_text().split("## Use it in your own TorchRL project", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    gap = float(re.search(r"old encoder's: ([0-9.]+)", capsys.readouterr().out).group(1))
    assert gap < 0.05  # the stitched latent is the old encoder's, nearly
    assert namespace["td"]["latent"].shape[-1] == 16


def test_every_rendered_table_equals_its_files():
    """The README's and the docs' tables are what `python -m torchrl_stitch.doc_tables`
    writes from the committed result files."""
    from torchrl_stitch import doc_tables

    for page in doc_tables.pages():
        text = page.read_text()
        assert doc_tables.render(text) == text, f"{page}: run python -m torchrl_stitch.doc_tables"
    assert "<!-- table: demo -->" in README.read_text()  # the first screen: the demo's Table 1


def test_a_table_that_drifted_from_its_file_is_rewritten(tmp_path):
    from torchrl_stitch import doc_tables

    page = (ROOT / "docs" / "results.md").read_text()
    drifted = re.sub(r"\*\*mean of 6\*\* \| \*\*[0-9.]+\*\*", "**mean of 6** | **99.9**", page)
    assert drifted != page and doc_tables.render(drifted) == page
    with pytest.raises(ValueError, match="unknown table 'nope'"):
        doc_tables.render("<!-- table: nope -->\n<!-- /table: nope -->")


def test_the_readme_is_an_entry_and_its_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        assert (ROOT / target).exists(), target
    for name in ("LICENSE", "CITATION.cff", "CHANGELOG.md"):
        assert (ROOT / name).exists()


def test_the_model_zoo_lists_each_shipped_stage_with_its_score_and_size(tmp_path):
    """A seeded native stack names its env seed and its own blind control's DS."""
    import json

    from torchrl_stitch import doc_tables

    files = {"model.safetensors": {"sha256": "0", "bytes": 2_500_000}}
    manifest = {
        "native/m1/s2": {"commit": "c" * 40, "files": {"w": {"sha256": "0", "bytes": 5_600_000}}},
        "perception/m7": {"commit": "a" * 40, "files": files},
    }
    (tmp_path / "pretrained" / "full").mkdir(parents=True)
    (tmp_path / "pretrained" / "full" / "MANIFEST.json").write_text(json.dumps(manifest))
    for stage, metrics in {
        "perception__m7": {"test": {"map50": 0.95}},
        "native__m1__s2": {"driving": {"ds": {"mean": 90.04}}},
        "blind__m1__s2": {"driving": {"ds": {"mean": 25.0}}},
    }.items():
        (tmp_path / "docs" / "results" / "full" / stage).mkdir(parents=True)
        (tmp_path / "docs" / "results" / "full" / stage / "metrics.json").write_text(
            json.dumps(metrics)
        )
    rows = doc_tables.model_zoo(tmp_path).splitlines()[2:]
    assert rows == [
        "| `perception/m7` | cnn_mlp fused, suite2 sim, detection | mAP@50 0.950 | 2.5 "
        "| `aaaaaaa` |",
        "| `native/m1/s2` | world model + SAC on m1's latent, env seed 2 | DS 90.0 (blind 25.0) "
        "| 5.6 | `ccccccc` |",
        "| **2 stages** |  |  | **8.1** |  |",
    ]


def test_the_frames_table_pivots_the_sweep_and_leaves_a_missing_m_empty(tmp_path):
    """One row per case and stitcher; a case swept without some m shows '-' there; the
    every-frame column names its count; lambda points are not frames."""
    import json

    from torchrl_stitch import doc_tables

    def point(case, m, every, ds, miou, align_weight=None):
        return {"case": case, "stitcher": "moments", "pairs": m, "all_pairs": every,
                "align_weight": align_weight, "ds": ds, "miou": miou}  # fmt: skip

    points = [
        point("case1", 256, False, 20.04, 0.31),
        point("case1", 2048, True, 23.0, 0.5),
        point("case2", 512, False, 30.0, 0.4),
        point("case2", 2048, True, 31.0, 0.6),
        point("case2", 2048, True, 99.0, 0.9, align_weight=0.0),
    ]
    path = tmp_path / doc_tables.UNPAIRED_FRAMES
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"points": points}))
    lines = doc_tables.unpaired_frames(tmp_path).splitlines()
    assert lines[0] == "| case | stitcher | m = 256 | m = 512 | every frame (m) |"
    assert lines[2:] == [
        "| case1 | moments | 20.0 / 0.310 | - | 23.0 / 0.500 (2,048) |",
        "| case2 | moments | - | 30.0 / 0.400 | 31.0 / 0.600 (2,048) |",
    ]


def test_the_fit_table_reads_each_fit_and_drive_of_the_kind_in_the_ledger(tmp_path):
    """A row per case and env seed with both its stages held; a snapshot step the fit did
    not reach shows '-'; another kind's stages and a fit without its drive are not rows."""
    import json

    from torchrl_stitch import doc_tables
    from torchrl_stitch.ledger import ledger_dir

    def hold(stage, metrics):
        folder = ledger_dir("full", tmp_path) / stage.replace("/", "__")
        folder.mkdir(parents=True)
        (folder / "metrics.json").write_text(json.dumps(metrics))

    def fit(steps):
        return {
            "decoder_metric": "miou",
            "fit_curve": [{"step": s, "miou": s / 4000} for s in steps],
        }

    def drive(steps, ds):
        curve = [{"step": s, "total_variation": 1 - s / 4000} for s in steps]
        return {"d_A": {"fit_curve": curve}, "driving": {"ds": {"mean": ds}}}

    every = [256, 512, 1024, 2000]
    hold("stitch/case2/world_model/s1", fit(every))
    hold("eval/case2/world_model/s1", drive(every, 61.04))
    hold("stitch/case1/world_model", fit(every[:3]))
    hold("eval/case1/world_model", drive(every[:3], 40.0))
    hold("stitch/case3/world_model", fit(every))  # its drive not held
    hold("stitch/case1/world_model_long", fit(every))  # another kind, its name longer
    hold("eval/case1/world_model_long", drive(every, 90.0))
    lines = doc_tables.fit_curve(tmp_path, "world_model").splitlines()
    assert lines[0] == "| case | env seed | step 256 | step 512 | step 1,024 | step 2,000 | DS |"
    assert lines[2:] == [
        "| case1 | 0 | 0.936 / 0.064 | 0.872 / 0.128 | 0.744 / 0.256 | - | 40.0 |",
        "| case2 | 1 | 0.936 / 0.064 | 0.872 / 0.128 | 0.744 / 0.256 | 0.500 / 0.500 | 61.0 |",
    ]
