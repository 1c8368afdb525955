"""What a stitcher fitted through the frozen world model minimises, with no pairs: how well the
native stack's world model explains the stitched latents of the new sensors' own recordings."""

from __future__ import annotations

import torch

from torchrl_stitch.downstream import Downstream, check_recorded_actions, context_rows, policy_heads


class WorldModelObjective:
    """The frozen world model's reading of a recorded sequence seen through a stitcher.

    On each recorded step ``t`` that has a next step in its episode, with the context ``C(t)``
    rebuilt from the recorded actions (:func:`~torchrl_stitch.downstream.context_rows`) over
    the stitched latents ``T(z_new)``:

    - *surprise*: ``||M(C(t), a_t) - T(z_new[t+1])||^2 / Var(T(z_new[t+1]))``, the share of the
      next stitched latent the world model's prediction leaves unexplained (the batch's
      variance in the denominator: shrinking every latent towards one point does not lower it);
    - *reward error*: ``(r_hat(C(t), a_t) - r_t)^2``, its reward head against the recorded
      reward.

    The loss is ``surprise + reward_weight * reward error``. Nothing of the old sensors is read:
    the world model was trained on old latents, so a map under which it predicts the new
    recordings well speaks its language. The downstream is frozen from here on: its parameters
    stop requiring gradients.
    """

    def __init__(
        self,
        downstream: Downstream,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        episode_starts: list[int],
        reward_weight: float = 10.0,
    ):
        check_recorded_actions(downstream, actions)
        if reward_weight < 0:
            raise ValueError(f"reward_weight must be >= 0, got {reward_weight}")
        rewards = rewards.reshape(-1).float()
        if rewards.shape[0] != actions.shape[0]:
            raise ValueError(
                f"{rewards.shape[0]} recorded rewards for {actions.shape[0]} recorded actions"
            )
        self.downstream, self.device = downstream, downstream.device
        self.reward_weight = float(reward_weight)
        cfg = downstream.config
        self.contexts, parts = context_rows(actions, episode_starts, cfg.context, cfg.clock_steps)
        self.parts = parts.to(self.device)
        self.actions = actions.float().to(self.device)
        self.rewards = rewards.to(self.device)
        last = torch.zeros(actions.shape[0], dtype=torch.bool)  # each episode's last step
        ends = [*episode_starts[1:], actions.shape[0]]
        last[torch.tensor(ends, dtype=torch.long) - 1] = True
        self.rows_with_next = torch.nonzero(~last).reshape(-1)
        """The recorded steps the loss is defined on: those with a next step in their episode."""
        if len(self.rows_with_next) < 2:
            raise ValueError(
                "the world model's objective needs two steps or more with a next step in their "
                f"episode; the sequence has {len(self.rows_with_next)}"
            )
        for module in (downstream.world_model, downstream.acting_policy, downstream.sac_loss):
            module.requires_grad_(False)

    def terms(
        self, mapped_contexts: torch.Tensor, mapped_next: torch.Tensor, rows: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The surprise and the reward error (means over ``rows``, recorded steps with a next
        step) of stitched contexts ``mapped_contexts`` (B, context, *latent) and stitched next
        latents ``mapped_next`` (B, *latent)."""
        if mapped_next.shape[0] < 2:
            raise ValueError("the surprise is normalised by a batch's variance: give two rows")
        heads = policy_heads(self.downstream, mapped_contexts, self.parts[self.contexts[rows]])
        dynamics = self.downstream.world_model.dynamics.module
        hidden, predicted = dynamics(heads["wm_state"], self.actions[rows.to(self.device)])
        reward = self.downstream.world_model.reward_head.module(hidden).reshape(-1)
        following = mapped_next.flatten(1).to(self.device)
        error = (predicted.flatten(1) - following).pow(2).sum(1).mean()
        spread = (following - following.mean(0)).pow(2).sum(1).mean()
        reward_error = (reward - self.rewards[rows.to(self.device)]).pow(2).mean()
        return {"surprise": error / spread, "reward_mse": reward_error}

    def __call__(
        self, mapped_contexts: torch.Tensor, mapped_next: torch.Tensor, rows: torch.Tensor
    ) -> torch.Tensor:
        terms = self.terms(mapped_contexts, mapped_next, rows)
        return terms["surprise"] + self.reward_weight * terms["reward_mse"]

    @torch.no_grad()
    def evaluate(self, stitcher, z_src: torch.Tensor) -> dict[str, float]:
        """The objective's terms over every recorded step with a next step, for a fitted
        ``stitcher`` of the sequence's latents ``z_src``."""
        mapped = stitcher(z_src).to(self.device)
        rows = self.rows_with_next
        terms = self.terms(mapped[self.contexts[rows]], mapped[rows + 1], rows)
        return {k: float(v) for k, v in terms.items()}
