"""Downstream training speed: the TorchRL update against the same update in plain PyTorch, and
the training loop's environment steps per second.

    python benchmarks/sac_speed.py --encoder runs/perception/m1_full/model

Builds the full preset's networks (or ``--d-model`` / ``--layers`` / ``--hidden``) and times,
on one batch of real transitions, in the same process and thread setting:

- ``torchrl``: :meth:`Downstream.update` (``WorldModelLoss`` + ``DiscreteSACLoss``, Adam,
  ``SoftUpdate``);
- ``plain``: the same networks (copies of the same weights) and the same losses written with
  plain tensors: no TensorDict, no vmap, the two critics called in turn;

each as the preset trains: a world-model update with every ``--wm-update-every``-th SAC update
(the times are per SAC update, the world model's cost shared among them), and, where the
preset compiles (``--compile``), both compiled (the losses through ``torch.compile``, as
``Downstream(compile=True)``) and eager, so each ratio compares like with like.

Then ``--train-frames`` steps of :func:`train_downstream` at one update per step, with the
trainer's collector settings (a worker process collecting while the trainer updates, one torch
thread each), reporting environment steps per second of wall time: over the whole call, and
steady, from the end of its first round of updates to the last (without the start-up that a
24,000-step training pays once). Prints a table.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import statistics
import tempfile
import time
from functools import partial

import torch
import torch.nn.functional as F
from omegaconf import OmegaConf

from torchrl_stitch.downstream import (
    TRANSITION_KEYS,
    Downstream,
    TrainSettings,
    make_driving_env,
    train_downstream,
)
from torchrl_stitch.models.downstream import DownstreamConfig
from torchrl_stitch.reporting import markdown_table

RECIPE = OmegaConf.load(
    os.path.join(os.path.dirname(__file__), "..", "trainers", "config", "preset", "base.yaml")
).sac
"""The recipe's downstream settings (the base preset's, which the full preset runs)."""


class PlainUpdate:
    """One world-model step and one discrete-SAC step, as :meth:`Downstream.update`, on plain
    tensors, compiled where ``compile`` (as ``Downstream(compile=True)`` compiles its losses).
    It holds its own copies of ``downstream``'s modules and weights."""

    def __init__(
        self,
        downstream: Downstream,
        lr: float,
        gamma: float = 0.95,
        tau: float = 0.005,
        target_entropy_weight: float = 0.3,
        compile: bool = False,
    ):
        wm = downstream.world_model
        self.transformer = copy.deepcopy(wm.encoder.module)
        self.dynamics = copy.deepcopy(wm.dynamics.module)
        self.reward_head = copy.deepcopy(wm.reward_head.module)
        self.done_head = copy.deepcopy(wm.done_head.module)
        actor_mlp = downstream.actor.module[0].module.net  # features -> logits
        critic_mlp = downstream.qvalue.module.net  # features -> action values
        self.actor = copy.deepcopy(actor_mlp)
        self.critics = [copy.deepcopy(critic_mlp) for _ in range(2)]
        self.targets = [copy.deepcopy(c).requires_grad_(False) for c in self.critics]
        self.log_alpha = torch.zeros((), requires_grad=True)
        self.gamma, self.tau = gamma, tau
        n = downstream.config.action_size
        self.target_entropy = -math.log(1.0 / n) * target_entropy_weight
        wm_params = [
            p
            for m in (self.transformer, self.dynamics, self.reward_head, self.done_head)
            for p in m.parameters()
        ]
        sac_params = [
            *self.actor.parameters(),
            *(p for c in self.critics for p in c.parameters()),
            self.log_alpha,
        ]
        self.optim_wm = torch.optim.Adam(wm_params, lr=lr, fused=True)
        self.optim_sac = torch.optim.Adam(sac_params, lr=lr, fused=True)
        self.latent_dims = len(downstream.config.latent_shape)
        # compiled as Downstream compiles: the losses, not the optimisers' steps
        self._world_model_loss, self._sac_loss = self.world_model_loss, self.sac_loss
        if compile:
            self._world_model_loss = torch.compile(self.world_model_loss, dynamic=False)
            self._sac_loss = torch.compile(self.sac_loss, dynamic=False)

    def world_model_loss(self, b: dict) -> torch.Tensor:
        """Next latent, reward and done from (summary, action)."""
        summary = self.transformer(b["context"])
        hidden, pred_z = self.dynamics(summary, b["action"])
        return (
            F.mse_loss(pred_z, b["next_z"])
            + F.mse_loss(self.reward_head(hidden), b["reward"])
            + F.mse_loss(self.done_head(hidden), b["done"].float())
        )

    def sac_loss(self, b: dict) -> torch.Tensor:
        """SAC on (z, summary), the summaries (one pass over both contexts) without
        gradients."""
        with torch.no_grad():
            h, h2 = self.transformer(torch.cat([b["context"], b["next_context"]])).chunk(2)
            s = torch.cat([b["z"].flatten(-self.latent_dims), h], -1)
            s2 = torch.cat([b["next_z"].flatten(-self.latent_dims), h2], -1)
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_logp = self.actor(s2).log_softmax(-1)
            next_q = torch.minimum(*(t(s2) for t in self.targets))
            next_v = (next_logp.exp() * (next_q - alpha * next_logp)).sum(-1, keepdim=True)
            target = b["reward"] + self.gamma * (1.0 - b["terminated"].float()) * next_v
        action = b["action"].float()
        loss_q = sum(
            F.smooth_l1_loss((c(s) * action).sum(-1, keepdim=True), target) for c in self.critics
        )
        logp = self.actor(s).log_softmax(-1)
        with torch.no_grad():
            min_q = torch.minimum(*(c(s) for c in self.critics))
        loss_actor = (logp.exp() * (alpha * logp - min_q)).sum(-1).mean()
        entropy_term = (logp.exp() * logp).sum(-1).detach()
        loss_alpha = (-self.log_alpha * (entropy_term + self.target_entropy)).mean()
        return loss_q + loss_actor + loss_alpha

    def __call__(self, b: dict, world_model: bool = True) -> None:
        if world_model:
            loss_wm = self._world_model_loss(b)
            self.optim_wm.zero_grad(set_to_none=True)
            loss_wm.backward()
            self.optim_wm.step()
        loss = self._sac_loss(b)
        self.optim_sac.zero_grad(set_to_none=True)
        loss.backward()
        self.optim_sac.step()
        with torch.no_grad():
            for c, t in zip(self.critics, self.targets, strict=True):
                torch._foreach_lerp_(list(t.parameters()), list(c.parameters()), self.tau)


