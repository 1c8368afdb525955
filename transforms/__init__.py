"""TorchRL transforms of torchrl-stitch (installed as ``torchrl_stitch.transforms``)."""

from .encoder import EncoderTransform

__all__ = ["EncoderTransform"]
