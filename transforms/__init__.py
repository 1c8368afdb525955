"""TorchRL transforms of torchrl-stitch (installed as ``torchrl_stitch.transforms``)."""

from .encoder import EncoderTransform
from .oracle import ORACLES, BEVLabelLatent, PrivilegedLatent
from .stitch import StitchTransform

__all__ = ["ORACLES", "BEVLabelLatent", "EncoderTransform", "PrivilegedLatent", "StitchTransform"]
