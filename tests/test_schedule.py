"""The critical path and the makespan of a stage graph, computed by hand."""

import dataclasses
import json

import pytest

from torchrl_stitch.schedule import (
    critical_path,
    describe_schedule,
    ends_by,
    makespan,
    parse_stop_by,
    stage_seconds,
)
from torchrl_stitch.stages import Stage, elapsed_file
from torchrl_stitch.stores import RECORD, entry_folder


def graph(tmp_path):
    """data (10 s) -> fit/a (30 s) -> eval/a (5 s); data -> fit/b (20 s) -> eval/b (5 s);
    other (12 s) on its own."""

    def stage(name, needs=()):
        return Stage(name, tmp_path / "trainer.py", {}, tmp_path / name, needs=needs)

    return [
        stage("data"),
        stage("fit/a", ["data"]),
        stage("fit/b", ["data"]),
        stage("eval/a", ["fit/a"]),
        stage("eval/b", ["fit/b"]),
        stage("other"),
    ]


SECONDS = {"data": 10, "fit/a": 30, "fit/b": 20, "eval/a": 5, "eval/b": 5, "other": 12}


def test_the_critical_path_is_the_longest_chain(tmp_path):
    assert critical_path(graph(tmp_path), SECONDS) == (45, ["data", "fit/a", "eval/a"])


@pytest.mark.parametrize(
    "cpus, seconds",
    [
        (1, 82),  # every stage one after the other
        # in the run order (data, fit/a, eval/a, fit/b, eval/b, other): data 0-10 and other
        # 0-12 (the first ready); fit/a 10-40, fit/b 12-32; eval/b 32-37, eval/a 40-45
        (2, 45),
        (8, 45),  # no more than the critical path
    ],
)
def test_the_makespan_by_hand(tmp_path, cpus, seconds):
    assert makespan(graph(tmp_path), SECONDS, cpus) == seconds


@pytest.mark.parametrize(
    "cpus, seconds",
    [
        (1, 82),  # the training runs alone on the one CPU
        # data 0-10 (other, two CPUs, waits); fit/a 10-40 and fit/b 10-30; eval/b 30-35;
        # eval/a 40-45; other 45-57, once both CPUs are free
        (2, 57),
        (8, 45),
    ],
)
def test_a_training_holds_two_cpus_and_the_first_ready_stage_waits_for_them(
    tmp_path, cpus, seconds
):
    stages = [dataclasses.replace(s, cpus=2) if s.name == "other" else s for s in graph(tmp_path)]
    assert makespan(stages, SECONDS, cpus) == seconds
    # done stages take no time and hold no CPU: what is left of the run is fit/b's chain
    done = ["data", "fit/a", "eval/a", "other"]
    assert makespan(stages, SECONDS, cpus, done) == 25


def test_unrecorded_stages_take_their_kinds_median_and_the_ledger_has_times(tmp_path):
    stages = graph(tmp_path)
    assert "no stage of this graph has a recorded time" in describe_schedule(stages, [2])
    for name, s in (("fit/a", 30.0), ("fit/b", 20.0), ("eval/a", 4.0)):
        (tmp_path / name).mkdir(parents=True)
        (tmp_path / name / RECORD).write_text(json.dumps({"key": "k", "seconds": s}))
    seconds, known = stage_seconds(stages)
    assert known == 3 and seconds["eval/b"] == 4.0  # the median of the eval stages recorded
    assert seconds["data"] == 0.0  # no data stage recorded
    text = describe_schedule(stages, [1, 2])
    assert "3 of 6 stages recorded" in text and "on 2 CPUs: makespan" in text
    assert text.splitlines()[-1].startswith("left to run: 6 stages")  # made by other keys
    with pytest.raises(ValueError, match="workers must be at least 1"):
        makespan(stages, seconds, 0)
    ledger = tmp_path / "ledger"  # a store's entry: a record of another machine's run
    (entry_folder(ledger, "data")).mkdir(parents=True)
    (entry_folder(ledger, "data") / RECORD).write_text(json.dumps({"key": "x", "seconds": 7.0}))
    seconds, known = stage_seconds(stages, [ledger])
    assert known == 4 and seconds["data"] == 7.0 and seconds["fit/a"] == 30.0


