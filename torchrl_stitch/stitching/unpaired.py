"""Stitchers fitted without pairs: after a hardware change the old sensors are gone.

What is left is the frozen stack (its world model, policy and the old model's decoder), the
new model, and data from the new sensors only; at most, latents of the old model recorded on
other routes. Each stitcher here reads no state seen through both perceptions:

- ``decoder_pseudo`` (1x1 conv + BN) and ``decoder_pseudo_dense`` (affine on the flattened
  latent): trained so that the frozen old decoder's BEV of ``T(z_new)`` is the BEV the new
  model's own decoder reads from ``z_new`` (pseudo-labels: no ground truth, no pairs).
- ``decoder_label``: the same map trained against the new data's ground-truth BEV labels. It is
  the paired conv's objective at ``align_weight = 0`` (its label-only path), which never reads
  ``z_tgt``: the class is that path, taking no alignment weight.
- ``moments``: the optimal transport map between Gaussians with the two sets' means and
  covariances (:func:`~torchrl_stitch.stitching.functional.fit_moments`), new-side latents
  against old-side latents of other routes.
- ``moments_pseudo``: the dense form started at ``moments`` and trained on the pseudo-labels
  (the moments and the decoder term combined).
- ``world_model``: the dense form started at ``moments`` and trained through the frozen
  downstream's world model on the new sensors' own recordings (how well it predicts the next
  stitched latent and the recorded reward) beside ``decoder_pseudo``'s term.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn
from tqdm.auto import tqdm

from . import functional as F
from .conv import ConvStitcher
from .stitchers import AffineStitcher, Stitcher, _check_options, _numel


class MomentsStitcher(AffineStitcher):
    """Affine ``z A^T + b`` matching the new latents' mean and covariance to the old ones'
    (unpaired sets: other states, any counts)."""

    kind = "moments"
    unpaired = True
    dense = True
    equal_sizes = True

    def __init__(self, source_shape, target_shape, eps: float = 1e-6):
        super().__init__(source_shape, target_shape)
        self.eps = float(eps)

    @property
    def options(self) -> dict:
        return {"eps": self.eps}

    def _solve(self, z_src, z_tgt):
        return F.fit_moments(z_src, z_tgt, self.eps)


class _DecoderOnly(ConvStitcher):
    """The conv stitchers' training loop through the frozen target decoder with no alignment
    term (nothing of the target latents of the same states is known)."""

    unpaired = True
    reads_target_latents = False

    def __init__(
        self,
        source_shape,
        target_shape,
        depth: int = 1,
        epochs: int = 1,
        batch_size: int = 16,
        lr: float = 1e-3,
        seed: int = 0,
        steps: int | None = None,
    ):
        super().__init__(
            source_shape, target_shape, depth, epochs, batch_size, lr, 0.0, seed, steps
        )

    @property
    def options(self) -> dict:
        return {k: v for k, v in super().options.items() if k != "align_weight"}

    def fit(self, z_src, z_tgt=None, decoder=None, labels=None, task_loss=None, **kwargs):
        """Train through ``decoder`` on ``labels`` (ground truth or pseudo-labels);
        ``z_tgt``, old latents of other states, only for a start that reads them."""
        if decoder is None:
            raise ValueError(
                f"{self.kind} is trained through the frozen target decoder alone: give "
                "decoder, labels and task_loss"
            )
        return super().fit(z_src, z_tgt, decoder, labels, task_loss, **kwargs)


class DecoderLabelStitcher(_DecoderOnly):
    """1x1 conv + BN trained through the old decoder on the new data's ground-truth labels."""

    kind = "decoder_label"


class DecoderPseudoStitcher(_DecoderOnly):
    """1x1 conv + BN trained through the old decoder on the new model's own decoded BEV."""

    kind = "decoder_pseudo"
    pseudo_labels = True


