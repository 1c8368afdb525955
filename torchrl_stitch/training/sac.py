"""The downstream trainer: one set of objects for train, retrain, fine-tune and evaluation.

The env carries the perception (``EncoderTransform``, optionally a ``StitchTransform``) and the
context transforms; :class:`Downstream` holds the world model, the SAC networks and their
TorchRL losses (``WorldModelLoss``, ``DiscreteSACLoss`` / ``SACLoss``). Weights are saved,
loaded and frozen through the loss modules (pytorch/rl#3032: ``SACLoss`` keeps its own copy of
the critic).
"""

from __future__ import annotations

import hashlib
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import set_interaction_type
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    CatFrames,
    CatTensors,
    Compose,
    DTypeCastTransform,
    ExcludeTransform,
    ExplorationType,
    FlattenObservation,
    InitTracker,
    LastAction,
    TransformedEnv,
    UnsqueezeTransform,
)
from torchrl.objectives import DiscreteSACLoss, SACLoss, SoftUpdate, WorldModelLoss
from tqdm.auto import tqdm

from torchrl_stitch.checkpoints import (
    checkpoint_exists,
    load_checkpoint,
    load_state,
    save_checkpoint,
    save_state,
)
from torchrl_stitch.envs import EVAL_ROUTES, make_env
from torchrl_stitch.evaluation import evaluate_routes
from torchrl_stitch.metrics import driving_score
from torchrl_stitch.models.downstream import (
    DownstreamConfig,
    make_sac_networks,
    make_world_model,
)
from torchrl_stitch.transforms import EncoderTransform, StitchTransform

KIND = "downstream"


# ---------------------------------------------------------------------------- environment
def make_pipeline(encoder: EncoderTransform, stitcher: StitchTransform | None,
                  context: int, action: str) -> Compose:
    """V and the context: sensors -> ``z`` -> (``z``, last action) x ``context`` steps."""
    transforms = [encoder]
    if stitcher is not None:
        transforms.append(stitcher)
    transforms += [FlattenObservation(-3, -1, in_keys=["z"], out_keys=["z_flat"]), LastAction()]
    if action == "discrete":  # one-hot actions are booleans
        transforms.append(DTypeCastTransform(torch.bool, torch.float32, in_keys=["last_action"]))
    transforms += [
        CatTensors(in_keys=["z_flat", "last_action"], out_key="step", del_keys=True),
        UnsqueezeTransform(-2, in_keys=["step"], out_keys=["context"]),
        CatFrames(N=context, dim=-2, in_keys=["context"]),
        ExcludeTransform("step"),
        InitTracker(),
    ]
    return Compose(*transforms)


def make_driving_env(encoder_checkpoint: str | Path, stitcher_checkpoint: str | Path | None,
                     context: int, scenario: str = "merge", action: str = "discrete",
                     routes: str = "train", seed: int = 0, device: str = "cpu"
                     ) -> TransformedEnv:
    """The sensor world the encoder was trained on, seen through encoder (+ stitcher)."""
    encoder = EncoderTransform.from_checkpoint(encoder_checkpoint, out_key="z", del_keys=True)
    stitcher = (StitchTransform.from_checkpoint(stitcher_checkpoint, in_key="z")
                if stitcher_checkpoint is not None else None)
    cfg = encoder.config
    env = make_env(scenario=scenario, suite=cfg.suite, modality=cfg.modality, domain="sim",
                   action=action, routes=routes, seed=seed, labels=False, device=device)
    return TransformedEnv(env, make_pipeline(encoder, stitcher, context, action))


