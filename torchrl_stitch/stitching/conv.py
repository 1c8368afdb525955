"""The paper's trained stitcher, a 1x1 conv + BatchNorm through the frozen target decoder, and
its variants beyond the paper."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn
from tqdm.auto import tqdm

from . import functional as F
from .stitchers import Stitcher, _check_options


class ConvStitcher(Stitcher):
    """``BN(conv1x1(z))`` (depth 1, the paper's Eq. 10) or ``BN(conv(ReLU(BN(conv(z)))))``
    (depth 2), trained through the frozen target decoder.

    Loss (Eq. 13): ``task_loss(decoder, T(z_src), labels) + align_weight * ||T(z_src) -
    z_tgt||^2``. Without a decoder only the alignment term is trained. The source latents are
    precomputed: the source encoder is frozen, so this equals training through it.

    The paper's recipe: a plain start (the identity where the channels match), 1 epoch, batch
    16, Adam at lr 1e-3. :class:`ConvLSStitcher` (``conv_ls``) is the same map warm-started,
    :class:`ConvLongStitcher` (``conv_long``) the same recipe trained until it has converged.
    """

    kind = "conv"
    through_decoder = True
    options_group = "conv"
    one_grid = True
    warm_start = False
    """Start from the spatial-linear least-squares solution (:class:`ConvLSStitcher`)."""
    default_steps: int | None = None
    """Optimiser steps when ``steps`` is not given (``None``: ``epochs`` passes)."""

    def __init__(
        self,
        source_shape,
        target_shape,
        depth: int = 1,
        epochs: int = 1,
        batch_size: int = 16,
        lr: float = 1e-3,
        align_weight: float = 1.0,
        seed: int = 0,
        steps: int | None = None,
    ):
        super().__init__(source_shape, target_shape)
        if depth not in (1, 2):
            raise ValueError(f"depth must be 1 or 2, got {depth}")
        steps = self.default_steps if steps is None else steps
        _check_options(
            positive={"epochs": epochs, "batch_size": batch_size, "lr": lr}
            | ({} if steps is None else {"steps": steps}),
            non_negative={"align_weight": align_weight},
        )
        if self.warm_start and depth != 1:
            raise ValueError(
                f"{self.kind} warm-starts one conv + BN from least squares: depth must be 1, "
                f"got {depth} (use conv for depth 2)"
            )
        self.depth, self.epochs, self.batch_size = int(depth), int(epochs), int(batch_size)
        self.lr, self.align_weight, self.seed = float(lr), float(align_weight), int(seed)
        self.steps = None if steps is None else int(steps)
        self.net = self._make_net()
        self.loss_curve: list[float] = []

    def _make_net(self) -> nn.Module:
        """``depth`` blocks of 1x1 conv + BN (ReLU between them), starting at the identity
        where the channels match."""
        c_in, c_out = self.source_shape[0], self.target_shape[0]
        layers = []
        for i in range(self.depth):
            conv = nn.Conv2d(c_in if i == 0 else c_out, c_out, 1)
            if conv.in_channels == c_out:  # start at the identity map
                nn.init.zeros_(conv.bias)
                with torch.no_grad():
                    conv.weight.copy_(torch.eye(c_out)[:, :, None, None])
            layers += [conv, nn.BatchNorm2d(c_out)]
            if i < self.depth - 1:
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)

    def _warm_start(self, z_src: torch.Tensor, z_tgt: torch.Tensor | None) -> None:
        """Set the map to its closed-form start before training (``warm_start`` kinds)."""
        _conv_bn_from_least_squares(self.net[0], self.net[1], z_src, z_tgt)

    @property
    def options(self) -> dict:
        return {
            "depth": self.depth,
            "epochs": self.epochs,
            "batch_size": self.batch_size,
            "lr": self.lr,
            "align_weight": self.align_weight,
            "seed": self.seed,
            "steps": self.steps,
        }

    def fit(
        self,
        z_src,
        z_tgt,
        decoder: nn.Module | None = None,
        labels=None,
        task_loss: Callable | None = None,
        progress: bool = True,
        on_step: Callable[[int, ConvStitcher], None] | None = None,
        **kwargs,
    ) -> ConvStitcher:
        """Train for ``epochs`` over the pairs, or for ``steps`` optimiser steps (as many passes
        as they take) where given. ``task_loss(decoder, z, labels_batch)`` is the
        target decoder's supervision loss; ``labels`` is indexable like the latents.
        ``on_step(step, self)`` is called before the first optimiser step (step 0) and after
        every one, in eval mode (for a curve of the fit against steps)."""
        self._check_fit_inputs(z_src, z_tgt)
        if (decoder is None) != (task_loss is None) or (decoder is None) != (labels is None):
            raise ValueError("give decoder, labels and task_loss together, or none of them")
        if decoder is not None:
            decoder.eval().requires_grad_(False)
        if self.align_weight and z_tgt is None:
            raise ValueError(
                f"{self.kind}: align_weight={self.align_weight} needs the target latents of the "
                "same states (z_tgt); pass them, or align_weight=0 to train on the decoder alone"
            )
        if self.warm_start:
            self._warm_start(z_src, z_tgt)
        # trained where the decoder is (a GPU, say); the fitted map comes back to the pairs'
        device = next(decoder.parameters()).device if decoder is not None else z_src.device
        self.to(device)
        generator = torch.Generator().manual_seed(self.seed)
        optimizer = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        self.train()
        m = z_src.shape[0]
        per_epoch = sum(1 for i in range(0, m, self.batch_size) if m - i >= 2)
        steps = self.steps or self.epochs * per_epoch
        bar = tqdm(total=steps, desc=f"{self.kind} stitch", unit="batch", disable=not progress)
        step = 0
        self._observe(on_step, step)
        while step < steps:
            order = torch.randperm(m, generator=generator)
            for i in range(0, m, self.batch_size):
                idx = order[i : i + self.batch_size]
                if len(idx) < 2:  # BatchNorm needs two samples
                    continue
                if step == steps:
                    break
                out = self.net(z_src[idx].to(device))
                loss = out.new_zeros(())
                if self.align_weight:
                    loss = self.align_weight * (out - z_tgt[idx].to(device)).pow(2).mean()
                if decoder is not None:
                    loss = loss + task_loss(decoder, out, labels[idx].to(device))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                self.loss_curve.append(loss.item())
                bar.update(1)
                step += 1
                self._observe(on_step, step)
        bar.close()
        self.to(z_src.device).eval()
        self.fitted = True
        return self

    def _map(self, z):
        return self.net(z)


class ConvLSStitcher(ConvStitcher):
    """Beyond the paper: the conv stitcher (depth 1) started from the spatial-linear least
    squares solution, with BatchNorm set to reproduce it, so its epoch refines a good map
    instead of learning one from the identity."""

    kind = "conv_ls"
    warm_start = True


class ConvLongStitcher(ConvStitcher):
    """Beyond the paper: the paper's conv (plain start, its loss, batch and learning rate)
    trained for ``steps`` optimiser steps instead of one epoch, which is too short for it to
    converge on our pairs (the measurements: ``docs/recipe.md``)."""

    kind = "conv_long"
    default_steps = 1024


@torch.no_grad()
def _conv_bn_from_least_squares(
    conv: nn.Conv2d, norm: nn.BatchNorm2d, z_src, z_tgt, ridge: float = 1e-6
) -> None:
    """Set ``BN(conv(z))`` to the spatial-linear least-squares map (with ``ridge``): the conv
    solves it, the BatchNorm's statistics are the conv outputs' and its affine undoes them."""
    weight, bias = F.fit_spatial_affine(z_src, z_tgt, ridge=ridge)
    conv.weight.copy_(weight[:, :, None, None])
    conv.bias.copy_(bias)
    out = conv(z_src)
    mean, var = out.mean((0, 2, 3)), out.var((0, 2, 3), unbiased=False)
    norm.running_mean.copy_(mean)
    norm.running_var.copy_(var)
    norm.weight.copy_((var + norm.eps).sqrt())
    norm.bias.copy_(mean)
