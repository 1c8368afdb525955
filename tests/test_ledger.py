"""The results ledger and the shipped weights: exported from a run, restored instead of run,
rebuilt only where a stage that runs reads what they do not ship (stand-in trainers)."""

import json
import subprocess

import pytest

from torchrl_stitch.ledger import (
    MANIFEST,
    REPO,
    default_stores,
    export,
    ledger_dir,
    pretrained_dir,
)
from torchrl_stitch.prerequisites import without_unheld
from torchrl_stitch.stages import RECORD, Stage, decide, plan, restore_held, run_stages

# a stand-in trainer: writes its arguments, a checkpoint, and with weights=<name> the weights
# a hub stage ships; counts its runs
TRAINER = """
import json, sys
from pathlib import Path
args = dict(a.split("=", 1) for a in sys.argv[1:])
out = Path(args["out"])
out.mkdir(parents=True, exist_ok=True)
(out / "metrics.json").write_text(json.dumps(args))
(out / "figure.png").write_bytes(b"png")
(out / "drive.gif").write_bytes(b"gif")
(out / "step.pt").write_bytes(b"checkpoint")
if "weights" in args:
    (out / (args["weights"] + ".safetensors")).write_bytes(b"weights of " + args["name"].encode())
    (out / (args["weights"] + ".json")).write_text("{}")
with open(args["counter"], "a") as f:
    f.write(args["name"] + "\\n")
"""


@pytest.fixture
def trainer(tmp_path):
    """The stand-in trainer, committed in a git checkout of its own (a clean commit)."""
    code = tmp_path / "code"
    code.mkdir()
    (code / "trainer.py").write_text(TRAINER)
    for args in (["init", "-q"], ["add", "."], ["commit", "-qm", "trainer"]):
        subprocess.run(
            ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=code, check=True
        )
    return code / "trainer.py"


def make_stages(root, trainer, routes=2):
    counter = root.parent / f"{root.name}_runs.txt"

    def stage(name, config, needs=(), folder=None):
        out = root / (folder or name.replace("/", "_"))
        config = {"name": name, **({} if folder else {"preset": "p"}), **config}
        return Stage(
            name, trainer, config, out, paths={"out": out, "counter": counter}, needs=needs
        )

    return [
        stage("collect/sim", {"steps": 10}, folder="sim_p"),  # a dataset: its size, no preset
        stage("native/m1", {"weights": "downstream"}, needs=["collect/sim"]),
        stage("stitch/case1/linear", {"ridge": 0.0}, needs=["collect/sim"]),
        stage("eval/case1/linear", {"routes": routes}, needs=["native/m1", "stitch/case1/linear"]),
        stage("blind/m1", {"routes": 3}, needs=["native/m1"]),
    ]


def runs(root):
    path = root.parent / f"{root.name}_runs.txt"
    return path.read_text().split() if path.exists() else []


@pytest.fixture
def exported(tmp_path, trainer):
    """A run of the stand-in graph, exported into a checkout ``repo``."""
    run_stages(make_stages(tmp_path / "first", trainer), tmp_path / "logs")
    repo = tmp_path / "repo"
    assert set(export(tmp_path / "first", "p", repo).values()) == {"added"}
    return repo


def test_the_ledger_keeps_records_and_figures_and_pretrained_the_hub_weights(exported):
    ledger, pretrained = ledger_dir("p", exported), pretrained_dir("p", exported)
    assert sorted(p.name for p in ledger.iterdir()) == [
        "STATUS.md",
        "blind__m1",
        "collect__sim",
        "eval__case1__linear",
        "native__m1",
        "stitch__case1__linear",
    ]
    assert sorted(p.name for p in (ledger / "native__m1").iterdir()) == [
        "drive.gif",
        "figure.png",
        "metrics.json",
        RECORD,
    ]  # no checkpoint, no weights
    assert sorted(p.name for p in (pretrained / "native__m1").iterdir()) == [
        "downstream.json",
        "downstream.safetensors",
        RECORD,
    ]
    status = (ledger / "STATUS.md").read_text()
    assert "5 stages" in status and "| `native/m1` |" in status and "| yes |" in status
    manifest = json.loads((pretrained / MANIFEST).read_text())
    assert list(manifest) == ["native/m1"]
    record = json.loads((ledger / "native__m1" / RECORD).read_text())
    assert manifest["native/m1"]["key"] == record["key"]
    assert len(manifest["native/m1"]["commit"]) == 40
    assert manifest["native/m1"]["files"]["downstream.safetensors"]["bytes"] == len(
        b"weights of native/m1"
    )


