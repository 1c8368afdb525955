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
"""

from __future__ import annotations

import torch
from torch import nn

from . import functional as F
from .conv import ConvStitcher
from .stitchers import DENSE_MAX_VALUES, AffineStitcher, _numel


class MomentsStitcher(AffineStitcher):
    """Affine ``z A^T + b`` matching the new latents' mean and covariance to the old ones'
    (unpaired sets: other states, any counts)."""

    kind = "moments"
    unpaired = True

    def __init__(self, source_shape, target_shape, eps: float = 1e-6):
        super().__init__(source_shape, target_shape)
        if _numel(self.source_shape) != _numel(self.target_shape):
            raise ValueError(
                f"moments needs latents of equal size, got {self.source_shape} and "
                f"{self.target_shape}"
            )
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

    def _make_net(self) -> nn.Module:
        if self.depth != 1:
            raise ValueError(f"{self.kind} is one affine map: depth must be 1, got {self.depth}")
        n, k = _numel(self.source_shape), _numel(self.target_shape)
        if max(n, k) > DENSE_MAX_VALUES:
            raise ValueError(
                f"{self.kind} is a dense map: {n} -> {k} latent values exceed the "
                f"{DENSE_MAX_VALUES} it is fitted on (decoder_pseudo applies)"
            )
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


UNPAIRED = (
    MomentsStitcher,
    DecoderLabelStitcher,
    DecoderPseudoStitcher,
    DecoderPseudoDenseStitcher,
    MomentsPseudoStitcher,
)
"""The stitchers fitted without pairs."""