# ---------------------------------------------------------------------------- the stack
class Downstream:
    """M and C with their losses and optimisers."""

    def __init__(self, config: DownstreamConfig, action_spec, lr: float = 3e-4,
                 wm_lr: float = 3e-4, gamma: float = 0.95, target_eps: float = 0.995,
                 alpha_init: float = 1.0):
        self.config = config
        self.world_model = make_world_model(config)
        self.actor, self.qvalue, self.acting_policy = make_sac_networks(
            config, self.world_model, action_spec)
        if config.action == "discrete":
            self.sac_loss = DiscreteSACLoss(self.actor, self.qvalue, action_space=action_spec,
                                            num_actions=config.action_size,
                                            target_entropy_weight=0.3, alpha_init=alpha_init)
        else:
            self.sac_loss = SACLoss(self.actor, self.qvalue, num_qvalue_nets=2,
                                    alpha_init=alpha_init)
        self.sac_loss.make_value_estimator(gamma=gamma)
        self.updater = SoftUpdate(self.sac_loss, eps=target_eps)
        self.wm_loss = WorldModelLoss(self.world_model, losses=["reward", "done", "latent"])
        self.wm_loss.set_keys(predicted_latent=("next", "pred_z"), target_latent=("next", "z"))
        self.optim_sac = torch.optim.Adam(self.sac_loss.parameters(), lr=lr, foreach=True)
        self.optim_wm = torch.optim.Adam(self.world_model.parameters(), lr=wm_lr, foreach=True)

    # the parameters that make up the downstream (what an update may change)
    def parameters(self) -> list[torch.nn.Parameter]:
        return [*self.world_model.parameters(), *self.sac_loss.parameters()]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @torch.no_grad()
    def summarize(self, batch: TensorDict) -> TensorDict:
        """Write M's summary ``wm_state`` of ``context`` (and of the next context) into
        ``batch``, without gradients: the SAC losses read it from there."""
        encoder = self.world_model.encoder
        encoder(batch)
        encoder(batch["next"])
        return batch

    def update(self, batch: TensorDict) -> dict:
        """One world-model step and one SAC step on ``batch``."""
        wm = self.wm_loss(batch)
        loss_wm = sum(wm.values())
        self.optim_wm.zero_grad(set_to_none=True)
        loss_wm.backward()
        self.optim_wm.step()
        out = self.sac_loss(self.summarize(batch))
        loss = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        self.optim_sac.zero_grad(set_to_none=True)
        loss.backward()
        self.optim_sac.step()
        self.updater.step()
        return {"loss_wm": loss_wm.item(), "loss_actor": out["loss_actor"].item(),
                "loss_qvalue": out["loss_qvalue"].item(), "alpha": out["alpha"].item(),
                **{k: v.item() for k, v in wm.items()}}

    def policy(self, deterministic: bool):
        """The actor as a TorchRL policy (the mode of its distribution when deterministic)."""
        interaction = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM

        def act(td):
            with torch.no_grad(), set_interaction_type(interaction):
                return self.acting_policy(td)

        return act

    def _parts(self) -> dict:
        # WorldModel's own state_dict aliases every weight through its sequences: save the
        # components once each
        wm = self.world_model
        return {"wm_encoder": wm.encoder, "wm_dynamics": wm.dynamics,
                "wm_reward": wm.reward_head, "wm_done": wm.done_head, "sac": self.sac_loss}

    def state_dict(self) -> dict:
        return {f"{name}.{k}": v for name, part in self._parts().items()
                for k, v in part.state_dict().items()}

    def load_state_dict(self, state: dict) -> None:
        for name, part in self._parts().items():
            prefix = f"{name}."
            part.load_state_dict({k[len(prefix):]: v for k, v in state.items()
                                  if k.startswith(prefix)})

    def optim_state(self) -> dict:
        return {"sac": self.optim_sac.state_dict(), "wm": self.optim_wm.state_dict()}

    def load_optim_state(self, state: dict) -> None:
        self.optim_sac.load_state_dict(state["sac"])
        self.optim_wm.load_state_dict(state["wm"])


def save_downstream(path, downstream: Downstream, meta: dict) -> Path:
    return save_checkpoint(path, downstream.state_dict(), {
        "kind": KIND, "config": downstream.config.to_dict(), **meta})


def load_downstream(path, action_spec, **kwargs) -> tuple[Downstream, dict]:
    state, meta = load_checkpoint(path, kind=KIND)
    cfg = dict(meta["config"])
    cfg["latent_shape"] = tuple(cfg["latent_shape"])
    downstream = Downstream(DownstreamConfig(**cfg), action_spec, **kwargs)
    downstream.load_state_dict(state)
    return downstream, meta


def check_latent_shape(downstream: Downstream, env, source: str = "the downstream") -> None:
    """Refuse an env whose perception writes latents of another shape than the downstream
    reads, naming both."""
    written = tuple(env.observation_spec["z"].shape[-len(downstream.config.latent_shape):])
    if written != tuple(downstream.config.latent_shape):
        raise ValueError(f"{source} reads {tuple(downstream.config.latent_shape)} latents but "
                         f"the env's perception writes {tuple(env.observation_spec['z'].shape)}")


# ---------------------------------------------------------------------------- evaluation
def evaluate_downstream(downstream: Downstream, env, route_seeds=EVAL_ROUTES,
                        desc: str = "eval") -> dict:
    """Closed-loop driving score of the deterministic policy on ``route_seeds``."""
    results = evaluate_routes(env, downstream.policy(deterministic=True), route_seeds, desc)
    return driving_score(results)


