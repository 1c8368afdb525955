"""Oracle perceptions: latents made from the simulator's truth, for the perception ladder.

Each stands where an :class:`~torchrl_stitch.transforms.EncoderTransform` stands (it writes
``"z"``), so the same downstream trainer, budget and routes tell whether a driving gap is the
learner's or the perception's:

- :class:`PrivilegedLatent`: the true kinematics of the ego and its nearest cars, normalised
  (``make_env(privileged=True)``);
- :class:`BEVLabelLatent`: the true BEV segmentation label as class fractions pooled to a
  coarse grid (``make_env(labels=True)``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_stitch.envs import BEV_CLASSES
from torchrl_stitch.envs.privileged import (
    EGO_FEATURES,
    EGO_SCALE,
    NEIGHBOURS,
    VEHICLE_FEATURES,
    VEHICLE_SCALE,
)


class _OracleLatent(Transform):
    """What both oracles share: a stateless map of each step's (and reset's) observation to
    ``"z"``, whose spec is checked when the transform is attached to an env."""

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def set_container(self, container) -> None:
        super().set_container(container)
        if self.parent is not None:  # fail at construction, not at the first reset
            self.transform_observation_spec(self.parent.observation_spec.clone())


class PrivilegedLatent(_OracleLatent):
    """``("privileged", "ego" | "vehicles")`` -> ``out_key``: one normalised vector of
    ``len(EGO_FEATURES) + NEIGHBOURS * len(VEHICLE_FEATURES)`` numbers. The privileged entries
    stay (an expert may read them)."""

    def __init__(self, out_key: NestedKey = "z"):
        super().__init__(
            in_keys=[("privileged", "ego"), ("privileged", "vehicles")], out_keys=[out_key]
        )
        self.register_buffer("ego_scale", torch.tensor(EGO_SCALE))
        self.register_buffer("vehicle_scale", torch.tensor(VEHICLE_SCALE))

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return (len(EGO_FEATURES) + NEIGHBOURS * len(VEHICLE_FEATURES),)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        ego = next_tensordict.get(self.in_keys[0]) / self.ego_scale
        cars = next_tensordict.get(self.in_keys[1]) / self.vehicle_scale
        return next_tensordict.set(self.out_keys[0], torch.cat([ego, cars.flatten(-2)], -1))

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if self.in_keys[0] not in observation_spec.keys(True, True):
            raise ValueError(
                "PrivilegedLatent reads ('privileged', ...): make the env with privileged=True"
            )
        ego = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*ego.shape[:-1], *self.latent_shape), dtype=torch.float32, device=ego.device
        )
        return observation_spec


class BEVLabelLatent(_OracleLatent):
    """``("labels", "bev")`` (S, S) class ids -> ``out_key``: the fraction of each class in
    every cell of a ``grid`` x ``grid`` pooling, shape ``(len(BEV_CLASSES), grid, grid)``.
    The labels are removed (nothing downstream may read them)."""

    def __init__(self, grid: int = 8, out_key: NestedKey = "z"):
        super().__init__(in_keys=[("labels", "bev")], out_keys=[out_key])
        self.grid = int(grid)

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return (len(BEV_CLASSES), self.grid, self.grid)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        bev = next_tensordict.get(self.in_keys[0]).long()
        batch, size = bev.shape[:-2], bev.shape[-1]
        onehot = F.one_hot(bev.reshape(-1, size, size), len(BEV_CLASSES))
        pooled = F.avg_pool2d(onehot.permute(0, 3, 1, 2).float(), size // self.grid)
        next_tensordict.set(self.out_keys[0], pooled.reshape(*batch, *self.latent_shape))
        return next_tensordict.exclude("labels", inplace=True)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if self.in_keys[0] not in observation_spec.keys(True, True):
            raise ValueError(
                "BEVLabelLatent reads ('labels', 'bev'): make the env with labels=True"
            )
        bev = observation_spec[self.in_keys[0]]
        if bev.shape[-1] % self.grid:
            raise ValueError(
                f"BEVLabelLatent: a {bev.shape[-1]}-cell label does not pool to a "
                f"{self.grid}x{self.grid} grid"
            )
        del observation_spec["labels"]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*bev.shape[:-2], *self.latent_shape), dtype=torch.float32, device=bev.device
        )
        return observation_spec
