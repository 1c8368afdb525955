"""``StitchTransform``: a frozen stitcher as a TorchRL transform (latent -> latent).

The repair of a perception update is inserting this transform after the updated encoder (a
sequence of stitchers, one per update in a chain, composes into one transform)::

    env = TransformedEnv(make_env(suite="suite2"), Compose(
        EncoderTransform.from_checkpoint(updated_encoder),
        StitchTransform.from_checkpoint(stitcher),
    ))
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_stitch.stitching import Stitcher, load_stitcher


class StitchTransform(Transform):
    """Maps ``in_keys`` (default ``["latent"]``) through a fitted, frozen stitcher into
    ``out_keys`` (default: the same keys, replaced). Fails at construction when an incoming
    latent does not have the stitcher's source shape."""

    def __init__(
        self,
        stitcher: Stitcher,
        in_keys: Sequence[NestedKey] = ("latent",),
        out_keys: Sequence[NestedKey] | None = None,
    ):
        if not stitcher.fitted:
            raise ValueError("StitchTransform needs a fitted stitcher")
        in_keys = [in_keys] if isinstance(in_keys, str) else list(in_keys)
        out_keys = (
            in_keys
            if out_keys is None
            else [out_keys]
            if isinstance(out_keys, str)
            else list(out_keys)
        )
        if len(out_keys) != len(in_keys):
            raise ValueError(
                f"StitchTransform: {len(in_keys)} in_keys but {len(out_keys)} out_keys"
            )
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.stitcher = stitcher.eval().requires_grad_(False)

    @classmethod
    def from_checkpoint(cls, path: str | Path | Sequence[str | Path], **kwargs) -> StitchTransform:
        """The stitcher saved by ``trainers/stitch.py`` (see :func:`save_stitcher`); a sequence
        of checkpoints composes them, applied in order (a :class:`ChainStitcher`, refused
        when one link's output shape is not the next one's input)."""
        stitcher, _ = load_stitcher(path)
        return cls(stitcher, **kwargs)

    def train(self, mode: bool = True) -> StitchTransform:
        super().train(mode)
        self.stitcher.eval()  # BatchNorm keeps its fitted statistics
        return self

    def _apply_transform(self, latent: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.stitcher(latent)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        source = self.stitcher.source_shape
        for key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if key not in observation_spec.keys(True, True):
                raise ValueError(
                    f"StitchTransform reads {key!r}, which the env does not "
                    "provide: put it after an EncoderTransform"
                )
            spec = observation_spec[key]
            if tuple(spec.shape[len(spec.shape) - len(source) :]) != source:
                raise ValueError(
                    f"StitchTransform: the stitcher maps {source} latents, but "
                    f"{key!r} has shape {tuple(spec.shape)}"
                )
            batch = spec.shape[: len(spec.shape) - len(source)]
            observation_spec[out_key] = Unbounded(
                shape=(*batch, *self.stitcher.target_shape), dtype=torch.float32, device=spec.device
            )
        return observation_spec

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is not None:
            self.transform_observation_spec(parent.observation_spec.clone())

    def __repr__(self) -> str:
        s = self.stitcher
        return (
            f"{type(self).__name__}({s.kind}, {s.source_shape} -> {s.target_shape}, "
            f"in_keys={self.in_keys}, out_keys={self.out_keys})"
        )
