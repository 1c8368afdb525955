"""``EncoderTransform``: a frozen perception encoder as a TorchRL transform (sensors -> latent).

Swapping a perception update means swapping this transform. Any frozen ``nn.Module`` works::

    env = TransformedEnv(GymEnv("CartPole-v1"), EncoderTransform(
        my_encoder, in_keys=["observation"], out_keys=["latent"]))

and this project's perception checkpoints come with their suite checks::

    env = TransformedEnv(make_env(suite="suite1"), EncoderTransform.from_checkpoint(path))
    env.rollout(10)["latent"]          # (10, 32, 4, 4)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_stitch.envs import SUITES, get_suite
from torchrl_stitch.models.perception import load_perception


def _as_key(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class EncoderTransform(Transform):
    """Runs a frozen ``module`` on ``in_keys`` (passed in that order) and writes ``out_keys``.

    Args:
        module: any ``nn.Module``; ``forward(*inputs)`` returns one tensor per out key (a
            tensor, or a tuple of them). It is frozen: ``requires_grad=False``, eval mode,
            run under ``no_grad``, and kept in eval mode when the transform is trained.
        in_keys: the observations the module reads.
        out_keys: where its outputs go (default ``["latent"]``).
        del_keys: remove the inputs after encoding (and their folder once it is empty).
        expected_shapes: optionally, the trailing shape each in key must have, checked as
            soon as the transform is attached to an env; ``describe`` names what the module
            was trained on in the error (see :meth:`for_perception`).

    The output specs are inferred by running the module once on the input specs' zeros.
    """

    def __init__(
        self,
        module: nn.Module,
        in_keys: Sequence[NestedKey],
        out_keys: Sequence[NestedKey] = ("latent",),
        del_keys: bool = False,
        expected_shapes: Mapping[NestedKey, tuple[int, ...]] | None = None,
        describe: str | None = None,
    ):
        if not in_keys or not out_keys:
            raise ValueError("EncoderTransform needs at least one in key and one out key")
        super().__init__(
            in_keys=[_as_key(k) for k in in_keys], out_keys=[_as_key(k) for k in out_keys]
        )
        self.module = module.eval().requires_grad_(False)
        self.del_keys = del_keys
        self._expected = {_as_key(k): tuple(v) for k, v in (expected_shapes or {}).items()}
        self.describe = describe or f"a {type(module).__name__}'s inputs"
        self.config = getattr(module, "config", None)

    @classmethod
    def for_perception(
        cls,
        encoder: nn.Module,
        sensors_key: NestedKey = "sensors",
        out_keys: Sequence[NestedKey] = ("latent",),
        del_keys: bool = False,
    ) -> EncoderTransform:
        """One of this project's encoders (a module with a
        :class:`~torchrl_stitch.models.PerceptionConfig` ``config``, e.g. a
        ``BEVFusionEncoder``): it reads ``config.sensor_keys`` under ``sensors_key``
        (``("pair", "b", "sensors")`` on a paired env or dataset) and refuses, when attached,
        an env whose sensors are not the suite and modality it was trained on."""
        config = encoder.config
        prefix = _as_key(sensors_key)
        in_keys = [(*prefix, k) for k in config.sensor_keys]
        suite = get_suite(config.suite)
        shapes = {"cameras": suite.camera_shape, "lidar": suite.lidar_shape}
        return cls(
            encoder,
            in_keys,
            out_keys,
            del_keys,
            expected_shapes={k: shapes[k[-1]] for k in in_keys},
            describe=f"{config.suite}/{config.modality}",
        )

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs) -> EncoderTransform:
        """The encoder of a perception checkpoint (see ``trainers/perception.py``), with the
        checks of :meth:`for_perception` (its keyword arguments go there)."""
        model, _ = load_perception(path)
        return cls.for_perception(model.encoder, **kwargs)

    @property
    def latent_shape(self) -> tuple[int, ...]:
        """The shape of the (first) output, for one of this project's encoders."""
        if self.config is None:
            raise AttributeError(
                "latent_shape is known for this project's encoders only: "
                "read the env's observation_spec"
            )
        return tuple(self.config.latent_shape)

    def train(self, mode: bool = True) -> EncoderTransform:
        super().train(mode)
        self.module.eval()  # frozen: a VAE keeps returning its mean
        return self

    # -------------------------------------------------------------- transform
    def _run(self, inputs: list[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        param = next(self.module.parameters(), None)
        device = param.device if param is not None else inputs[0].device
        with torch.no_grad():
            out = self.module(*[x.to(device) for x in inputs])
        out = out if isinstance(out, tuple) else (out,)
        if len(out) != len(self.out_keys):
            raise ValueError(
                f"EncoderTransform: the module returned {len(out)} outputs for "
                f"{len(self.out_keys)} out keys {self.out_keys}"
            )
        return tuple(o.to(inputs[0].device) for o in out)

    def _encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        outputs = self._run([tensordict.get(key) for key in self.in_keys])
        for key, value in zip(self.out_keys, outputs, strict=True):
            tensordict.set(key, value)
        if self.del_keys:
            tensordict.exclude(*self.in_keys, inplace=True)
            for prefix in {k[:-1] for k in self.in_keys if len(k) > 1}:
                if prefix in tensordict.keys(True) and tensordict.get(prefix).is_empty():
                    tensordict.exclude(prefix, inplace=True)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._encode(next_tensordict)

    forward = _call

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    # ------------------------------------------------------------------ specs
    def _check_inputs(self, observation_spec: Composite) -> None:
        provided = list(observation_spec.keys(True, True))
        for key in self.in_keys:
            if key not in provided:
                raise ValueError(
                    f"EncoderTransform: the encoder was trained on {self.describe} and reads "
                    f"{key}, which the env does not provide (it provides "
                    f"{sorted(k for k in provided if _as_key(k)[0] == key[0])})"
                )
        for key, shape in self._expected.items():
            got = tuple(observation_spec[key].shape[-len(shape) :])
            if got != shape:
                raise ValueError(self._shape_error(key, shape, got))

    def _shape_error(self, key, shape, got) -> str:
        message = (
            f"EncoderTransform: the encoder was trained on {self.describe} and expects "
            f"{key} of shape {shape}, but the env provides {got}"
        )
        if self.config is not None:  # name the suite the env's sensors belong to
            matches = [
                n
                for n, s in SUITES.items()
                if (s.camera_shape if key[-1] == "cameras" else s.lidar_shape) == got
            ]
            message += f" ({'/'.join(matches)}'s)" if matches else ""
        return message

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        self._check_inputs(observation_spec)
        specs = [observation_spec[key] for key in self.in_keys]
        outputs = self._run([spec.zero() for spec in specs])
        if self.del_keys:
            for key in self.in_keys:
                del observation_spec[key]
            for prefix in {k[:-1] for k in self.in_keys if len(k) > 1}:
                if prefix in observation_spec.keys(True) and not list(
                    observation_spec[prefix].keys()
                ):
                    del observation_spec[prefix]
        for key, value in zip(self.out_keys, outputs, strict=True):
            observation_spec[key] = Unbounded(
                shape=value.shape, dtype=value.dtype, device=specs[0].device
            )
        return observation_spec

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is not None:  # fail at construction, not at the first reset
            self._check_inputs(parent.observation_spec)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.describe}, in_keys={self.in_keys}, "
            f"out_keys={self.out_keys})"
        )


__all__: Sequence[str] = ["EncoderTransform"]