@torch.no_grad()
def policy_outputs(downstream: Downstream, z: torch.Tensor, actions: torch.Tensor,
                   episode_starts: list[int]) -> torch.Tensor:
    """Action probabilities (discrete) or mean actions (continuous) of the policy on a recorded
    sequence: ``z`` (T, *latent), ``actions`` (T, action) taken, ``episode_starts`` the first
    row of each episode. Contexts are rebuilt as ``CatFrames`` builds them (first step
    repeated at an episode start; the last action is zeros there)."""
    cfg = downstream.config
    t = z.shape[0]
    last = torch.zeros(t, cfg.action_size)
    starts = set(episode_starts)
    for i in range(1, t):
        if i not in starts and actions.shape[-1] == cfg.action_size:
            last[i] = actions[i - 1].float()
    steps = torch.cat([z.reshape(t, -1), last], -1)
    first = torch.zeros(t, dtype=torch.long)
    for i in range(t):
        first[i] = i if i in starts else first[i - 1]
    offsets = torch.arange(-cfg.context + 1, 1)
    index = torch.maximum(torch.arange(t)[:, None] + offsets, first[:, None])
    td = TensorDict({"context": steps[index], "z": z}, [t])
    out = downstream.acting_policy.get_dist_params(td)  # distribution parameters only
    if cfg.action == "discrete":
        return out["logits"].softmax(-1)
    return torch.tanh(out["loc"])


def action_discrepancy(native: torch.Tensor, tested: torch.Tensor, action: str) -> dict:
    """``d_A``: how far the tested pipeline's actions are from the native pipeline's, on the same
    states. Discrete: total variation between action distributions and the rate at which the
    greedy actions differ; continuous: mean L2 distance between mean actions."""
    if action == "discrete":
        tv = 0.5 * (native - tested).abs().sum(-1)
        disagree = (native.argmax(-1) != tested.argmax(-1)).float()
        return {"total_variation": float(tv.mean()), "greedy_disagreement": float(
            disagree.mean())}
    return {"l2": float((native - tested).norm(dim=-1).mean())}


# ---------------------------------------------------------------------------- training
@dataclass
class TrainSettings:
    total_frames: int
    """Environment steps of the whole run (a resumed run counts the steps already done)."""
    frames_per_batch: int = 50
    """Steps the collector gathers between two rounds of updates."""
    init_random_frames: int = 500
    """Steps of random actions before the policy acts and updates start."""
    batch_size: int = 128
    """Transitions per update."""
    updates_per_frame: float = 1.0
    """World-model + SAC updates per collected step."""
    buffer_size: int = 100_000
    """Replay capacity (capped at ``total_frames``)."""
    eval_every_frames: int = 1000
    """Closed-loop evaluation period, in steps."""
    eval_routes: int = 10
    """Evaluation routes per evaluation (the first of ``EVAL_ROUTES``)."""
    checkpoint_every_frames: int = 1000
    """Checkpoint period: a killed run loses at most this many steps."""
    collector_backend: str = "direct"
    """``direct`` (one process), ``process`` (worker processes) or ``ray``."""
    num_workers: int = 1
    """Worker processes (or Ray actors) for the ``process`` and ``ray`` backends."""
    target_ds: float | None = None
    """90 % of this native DS counts as recovered (the paper's interaction-step column)."""
    seed: int = 0
    """Seeds torch for collection and updates."""


