"""What a policy-aware stitcher minimises: the frozen downstream's reading of the stitched
latents against its reading of the native ones."""

from __future__ import annotations

import torch

from torchrl_stitch.downstream import Downstream, check_recorded_actions, context_rows, policy_heads
from torchrl_stitch.stitching import functional as F


class PolicyObjective:
    """What a policy-aware stitcher minimises, through a frozen downstream.

    On each recorded step ``t``, with contexts rebuilt from the recorded actions
    (:func:`~torchrl_stitch.downstream.context_rows`):
    ``KL(pi(.|C_native(t)) || pi(.|C_stitched(t))) + summary_weight * ||h(C_stitched(t)) -
    h(C_native(t))||^2``, where ``C_native`` holds the native encoder's latents, ``C_stitched``
    the stitched ones and ``h`` is the world model's summary (``wm_state``). The KL is the
    categorical one for discrete actions and the pre-tanh Gaussian's for continuous ones. The
    downstream is frozen from here on: its parameters stop requiring gradients.
    """

    def __init__(
        self,
        downstream: Downstream,
        z_native: torch.Tensor,
        actions: torch.Tensor,
        episode_starts: list[int],
        summary_weight: float = 1.0,
    ):
        check_recorded_actions(downstream, actions)
        if summary_weight < 0:
            raise ValueError(f"summary_weight must be >= 0, got {summary_weight}")
        self.downstream, self.device = downstream, downstream.device
        self.summary_weight = float(summary_weight)
        cfg = downstream.config
        self.contexts, parts = context_rows(actions, episode_starts, cfg.context, cfg.clock_steps)
        self.parts = parts.to(self.device)
        for module in (downstream.world_model, downstream.acting_policy, downstream.sac_loss):
            module.requires_grad_(False)
        with torch.no_grad():
            rows = torch.arange(z_native.shape[0])
            self.native = self.heads(z_native[self.contexts].to(self.device), rows)

    def heads(self, z_context: torch.Tensor, rows: torch.Tensor):
        """The policy's parameters and the summary on contexts of the recorded ``rows``."""
        return policy_heads(self.downstream, z_context, self.parts[self.contexts[rows]])

    def terms(self, mapped: torch.Tensor, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-row action divergence and summary MSE of stitched contexts ``mapped``."""
        out, native = self.heads(mapped, rows), self.native[rows.to(self.device)]
        if self.downstream.config.action == "discrete":
            divergence = F.categorical_kl(native["logits"], out["logits"])
        else:
            divergence = F.gaussian_kl(native["loc"], native["scale"], out["loc"], out["scale"])
        summary = (out["wm_state"] - native["wm_state"]).pow(2).mean(-1)
        return {"divergence": divergence, "summary_mse": summary}

    def __call__(self, mapped: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        terms = self.terms(mapped, rows)
        return (terms["divergence"] + self.summary_weight * terms["summary_mse"]).mean()

    @torch.no_grad()
    def evaluate(self, stitcher, z_src: torch.Tensor) -> dict[str, float]:
        """The objective's terms over every recorded step for a fitted ``stitcher``."""
        rows = torch.arange(z_src.shape[0])
        mapped = stitcher(z_src[self.contexts]).to(self.device)
        return {k: float(v.mean()) for k, v in self.terms(mapped, rows).items()}
