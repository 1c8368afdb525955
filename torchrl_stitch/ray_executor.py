"""The stage graph on Ray (``executor=ray``, the ``[ray]`` extra): one Ray task a stage."""

from __future__ import annotations

import os

from torchrl_stitch.stages import Outcome, Stage, StageFailed, run_stage, settle


def run_on_ray(decided, log_dir, progress, address) -> list[Outcome]:
    """Run :func:`~torchrl_stitch.stages.decide`'s stages as Ray tasks: each needs its stage's
    CPUs and GPUs and starts once the tasks of the stages it needs are done; a stage cached or
    restored is settled here, in the driver. ``ray.init(address)``: this machine by default,
    a cluster's address otherwise."""
    import ray  # the optional extra: pip install torchrl-stitch[ray]

    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)

    threads = os.environ.get("OMP_NUM_THREADS")  # Ray sets a task's: a stage keeps the driver's

    @ray.remote
    def task(stage: Stage, key: str, log_dir: str, *needed: Outcome) -> Outcome:
        env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
        env.update({} if threads is None else {"OMP_NUM_THREADS": threads})
        return run_stage(stage, key, log_dir, env)  # ``needed``: started once they are done

    outcomes, refs = {}, {}
    for stage, key, record, action, entries in decided:
        outcome = settle(stage, key, record, action, entries, progress)
        if outcome is not None:
            outcomes[stage.name] = outcome
            continue
        needed = [refs[n] for n in stage.needs if n in refs]
        resources = {"num_cpus": stage.cpus, "num_gpus": stage.gpus}
        refs[stage.name] = task.options(**resources).remote(stage, key, str(log_dir), *needed)
        if progress:
            progress(stage, "running")
    by_ref = {ref: name for name, ref in refs.items()}
    by_name = {row[0].name: row[0] for row in decided}
    pending = list(refs.values())
    while pending:
        (done,), pending = ray.wait(pending, num_returns=1)
        try:
            outcomes[by_ref[done]] = ray.get(done)
        except ray.exceptions.RayTaskError as error:
            ray.wait(pending, num_returns=len(pending))  # let the running ones end
            raise StageFailed(str(error.cause)) from None
        if progress:
            progress(by_name[by_ref[done]], "ran")
    return [outcomes[row[0].name] for row in decided]