def test_a_fresh_root_restores_every_stage_and_runs_none(tmp_path, trainer, exported):
    fresh = tmp_path / "fresh"
    stores = default_stores("p", exported)
    stages = make_stages(fresh, trainer)
    assert {s.name: status for s, status, _ in plan(stages, stores)} == dict.fromkeys(
        [s.name for s in stages], "restore"
    )
    outcomes = run_stages(stages, tmp_path / "logs", stores=stores)
    assert {o.status for o in outcomes} == {"restored"}
    assert runs(fresh) == []
    assert (fresh / "native_m1" / "downstream.safetensors").read_bytes() == b"weights of native/m1"
    assert not (fresh / "stitch_case1_linear" / "step.pt").exists()
    assert (fresh / "sim_p" / "metrics.json").exists()  # the dataset's record, by its folder
    again = run_stages(make_stages(fresh, trainer), tmp_path / "logs", stores=stores)
    assert {o.status for o in again} == {"cached"}


def test_restore_held_readies_a_root_for_a_run_without_stores(tmp_path, trainer, exported):
    """A new machine's root, restored from the stores and run nothing; a later run that
    cannot read those stores (a pinned checkout's older ledger) finds every stage there, and
    rebuilds only what a stage that must run reads and the stores did not ship."""
    fresh = tmp_path / "fresh"
    restored = restore_held(make_stages(fresh, trainer), default_stores("p", exported))
    assert {o.status for o in restored} == {"restored"} and len(restored) == 5
    assert runs(fresh) == [] and restore_held(make_stages(fresh, trainer), [exported]) == []
    later = run_stages(make_stages(fresh, trainer, routes=9), tmp_path / "logs")  # no stores
    assert {o.name: o.status for o in later} == {
        "collect/sim": "ran",  # a dataset, not shipped, that the changed evaluation reads
        "native/m1": "cached",
        "stitch/case1/linear": "ran",  # its fitted stitcher, not shipped: the same
        "eval/case1/linear": "ran",
        "blind/m1": "cached",
    }


def test_a_run_that_only_reads_some_stages_keeps_those_held_and_names_the_others(
    tmp_path, trainer, exported
):
    """The demo's baselines: read where the ledger (or the root) holds them, never run."""
    stores = default_stores("p", exported)
    stages = make_stages(tmp_path / "fresh", trainer, routes=5)  # the eval's key: not held
    kept, unheld = without_unheld(stages, ["blind/m1", "eval/case1/linear"], stores)
    assert unheld == ["eval/case1/linear"]
    assert [s.name for s in kept] == [s.name for s in stages if s.name != "eval/case1/linear"]
    assert without_unheld(stages, ["blind/m1"], [])[1] == ["blind/m1"]  # no store: not held
    run_stages(kept, tmp_path / "logs", stores=stores)  # held by the root from now on
    assert without_unheld(stages, ["blind/m1"], [])[1] == []
    assert runs(tmp_path / "fresh") == []


def test_a_changed_stage_rebuilds_only_the_unshipped_outputs_it_reads(tmp_path, trainer, exported):
    fresh = tmp_path / "fresh"
    stores = default_stores("p", exported)
    run_stages(make_stages(fresh, trainer), tmp_path / "logs", stores=stores)
    changed = make_stages(fresh, trainer, routes=5)
    assert {s.name: status for s, status, _ in plan(changed, stores)} == {
        "collect/sim": "rebuild",  # the stitcher's rebuild reads the dataset
        "native/m1": "cached",  # its weights are shipped
        "stitch/case1/linear": "rebuild",  # the changed evaluation reads the fitted stitcher
        "eval/case1/linear": "stale",
        "blind/m1": "cached",
    }
    outcomes = {o.name: o.status for o in run_stages(changed, tmp_path / "logs", stores=stores)}
    assert runs(fresh) == ["collect/sim", "stitch/case1/linear", "eval/case1/linear"]
    assert outcomes["native/m1"] == "cached"
    assert (fresh / "stitch_case1_linear" / "step.pt").exists()