class DecoderPseudoDenseStitcher(_DecoderOnly):
    """Affine on the flattened latent (the identity at the start), trained through the old
    decoder on the new model's own decoded BEV."""

    kind = "decoder_pseudo_dense"
    pseudo_labels = True
    dense = True
    one_grid = False

    def _make_net(self) -> nn.Module:
        if self.depth != 1:
            raise ValueError(f"{self.kind} is one affine map: depth must be 1, got {self.depth}")
        n, k = _numel(self.source_shape), _numel(self.target_shape)
        linear = nn.Linear(n, k)
        if n == k:
            with torch.no_grad():
                linear.weight.copy_(torch.eye(n))
                linear.bias.zero_()
        return nn.Sequential(nn.Flatten(), linear, nn.Unflatten(1, self.target_shape))


class MomentsPseudoStitcher(DecoderPseudoDenseStitcher):
    """:class:`DecoderPseudoDenseStitcher` started at the :class:`MomentsStitcher` map of the
    new latents onto old ones from other routes."""

    kind = "moments_pseudo"
    equal_sizes = True
    warm_start = True
    reads_target_latents = True

    def _warm_start(self, z_src, z_tgt) -> None:
        if z_tgt is None:
            raise ValueError(f"{self.kind} starts at the moments map: give old latents (z_tgt)")
        a, b = F.fit_moments(z_src, z_tgt)
        linear = self.net[1]
        with torch.no_grad():
            linear.weight.copy_(a.to(linear.weight.dtype))
            linear.bias.copy_(b.to(linear.bias.dtype))


LR_DECAYS: dict[str, Callable] = {
    "none": lambda optimizer, steps: torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0),
    "cosine": lambda optimizer, steps: torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps),
}
"""The learning-rate schedules of :class:`WorldModelStitcher`: by name, a factory of the
scheduler over its ``steps``."""


