"""The downstream stack: the world model M and SAC's actor and critics C, with their TorchRL
losses (``WorldModelLoss``, ``DiscreteSACLoss`` / ``SACLoss``) and optimisers; saved, loaded
and checked against the env it drives. Weights are saved, loaded and frozen through the loss
modules (pytorch/rl#3032: ``SACLoss`` keeps its own copy of the critic).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import set_interaction_type
from torchrl.envs import (
    ExplorationType,
)
from torchrl.objectives import DiscreteSACLoss, SACLoss, SoftUpdate, WorldModelLoss

from torchrl_stitch.checkpoints import (
    load_checkpoint,
    save_checkpoint,
)
from torchrl_stitch.downstream.pipeline import env_clock_steps
from torchrl_stitch.envs import EVAL_ROUTES, action_spec_for
from torchrl_stitch.evaluation import evaluate_routes
from torchrl_stitch.metrics import driving_score
from torchrl_stitch.models.downstream import (
    DownstreamConfig,
    make_sac_networks,
    make_world_model,
)

KIND = "downstream"


class Downstream:
    """M and C with their losses and optimisers.

    Args:
        config: the architecture (and the latent shape it reads).
        action_spec: the env's action spec.
        lr: Adam learning rate of the SAC actor, critics and temperature.
        wm_lr: Adam learning rate of the world model.
        gamma: discount of the SAC value targets.
        target_eps: Polyak factor of the target critics (``SoftUpdate``'s ``eps``).
        alpha_init: initial entropy temperature (tuned automatically after).
        target_entropy_weight: discrete SAC's target entropy, as a share of the uniform
            policy's (``DiscreteSACLoss``'s ``target_entropy_weight``).
        device: where the networks, the losses and the batches live (the env's tensors stay
            where the env puts them; the acting policy moves them).
        compile: run the update's two losses and the summaries SAC reads through
            ``torch.compile`` (the same computation, fused: on this 2-core CPU an update takes
            ~20 % less, see ``benchmarks/sac_speed.py``; a process's first update compiles,
            ~15 s). The SAC loss then calls its two critics through ``vmap``, which compiles
            into one graph; eager, a loop over them is the faster.
    """

    def __init__(
        self,
        config: DownstreamConfig,
        action_spec,
        lr: float = 3e-4,
        wm_lr: float = 3e-4,
        gamma: float = 0.9,
        target_eps: float = 0.995,
        alpha_init: float = 0.1,
        target_entropy_weight: float = 0.3,
        device: str | torch.device = "cpu",
        compile: bool = True,
    ):
        self.config = config
        self.device = torch.device(device)
        action_spec = action_spec.to(self.device)
        self.world_model = make_world_model(config).to(self.device)
        self.actor, self.qvalue, self.acting_policy = make_sac_networks(
            config, self.world_model, action_spec
        )
        self.actor.to(self.device)
        self.qvalue.to(self.device)
        if config.action == "discrete":
            self.sac_loss = DiscreteSACLoss(
                self.actor,
                self.qvalue,
                action_space=action_spec,
                num_actions=config.action_size,
                target_entropy_weight=target_entropy_weight,
                alpha_init=alpha_init,
                deactivate_vmap=not compile,  # eager, a loop over two small critics is faster
            )
        else:
            self.sac_loss = SACLoss(
                self.actor,
                self.qvalue,
                num_qvalue_nets=2,
                alpha_init=alpha_init,
                deactivate_vmap=not compile,
            )
        self.sac_loss.to(self.device)
        self.gamma = gamma
        self.sac_loss.make_value_estimator(gamma=gamma)
        self.updater = SoftUpdate(self.sac_loss, eps=target_eps)
        self.wm_loss = WorldModelLoss(self.world_model, losses=["reward", "done", "latent"])
        self.wm_loss.set_keys(predicted_latent=("next", "pred_z"), target_latent=("next", "z"))
        # fused: one kernel for every parameter's step (12 % off a CPU update against foreach)
        self.optim_sac = torch.optim.Adam(self.sac_loss.parameters(), lr=lr, fused=True)
        self.optim_wm = torch.optim.Adam(self.world_model.parameters(), lr=wm_lr, fused=True)
        # what an update calls: the loss modules, or compiled views of them (sharing their
        # weights; the optimisers, the target update and the acting policy stay eager)
        self._wm_loss, self._sac_loss = self.wm_loss, self.sac_loss
        self._summarizer = self.world_model.encoder.module
        if compile:
            self._wm_loss = torch.compile(self.wm_loss, dynamic=False)
            self._sac_loss = torch.compile(self.sac_loss, dynamic=False)
            self._summarizer = torch.compile(self._summarizer, dynamic=False)

    # the parameters that make up the downstream (what an update may change)
    def parameters(self) -> list[torch.nn.Parameter]:
        return [*self.world_model.parameters(), *self.sac_loss.parameters()]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @torch.no_grad()
    def summarize(self, batch: TensorDict) -> TensorDict:
        """Write M's summary ``wm_state`` of ``context`` and of the next context into
        ``batch`` (one pass of the transformer over both), without gradients: the SAC losses
        read it from there."""
        context = torch.cat([batch["context"], batch["next", "context"]])
        summary = self._summarizer(context).split(batch.shape[0])
        batch.set("wm_state", summary[0])
        batch.set(("next", "wm_state"), summary[1])
        return batch

    def update(
        self, batch: TensorDict, world_model: bool = True, sac_batch: TensorDict | None = None
    ) -> dict[str, torch.Tensor]:
        """One world-model step (unless ``world_model`` is false) on ``batch`` and one SAC
        step on ``sac_batch``, SAC's view of the same transitions where it differs (n-step
        targets: :func:`~torchrl_stitch.downstream.nstep.n_step_view`; ``None``: ``batch``);
        returns the losses of the steps taken (detached scalar tensors: reading them
        synchronises, so the trainer reads them only to log)."""
        losses = {}
        if world_model:
            wm = self._wm_loss(batch)
            loss_wm = sum(wm.values())
            self.optim_wm.zero_grad(set_to_none=True)
            loss_wm.backward()
            self.optim_wm.step()
            losses = {"loss_wm": loss_wm.detach(), **{k: v.detach() for k, v in wm.items()}}
        view = batch if sac_batch is None else sac_batch
        if self.config.clock_steps:  # the time left is in the state: a timeout ends the task
            done = view["next", "done"]  # (a new structure: the sampled batch keeps its flags)
            view = view.exclude(("next", "terminated")).set(("next", "terminated"), done)
        out = self._sac_loss(self.summarize(view))
        loss = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        self.optim_sac.zero_grad(set_to_none=True)
        loss.backward()
        self.optim_sac.step()
        self.updater.step()
        return {
            **losses,
            "loss_actor": out["loss_actor"].detach(),
            "loss_qvalue": out["loss_qvalue"].detach(),
            "alpha": out["alpha"],
        }

    def policy(self, deterministic: bool):
        """The actor as a TorchRL policy (the mode of its distribution when deterministic)."""
        interaction = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM

        def act(td):
            with torch.no_grad(), set_interaction_type(interaction):
                if td.device == self.device:
                    return self.acting_policy(td)
                action = self.acting_policy(td.to(self.device))["action"]
                return td.set("action", action.to(td.device))

        return act

    def _parts(self) -> dict:
        # WorldModel's own state_dict aliases every weight through its sequences: save the
        # components once each
        wm = self.world_model
        return {
            "wm_encoder": wm.encoder,
            "wm_dynamics": wm.dynamics,
            "wm_reward": wm.reward_head,
            "wm_done": wm.done_head,
            "sac": self.sac_loss,
        }

    def state_dict(self) -> dict:
        return {
            f"{name}.{k}": v
            for name, part in self._parts().items()
            for k, v in part.state_dict().items()
        }

    def load_state_dict(self, state: dict) -> None:
        for name, part in self._parts().items():
            prefix = f"{name}."
            part.load_state_dict(
                {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            )

    def optim_state(self) -> dict:
        return {"sac": self.optim_sac.state_dict(), "wm": self.optim_wm.state_dict()}

    def load_optim_state(self, state: dict) -> None:
        self.optim_sac.load_state_dict(state["sac"])
        self.optim_wm.load_state_dict(state["wm"])


def save_downstream(path, downstream: Downstream, meta: dict) -> Path:
    return save_checkpoint(
        path, downstream.state_dict(), {"kind": KIND, "config": downstream.config.to_dict(), **meta}
    )


def load_downstream(path, action_spec=None, **kwargs) -> tuple[Downstream, dict]:
    """A saved downstream and its description; ``action_spec`` defaults to the spec of the
    action interface it was trained on (for use without an env). ``kwargs`` are
    :class:`Downstream`'s learning settings; a loaded stack is not compiled unless they say
    so (it is driven, not trained, by default)."""
    state, meta = load_checkpoint(path, kind=KIND)
    cfg = dict(meta["config"])
    cfg["latent_shape"] = tuple(cfg["latent_shape"])
    if action_spec is None:
        action_spec = action_spec_for(cfg["action"])
    downstream = Downstream(DownstreamConfig(**cfg), action_spec, **{"compile": False, **kwargs})
    downstream.load_state_dict({k: v.to(downstream.device) for k, v in state.items()})
    return downstream, meta


def check_latent_shape(downstream: Downstream, env, source: str = "the downstream") -> None:
    """Refuse an env whose perception writes latents of another shape than the downstream
    reads, whose context steps are of another width (a clock where the stack has none, or
    none where it has one), or whose clock counts down another time limit, naming both."""
    cfg = downstream.config
    written = tuple(env.observation_spec["z"].shape[-len(cfg.latent_shape) :])
    if written != tuple(cfg.latent_shape):
        raise ValueError(
            f"{source} reads {tuple(cfg.latent_shape)} latents but "
            f"the env's perception writes {tuple(env.observation_spec['z'].shape)}"
        )
    step = env.observation_spec["context"].shape[-1]
    if step != cfg.step_size:
        clock = f"a clock of {cfg.clock_steps} decisions" if cfg.clock_steps else "no clock"
        raise ValueError(
            f"{source} reads context steps of {cfg.step_size} values ({clock}) but the env's "
            f"pipeline writes {step}: build the env with clock={bool(cfg.clock_steps)} "
            "(preset.sac.env.clock)"
        )
    if cfg.clock_steps and cfg.clock_steps != env_clock_steps(env):
        raise ValueError(
            f"{source} reads a clock of {cfg.clock_steps} decisions but the env's route "
            f"({env.base_env.scenario.name}) lasts {env_clock_steps(env)}: its time left would "
            "be read at another pace; drive the scenario the stack was trained on, or train "
            "one on this scenario"
        )


# ---------------------------------------------------------------------------- evaluation
def evaluate_downstream(
    downstream: Downstream, env, route_seeds=EVAL_ROUTES, desc: str = "eval"
) -> dict:
    """Closed-loop driving score of the deterministic policy on ``route_seeds``."""
    results = evaluate_routes(env, downstream.policy(deterministic=True), route_seeds, desc)
    return driving_score(results)


def parameter_hash(downstream: Downstream) -> str:
    """A fingerprint of every downstream weight (to prove evaluation changes none)."""
    h = hashlib.sha256()
    for _, v in sorted(downstream.state_dict().items()):
        h.update(np.ascontiguousarray(v.detach().cpu().numpy()).tobytes())
    return h.hexdigest()[:16]