def train_downstream(downstream: Downstream, env_factory, eval_env, run_dir: str | Path,
                     settings: TrainSettings, meta: dict, logger=None) -> dict:
    """Collect with the stochastic policy, update M and C, evaluate every
    ``eval_every_frames``; checkpoints (weights, optimisers, replay buffer, counters) every
    ``checkpoint_every_frames`` and resumes from them. Returns the training record."""
    run_dir = Path(run_dir)
    last = run_dir / "last"
    capacity = min(settings.buffer_size, settings.total_frames)
    rb = ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=settings.batch_size)
    record = {"frames": 0, "updates": 0, "curve": [], "frames_to_target": None,
              "collect_s": 0.0, "train_s": 0.0, "eval_s": 0.0}
    if checkpoint_exists(last) and (run_dir / "last_state.pt").exists():
        state, _ = load_checkpoint(last, kind=KIND)
        downstream.load_state_dict(state)
        resume = load_state(run_dir / "last_state.pt")
        downstream.load_optim_state(resume["optim"])
        record = resume["record"]
        torch.set_rng_state(resume["rng"])
        saved = record.get("buffer_capacity", min(settings.buffer_size, record["frames"]))
        if saved == capacity:
            rb.loads(run_dir / "last_buffer")
        else:  # the run was extended: move the transitions into the larger (or smaller) buffer
            old = ReplayBuffer(storage=LazyTensorStorage(saved))
            old.loads(run_dir / "last_buffer")
            rb.extend(old[: len(old)][-capacity:])
    record["buffer_capacity"] = capacity
    remaining = settings.total_frames - record["frames"]
    if remaining <= 0:
        return record
    torch.manual_seed(settings.seed + record["frames"])
    direct = settings.collector_backend == "direct"
    collector = Collector(
        env_factory() if direct else env_factory,
        downstream.acting_policy,
        frames_per_batch=settings.frames_per_batch,
        total_frames=remaining,
        init_random_frames=max(0, settings.init_random_frames - record["frames"]),
        backend=settings.collector_backend,
        num_collectors=None if direct else settings.num_workers,
    )
    next_eval = (record["frames"] // settings.eval_every_frames + 1) * settings.eval_every_frames
    next_ckpt = (record["frames"] // settings.checkpoint_every_frames + 1) * \
        settings.checkpoint_every_frames
    bar = tqdm(total=settings.total_frames, initial=record["frames"], desc="sac", unit="frame")
    start = time.perf_counter()
    for data in collector:
        record["collect_s"] += time.perf_counter() - start
        frames = data.numel()
        rb.extend(data.reshape(-1))
        record["frames"] += frames
        bar.update(frames)
        t0 = time.perf_counter()
        if record["frames"] >= settings.init_random_frames:
            losses = {}
            for _ in range(max(1, int(round(settings.updates_per_frame * frames)))):
                losses = downstream.update(rb.sample())
                record["updates"] += 1
            if logger is not None:
                for k, v in losses.items():
                    logger.log_scalar(f"train/{k}", v, step=record["frames"])
            bar.set_postfix(q=f"{losses['loss_qvalue']:.3f}", alpha=f"{losses['alpha']:.3f}")
        record["train_s"] += time.perf_counter() - t0
        if record["frames"] >= next_eval or record["frames"] >= settings.total_frames:
            t0 = time.perf_counter()
            score = evaluate_downstream(downstream, eval_env,
                                        EVAL_ROUTES[: settings.eval_routes], "eval")
            record["eval_s"] += time.perf_counter() - t0
            point = {"frames": record["frames"], "ds": score["ds"]["mean"],
                     "rc": score["rc"]["mean"]}
            record["curve"].append(point)
            if logger is not None:
                logger.log_scalar("eval/ds", point["ds"], step=record["frames"])
                logger.log_scalar("eval/rc", point["rc"], step=record["frames"])
            if (settings.target_ds is not None and record["frames_to_target"] is None
                    and point["ds"] >= 0.9 * settings.target_ds):
                record["frames_to_target"] = record["frames"]
            next_eval += settings.eval_every_frames
        if not direct:
            collector.update_policy_weights_()
        if record["frames"] >= next_ckpt or record["frames"] >= settings.total_frames:
            checkpoint_training(run_dir, downstream, rb, record, meta)
            next_ckpt += settings.checkpoint_every_frames
        start = time.perf_counter()
    bar.close()
    collector.shutdown()
    return record


def checkpoint_training(run_dir: Path, downstream: Downstream, rb: ReplayBuffer, record: dict,
                        meta: dict) -> None:
    """Weights, then the buffer (into a fresh folder swapped in), then counters: a kill at any
    point leaves the previous complete checkpoint or the new one."""
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "last_buffer.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    rb.dumps(tmp)
    state = {"optim": downstream.optim_state(), "record": record, "rng": torch.get_rng_state()}
    save_state(run_dir / "last_state.pt.next", state)
    save_downstream(run_dir / "last", downstream, meta)
    final = run_dir / "last_buffer"
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    (run_dir / "last_state.pt.next").replace(run_dir / "last_state.pt")


def parameter_hash(downstream: Downstream) -> str:
    """A fingerprint of every downstream weight (to prove evaluation changes none)."""
    h = hashlib.sha256()
    for _, v in sorted(downstream.state_dict().items()):
        h.update(np.ascontiguousarray(v.detach().cpu().numpy()).tobytes())
    return h.hexdigest()[:16]
