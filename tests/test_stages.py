"""Stage caching: a rerun does nothing, a change reruns its stage and what reads it."""

import dataclasses
import json
import sys
from pathlib import Path

import pytest

from torchrl_stitch.stages import (
    RECORD,
    Stage,
    StageFailed,
    code_commit,
    commits,
    cpu_share,
    finishing_order,
    next_to_start,
    order,
    plan,
    run_stages,
    select,
    stage_key,
)

# a stand-in trainer: writes <out>/metrics.json holding its arguments and its thread count,
# counts its runs
TRAINER = """
import json, os, sys
from pathlib import Path
args = dict(a.split("=", 1) for a in sys.argv[1:])
if args.get("fail") == "true":
    print("boom: bad input")
    sys.exit(3)
out = Path(args["out"])
out.mkdir(parents=True, exist_ok=True)
threads = os.environ.get("OMP_NUM_THREADS")
(out / "metrics.json").write_text(json.dumps({**args, "threads": threads}))
with open(args["counter"], "a") as f:
    f.write(args["name"] + "\\n")
"""


@pytest.fixture
def trainer(tmp_path):
    path = tmp_path / "trainer.py"
    path.write_text(TRAINER)
    return path


def make_stages(tmp_path, trainer, lr=0.1, fail=False):
    counter = tmp_path / "runs.txt"

    def stage(name, config, needs=()):
        out = tmp_path / "out" / name
        return Stage(
            name,
            trainer,
            {"name": name, **config},
            out,
            paths={"out": out, "counter": counter},
            needs=needs,
        )

    # listed out of order on purpose: the runner orders them by what they need
    return [
        stage("fit", {"lr": lr, "fail": fail}, needs=["data"]),
        stage("data", {"steps": 10}),
        stage("eval", {"routes": 2}, needs=["fit", "data"]),
        stage("other", {"routes": 3}, needs=["data"]),
    ]


def runs(tmp_path):
    path = tmp_path / "runs.txt"
    return path.read_text().split() if path.exists() else []


def test_second_run_does_no_work_and_a_change_reruns_only_its_stage(tmp_path, trainer):
    first = run_stages(make_stages(tmp_path, trainer), tmp_path / "logs")
    assert [o.name for o in first] == ["data", "fit", "eval", "other"]
    assert all(o.status == "ran" for o in first)
    assert runs(tmp_path) == ["data", "fit", "eval", "other"]

    again = run_stages(make_stages(tmp_path, trainer), tmp_path / "logs")
    assert all(o.status == "cached" for o in again)
    assert runs(tmp_path) == ["data", "fit", "eval", "other"]  # nothing ran

    changed = run_stages(make_stages(tmp_path, trainer, lr=0.2), tmp_path / "logs")
    status = {o.name: o.status for o in changed}
    assert status == {"data": "cached", "fit": "ran", "eval": "ran", "other": "cached"}
    assert json.loads((tmp_path / "out" / "fit" / "metrics.json").read_text())["lr"] == "0.2"
    # the stale output was moved aside, not deleted
    stale = [p for p in (tmp_path / "out").iterdir() if p.name.startswith("fit.stale-")]
    assert len(stale) == 1 and json.loads((stale[0] / "metrics.json").read_text())["lr"] == "0.1"


def test_moving_the_outputs_keeps_the_keys(tmp_path, trainer):
    stages = make_stages(tmp_path, trainer)
    keys = {}
    for s in order(stages):
        keys[s.name] = stage_key(s, keys)
    moved = [
        Stage(
            s.name,
            s.script,
            s.config,
            Path("/elsewhere") / s.name,
            paths={"out": "/elsewhere"},
            needs=s.needs,
        )
        for s in stages
    ]
    moved_keys = {}
    for s in order(moved):
        moved_keys[s.name] = stage_key(s, moved_keys)
    assert moved_keys == keys


