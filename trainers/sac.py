"""The downstream stack (transformer world model + SAC) and every baseline around it.

    python trainers/sac.py env.transform=native mode=train            # the native stack on m1
    python trainers/sac.py env.transform=direct mode=eval updated=m6    # no action (m6 -> m1)
    python trainers/sac.py env.transform=stitched mode=eval updated=m6 stitcher=conv
    python trainers/sac.py env.transform=direct mode=retrain updated=m6
    python trainers/sac.py env.transform=direct mode=finetune updated=m6

Perception models, datasets and stitchers are trained / collected / fitted first when missing.
Writes ``downstream.safetensors`` + ``downstream.json`` (training modes), ``metrics.json`` and
``learning_curve.png`` to ``run_dir``; a killed training run resumes from its last checkpoint.
"""

from __future__ import annotations

import json
import os
import time
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_stitch.checkpoints import checkpoint_exists
from torchrl_stitch.data import load_dataset, load_manifest
from torchrl_stitch.envs import EVAL_ROUTES
from torchrl_stitch.figures import learning_curve
from torchrl_stitch.layout import native_downstream_dir, register_resolvers, stitch_dir
from torchrl_stitch.models.downstream import DownstreamConfig
from torchrl_stitch.models.perception import load_perception
from torchrl_stitch.registry import CASE_DOMAIN, CASES, DATASETS, MODELS, get_model
from torchrl_stitch.reporting import make_logger, write_json
from torchrl_stitch.stitching import ConstantStitcher, load_stitcher, save_stitcher
from torchrl_stitch.training.perception import (
    encode,
    ensure_perception,
    side_data,
)
from torchrl_stitch.training.sac import (
    Downstream,
    TrainSettings,
    action_discrepancy,
    check_latent_shape,
    evaluate_downstream,
    load_downstream,
    make_driving_env,
    parameter_hash,
    policy_outputs,
    save_downstream,
    train_downstream,
)
from torchrl_stitch.training.stitch import (
    CLOSED_FORM_PAIRS,
    ensure_stitcher,
    peak_host_memory_gb,
)
from torchrl_stitch.transforms import ORACLES

MODES = ("train", "retrain", "finetune", "eval")
TRANSFORMS = ("native", "direct", "stitched", "blind", *ORACLES)


register_resolvers()


def check_cfg(cfg: DictConfig) -> None:
    if cfg.mode not in MODES:
        raise ValueError(f"unknown mode {cfg.mode!r}; valid modes: {list(MODES)}")
    if cfg.env.transform not in TRANSFORMS:
        raise ValueError(f"unknown env.transform {cfg.env.transform!r}; valid: {list(TRANSFORMS)}")
    needs_update = cfg.env.transform in ("direct", "stitched") or cfg.mode in ("retrain",
                                                                              "finetune")
    if needs_update and cfg.updated is None:
        raise ValueError(f"mode={cfg.mode} env.transform={cfg.env.transform} needs updated=<model>")
    if cfg.mode == "train" and cfg.env.transform not in ("native", *ORACLES):
        raise ValueError("mode=train trains the native stack: use env.transform=native, or an "
                         f"oracle of the perception ladder ({'/'.join(ORACLES)}); retrain is "
                         "training from scratch on the updated encoder")
    if cfg.env.transform in ORACLES and cfg.mode != "train":
        raise ValueError(f"env.transform={cfg.env.transform} is a rung of the perception ladder: "
                         "it only trains (mode=train)")
    if cfg.mode in ("retrain", "finetune") and cfg.env.transform != "direct":
        raise ValueError(f"mode={cfg.mode} adapts the downstream to the updated encoder as it is:"
                         " use env.transform=direct")


def make_perception(cfg: DictConfig, name: str) -> Path:
    p = cfg.preset
    return ensure_perception(get_model(name), cfg.data_root, cfg.perception_root, p.name,
                             p.data.steps, p.perception.epochs, p.perception.batch_size,
                             p.perception.lr)


