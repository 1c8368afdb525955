"""The downstream stack (transformer world model + SAC) and every baseline around it.

    python trainers/sac.py env.transform=stitched                   # case 5 (m6 -> m1), linear
    python trainers/sac.py env.transform=native                     # train the native stack
    python trainers/sac.py env.transform=direct updated=m2          # no action (m2 -> m1)
    python trainers/sac.py env.transform=stitched stitcher=conv     # the conv stitcher
    python trainers/sac.py env.transform=blind                      # perception-blind control
    python trainers/sac.py env.transform=direct mode=retrain        # or mode=finetune
    python trainers/sac.py env.transform=privileged                 # a rung of the ladder
    python trainers/sac.py env.transform=stitched updated=path/to/my_encoder/model
    python trainers/sac.py env.transform=stitched updated=m3 "stitcher_checkpoint=[a,b]"  # a chain

``env.transform`` says what perceives for the downstream
(:data:`~torchrl_stitch.pipelines.PIPELINES`); ``mode`` follows from it: the native stack and
the ladder's oracles train, the other pipelines evaluate the frozen native stack; ``direct``
also retrains or fine-tunes. Every prerequisite (datasets, perception
models, the stitcher, the native stack) is built first through the stage graph of
:mod:`prerequisites` when missing or stale, with progress and a log per stage. Writes
``downstream.safetensors`` + ``downstream.json`` (training modes), ``metrics.json`` and
``learning_curve.png`` to ``run_dir``; a killed training run resumes from its last checkpoint.
"""

from __future__ import annotations

import inspect
import json
import os
import time
from dataclasses import fields, is_dataclass
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_stitch import prerequisites
from torchrl_stitch.checkpoints import checkpoint_exists
from torchrl_stitch.devices import peak_cuda_memory_gb, peak_host_memory_gb, resolve_device
from torchrl_stitch.downstream import (
    RESUMABLE,
    Downstream,
    TrainSettings,
    check_latent_shape,
    curve_target_ds,
    env_clock_steps,
    evaluate_downstream,
    load_averaged,
    load_downstream,
    load_selected,
    make_driving_env,
    parameter_hash,
    perception_weights,
    pipeline_discrepancies,
    save_downstream,
    train_downstream,
)
from torchrl_stitch.envs import EVAL_ROUTES
from torchrl_stitch.envs.driving_env import REWARD_SETTINGS
from torchrl_stitch.evaluation import record_routes
from torchrl_stitch.figures import learning_curve
from torchrl_stitch.layout import stitch_dir
from torchrl_stitch.models.downstream import DownstreamConfig
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.pipelines import Pipeline, get_pipeline, run_mode
from torchrl_stitch.registry import CASE_DOMAIN, CASES, DATASETS, MODELS, get_model
from torchrl_stitch.reporting import end_to_end, make_logger, write_json
from torchrl_stitch.resolvers import register_resolvers
from torchrl_stitch.run_settings import claim_run_dir, run_settings
from torchrl_stitch.stitching import ConstantStitcher, save_stitcher
from torchrl_stitch.training.perception import encode, side_data
from torchrl_stitch.updates import is_checkpoint_ref, perception_ref, resolve_update

BUDGETS = {"train": "total_frames", "retrain": "retrain_frames", "finetune": "finetune_frames"}
"""The preset's interaction budget of each training mode (``preset.sac.run``)."""
RESUMABLE_SETTINGS = (
    "collector.*",
    "record",
    "record_routes",
    "preset.sac.run.*",
    *(f"preset.sac.train.{k}" for k in RESUMABLE),
)
"""The settings of the resolved config a run folder may be resumed (or its finished result
reused) with other values of: the collector, a recording of the run's weights, the budgets
(a longer run) and the final evaluation's routes (``preset.sac.run``: measured anew by every
invocation), and the training's bookkeeping (:data:`~torchrl_stitch.downstream.RESUMABLE`).
Any other setting that differs from the folder's is refused (:func:`claim`)."""


register_resolvers()


def preset_section(cfg: DictConfig, group: str, reader) -> dict:
    """The preset's ``sac.<group>`` section as keyword arguments of ``reader`` (a dataclass or
    a class), refusing a key it does not take, with the keys it does."""
    values = OmegaConf.to_container(cfg.preset.sac[group])
    accepted = (
        {f.name for f in fields(reader)}
        if is_dataclass(reader)
        else set(inspect.signature(reader).parameters)
    )
    unknown = sorted(set(values) - accepted)
    if unknown:
        raise ValueError(
            f"preset.sac.{group} has keys {reader.__name__} does not read: {unknown} "
            f"(it reads {sorted(accepted)})"
        )
    return values