def test_what_a_trainer_reads_itself_is_rebuilt_where_only_its_record_is_held(
    tmp_path, trainer, exported
):
    """A trainer's own prerequisites (``reads``: the fitted stitcher it drives with) on a
    fresh root: the stitcher, whose files are not shipped, is rebuilt from the dataset it
    reads; what nothing reads stays a restored record, the shipped stack is restored."""
    fresh = tmp_path / "fresh"
    stages = [s for s in make_stages(fresh, trainer) if not s.name.startswith(("eval", "blind"))]
    stores = default_stores("p", exported)
    assert {s.name: a for s, a, _ in plan(stages, stores)} == dict.fromkeys(
        ("collect/sim", "native/m1", "stitch/case1/linear"), "restore"
    )
    outcomes = run_stages(stages, tmp_path / "logs", stores=stores, reads=["stitch/case1/linear"])
    assert runs(fresh) == ["collect/sim", "stitch/case1/linear"]
    assert {o.name: o.status for o in outcomes}["native/m1"] == "restored"
    assert (fresh / "stitch_case1_linear" / "step.pt").exists()


def test_the_export_says_what_changed_and_refuses_a_dirty_commit(tmp_path, trainer, exported):
    assert set(export(tmp_path / "first", "p", exported).values()) == {"same"}
    (trainer.parent / "trainer.py").write_text(TRAINER + "\n")  # a working tree with changes
    run_stages(make_stages(tmp_path / "first", trainer, routes=5), tmp_path / "logs")
    with pytest.raises(ValueError, match=r"working tree with changes: \['eval/case1/linear'\]"):
        export(tmp_path / "first", "p", exported)


def test_shipped_weights_that_differ_from_the_manifest_are_refused(exported):
    weights = pretrained_dir("p", exported) / "native__m1" / "downstream.safetensors"
    weights.write_bytes(b"version https://git-lfs.github.com/spec/v1")
    with pytest.raises(ValueError, match=r"native__m1/downstream.safetensors is not the file"):
        default_stores("p", exported)


def test_every_stage_the_committed_ledger_holds_restores_in_the_graph_that_made_it(tmp_path):
    """The long run's stages stay valid across commits: a change to a stage's config or
    definitions that moved its key would make the full report (or the committed unpaired
    frames sweep, `docs/results.md`) rerun it from scratch."""
    import experiment as runner  # trainers/experiment.py
    import pairs as sweep  # trainers/pairs.py
    from hydra import compose, initialize_config_dir

    from torchrl_stitch.prerequisites import with_prerequisites

    frames = ["cases=[case1,case2,case3,case4,case5,case6]", "pairs=[256,512,1024,null]"]
    frames += ["stitchers=[decoder_pseudo,moments]", "align_weights=[]"]
    with initialize_config_dir(str(REPO / "trainers" / "config"), version_base="1.3"):
        cfg = compose("experiment", overrides=["preset=full", f"root={tmp_path}"])
        frames_cfg = compose("pairs", overrides=["preset=full", f"root={tmp_path}", *frames])
    stages = runner.make_stages(cfg, list(cfg.cases), list(cfg.alignment_cases or cfg.cases))
    points = with_prerequisites(frames_cfg, sweep.make_stages(frames_cfg).values())
    stages += [s for s in points if s.name.startswith("pairs")]
    held = {p.name.replace("__", "/") for p in ledger_dir("full").iterdir() if p.is_dir()}
    actions = {s.name: action for s, _, _, action, _ in decide(stages, default_stores("full"))}
    assert {"native/m1", "stitch/case1/linear", "pairs_eval/case6/moments/mall"} <= held & set(
        actions
    )
    moved = {n: a for n, a in actions.items() if n in held and a not in ("restore", "rebuild")}
    assert not moved, f"ledger stages whose key their graph no longer computes: {moved}"


def test_the_sweeps_runner_restores_what_the_stores_hold_unless_told_not_to(
    tmp_path, trainer, exported, monkeypatch
):
    """pairs.py, chain.py and ladder.py run their graphs through `run_graph`: by default it
    restores from the stages' preset's stores, as the experiment does; `restore=false` runs
    every stage here."""
    from torchrl_stitch import prerequisites

    monkeypatch.setattr(prerequisites, "default_stores", lambda p: default_stores(p, exported))
    restored = prerequisites.run_graph(make_stages(tmp_path / "a", trainer), tmp_path, "sweep")
    assert {o.status for o in restored} == {"restored"} and runs(tmp_path / "a") == []
    ran = prerequisites.run_graph(make_stages(tmp_path / "b", trainer), tmp_path, "sweep", False)
    assert {o.status for o in ran} == {"ran"} and len(runs(tmp_path / "b")) == 5