class RoundClock:
    """A logger that notes when each round of updates ends (the trainer logs its losses once a
    round), so that the loop's steady rate can be read apart from its start-up (spawning the
    collector's worker, the first batch)."""

    def __init__(self):
        self.marks: list[tuple[float, int]] = []

    def log_scalar(self, name, value, step=None):
        if name == "train/loss_wm":
            self.marks.append((time.perf_counter(), step))

    def steady_rate(self) -> float:
        """Environment steps per second from the end of the first round to the last."""
        (t0, s0), (t1, s1) = self.marks[0], self.marks[-1]
        return (s1 - s0) / (t1 - t0)


def as_plain(batch) -> dict:
    return {
        "context": batch["context"],
        "z": batch["z"],
        "action": batch["action"],
        "next_context": batch["next", "context"],
        "next_z": batch["next", "z"],
        "reward": batch["next", "reward"],
        "done": batch["next", "done"],
        "terminated": batch["next", "terminated"],
    }


def timings(fns: dict, n: int, rounds: int = 5) -> dict:
    """Seconds per call of each function, wall clock and this process's CPU time: the median
    of ``rounds`` rounds of ``n`` calls, the functions taking turns so that both see the same
    machine load (CPU time is the steadier on a shared virtual machine)."""
    for fn in fns.values():
        for _ in range(3):
            fn()
    out = {name: {"wall": [], "cpu": []} for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            wall, cpu = time.perf_counter(), time.process_time()
            for _ in range(n):
                fn()
            out[name]["wall"].append((time.perf_counter() - wall) / n)
            out[name]["cpu"].append((time.process_time() - cpu) / n)
    return {name: {k: statistics.median(v) for k, v in t.items()} for name, t in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--encoder", required=True, help="a perception checkpoint")
    parser.add_argument("--batch", type=int, default=RECIPE.train.batch_size)
    parser.add_argument("--d-model", type=int, default=RECIPE.model.d_model)
    parser.add_argument("--layers", type=int, default=RECIPE.model.layers)
    parser.add_argument("--hidden", type=int, default=RECIPE.model.hidden)
    parser.add_argument(
        "--wm-update-every",
        type=int,
        default=RECIPE.train.wm_update_every,
        help="one world-model update every this many SAC updates (the preset's by default)",
    )
    parser.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="compile the losses (the preset's setting by default; eager is timed beside)",
    )
    parser.add_argument("--updates", type=int, default=20, help="updates per timing round")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--train-frames",
        type=int,
        default=1500,
        help="steps of the training loop to time (0: skip)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    factory = partial(make_driving_env, args.encoder, None, RECIPE.model.context)
    env = factory()
    config = DownstreamConfig(
        latent_shape=tuple(env.observation_spec["z"].shape),
        action="discrete",
        context=RECIPE.model.context,
        d_model=args.d_model,
        layers=args.layers,
        hidden=args.hidden,
        heads=RECIPE.model.heads,
        layer_norm=RECIPE.model.layer_norm,
    )
    learning = {
        k: RECIPE.learning[k]
        for k in ("gamma", "target_eps", "alpha_init", "target_entropy_weight")
    }
    compiled = RECIPE.learning.compile if args.compile is None else args.compile

    def build(compile: bool) -> Downstream:
        torch.manual_seed(0)  # every path starts from the same weights
        return Downstream(
            config,
            env.action_spec,
            lr=RECIPE.learning.lr,
            wm_lr=RECIPE.learning.wm_lr,
            compile=compile,
            **learning,
        )

    downstream = build(compiled)
    batch = env.rollout(args.batch, downstream.policy(False), break_when_any_done=False)
    # dense, as the replay buffer samples it (env.rollout stacks lazily: each read would
    # gather from 128 step TensorDicts and time TensorDict bookkeeping, not the update)
    batch = batch.select(*TRANSITION_KEYS).contiguous()
    plain_kwargs = {
        "lr": RECIPE.learning.lr,
        "gamma": RECIPE.learning.gamma,
        "tau": 1.0 - RECIPE.learning.target_eps,
        "target_entropy_weight": RECIPE.learning.target_entropy_weight,
    }
    every = args.wm_update_every

    def cycle(update):  # one world-model update and ``every`` SAC updates, as training runs
        def run():
            for i in range(every):
                update(i == 0)

        return run

    # the preset's setting, and eager beside it where the preset compiles
    settings_timed = [True, False] if compiled else [False]
    paths, first_call_s = {}, {}
    for compile in settings_timed:
        ds = downstream if compile == compiled else build(compile)
        plain = PlainUpdate(ds, compile=compile, **plain_kwargs)
        mode = "compiled" if compile else "eager"
        paths[("torchrl", mode)] = cycle(lambda wm, ds=ds: ds.update(batch, wm))
        paths[("plain", mode)] = cycle(lambda wm, plain=plain: plain(as_plain(batch), wm))
    for key, run in paths.items():  # the first call compiles (with the world model's step)
        t0 = time.perf_counter()
        run()
        first_call_s[key] = time.perf_counter() - t0
    t = timings(paths, max(1, args.updates // every))
    t = {key: {k: v / every for k, v in times.items()} for key, times in t.items()}
    rows = []
    for (path, mode), times in t.items():
        label = "TorchRL losses" if path == "torchrl" else "plain PyTorch"
        rows.append(
            [
                f"update, {label}, {mode} (batch {args.batch})",
                f"{1 / times['wall']:.1f} updates/s",
                f"{1000 * times['wall']:.1f} ms wall, {1000 * times['cpu']:.1f} ms CPU"
                + (f"; first call {first_call_s[path, mode]:.1f} s" if mode == "compiled" else ""),
            ]
        )
    for compile in settings_timed:
        mode = "compiled" if compile else "eager"
        torchrl, plain = t["torchrl", mode], t["plain", mode]
        rows.append(
            [
                f"TorchRL / plain, {mode}",
                "",
                f"{torchrl['wall'] / plain['wall']:.2f}x wall, "
                f"{torchrl['cpu'] / plain['cpu']:.2f}x CPU",
            ]
        )
    if args.train_frames > 0:
        settings = TrainSettings(
            total_frames=args.train_frames,
            frames_per_batch=RECIPE.train.frames_per_batch,
            init_random_frames=RECIPE.train.frames_per_batch,
            batch_size=args.batch,
            updates_per_frame=1.0,
            wm_update_every=every,
            n_steps=RECIPE.train.n_steps,  # the recipe's value targets (sampled in the loop)
            eval_every_frames=10**9,
            eval_routes=1,
            checkpoint_every_frames=10**9,
            collector_backend="process",
            num_workers=1,
            collector_sync=False,
        )
        clock = RoundClock()
        with tempfile.TemporaryDirectory() as run_dir:
            start = time.perf_counter()
            record = train_downstream(downstream, factory, env, run_dir, settings, {}, clock)
            wall = time.perf_counter() - start - record["eval_s"]
        rows.append(
            [
                f"training loop, 1 update/step, async collector ({record['frames']} steps)",
                f"{record['frames'] / wall:.1f} env steps/s",
                f"{record['updates']} updates, start-up included",
            ]
        )
        first, last = clock.marks[0][1], clock.marks[-1][1]
        rows.append(
            [
                f"the same loop, steady (steps {first:,} to {last:,})",
                f"{clock.steady_rate():.1f} env steps/s",
                f"start-up and first round: {clock.marks[0][0] - start:.1f} s",
            ]
        )
    print(markdown_table(["what", "speed", ""], rows))
    print(
        f"\n(d_model {args.d_model}, {args.layers} layers, hidden {args.hidden}; a world-model "
        f"update every {every} SAC update(s), the times per SAC update; the loop "
        f"{'compiled' if compiled else 'eager'}; torch "
        f"{torch.__version__}, {args.threads} thread(s) per process, "
        f"{os.cpu_count()} cores)"
    )


if __name__ == "__main__":
    main()