def test_plan_says_what_a_run_would_do_and_runs_nothing(tmp_path, trainer):
    def planned(**kwargs):
        return {s.name: status for s, status, _ in plan(make_stages(tmp_path, trainer, **kwargs))}

    assert planned() == dict.fromkeys(["data", "fit", "eval", "other"], "new")
    assert runs(tmp_path) == []
    first = {o.name: o.seconds for o in run_stages(make_stages(tmp_path, trainer), tmp_path)}
    cached = plan(make_stages(tmp_path, trainer))
    assert {s.name: (status, seconds) for s, status, seconds in cached} == {
        name: ("cached", seconds) for name, seconds in first.items()
    }
    # a changed stage and the stage reading it rerun; a folder without a record resumes
    (tmp_path / "out" / "other" / RECORD).unlink()
    assert planned(lr=0.2) == {"data": "cached", "fit": "stale", "eval": "stale", "other": "resume"}
    assert runs(tmp_path) == ["data", "fit", "eval", "other"]  # planning ran nothing


def test_an_interrupted_stage_is_handed_back_to_its_trainer(tmp_path, trainer):
    run_stages(make_stages(tmp_path, trainer), tmp_path / "logs")
    (tmp_path / "out" / "eval" / RECORD).unlink()  # killed before its record was written
    status = {
        o.name: o.status for o in run_stages(make_stages(tmp_path, trainer), tmp_path / "logs")
    }
    assert status["eval"] == "ran" and status["fit"] == "cached"
    assert not any(p.name.startswith("eval.stale") for p in (tmp_path / "out").iterdir())


def test_a_failed_stage_names_itself_and_its_log(tmp_path, trainer):
    with pytest.raises(
        StageFailed,
        match=r"stage fit failed \(exit code 3\); its log: .*fit\.log"
        r"(.|\n)*boom: bad input",
    ):
        run_stages(make_stages(tmp_path, trainer, fail=True), tmp_path / "logs")
    assert runs(tmp_path) == ["data"]
    assert not (tmp_path / "out" / "fit" / RECORD).exists()


def test_order_rejects_cycles_and_unknown_stages(trainer, tmp_path):
    a = Stage("a", trainer, {}, tmp_path / "a", needs=["b"])
    b = Stage("b", trainer, {}, tmp_path / "b", needs=["a"])
    with pytest.raises(ValueError, match="cycle"):
        order([a, b])
    with pytest.raises(ValueError, match="stage 'a' needs unknown stage 'b'"):
        order([a])
    with pytest.raises(ValueError, match="unique"):
        order([b, b])


def fits_and_drives(tmp_path, trainer):
    """Two fits on one dataset and a drive of each, listed fits first (as the experiment's
    graph lists them)."""
    counter = tmp_path / "runs.txt"

    def stage(name, needs=()):
        out = tmp_path / "out" / name
        return Stage(name, trainer, {"name": name}, out, {"out": out, "counter": counter}, needs)

    return [
        stage("data"),
        stage("fit_a", ["data"]),
        stage("fit_b", ["data"]),
        stage("drive_a", ["fit_a"]),
        stage("drive_b", ["fit_b", "data"]),
    ]


FINISHING = ["data", "fit_a", "drive_a", "fit_b", "drive_b"]
"""Each drive right after its fit: a run stopped after three stages has one chain whole."""


def test_a_run_finishes_each_chain_before_it_begins_the_next(tmp_path, trainer):
    stages = fits_and_drives(tmp_path, trainer)
    assert [s.name for s in order(stages)] == ["data", "fit_a", "fit_b", "drive_a", "drive_b"]
    assert [s.name for s in finishing_order(stages)] == FINISHING
    assert [stage.name for stage, *_ in plan(stages)] == FINISHING
    run_stages(stages, tmp_path / "logs")
    assert runs(tmp_path) == FINISHING


