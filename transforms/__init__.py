"""TorchRL transforms of torchrl-stitch (installed as ``torchrl_stitch.transforms``)."""

from .encoder import EncoderTransform
from .stitch import StitchTransform

__all__ = ["EncoderTransform", "StitchTransform"]
