"""Beyond the paper: stitchers fitted through the frozen downstream, on the policy's own
objective."""

from __future__ import annotations

import torch
from torch import nn
from tqdm.auto import tqdm

from . import functional as F
from .conv import _conv_bn_from_least_squares
from .stitchers import Stitcher, _check_options, _numel


class PolicyStitcher(Stitcher):
    """Beyond the paper: a map fitted through the frozen *downstream*, on the policy's own
    objective ``pi(T(z_new)) ~ pi(z_old)``, where conv is fitted through the decoder.

    Loss on a batch of recorded states, each read with its context of ``C`` steps:
    ``objective(T(z_src[contexts]), rows)`` (the action divergence to the native pipeline plus
    ``summary_weight`` times the world-model summary's MSE, see
    :class:`torchrl_stitch.training.policy_objective.PolicyObjective`) ``+ latent_weight *
    ||T(z_src) - z_tgt||^2``. The map starts at the closed-form least squares (``linear``
    for the dense affine map, ``spatial_linear`` for the 1x1 conv + BN of ``policy_conv``), then
    Adam runs ``epochs`` over the pairs in batches of ``batch_size``. No environment
    interaction; the downstream's weights are not touched.
    """

    kind = "policy"
    through_policy = True
    reads_downstream = True
    options_group = "policy"
    dense = True
    conv_map = False
    """The 1x1 conv + BatchNorm map (``policy_conv``) instead of the dense affine one."""
    default_epochs, default_lr = 8, 1e-5
    """The dense map's 262k weights need small Adam steps (the choice: ``docs/recipe.md``)."""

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
                "(torchrl_stitch.training.policy_objective.PolicyObjective)"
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
    dense = False
    one_grid = True
    default_epochs, default_lr = 4, 1e-4
    """The conv map's defaults (the choice: ``docs/recipe.md``)."""