def pipeline_of(cfg: DictConfig) -> Pipeline:
    """What perceives in this run (``env.transform``)."""
    return get_pipeline(cfg.env.transform)


def updated_model(cfg: DictConfig) -> str | None:
    """The updated perception model, for the pipelines that read one."""
    return cfg.updated if pipeline_of(cfg).updated else None


def stitcher_kind(cfg: DictConfig) -> str | None:
    """The stitcher kind, for the pipelines that stitch."""
    return cfg.stitcher if pipeline_of(cfg).stitched else None


# ---------------------------------------------------------------------------- prerequisites
def make_update(cfg: DictConfig):
    """The update ``updated`` -> ``native`` (``updated`` a registry id or a perception
    checkpoint): a registry case when one pairs them."""
    return resolve_update(cfg.updated, cfg.native)


def prerequisite_stages(cfg: DictConfig) -> list | None:
    """What this run loads itself, as stages of the graph: perception models, the stitcher and
    the native stack (not when ``downstream=`` names the stack to load); ``None`` for an
    oracle, which reads none of them."""
    pipeline, action = pipeline_of(cfg), cfg.env.action
    if pipeline.oracle:
        return None
    models = [cfg.native, pipeline.encoder(cfg.native, cfg.updated)]
    models = [m for m in models if not is_checkpoint_ref(m)]  # a user's own is there already
    stages = [prerequisites.perception_stage(cfg, m) for m in dict.fromkeys(models)]
    if pipeline.stitched and cfg.stitcher_checkpoint is None:
        update = make_update(cfg)
        if update.name in CASES:  # the very stage the experiment runner builds
            stitch = prerequisites.stitch_stage(cfg, update.name, cfg.stitcher, cfg.env.seed)
        else:
            stitch = prerequisites.stitch_stage(
                cfg, None, cfg.stitcher, cfg.env.seed, source=cfg.updated, target=cfg.native
            )
        stages.append(stitch)
    if cfg.mode != "train" and cfg.downstream is None:
        stages.append(prerequisites.native_stage(cfg, cfg.native, cfg.env.seed, action))
    return stages


def perception_checkpoint(cfg: DictConfig, name: str) -> Path:
    """A registry model's checkpoint at this preset, or the checkpoint ``name`` is."""
    return perception_ref(name).checkpoint(cfg.perception_root, cfg.preset.name)


def make_blind_checkpoint(cfg: DictConfig) -> Path:
    """A constant stitcher on the native latent (the perception-blind control), kept in the
    blind run's folder."""
    path = Path(cfg.run_dir) / "constant_stitcher"
    if not checkpoint_exists(path):
        spec = get_model(cfg.native)
        model, _ = load_perception(perception_checkpoint(cfg, cfg.native))
        steps = prerequisites.pairs_steps(cfg) if spec.dataset.name == CASE_DOMAIN else None
        dataset = spec.dataset.path(cfg.data_root, cfg.preset.name, steps=steps)
        data = side_data(dataset, spec.side, "train", model.config.sensor_keys)
        z = encode(model.encoder, data["sensors"], model.config.sensor_keys)
        stitcher = ConstantStitcher(z.shape[1:], z.shape[1:]).fit(z, z)
        save_stitcher(path, stitcher, case="blind", model=cfg.native)
    return path