def record(tmp_path, name, seconds):
    (tmp_path / name).mkdir(parents=True)
    (tmp_path / name / RECORD).write_text(json.dumps({"key": "k", "seconds": seconds}))


def test_a_fit_s_time_is_estimated_by_its_stitcher_s_recorded_fits(tmp_path):
    names = ["stitch/case1/linear", "stitch/case1/world_model", "stitch/case2/linear"]
    names += ["stitch/case2/world_model", "eval/case2/world_model", "native/m1"]
    stages = [Stage(n, tmp_path / "trainer.py", {}, tmp_path / n) for n in names]
    record(tmp_path, "stitch/case1/linear", 20.0)
    record(tmp_path, "stitch/case1/world_model", 800.0)
    seconds, known = stage_seconds(stages)
    assert known == 2 and seconds["stitch/case2/linear"] == 20.0
    assert seconds["stitch/case2/world_model"] == 800.0  # not the median of every fit
    assert seconds["eval/case2/world_model"] == 0.0  # no drive recorded
    stages.append(Stage("stitch/case1/conv", tmp_path / "t.py", {}, tmp_path / "conv"))
    assert stage_seconds(stages)[0]["stitch/case1/conv"] == 410.0  # no conv fit: every fit's


def test_a_stage_ends_by_a_deadline_from_its_estimate_less_what_earlier_attempts_ran(tmp_path):
    stages = graph(tmp_path)
    record(tmp_path, "fit/a", 30.0)  # fit/b: the median of the fits, 30 s
    now = 1000.0
    ends = ends_by(stages, now + 25, clock=lambda: now)
    fit_b = stages[2]
    assert not ends(fit_b) and ends(stages[0])  # data: no data stage recorded, 0 s
    fit_b.output.mkdir(parents=True)
    elapsed_file(fit_b).write_text("10.0")  # an attempt that ran 10 s, its folder to resume
    assert ends(fit_b)
    assert not ends_by(stages, now + 19, clock=lambda: now)(fit_b)


def test_stop_by_is_a_duration_or_a_time_and_anything_else_is_refused():
    assert parse_stop_by("2h30m", now=100.0) == 100.0 + 9000
    assert parse_stop_by("45m", now=0.0) == 2700 and parse_stop_by("90s", now=0.0) == 90
    utc = parse_stop_by("2030-01-01T06:00")
    assert parse_stop_by("2030-01-01T07:00+01:00") == utc == parse_stop_by("2030-01-01T06:00Z")
    for bad in ("soon", "", "2h30", "-5m"):
        with pytest.raises(ValueError, match=r"neither a duration \(e.g. 2h30m, 45m, 90s\)"):
            parse_stop_by(bad)


def test_what_is_left_to_run_is_scheduled_without_the_stages_done(tmp_path):
    """Cached stages count 0 s in the left-to-run makespan; the others keep their estimate."""
    from torchrl_stitch.stages import decide

    stages = graph(tmp_path)
    keys = {stage.name: key for stage, key, *_ in decide(stages)}
    for name, seconds in (("data", 3600.0), ("fit/a", 7200.0)):  # done here, at their keys
        (tmp_path / name).mkdir(parents=True)
        record = {"key": keys[name], "seconds": seconds}
        (tmp_path / name / RECORD).write_text(json.dumps(record))
    # left: fit/b (the fits' median, 2 h), eval/a, eval/b and other (none recorded: 0 s)
    assert describe_schedule(stages, [1, 2]).splitlines()[-1] == (
        "left to run: 4 stages, 2.00 h of stage time; makespan 2.00 h on 1, 2.00 h on 2"
    )