def test_a_sweep_with_stop_by_starts_no_stage_past_it_and_writes_no_report(
    tmp_path, trainer, capsys
):
    """`stop_by` of the sweeps (`run_graph`) as of the experiment: a deadline already past
    leaves every stage for a later run, which says so; one an hour away runs them all."""
    from torchrl_stitch import prerequisites

    stages = make_stages(tmp_path / "a", trainer)
    left = prerequisites.run_graph(stages, tmp_path, "sweep", False, "2000-01-01T00:00")
    assert {o.status for o in left} == {"left"} and runs(tmp_path / "a") == []
    assert prerequisites.left_for_later(left, "2000-01-01T00:00")
    assert "stop_by=2000-01-01T00:00: 5 stages left for a later run" in capsys.readouterr().out
    ran = prerequisites.run_graph(stages, tmp_path, "sweep", False, "1h")
    assert {o.status for o in ran} == {"ran"} and len(runs(tmp_path / "a")) == 5
    assert not prerequisites.left_for_later(ran, "1h")
    with pytest.raises(ValueError, match="stop_by='soon' is neither a duration"):
        prerequisites.run_graph(stages, tmp_path, "sweep", False, "soon")


def test_a_rerun_stage_runs_here_and_is_compared_with_its_ledger_entry(tmp_path, trainer, exported):
    """`rerun=` (experiment): the named stage runs whatever holds its key, what it reads is
    rebuilt or restored as for any run, and its figures are compared with its entry's: equal
    where the code computes it alike, the differing figure named where it does not."""
    from torchrl_stitch.reproduction import compare_with_stores, reproduced_markdown

    stores = default_stores("p", exported)
    stages = make_stages(tmp_path / "again", trainer)
    outcomes = run_stages(stages, tmp_path / "logs", stores=stores, rerun=["eval/case1/linear"])
    status = {o.name: o.status for o in outcomes}
    assert status == {
        "collect/sim": "ran",  # rebuilt: read by the fit the drive reads (the ledger: records)
        "native/m1": "restored",  # the shipped weights
        "stitch/case1/linear": "ran",
        "eval/case1/linear": "ran",  # held by the ledger, run again
        "blind/m1": "restored",
    }
    (row,) = compare_with_stores([stages[3]], outcomes, stores)
    assert row["figures"] == 3 and row["differing"] == []  # name, preset, routes; not paths
    assert row["recorded_at"] == row["rerun_at"] is not None
    entry = exported / "docs" / "results" / "p" / "eval__case1__linear" / "metrics.json"
    figures = json.loads(entry.read_text())
    entry.write_text(json.dumps({**figures, "routes": "3"}))  # a ledger made by other code
    (row,) = compare_with_stores([stages[3]], outcomes, stores)
    assert row["differing"] == [{"figure": "routes", "rerun": "2", "recorded": "3"}]
    text = reproduced_markdown([row], "python trainers/experiment.py rerun=[eval/*]")
    assert "| `eval/case1/linear` |" in text and "| 3 | 1 | 1 | `routes`: '2' vs '3' |" in text


def test_a_float_s_rounding_is_told_from_another_figure():
    from torchrl_stitch.reporting import differing_figures
    from torchrl_stitch.reproduction import REL_TOL, relative_difference

    def rel(a, b):
        return relative_difference({"rerun": a, "recorded": b})

    assert rel(0.157913, 0.157911) < REL_TOL < rel(90.9, 91.2)  # a thread sum; a route's score
    assert rel("m1", "m2") == rel(1.0, None) == rel(True, False) == float("inf")
    ours = {"ds": 90.9, "seconds_s": 3.0, "config": {"seed": 1}, "run": "/a/b", "n": [1, 2]}
    theirs = {"ds": 90.9, "seconds_s": 4.0, "config": {"seed": 2}, "run": "/c/d", "n": [1, 3]}
    assert differing_figures(ours, theirs) == (3, [("n[1]", 2, 3)])