def make_env_factory(cfg: DictConfig, routes: str):
    """Encoder (+ stitcher) for ``env.transform``, as a factory of TorchRL envs."""
    perceives = pipeline_of(cfg)
    stitcher = None
    if perceives.oracle:
        encoder = perceives.name
    else:
        encoder = perception_checkpoint(cfg, perceives.encoder(cfg.native, cfg.updated))
    if perceives.blind:
        stitcher = make_blind_checkpoint(cfg)
    elif perceives.stitched:
        if cfg.stitcher_checkpoint is not None:
            stitcher = cfg.stitcher_checkpoint
            if not isinstance(stitcher, str):  # a chain, applied in order
                stitcher = [str(p) for p in stitcher]
        else:
            name = make_update(cfg).name
            stitcher = (
                stitch_dir(cfg.stitch_root, name, cfg.stitcher, cfg.preset.name, cfg.env.seed)
                / "stitcher"
            )
    return partial(
        make_driving_env,
        encoder,
        stitcher,
        cfg.preset.sac.model.context,
        scenario=cfg.env.scenario,
        action=cfg.env.action,
        routes=routes,
        seed=cfg.env.seed,
        device=cfg.env.device,
        reward=training_reward(cfg),
        clock=cfg.preset.sac.env.clock,
    ), {
        "encoder": str(encoder),
        "stitcher": None if stitcher is None or isinstance(stitcher, list) else str(stitcher),
        **({"stitchers": stitcher} if isinstance(stitcher, list) else {}),
    }


def training_reward(cfg: DictConfig) -> dict[str, float]:
    """The preset's reward terms, for the env (the metrics ignore them)."""
    return {k: float(cfg.preset.sac.env[k]) for k in REWARD_SETTINGS}


def native_path(cfg: DictConfig) -> Path:
    """The native stack to evaluate, fine-tune or compare with (``downstream=``, or this
    preset's and seed's native run)."""
    if cfg.downstream is not None:
        return Path(cfg.downstream)
    return prerequisites.native_checkpoint(cfg, cfg.native, cfg.env.seed, cfg.env.action)


def make_downstream(cfg: DictConfig, env) -> tuple[Downstream, dict]:
    """A fresh stack (train, retrain) or the native checkpoint (finetune, eval), whose latent
    shape must be the one the env's perception writes."""
    architecture = preset_section(cfg, "model", DownstreamConfig)
    learning = preset_section(cfg, "learning", Downstream)
    device = resolve_device(cfg.device)
    if cfg.mode in ("train", "retrain"):
        config = DownstreamConfig(
            latent_shape=tuple(env.observation_spec["z"].shape),
            action=cfg.env.action,
            clock_steps=env_clock_steps(env) if cfg.preset.sac.env.clock else 0,
            **architecture,
        )
        return Downstream(config, env.action_spec, device=device, **learning), {}
    path = native_path(cfg)
    downstream, meta = load_downstream(path, env.action_spec, device=device, **learning)
    check_latent_shape(downstream, env, f"the downstream at {path}")
    return downstream, meta


def d_a(
    cfg: DictConfig, downstream: Downstream, pipeline: dict, native_downstream: Downstream | None
) -> dict | None:
    """The action discrepancy of this pipeline against the native one on paired test states
    of the downstream's world (:func:`pipeline_discrepancies`), and for a trained stitcher the
    same at each point of its fit curve (``fit_curve``: its snapshot at that optimiser step,
    beside the decoder metric its stitch stage measured); ``None`` without a native stack to
    compare with."""
    perceives = pipeline_of(cfg)
    if native_downstream is None or perceives.oracle:
        return None
    tested = perceives.encoder(cfg.native, cfg.updated)
    spec = DATASETS[CASE_DOMAIN]  # the downstream's world, every suite on a side
    stitcher = pipeline.get("stitchers", pipeline["stitcher"])  # one stitcher, or a chain
    curve = fit_curve_snapshots(stitcher)
    out = pipeline_discrepancies(
        spec.path(cfg.data_root, cfg.preset.name, cfg.env.action, prerequisites.pairs_steps(cfg)),
        perception_checkpoint(cfg, cfg.native),
        spec.side(MODELS[cfg.native].suite, CASE_DOMAIN),
        perception_checkpoint(cfg, tested),
        spec.side(perception_ref(tested).suite, CASE_DOMAIN),
        {"": stitcher, **{s: p for s, p in curve.items() if str(p) != stitcher}},
        native_downstream,
        downstream,
    )
    if curve:  # the curve's last point is the fitted stitcher itself: measured once
        out[""]["fit_curve"] = [{"step": s, **out.get(s, out[""])} for s in curve]
    return out[""]


def fit_curve_snapshots(stitcher) -> dict[int, Path]:
    """A fitted stitcher's snapshots along its fit (optimiser step -> checkpoint), as its
    stitch run's ``metrics.json`` lists them; none for a closed form, a chain or no stitcher."""
    if not isinstance(stitcher, str):
        return {}
    metrics = Path(stitcher).parent / "metrics.json"
    if not metrics.exists():
        return {}
    curve = json.loads(metrics.read_text()).get("fit_curve") or []
    return {
        p["step"]: Path(stitcher).parent / p["checkpoint"]
        for p in curve
        if checkpoint_exists(Path(stitcher).parent / p["checkpoint"])
    }