def test_on_ray_a_ready_drive_goes_before_a_fit_not_begun(tmp_path, trainer):
    """On one CPU, Ray tasks run in the finishing order too (handed to Ray as they become
    ready, not all at once, which would run every fit first); a stage asking two CPUs (a
    training) runs on the one there is, not never."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    stages = fits_and_drives(tmp_path, trainer)
    stages[1] = dataclasses.replace(stages[1], cpus=2)
    try:
        run_stages(stages, tmp_path / "logs", executor="ray")
    finally:
        ray.shutdown()
    assert runs(tmp_path) == FINISHING


def stand_in(name, needs=(), cpus=1):
    return Stage(name, "trainer.py", {}, Path(name), needs=needs, cpus=cpus)


def test_the_next_stage_to_start_is_the_first_ready_one_if_its_cpus_are_free():
    data, fit, train = stand_in("data"), stand_in("fit", ["data"]), stand_in("train", cpus=2)
    waiting = [data, fit, train]
    assert next_to_start(waiting, set(), busy=0, cpus=4) is data
    assert next_to_start(waiting[1:], set(), busy=1, cpus=4) is train  # fit is not ready
    assert next_to_start(waiting[1:], set(), busy=1, cpus=2) is None  # train waits for a CPU
    assert next_to_start([train, fit], {"data"}, busy=1, cpus=2) is None  # none passes it
    assert next_to_start([train], set(), busy=0, cpus=1) is train  # alone, on the one CPU
    assert cpu_share(train, 1) == 1 and cpu_share(train, 8) == 2
    assert next_to_start([fit], set(), busy=0, cpus=2) is None  # its need is not done


@pytest.mark.parametrize("executor", ["serial", "ray"])
def test_a_stage_may_start_refuses_is_left_with_what_needs_it_and_a_rerun_runs_them(
    tmp_path, trainer, executor
):
    """``may_start`` (a deadline) leaves a stage and those that need it for a later run; the
    others run; the next run continues with exactly what was left."""
    if executor == "ray":
        ray = pytest.importorskip("ray")
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        asked = []

        def may_start(stage):
            asked.append(stage.name)
            return stage.name != "fit"

        stages = make_stages(tmp_path, trainer)
        first = run_stages(stages, tmp_path / "logs", executor=executor, may_start=may_start)
        status = {o.name: o.status for o in first}
        assert status == {"data": "ran", "fit": "left", "eval": "left", "other": "ran"}
        assert sorted(runs(tmp_path)) == ["data", "other"] and "eval" not in asked
        assert not (tmp_path / "out" / "fit").exists()
        again = run_stages(stages, tmp_path / "logs", executor=executor)
        assert {o.name: o.status for o in again} == {
            "data": "cached",
            "fit": "ran",
            "eval": "ran",
            "other": "cached",
        }
    finally:
        if executor == "ray":
            ray.shutdown()


def test_select_runs_the_matching_stages_and_what_they_need(tmp_path, trainer):
    stages = make_stages(tmp_path, trainer)
    assert [s.name for s in select(stages, ["ev*"])] == ["fit", "data", "eval"]
    assert [s.name for s in select(stages, ["other", "data"])] == ["data", "other"]
    outcomes = run_stages(select(stages, ["other"]), tmp_path / "logs")
    assert [o.name for o in outcomes] == ["data", "other"]
    assert runs(tmp_path) == ["data", "other"]
    with pytest.raises(ValueError, match=r"no stage matches \['native/\*'\]; the stages are "):
        select(stages, ["fit", "native/*"])


def test_command_quotes_hydra_values(tmp_path):
    stage = Stage(
        "s", "t.py", {"cases": ["case1", "case5"], "x": None, "flag": True, "name": "a b"}, tmp_path
    )
    assert stage.command() == [
        sys.executable,
        "t.py",
        "cases=[case1,case5]",
        "x=null",
        "flag=true",
        "name='a b'",
    ]


def test_every_stage_records_the_commit_its_code_ran_at(tmp_path):
    """A stage whose trainer lives in a git checkout records the checkout's commit, marked
    ``+dirty`` when its tracked files differ; the outcomes group the stages by commit."""
    import subprocess

    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run([*git, "init", "-q"], check=True)
    (repo / "trainer.py").write_text(TRAINER)
    subprocess.run([*git, "add", "trainer.py"], check=True)
    subprocess.run([*git, "commit", "-qm", "trainer"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    stages = make_stages(tmp_path, repo / "trainer.py")
    outcomes = run_stages(stages, tmp_path / "logs")
    assert commits(outcomes) == {head.strip(): [o.name for o in outcomes]}
    assert json.loads((tmp_path / "out" / "data" / RECORD).read_text())["commit"] == head.strip()
    (repo / "trainer.py").write_text(TRAINER + "\n# an edit\n")
    assert code_commit(repo / "trainer.py") == head.strip() + "+dirty"
    changed = run_stages(make_stages(tmp_path, repo / "trainer.py", lr=0.2), tmp_path / "logs")
    by_commit = commits(changed)  # the cached stages keep the commit they ran at
    assert by_commit == {head.strip(): ["data", "other"], head.strip() + "+dirty": ["fit", "eval"]}
    assert code_commit(tmp_path / "trainer.py") is None  # outside a checkout: unrecorded


def test_ray_runs_the_graph_as_the_serial_executor_does(tmp_path, trainer):
    """executor="ray": each stage a Ray task after the stages it needs; the same keys,
    records and outputs as serial (the driver's thread count, not the one Ray gives a task),
    a rerun all cached, a failing stage named."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        results = {}
        for executor in ("serial", "ray"):
            root = tmp_path / executor
            root.mkdir()
            outcomes = run_stages(make_stages(root, trainer), root / "logs", executor=executor)
            outputs = {
                name: {
                    k: v
                    for k, v in json.loads(
                        (root / "out" / name / "metrics.json").read_text()
                    ).items()
                    if k not in ("out", "counter")
                }
                for name in ("data", "fit", "eval", "other")
            }
            results[executor] = ([(o.name, o.key, o.status) for o in outcomes], outputs)
            assert sorted(runs(root)) == ["data", "eval", "fit", "other"]
        assert results["ray"] == results["serial"]
        root = tmp_path / "ray"
        again = run_stages(make_stages(root, trainer), root / "logs", executor="ray")
        assert {o.status for o in again} == {"cached"}
        with pytest.raises(StageFailed, match="stage fit failed"):
            run_stages(make_stages(root, trainer, fail=True), root / "logs", executor="ray")
    finally:
        ray.shutdown()


def test_a_resumed_stage_records_the_seconds_of_every_attempt(tmp_path, trainer):
    """A killed attempt leaves its seconds beside its folder; the attempt that finishes adds
    its own and clears the file. Without the folder to resume, earlier seconds are not
    counted."""
    from torchrl_stitch.stages import elapsed_file

    stages = make_stages(tmp_path, trainer)
    data = next(s for s in stages if s.name == "data")
    elapsed_file(data).parent.mkdir(parents=True)
    elapsed_file(data).write_text("1000.0")  # an attempt killed before its folder existed
    first = {o.name: o.seconds for o in run_stages(stages, tmp_path / "logs")}
    assert first["data"] < 1000.0 and not elapsed_file(data).exists()

    (tmp_path / "out" / "eval" / RECORD).unlink()  # killed after 1,000 s, its folder kept
    elapsed_file(next(s for s in stages if s.name == "eval")).write_text("1000.0")
    again = {o.name: o for o in run_stages(stages, tmp_path / "logs")}
    assert again["eval"].status == "ran" and 1000.0 < again["eval"].seconds < 1000.0 + 60
    record = json.loads((tmp_path / "out" / "eval" / RECORD).read_text())
    assert record["seconds"] == again["eval"].seconds
    assert not (tmp_path / "out" / ".eval.elapsed").exists()


def test_a_running_stage_writes_its_seconds_as_it_goes(tmp_path):
    """While an attempt runs its clock is written every few seconds (here every 10 ms), so a
    kill loses at most that much."""
    import threading

    from torchrl_stitch.stages import attempt_clock, elapsed_file

    stage = Stage("s", "trainer.py", {}, tmp_path / "out" / "s")
    tick = threading.Event()  # never set: its wait bounds each look at the file to 1 ms
    with attempt_clock(stage, every_s=0.01) as elapsed:
        for _ in range(2000):
            if elapsed_file(stage).exists():
                break
            tick.wait(0.001)
        assert elapsed_file(stage).exists(), "no write within 2 s of a 10 ms clock"
        assert 0.0 < float(elapsed_file(stage).read_text()) <= elapsed()
