"""``EncoderTransform``: a frozen perception encoder as a TorchRL transform (sensors -> latent).

Swapping a perception update means swapping this transform::

    env = TransformedEnv(make_env(suite="suite1"), EncoderTransform.from_checkpoint(path))
    env.rollout(10)["latent"]          # (10, 32, 4, 4)
"""

from __future__ import annotations

from collections.abc import Sequence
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
    """Runs a frozen encoder on the sensor keys it was trained on and writes ``out_key``.

    Args:
        encoder: a module with a ``config`` (a
            :class:`~torchrl_stitch.models.PerceptionConfig`) whose ``forward(*sensors)``
            reads ``config.sensor_keys`` in order, e.g. a ``BEVFusionEncoder``.
        sensors_key: where the sensor readings live (``"sensors"``, or ``("pair", "b",
            "sensors")`` on a paired env or dataset).
        out_key: the latent's key (default ``"latent"``).
        del_keys: remove the sensor readings after encoding (and their folder once empty).

    The encoder is frozen (``requires_grad=False``, eval mode, run under ``no_grad``). The
    transform checks, as soon as it is attached to an env, that the env's sensors are the ones
    the encoder was trained on (suite and modality), and fails naming both otherwise.
    """

    def __init__(
        self,
        encoder: nn.Module,
        sensors_key: NestedKey = "sensors",
        out_key: NestedKey = "latent",
        del_keys: bool = False,
    ):
        config = encoder.config
        prefix = _as_key(sensors_key)
        in_keys = [(*prefix, k) for k in config.sensor_keys]
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        self.encoder = encoder.eval().requires_grad_(False)
        self.config = config
        self.del_keys = del_keys
        suite = get_suite(config.suite)
        shapes = {"cameras": suite.camera_shape, "lidar": suite.lidar_shape}
        self._expected = {key: shapes[key[-1]] for key in in_keys}

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs) -> EncoderTransform:
        """The encoder of a perception checkpoint (see ``trainers/perception.py``)."""
        model, _ = load_perception(path)
        return cls(model.encoder, **kwargs)

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return tuple(self.config.latent_shape)

    def train(self, mode: bool = True) -> EncoderTransform:
        super().train(mode)
        self.encoder.eval()  # frozen: a VAE keeps returning its mean
        return self

    # -------------------------------------------------------------- transform
    def _encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        device = next(self.encoder.parameters()).device
        inputs = [tensordict.get(key) for key in self.in_keys]
        with torch.no_grad():
            z = self.encoder(*[x.to(device) for x in inputs])
        tensordict.set(self.out_keys[0], z.to(inputs[0].device))
        if self.del_keys:
            tensordict.exclude(*self.in_keys, inplace=True)
            prefix = self.in_keys[0][:-1]
            if prefix and prefix in tensordict.keys(True) and tensordict.get(prefix).is_empty():
                tensordict.exclude(prefix, inplace=True)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._encode(next_tensordict)

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        return self._call(tensordict_reset)

    # ------------------------------------------------------------------ specs
    def _check_sensors(self, observation_spec: Composite) -> None:
        trained_on = f"{self.config.suite}/{self.config.modality}"
        for key, shape in self._expected.items():
            if key not in observation_spec.keys(True, True):
                raise ValueError(
                    f"EncoderTransform: the encoder was trained on {trained_on} and reads "
                    f"{key}, which the env does not provide (it provides "
                    f"{sorted(k for k in observation_spec.keys(True, True) if k[0] == key[0])})"
                )
            got = tuple(observation_spec[key].shape[-len(shape):])
            if got != tuple(shape):
                matches = [n for n, s in SUITES.items()
                           if (s.camera_shape if key[-1] == "cameras" else s.lidar_shape) == got]
                raise ValueError(
                    f"EncoderTransform: the encoder was trained on {trained_on} and expects "
                    f"{key} of shape {tuple(shape)}, but the env provides {got}"
                    + (f" ({'/'.join(matches)}'s)" if matches else "")
                )

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        self._check_sensors(observation_spec)
        reading = observation_spec[self.in_keys[0]]
        batch = reading.shape[: len(reading.shape) - len(self._expected[self.in_keys[0]])]
        if self.del_keys:
            for key in self.in_keys:
                del observation_spec[key]
            prefix = self.in_keys[0][:-1]
            if prefix and prefix in observation_spec.keys(True) and not list(
                    observation_spec[prefix].keys()):
                del observation_spec[prefix]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*batch, *self.latent_shape), dtype=torch.float32, device=reading.device
        )
        return observation_spec

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is not None:  # fail at construction, not at the first reset
            self._check_sensors(parent.observation_spec)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.config.representation}, "
                f"{self.config.suite}/{self.config.modality}/{self.config.domain}, "
                f"in_keys={self.in_keys}, out_key={self.out_keys[0]}, "
                f"latent_shape={self.latent_shape})")


__all__: Sequence[str] = ["EncoderTransform"]