def native_target_ds(cfg: DictConfig, routes) -> float | None:
    """The native stack's DS on ``routes`` (the learning curves' validation routes): its
    result's curve point, the selected one or else the last; ``None`` without a native run."""
    path = native_path(cfg).parent / "metrics.json"
    if not path.exists():
        return None
    native = json.loads(path.read_text())
    if native.get("curve_routes") != list(routes) or not native["learning_curve"]:
        raise ValueError(
            f"the native stack at {path} drove its learning curve on the routes "
            f"{native.get('curve_routes')}, not on these {list(routes)}: retrain it with this "
            "preset's eval_routes"
        )
    return curve_target_ds(native)


def claim(cfg: DictConfig) -> str:
    """Claim ``run_dir`` for this run's settings (:func:`claim_run_dir`): a training run
    whose folder holds other settings is refused, naming them; an evaluation, recomputed
    whole, moves such a folder aside and starts afresh."""
    return claim_run_dir(
        cfg.run_dir, run_settings(cfg), RESUMABLE_SETTINGS, rebuild=cfg.mode == "eval"
    )


# ---------------------------------------------------------------------------- the run
@hydra.main(config_path="config", config_name="sac", version_base="1.3")
def main(cfg: DictConfig) -> None:
    cfg.mode = run_mode(cfg.mode, cfg.env.transform)
    resolve_device(cfg.device)  # a device that is not there, refused before any work
    torch.set_num_threads(cfg.threads)
    os.environ["OMP_NUM_THREADS"] = str(cfg.threads)  # collector workers are spawned with it
    start = time.perf_counter()
    run_dir = Path(cfg.run_dir)
    print(
        f"sac.py: mode={cfg.mode} env.transform={cfg.env.transform} native={cfg.native}"
        + (f" updated={cfg.updated}" if updated_model(cfg) else "")
        + (f" stitcher={cfg.stitcher}" if stitcher_kind(cfg) else "")
        + f" preset={cfg.preset.name} -> {run_dir}"
    )
    claim(cfg)
    stages = prerequisite_stages(cfg)
    if stages is not None:  # a frozen evaluation reads the paired dataset too (d_A, blind)
        pairs = cfg.mode == "eval"
        prerequisites.build_inputs(cfg, stages, cfg.build_logs, cfg.env.action, pairs)
    started = time.perf_counter()  # this run's own cost (its prerequisites are other stages')

    # -- the pipeline and the stack
    torch.manual_seed(cfg.env.seed)
    train_env_factory, pipeline = make_env_factory(cfg, routes="train")
    eval_env = make_env_factory(cfg, routes="eval")[0]()
    downstream, loaded_meta = make_downstream(cfg, eval_env)
    native_downstream = downstream  # what d_A compares against: the stack before any update
    if cfg.mode in ("retrain", "finetune"):
        native_downstream = load_downstream(
            native_path(cfg), eval_env.action_spec, device=downstream.device
        )[0]
    logger = make_logger(
        cfg.logger.backend, run_dir, f"sac_{cfg.mode}_{cfg.env.transform}", cfg.logger.project
    )
    before = parameter_hash(downstream)
    setup_s = time.perf_counter() - started

    # -- training (not for a frozen evaluation)
    final_routes = EVAL_ROUTES[: cfg.preset.sac.run.final_eval_routes]
    record = {"frames": 0, "curve": [], "frames_to_target": None}
    last_score = None  # the last weights' score, where averaging or selection deploys others
    training_here_s = 0.0  # this process's time in train_downstream
    if cfg.mode != "eval":
        settings = TrainSettings(
            **preset_section(cfg, "train", TrainSettings),
            total_frames=cfg.preset.sac.run[BUDGETS[cfg.mode]],
            collector_backend=cfg.collector.backend,
            num_workers=cfg.collector.workers,
            collector_sync=cfg.collector.sync,
            seed=cfg.env.seed,
        )
        if cfg.mode == "finetune":  # starts from a trained policy: no random steps
            settings.init_random_frames = 0
        if cfg.mode != "train":
            settings.target_ds = native_target_ds(cfg, settings.curve_routes)
        meta = {
            "mode": cfg.mode,
            "perception": pipeline,
            "perception_weights": perception_weights(pipeline),
            "native": cfg.native,
            "updated": updated_model(cfg),
            "latent_shape": list(downstream.config.latent_shape),
            "scenario": cfg.env.scenario,
            "action": cfg.env.action,
            **training_reward(cfg),
        }
        entered = time.perf_counter()
        record = train_downstream(
            downstream, train_env_factory, eval_env, run_dir, settings, meta, logger
        )
        training_here_s = time.perf_counter() - entered
        averaged = settings.ema_decay is not None
        if averaged or (settings.keep_best and record["selected"]["frames"] != record["frames"]):
            # the last weights too, on the same routes: what averaging or selection changed
            last_score = evaluate_downstream(downstream, eval_env, final_routes, "eval last")
            (load_averaged if averaged else load_selected)(downstream, run_dir)
        save_downstream(
            run_dir / "downstream",
            downstream,
            {**meta, "frames": record["frames"], "selected": record["selected"]},
        )

    # -- the final evaluation and its record
    score = evaluate_downstream(downstream, eval_env, final_routes)
    after = parameter_hash(downstream)
    if cfg.mode == "eval" and before != after:
        raise RuntimeError("evaluation changed downstream weights")
    action_discrepancy = d_a(cfg, downstream, pipeline, native_downstream)
    # the whole run by part, each summed over the processes of a resumed run where it spans them
    costs = end_to_end(
        {
            "setup_s": setup_s,
            "expert_demos_s": record.get("demo_s", 0.0),
            "training_s": record.get("run_s", 0.0),
            "final_evaluation_s": time.perf_counter() - started - setup_s - training_here_s,
        }
    )
    n_params = downstream.num_parameters()
    updated = n_params if cfg.mode != "eval" else 0
    metrics = {
        "mode": cfg.mode,
        "transform": cfg.env.transform,
        "native": cfg.native,
        "updated": updated_model(cfg),
        "stitcher": stitcher_kind(cfg),
        "preset": cfg.preset.name,
        "perception": pipeline,
        "driving": score,
        "selected": record.get("selected"),
        "driving_last": last_score,
        "d_A": action_discrepancy,
        "wall_time_s": time.perf_counter() - start,
        "end_to_end": costs,
        "training_time_s": sum(record.get(k, 0.0) for k in ("collect_s", "train_s", "eval_s")),
        "expert_demo_steps": record.get("demo_frames", 0),
        "peak_host_memory_gb": peak_host_memory_gb(),
        "peak_cuda_memory_gb": peak_cuda_memory_gb(),
        "downstream_parameters": n_params,
        "parameters_updated": updated,
        "parameters_updated_pct": 100.0 * updated / n_params,
        "interaction_steps": record["frames"],
        "frames_to_90pct_native": record["frames_to_target"],
        "learning_curve": record["curve"],
        "curve_routes": record.get("curve_routes"),
        "parameter_hash": after,
        "loaded": loaded_meta.get("perception"),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if cfg.record:  # watch it drive
        video = record_routes(
            run_dir / "drive.gif",
            make_env_factory(cfg, "eval")[0](render=True),
            downstream.policy(deterministic=True),
            list(cfg.record_routes),
            " ".join(
                [cfg.mode, cfg.env.transform, updated_model(cfg) or cfg.native]
                + ([cfg.stitcher] if stitcher_kind(cfg) else [])
            ),
        )
        metrics["video"] = str(video)
    write_json(run_dir / "metrics.json", metrics)
    if record["curve"]:
        learning_curve(
            run_dir / "learning_curve.png",
            record["curve"],
            f"{cfg.mode} {cfg.env.transform} ({cfg.native}, {updated_model(cfg)})",
        )
    ds, rc = score["ds"], score["rc"]
    print(
        f"\n{cfg.mode} env.transform={cfg.env.transform}: RC {rc['mean']:.1f} ± "
        f"{rc['std'] or 0:.1f}, DS {ds['mean']:.1f} ± {ds['std'] or 0:.1f} on "
        f"{ds['n']} eval routes; d_A {metrics['d_A']}; {record['frames']} env steps; "
        f"{metrics['wall_time_s']:.0f} s -> {run_dir}"
    )


if __name__ == "__main__":
    main()
