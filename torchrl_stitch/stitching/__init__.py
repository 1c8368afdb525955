"""Stitchers ``T: z_src -> z_tgt``: a functional core under thin estimator modules."""

from .conv import ConvLongStitcher, ConvLSStitcher, ConvStitcher
from .kinds import (
    STITCHERS,
    accepted_options,
    load_stitcher,
    make_stitcher,
    not_applicable,
    save_stitcher,
    stitcher_class,
)
from .policy import PolicyConvStitcher, PolicyStitcher
from .stitchers import (
    ChainStitcher,
    ConstantStitcher,
    DirectStitcher,
    LinearStitcher,
    ProcrustesStitcher,
    SpatialLinearStitcher,
    Stitcher,
)
from .unpaired import (
    DecoderLabelStitcher,
    DecoderPseudoDenseStitcher,
    DecoderPseudoStitcher,
    MomentsPseudoStitcher,
    MomentsStitcher,
    WorldModelStitcher,
)

__all__ = [
    "STITCHERS",
    "accepted_options",
    "ChainStitcher",
    "ConstantStitcher",
    "ConvLongStitcher",
    "ConvLSStitcher",
    "ConvStitcher",
    "DecoderLabelStitcher",
    "DecoderPseudoDenseStitcher",
    "DecoderPseudoStitcher",
    "DirectStitcher",
    "LinearStitcher",
    "MomentsPseudoStitcher",
    "MomentsStitcher",
    "PolicyConvStitcher",
    "PolicyStitcher",
    "ProcrustesStitcher",
    "SpatialLinearStitcher",
    "Stitcher",
    "WorldModelStitcher",
    "load_stitcher",
    "make_stitcher",
    "not_applicable",
    "save_stitcher",
    "stitcher_class",
]