def make_case(cfg: DictConfig):
    """The registry case whose source is ``updated`` and target ``native``."""
    for case in CASES.values():
        if (case.source, case.target) == (cfg.updated, cfg.native):
            return case
    valid = [(c.source, c.target) for c in CASES.values()]
    raise ValueError(f"no case updates {cfg.native} with {cfg.updated}; valid (updated, native) "
                     f"pairs: {valid}")


def make_stitcher_checkpoint(cfg: DictConfig, case, kind: str) -> Path:
    p = cfg.preset
    run_dir = stitch_dir(cfg.stitch_root, case.name, kind, p.name)
    options = {"ridge": cfg.ridge} if kind in ("linear", "spatial_linear") else {}
    dataset = case.dataset.ensure(cfg.data_root, p.name, p.data.steps)
    return ensure_stitcher(case, kind, options, make_perception(cfg, case.source),
                           make_perception(cfg, case.target), dataset, run_dir,
                           n_pairs=None if kind == "conv" else CLOSED_FORM_PAIRS)


def make_blind_checkpoint(cfg: DictConfig) -> Path:
    """A constant stitcher on the native latent (the perception-blind control), kept in the
    blind run's folder."""
    path = Path(cfg.run_dir) / "constant_stitcher"
    if not checkpoint_exists(path):
        spec = get_model(cfg.native)
        model, _ = load_perception(make_perception(cfg, cfg.native))
        dataset = spec.dataset.ensure(cfg.data_root, cfg.preset.name, cfg.preset.data.steps)
        data = side_data(dataset, spec.side, "train", model.config.sensor_keys)
        z = encode(model.encoder, data["sensors"], model.config.sensor_keys)
        stitcher = ConstantStitcher(z.shape[1:], z.shape[1:]).fit(z, z)
        save_stitcher(path, stitcher, case="blind", model=cfg.native)
    return path


def make_env_factory(cfg: DictConfig, routes: str):
    """Encoder (+ stitcher) for ``env.transform``, as a factory of TorchRL envs."""
    transform = cfg.env.transform
    stitcher = None
    if transform in ORACLES:
        encoder = transform
    elif transform == "native":
        encoder = make_perception(cfg, cfg.native)
    elif transform == "blind":
        encoder, stitcher = make_perception(cfg, cfg.native), make_blind_checkpoint(cfg)
    else:
        encoder = make_perception(cfg, cfg.updated)
        if transform == "stitched":
            stitcher = make_stitcher_checkpoint(cfg, make_case(cfg), cfg.stitcher)
    return partial(make_driving_env, encoder, stitcher, cfg.preset.sac.context,
                   scenario=cfg.env.scenario, action=cfg.env.action, routes=routes,
                   seed=cfg.env.seed, device=cfg.env.device), {
        "encoder": str(encoder), "stitcher": None if stitcher is None else str(stitcher)}


def default_downstream(cfg: DictConfig) -> Path:
    return native_downstream_dir(cfg.sac_root, cfg.native, cfg.preset.name,
                                 cfg.env.action, cfg.env.seed) / "downstream"


def make_downstream(cfg: DictConfig, env) -> tuple[Downstream, dict]:
    """A fresh stack (train, retrain) or the checkpoint (finetune, eval), whose latent shape
    must be the one the env's perception writes."""
    latent_shape = tuple(env.observation_spec["z"].shape)
    s = cfg.preset.sac
    if cfg.mode in ("train", "retrain"):
        config = DownstreamConfig(latent_shape=latent_shape, action=cfg.env.action,
                                  context=s.context, d_model=s.d_model, layers=s.layers,
                                  layer_norm=s.layer_norm)
        return Downstream(config, env.action_spec, lr=s.lr, wm_lr=s.lr,
                          alpha_init=s.alpha_init), {}
    path = cfg.downstream or default_downstream(cfg)
    downstream, meta = load_downstream(path, env.action_spec, lr=s.lr, wm_lr=s.lr)
    check_latent_shape(downstream, env, f"the downstream at {path}")
    return downstream, meta