class WorldModelStitcher(Stitcher):
    """Affine on the flattened latent, started at the :class:`MomentsStitcher` map and trained
    with no pairs through the frozen native stack: on whole recorded episodes of the new
    sensors, its world model's surprise at the next stitched latent and its reward head's
    error (:class:`~torchrl_stitch.training.world_model_objective.WorldModelObjective`), plus
    ``decoder_weight`` times ``decoder_pseudo``'s term (the old decoder's BEV of ``T(z_new)``
    against the new model's own, on the first half of each batch).

    Adam runs ``steps`` optimiser steps on batches of ``batch_size`` recorded steps drawn with
    replacement, at ``lr`` throughout (``lr_decay="none"``) or annealed to 0 along a cosine
    (``"cosine"``). Old latents (of other routes) are read for the start only.
    """

    kind = "world_model"
    unpaired = True
    pseudo_labels = True
    through_decoder = True
    reads_downstream = True
    dense = True
    equal_sizes = True
    options_group = "world_model"

    def __init__(
        self,
        source_shape,
        target_shape,
        steps: int = 2000,
        batch_size: int = 128,
        lr: float = 1e-3,
        reward_weight: float = 10.0,
        decoder_weight: float = 1.0,
        eps: float = 1e-6,
        seed: int = 0,
        lr_decay: str = "none",
    ):
        super().__init__(source_shape, target_shape)
        n, k = _numel(self.source_shape), _numel(self.target_shape)
        if lr_decay not in LR_DECAYS:
            raise ValueError(f"unknown lr_decay {lr_decay!r}; valid: {list(LR_DECAYS)}")
        _check_options(
            positive={"steps": steps, "batch_size": batch_size, "lr": lr},
            non_negative={"reward_weight": reward_weight, "decoder_weight": decoder_weight},
        )
        if batch_size < 2:
            raise ValueError(f"batch_size must be 2 or more (a batch's variance), got {batch_size}")
        self.steps, self.batch_size, self.lr = int(steps), int(batch_size), float(lr)
        self.reward_weight, self.decoder_weight = float(reward_weight), float(decoder_weight)
        self.eps, self.seed, self.lr_decay = float(eps), int(seed), lr_decay
        self.net = nn.Linear(n, k)
        self.loss_curve: list[float] = []

    @property
    def options(self) -> dict:
        return {
            "steps": self.steps,
            "batch_size": self.batch_size,
            "lr": self.lr,
            "reward_weight": self.reward_weight,
            "decoder_weight": self.decoder_weight,
            "eps": self.eps,
            "seed": self.seed,
            "lr_decay": self.lr_decay,
        }

    def closed_form_start(self, z_src: torch.Tensor, z_tgt: torch.Tensor) -> WorldModelStitcher:
        """The map a fit starts from, alone: the moments map of these latents."""
        start = type(self)(self.source_shape, self.target_shape, **self.options)
        start._start(z_src, z_tgt)
        start.fitted = True
        return start.eval()

    @torch.no_grad()
    def _start(self, z_src: torch.Tensor, z_tgt: torch.Tensor) -> None:
        a, b = F.fit_moments(z_src, z_tgt, self.eps)
        self.net.weight.copy_(a.to(self.net.weight.dtype))
        self.net.bias.copy_(b.to(self.net.bias.dtype))

    def fit(
        self,
        z_src,
        z_tgt=None,
        objective=None,
        decoder: nn.Module | None = None,
        labels=None,
        task_loss: Callable | None = None,
        progress: bool = True,
        on_step: Callable[[int, WorldModelStitcher], None] | None = None,
        **kwargs,
    ) -> WorldModelStitcher:
        """Fit on the recorded sequence ``z_src`` (T, ...) of the new sensors, in its order:
        ``objective.contexts`` (T, C) says which rows make up each row's context; ``z_tgt``,
        old latents of other states, for the start. ``decoder``, ``labels`` (the pseudo-labels,
        indexable like the latents) and ``task_loss(decoder, z, labels_batch)`` for the
        decoder term; ``on_step(step, self)`` as :meth:`ConvStitcher.fit` calls it."""
        self._check_fit_inputs(z_src, z_tgt)
        if objective is None:
            raise ValueError(
                f"{self.kind} is fitted through the frozen downstream's world model: pass "
                "objective= (torchrl_stitch.training.world_model_objective.WorldModelObjective)"
            )
        if z_tgt is None:
            raise ValueError(f"{self.kind} starts at the moments map: give old latents (z_tgt)")
        if objective.contexts.shape[0] != z_src.shape[0]:
            raise ValueError(
                f"the objective has contexts for {objective.contexts.shape[0]} steps, the "
                f"sequence has {z_src.shape[0]}"
            )
        decoded = self.decoder_weight > 0
        if decoded and (decoder is None or labels is None or task_loss is None):
            raise ValueError(
                f"{self.kind}: decoder_weight={self.decoder_weight} needs decoder, labels and "
                "task_loss (or decoder_weight=0 for the world model's terms alone)"
            )
        if decoder is not None:
            decoder.eval().requires_grad_(False)
        self._start(z_src, z_tgt)
        home, device = z_src.device, objective.device
        self.to(device)
        z = z_src.to(device)
        rows_with_next = objective.rows_with_next
        generator = torch.Generator().manual_seed(self.seed)
        optimizer = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        decay = LR_DECAYS[self.lr_decay](optimizer, self.steps)
        bar = tqdm(total=self.steps, desc=f"{self.kind} stitch", unit="batch", disable=not progress)
        self._observe(on_step, 0)
        for step in range(1, self.steps + 1):
            draw = torch.randint(len(rows_with_next), (self.batch_size,), generator=generator)
            rows = rows_with_next[draw]
            contexts = objective.contexts[rows].to(device)
            mapped = self._map(z[contexts].flatten(0, 1)).view(*contexts.shape, *self.target_shape)
            loss = objective(mapped, self._map(z[rows.to(device) + 1]), rows)
            if decoded:
                half = rows[: self.batch_size // 2]
                task = task_loss(decoder, mapped[: len(half), -1], labels[half].to(device))
                loss = loss + self.decoder_weight * task
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            decay.step()
            self.loss_curve.append(loss.item())
            bar.update(1)
            self._observe(on_step, step)
        bar.close()
        self.to(home).eval()
        self.fitted = True
        return self

    def _map(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z.flatten(1)).view(-1, *self.target_shape)


UNPAIRED = (
    MomentsStitcher,
    DecoderLabelStitcher,
    DecoderPseudoStitcher,
    DecoderPseudoDenseStitcher,
    MomentsPseudoStitcher,
    WorldModelStitcher,
)
"""The stitchers fitted without pairs."""
