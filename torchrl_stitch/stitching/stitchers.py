"""Stitchers: scikit-learn-like estimators ``T: z_src -> z_tgt`` that are ``nn.Module`` s.

``fit(z_src, z_tgt, ...)`` returns the stitcher; its fitted state is explicit (``fitted``
and named buffers / parameters); ``forward`` maps latents with any leading batch dimensions.
The closed forms live in :mod:`torchrl_stitch.stitching.functional`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn
from tqdm.auto import tqdm

from . import functional as F

DENSE_MAX_VALUES = 4096
"""Largest latent (values per sample) a dense map (``linear``, ``procrustes``) is fitted on: the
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
    """Fitted through the frozen downstream (``fit`` takes ``objective``), on recorded
    sequences of pairs."""
    unpaired: bool = False
    """Fitted without pairs: ``z_src`` from the new sensors only and, where it reads any,
    ``z_tgt`` of other states (old data from other routes), so their counts may differ."""
    reads_target_latents: bool = True
    """Its fit reads target latents (paired ones, or for an unpaired kind old ones of other
    states); ``False``: the source latents and labels alone."""
    pseudo_labels: bool = False
    """Trained through the target decoder against what the *source* model's own decoder reads
    from ``z_src`` (no ground truth, no pairs), rather than against labels."""

    def __init__(self, source_shape, target_shape):
        super().__init__()
        self.source_shape = tuple(int(d) for d in source_shape)
        self.target_shape = tuple(int(d) for d in target_shape)
        self.fitted = False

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

    def _check_one_grid(self) -> None:
        """Refuse latents that are not (C, H, W) maps of one spatial size (the position-shared
        maps need them)."""
        if len(self.source_shape) != 3 or self.source_shape[1:] != self.target_shape[1:]:
            raise ValueError(
                f"{self.kind} needs (C, H, W) latents of one spatial size, got "
                f"{self.source_shape} and {self.target_shape}"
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
        if self.source_shape != self.target_shape:
            raise ValueError(
                f"direct connecting needs equal latent shapes, got "
                f"{self.source_shape} and {self.target_shape}"
            )
        self.fitted = True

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


class LinearStitcher(Stitcher):
    """Affine ``z A^T + b`` on flattened latents, by closed-form least squares (Eq. 9)."""

    kind = "linear"

    def __init__(self, source_shape, target_shape, ridge: float = 0.0):
        super().__init__(source_shape, target_shape)
        self.ridge = float(ridge)
        n, k = _numel(self.source_shape), _numel(self.target_shape)
        self.register_buffer("weight", torch.zeros(k, n))
        self.register_buffer("bias", torch.zeros(k))

    @property
    def options(self) -> dict:
        return {"ridge": self.ridge}

    def fit(self, z_src, z_tgt, **kwargs) -> LinearStitcher:
        self._check_fit_inputs(z_src, z_tgt)
        a, b = F.fit_affine(z_src, z_tgt, self.ridge)
        self.weight.copy_(a)
        self.bias.copy_(b)
        self.fitted = True
        return self

    def _map(self, z):
        return F.apply_affine(z.flatten(1), self.weight, self.bias)


class ProcrustesStitcher(Stitcher):
    """Orthogonal map after centring and scaling (keeps the latent geometry rigid)."""

    kind = "procrustes"

    def __init__(self, source_shape, target_shape):
        super().__init__(source_shape, target_shape)
        n = _numel(self.source_shape)
        if n != _numel(self.target_shape):
            raise ValueError(
                f"procrustes needs latents of equal size, got {self.source_shape} "
                f"and {self.target_shape}"
            )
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

    def __init__(self, source_shape, target_shape, ridge: float = 0.0):
        super().__init__(source_shape, target_shape)
        self._check_one_grid()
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
        self._check_one_grid()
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

    def _observe(self, on_step: Callable | None, step: int) -> None:
        if on_step is None:
            return
        self.eval()
        self.fitted = True  # callable as a map while it trains
        with torch.no_grad():
            on_step(step, self)
        self.fitted = False
        self.train()


class ConvLSStitcher(ConvStitcher):
    """Beyond the paper: the conv stitcher (depth 1) started from the spatial-linear least
    squares solution, with BatchNorm set to reproduce it, so its epoch refines a good map
    instead of learning one from the identity."""

    kind = "conv_ls"
    warm_start = True


class ConvLongStitcher(ConvStitcher):
    """Beyond the paper: the paper's conv (plain start, its loss, batch and learning rate)
    trained for ``steps`` optimiser steps instead of one epoch. One epoch over our pairs is
    too short for it: on the quick case 1 pairs (39 steps an epoch) its target mIoU went 0.47
    at 32 steps, 0.69 at 128, 0.703 at 256, 0.705 at 512 and 0.706 at 1024 (conv_ls: 0.707)."""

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


class PolicyStitcher(Stitcher):
    """Beyond the paper: a map fitted through the frozen *downstream*, on the policy's own
    objective ``pi(T(z_new)) ~ pi(z_old)``, where conv is fitted through the decoder.

    Loss on a batch of recorded states, each read with its context of ``C`` steps:
    ``objective(T(z_src[contexts]), rows)`` (the action divergence to the native pipeline plus
    ``summary_weight`` times the world-model summary's MSE, see
    :class:`torchrl_stitch.training.stitch.PolicyObjective`) ``+ latent_weight *
    ||T(z_src) - z_tgt||^2``. The map starts at the closed-form least squares (``linear``
    for the dense affine map, ``spatial_linear`` for the 1x1 conv + BN of ``policy_conv``), then
    Adam runs ``epochs`` over the pairs in batches of ``batch_size``. No environment
    interaction; the downstream's weights are not touched.
    """

    kind = "policy"
    through_policy = True
    """Fitted through the frozen downstream (``fit`` takes a ``PolicyObjective``)."""
    conv_map = False
    """The 1x1 conv + BatchNorm map (``policy_conv``) instead of the dense affine one."""
    default_epochs, default_lr = 8, 1e-5
    """Measured on the quick case 1 pairs (test KL 0.026 -> 0.022; at 4 epochs, or at lr 1e-4,
    the held-out divergence rose): the dense map's 262k weights need small Adam steps."""

    def __init__(
        self,
        source_shape,
        target_shape,
        epochs: int | None = None,
        batch_size: int = 32,
        lr: float | None = None,
        summary_weight: float = 1.0,
        latent_weight: float = 0.0,
        ridge: float = 10.0,
        seed: int = 0,
    ):
        super().__init__(source_shape, target_shape)
        epochs = self.default_epochs if epochs is None else epochs
        lr = self.default_lr if lr is None else lr
        _check_options(
            positive={"epochs": epochs, "batch_size": batch_size, "lr": lr},
            non_negative={
                "summary_weight": summary_weight,
                "latent_weight": latent_weight,
                "ridge": ridge,
            },
        )
        self.epochs, self.batch_size, self.lr = int(epochs), int(batch_size), float(lr)
        self.summary_weight, self.latent_weight = float(summary_weight), float(latent_weight)
        self.ridge, self.seed = float(ridge), int(seed)
        if self.conv_map:
            self._check_one_grid()
            c_in, c_out = self.source_shape[0], self.target_shape[0]
            self.net = nn.Sequential(nn.Conv2d(c_in, c_out, 1), nn.BatchNorm2d(c_out))
        else:
            self.net = nn.Linear(_numel(self.source_shape), _numel(self.target_shape))
        self.loss_curve: list[float] = []

    @property
    def options(self) -> dict:
        return {
            "epochs": self.epochs,
            "batch_size": self.batch_size,
            "lr": self.lr,
            "summary_weight": self.summary_weight,
            "latent_weight": self.latent_weight,
            "ridge": self.ridge,
            "seed": self.seed,
        }

    @torch.no_grad()
    def _init_closed_form(self, z_src: torch.Tensor, z_tgt: torch.Tensor) -> None:
        if self.conv_map:
            ridge = max(self.ridge, 1e-6)
            _conv_bn_from_least_squares(self.net[0], self.net[1], z_src, z_tgt, ridge)
            return
        a, b = F.fit_affine(z_src, z_tgt, self.ridge)
        self.net.weight.copy_(a)
        self.net.bias.copy_(b)

    def closed_form_start(self, z_src: torch.Tensor, z_tgt: torch.Tensor) -> PolicyStitcher:
        """The map a fit on these pairs starts from, alone (fitted, not trained further)."""
        start = type(self)(self.source_shape, self.target_shape, **self.options)
        start._init_closed_form(z_src, z_tgt)
        start.fitted = True
        return start.eval()

    def fit(self, z_src, z_tgt, objective=None, progress: bool = True, **kwargs) -> PolicyStitcher:
        """Fit on the recorded sequence ``z_src`` / ``z_tgt`` (T, ...), in its order:
        ``objective.contexts`` (T, C) says which rows make up each row's context,
        ``objective(mapped_contexts, rows)`` is the downstream's loss on them."""
        self._check_fit_inputs(z_src, z_tgt)
        if objective is None:
            raise ValueError(
                f"{self.kind} is fitted through the frozen downstream: pass objective= "
                "(torchrl_stitch.training.stitch.PolicyObjective)"
            )
        contexts = objective.contexts
        if contexts.shape[0] != z_src.shape[0]:
            raise ValueError(
                f"the objective has contexts for {contexts.shape[0]} steps, the pairs "
                f"have {z_src.shape[0]}"
            )
        self._init_closed_form(z_src, z_tgt)
        home, device = z_src.device, objective.device
        self.to(device)
        z_src, z_tgt = z_src.to(device), z_tgt.to(device)
        generator = torch.Generator().manual_seed(self.seed)
        optimizer = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        self.train()
        m, c = z_src.shape[0], contexts.shape[1]
        steps = self.epochs * ((m + self.batch_size - 1) // self.batch_size)
        bar = tqdm(total=steps, desc=f"{self.kind} stitch", unit="batch", disable=not progress)
        for _ in range(self.epochs):
            order = torch.randperm(m, generator=generator)
            for i in range(0, m, self.batch_size):
                rows = order[i : i + self.batch_size]
                if len(rows) < 2:  # BatchNorm needs two samples
                    continue
                batch = z_src[contexts[rows].to(device)].flatten(0, 1)
                mapped = self._map(batch).reshape(len(rows), c, *self.target_shape)
                loss = objective(mapped, rows)
                if self.latent_weight > 0:
                    loss = loss + self.latent_weight * (mapped[:, -1] - z_tgt[rows]).pow(2).mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                self.loss_curve.append(loss.item())
                bar.update(1)
        bar.close()
        self.to(home).eval()
        self.fitted = True
        return self

    def _map(self, z):
        if self.conv_map:
            return self.net(z)
        return self.net(z.flatten(1))


class PolicyConvStitcher(PolicyStitcher):
    """:class:`PolicyStitcher` with the paper's conv map: a 1x1 conv + BatchNorm, started at
    the spatial-linear least squares."""

    kind = "policy_conv"
    conv_map = True
    default_epochs, default_lr = 4, 1e-4
    """Measured on the quick case 5 pairs: test KL 0.095 -> 0.052 (at lr 1e-5 it rose)."""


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