def d_a(cfg: DictConfig, downstream: Downstream, pipeline: dict,
        native_downstream: Downstream | None) -> dict | None:
    """The action discrepancy of the tested pipeline (its perception, ``downstream``) against
    the native one (the native encoder, ``native_downstream``) on paired test states of the
    downstream's world (each encoder on its own suite's side), the contexts rebuilt from the
    expert's real last actions. ``None`` without a native stack to compare with."""
    if native_downstream is None or cfg.env.transform in ORACLES:
        return None
    tested = cfg.native if cfg.env.transform in ("native", "blind") else cfg.updated
    dataset_spec = DATASETS[CASE_DOMAIN]  # the downstream's world, every suite on a side
    native_side = dataset_spec.side(MODELS[cfg.native].suite, CASE_DOMAIN)
    tested_side = dataset_spec.side(MODELS[tested].suite, CASE_DOMAIN)
    # states the expert drove through, with its own actions in this stack's action space
    dataset = dataset_spec.ensure(cfg.data_root, cfg.preset.name, cfg.preset.data.steps,
                                  action=cfg.env.action)
    rows = load_dataset(dataset, "test")
    starts, offset = [], 0
    for ep in load_manifest(dataset)["episodes"]:
        if ep["split"] == "test":
            starts.append(offset)
            offset += ep["length"]
    latents = {}
    for role, name, side in (("native", cfg.native, native_side), ("tested", tested, tested_side)):
        model, _ = load_perception(make_perception(cfg, name))
        data = side_data(dataset, side, "test", model.config.sensor_keys)
        latents[role] = encode(model.encoder, data["sensors"], model.config.sensor_keys)
    if pipeline["stitcher"] is not None:
        stitcher, _ = load_stitcher(pipeline["stitcher"])
        with torch.no_grad():
            latents["tested"] = stitcher(latents["tested"])
    actions = rows["action"].float()
    native = policy_outputs(native_downstream, latents["native"], actions, starts)
    tested_out = policy_outputs(downstream, latents["tested"], actions, starts)
    return {**action_discrepancy(native, tested_out, downstream.config.action),
            "states": int(latents["native"].shape[0])}


def mode_frames(cfg: DictConfig) -> int:
    """The preset's interaction budget of a training mode."""
    s = cfg.preset.sac
    return {"train": s.total_frames, "retrain": s.retrain_frames,
            "finetune": s.finetune_frames}[cfg.mode]


def native_target_ds(cfg: DictConfig, routes) -> float | None:
    """The native stack's final DS on ``routes`` (the learning curves' routes), or ``None``
    before it is trained."""
    path = default_downstream(cfg).parent / "metrics.json"
    if not path.exists():
        return None
    by_route = {r["route_seed"]: r["ds"] for r in
                json.loads(path.read_text())["driving"]["routes"]}
    missing = [r for r in routes if r not in by_route]
    if missing:
        raise ValueError(f"the native stack at {path} was not evaluated on the curve routes "
                         f"{missing}: rerun its final evaluation on at least these")
    return sum(by_route[r] for r in routes) / len(routes)


