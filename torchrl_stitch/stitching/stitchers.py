"""Stitchers: scikit-learn-like estimators ``T: z_src -> z_tgt`` that are ``nn.Module`` s.

``fit(z_src, z_tgt, ...)`` returns the stitcher; its fitted state is explicit (``fitted``
and named buffers / parameters); ``forward`` maps latents with any leading batch dimensions.
The closed forms live in :mod:`torchrl_stitch.stitching.functional`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from . import functional as F

DENSE_MAX_VALUES = 4096
"""Largest latent (values per sample) a dense map (``Stitcher.dense``) is fitted on: the
paper's linear stitcher does not apply to the 32x16x16 detection maps (a 67M-entry matrix
from 2,048 pairs), where the position-shared maps do."""
BATCHNORM_STATISTICS = ("running_mean", "running_var")
"""State a BatchNorm measures rather than fits (not counted as parameters)."""


class Stitcher(nn.Module):
    """Base class: a map from ``source_shape`` latents to ``target_shape`` latents."""

    kind: str = ""
    through_decoder: bool = False
    """Trained through the frozen target decoder (``fit`` takes ``decoder``, ``labels`` and
    ``task_loss``), rather than fitted on the latent pairs alone."""
    through_policy: bool = False
    """Fitted through the frozen downstream on the policy's objective (``fit`` takes a
    ``PolicyObjective``), on recorded sequences of pairs."""
    reads_downstream: bool = False
    """Fitted through the target's frozen native stack (``fit`` takes ``objective``): the
    policy kinds and ``world_model``."""
    unpaired: bool = False
    """Fitted without pairs: ``z_src`` from the new sensors only and, where it reads any,
    ``z_tgt`` of other states (old data from other routes), so their counts may differ."""
    reads_target_latents: bool = True
    """Its fit reads target latents (paired ones, or for an unpaired kind old ones of other
    states); ``False``: the source latents and labels alone."""
    pseudo_labels: bool = False
    """Trained through the target decoder against what the *source* model's own decoder reads
    from ``z_src`` (no ground truth, no pairs), rather than against labels."""
    dense: bool = False
    """A map on the flattened latent: it applies to latents of at most ``DENSE_MAX_VALUES``
    values."""
    equal_sizes: bool = False
    """It needs source and target latents of equal size (a rotation, or a start at the moments
    map)."""
    one_grid: bool = False
    """A map shared by every position: it needs (C, H, W) latents of one spatial size."""
    options_group: str | None = None
    """The config group (``trainers/config/<group>/``) that holds its training options;
    ``None``: the top-level options its constructor takes (the closed forms' ``ridge``)."""

    def __init__(self, source_shape, target_shape):
        super().__init__()
        self.source_shape = tuple(int(d) for d in source_shape)
        self.target_shape = tuple(int(d) for d in target_shape)
        refusal = self.shape_refusal(self.source_shape, self.target_shape)
        if refusal is not None:
            raise ValueError(refusal)
        self.fitted = False

    @classmethod
    def shape_refusal(cls, source_shape, target_shape) -> str | None:
        """Why this kind does not apply between latents of these shapes; ``None`` if it does."""
        n, k = _numel(source_shape), _numel(target_shape)
        if cls.dense and max(n, k) > DENSE_MAX_VALUES:
            return (
                f"{cls.kind} is a dense map: {n} -> {k} latent values exceed the "
                f"{DENSE_MAX_VALUES} it is fitted on (the 1x1 conv kinds apply: spatial_linear, "
                "conv, decoder_pseudo)"
            )
        if cls.equal_sizes and n != k:
            return f"{cls.kind} needs latents of equal size, got {n} and {k} values"
        if cls.one_grid and (len(source_shape) != 3 or source_shape[1:] != target_shape[1:]):
            return (
                f"{cls.kind} needs (C, H, W) latents of one spatial size, got "
                f"{tuple(source_shape)} and {tuple(target_shape)}"
            )
        return None

    @property
    def options(self) -> dict:
        """The constructor options besides the shapes (saved in the checkpoint)."""
        return {}

    def _check_latents(self, z: torch.Tensor, shape: tuple[int, ...], name: str) -> None:
        if tuple(z.shape[z.dim() - len(shape) :]) != shape:
            raise ValueError(
                f"{type(self).__name__}: {name} latents of shape "
                f"{tuple(z.shape)} do not end in {shape}"
            )

    def _check_fit_inputs(self, z_src: torch.Tensor, z_tgt: torch.Tensor | None) -> None:
        self._check_latents(z_src, self.source_shape, "source")
        if z_tgt is not None:
            self._check_latents(z_tgt, self.target_shape, "target")
        if not self.unpaired:
            F.check_pairs(z_src, z_tgt)
            return
        for name, z in (("source", z_src), ("target", z_tgt)):
            if z is not None:
                F.check_samples(z, name)

    def fit(self, z_src: torch.Tensor, z_tgt: torch.Tensor, **kwargs) -> Stitcher:
        raise NotImplementedError

    def _map(self, z: torch.Tensor) -> torch.Tensor:
        """(N, *source_shape) -> (N, *target_shape)."""
        raise NotImplementedError

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if not self.fitted:
            raise RuntimeError(f"{type(self).__name__} is not fitted: call fit(z_src, z_tgt)")
        self._check_latents(z, self.source_shape, "input")
        batch = z.shape[: z.dim() - len(self.source_shape)]
        out = self._map(z.reshape(-1, *self.source_shape))
        return out.reshape(*batch, *self.target_shape)

    def _observe(self, on_step: Callable | None, step: int) -> None:
        """``on_step(step, self)`` with the map callable and in eval mode (a trained kind's
        curve against its optimiser steps), then back to training."""
        if on_step is None:
            return
        self.eval()
        self.fitted = True  # callable as a map while it trains
        with torch.no_grad():
            on_step(step, self)
        self.fitted = False
        self.train()

    def num_parameters(self) -> int:
        """Numbers a stitcher fits (trained, or solved in closed form); BatchNorm's running
        statistics are measured, not fitted, and do not count."""
        return sum(
            t.numel()
            for name, t in self.state_dict().items()
            if t.is_floating_point() and not name.endswith(BATCHNORM_STATISTICS)
        )

    def extra_repr(self) -> str:
        return f"{self.source_shape} -> {self.target_shape}, fitted={self.fitted}"


class DirectStitcher(Stitcher):
    """No action: the source latent goes to the target as it is (the paper's baseline)."""

    kind = "direct"

    def __init__(self, source_shape, target_shape):
        super().__init__(source_shape, target_shape)
        self.fitted = True

    @classmethod
    def shape_refusal(cls, source_shape, target_shape) -> str | None:
        if tuple(source_shape) != tuple(target_shape):
            return (
                f"direct connecting needs equal latent shapes, got "
                f"{tuple(source_shape)} and {tuple(target_shape)}"
            )
        return None

    def fit(self, z_src, z_tgt, **kwargs) -> DirectStitcher:
        self._check_fit_inputs(z_src, z_tgt)
        return self

    def _map(self, z):
        return z


class ConstantStitcher(Stitcher):
    """The perception-blind control: every input maps to the mean target latent."""

    kind = "constant"

    def __init__(self, source_shape, target_shape):
        super().__init__(source_shape, target_shape)
        self.register_buffer("mean", torch.zeros(self.target_shape))

    def fit(self, z_src, z_tgt, **kwargs) -> ConstantStitcher:
        self._check_fit_inputs(z_src, z_tgt)
        self.mean.copy_(z_tgt.mean(0))
        self.fitted = True
        return self

    def _map(self, z):
        return self.mean.expand(z.shape[0], *self.target_shape).clone()


class AffineStitcher(Stitcher):
    """Affine ``z A^T + b`` on flattened latents, solved in closed form by :meth:`_solve`."""

    def __init__(self, source_shape, target_shape):
        super().__init__(source_shape, target_shape)
        n, k = _numel(self.source_shape), _numel(self.target_shape)
        self.register_buffer("weight", torch.zeros(k, n))
        self.register_buffer("bias", torch.zeros(k))

    def _solve(self, z_src, z_tgt) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def fit(self, z_src, z_tgt, **kwargs) -> AffineStitcher:
        self._check_fit_inputs(z_src, z_tgt)
        a, b = self._solve(z_src, z_tgt)
        self.weight.copy_(a)
        self.bias.copy_(b)
        self.fitted = True
        return self

    def _map(self, z):
        return F.apply_affine(z.flatten(1), self.weight, self.bias)


class LinearStitcher(AffineStitcher):
    """Affine ``z A^T + b`` on flattened latents, by closed-form least squares (Eq. 9)."""

    kind = "linear"
    dense = True

    def __init__(self, source_shape, target_shape, ridge: float = 0.0):
        super().__init__(source_shape, target_shape)
        self.ridge = float(ridge)

    @property
    def options(self) -> dict:
        return {"ridge": self.ridge}

    def _solve(self, z_src, z_tgt):
        return F.fit_affine(z_src, z_tgt, self.ridge)


class ProcrustesStitcher(Stitcher):
    """Orthogonal map after centring and scaling (keeps the latent geometry rigid)."""

    kind = "procrustes"
    dense = True
    equal_sizes = True

    def __init__(self, source_shape, target_shape):
        super().__init__(source_shape, target_shape)
        n = _numel(self.source_shape)
        self.register_buffer("mu_src", torch.zeros(n))
        self.register_buffer("mu_tgt", torch.zeros(n))
        self.register_buffer("rotation", torch.eye(n))
        self.register_buffer("scale", torch.ones(()))

    def fit(self, z_src, z_tgt, **kwargs) -> ProcrustesStitcher:
        self._check_fit_inputs(z_src, z_tgt)
        for name, value in F.fit_procrustes(z_src, z_tgt).items():
            getattr(self, name).copy_(value)
        self.fitted = True
        return self

    def _map(self, z):
        return F.apply_procrustes(z.flatten(1), self.mu_src, self.mu_tgt, self.rotation, self.scale)


class SpatialLinearStitcher(Stitcher):
    """A 1x1 convolution solved in closed form: one channel map shared by every position."""

    kind = "spatial_linear"
    one_grid = True

    def __init__(self, source_shape, target_shape, ridge: float = 0.0):
        super().__init__(source_shape, target_shape)
        self.ridge = float(ridge)
        self.register_buffer("weight", torch.zeros(self.target_shape[0], self.source_shape[0]))
        self.register_buffer("bias", torch.zeros(self.target_shape[0]))

    @property
    def options(self) -> dict:
        return {"ridge": self.ridge}

    def fit(self, z_src, z_tgt, **kwargs) -> SpatialLinearStitcher:
        self._check_fit_inputs(z_src, z_tgt)
        w, b = F.fit_spatial_affine(z_src, z_tgt, self.ridge)
        self.weight.copy_(w)
        self.bias.copy_(b)
        self.fitted = True
        return self

    def _map(self, z):
        return F.apply_spatial_affine(z, self.weight, self.bias)


class ChainStitcher(Stitcher):
    """Fitted stitchers applied in turn: ``T_1`` first, then ``T_2``, ... (an update repaired
    in steps, m3 -> m2 -> m1, as ``ChainStitcher([T_32, T_21])``). Nothing is fitted here;
    each link's target shape must be the next link's source shape."""

    kind = "chain"

    def __init__(self, stitchers: Sequence[Stitcher]):
        stitchers = list(stitchers)
        if not stitchers:
            raise ValueError("a chain needs at least one stitcher")
        for i, (a, b) in enumerate(zip(stitchers, stitchers[1:], strict=False)):
            if a.target_shape != b.source_shape:
                raise ValueError(
                    f"stitchers {i} ({a.kind}) and {i + 1} ({b.kind}) do not chain: the "
                    f"first maps to {a.target_shape} latents, the second reads {b.source_shape}"
                )
        for i, link in enumerate(stitchers):
            if not link.fitted:
                raise ValueError(f"stitcher {i} ({link.kind}) of the chain is not fitted")
        super().__init__(stitchers[0].source_shape, stitchers[-1].target_shape)
        self.links = nn.ModuleList(stitchers)
        self.fitted = True

    def fit(self, z_src, z_tgt, **kwargs) -> ChainStitcher:
        raise TypeError("a chain is composed of fitted stitchers: fit each link instead")

    def _map(self, z):
        for link in self.links:
            z = link(z)
        return z

    def extra_repr(self) -> str:
        return " -> ".join(str(link.source_shape) for link in self.links) + (
            f" -> {self.target_shape}"
        )


def _check_options(positive: dict, non_negative: dict) -> None:
    """Refuse a trained stitcher's option outside its range, naming it."""
    for name, value in positive.items():
        if value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
    for name, value in non_negative.items():
        if value < 0:
            raise ValueError(f"{name} must be >= 0, got {value}")


def _numel(shape) -> int:
    n = 1
    for d in shape:
        n *= d
    return n