@hydra.main(config_path="config", config_name="sac", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_cfg(cfg)
    torch.set_num_threads(cfg.threads)
    os.environ["OMP_NUM_THREADS"] = str(cfg.threads)  # collector workers are spawned with it
    start = time.perf_counter()
    torch.manual_seed(cfg.env.seed)
    run_dir = Path(cfg.run_dir)
    train_env_factory, pipeline = make_env_factory(cfg, routes="train")
    eval_env = make_env_factory(cfg, routes="eval")[0]()
    downstream, loaded_meta = make_downstream(cfg, eval_env)
    native_downstream = downstream  # what d_A compares against: the stack before any update
    if cfg.mode in ("retrain", "finetune"):
        path = cfg.downstream or default_downstream(cfg)
        native_downstream = (load_downstream(path, eval_env.action_spec)[0]
                             if checkpoint_exists(path) else None)
    logger = make_logger(cfg.logger.backend, run_dir, f"sac_{cfg.mode}_{cfg.env.transform}",
                         cfg.logger.project)
    s = cfg.preset.sac
    before = parameter_hash(downstream)
    record = {"frames": 0, "curve": [], "frames_to_target": None}
    if cfg.mode != "eval":
        settings = TrainSettings(
            total_frames=mode_frames(cfg), frames_per_batch=s.frames_per_batch,
            init_random_frames=s.init_random_frames if cfg.mode != "finetune" else 0,
            batch_size=s.batch_size, updates_per_frame=s.updates_per_frame,
            demo_frames=s.demo_frames, demo_ratio=s.demo_ratio,
            eval_every_frames=s.eval_every_frames, eval_routes=s.eval_routes,
            checkpoint_every_frames=s.checkpoint_every_frames,
            collector_backend=cfg.collector.backend, num_workers=cfg.collector.workers,
            collector_sync=cfg.collector.sync, seed=cfg.env.seed)
        if cfg.mode != "train":
            settings.target_ds = native_target_ds(cfg, settings.curve_routes)
        meta = {"mode": cfg.mode, "perception": pipeline, "native": cfg.native,
                "updated": cfg.updated, "latent_shape": list(downstream.config.latent_shape),
                "scenario": cfg.env.scenario, "action": cfg.env.action}
        record = train_downstream(downstream, train_env_factory, eval_env, run_dir, settings,
                                  meta, logger)
        save_downstream(run_dir / "downstream", downstream, {**meta, "frames": record["frames"]})
    score = evaluate_downstream(downstream, eval_env, EVAL_ROUTES[: s.final_eval_routes])
    after = parameter_hash(downstream)
    if cfg.mode == "eval" and before != after:
        raise RuntimeError("evaluation changed downstream weights")
    n_params = downstream.num_parameters()
    updated = n_params if cfg.mode != "eval" else 0
    metrics = {
        "mode": cfg.mode, "transform": cfg.env.transform, "native": cfg.native,
        "updated": cfg.updated, "stitcher": cfg.stitcher if cfg.env.transform == "stitched"
        else None, "preset": cfg.preset.name, "perception": pipeline,
        "driving": score, "d_A": d_a(cfg, downstream, pipeline, native_downstream),
        "wall_time_s": time.perf_counter() - start,
        "training_time_s": sum(record.get(k, 0.0) for k in ("collect_s", "train_s", "eval_s")),
        "peak_host_memory_gb": peak_host_memory_gb(),
        "peak_cuda_memory_gb": (torch.cuda.max_memory_allocated() / 2**30
                                if torch.cuda.is_available() else None),
        "downstream_parameters": n_params, "parameters_updated": updated,
        "parameters_updated_pct": 100.0 * updated / n_params,
        "interaction_steps": record["frames"], "frames_to_90pct_native": record[
            "frames_to_target"], "learning_curve": record["curve"],
        "parameter_hash": after, "loaded": loaded_meta.get("perception"),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    write_json(run_dir / "metrics.json", metrics)
    if record["curve"]:
        learning_curve(run_dir / "learning_curve.png", record["curve"],
                       f"{cfg.mode} {cfg.env.transform} ({cfg.native}, {cfg.updated})")
    ds, rc = score["ds"], score["rc"]
    print(f"\n{cfg.mode} env.transform={cfg.env.transform}: RC {rc['mean']:.1f} ± "
          f"{rc['std'] or 0:.1f}, DS {ds['mean']:.1f} ± {ds['std'] or 0:.1f} on "
          f"{ds['n']} eval routes; d_A {metrics['d_A']}; {record['frames']} env steps; "
          f"{metrics['wall_time_s']:.0f} s -> {run_dir}")


if __name__ == "__main__":
    main()
