"""Stitchers ``T: z_src -> z_tgt``: a functional core under thin estimator modules."""

from .stitchers import (
    STITCHERS,
    ConstantStitcher,
    ConvLSStitcher,
    ConvStitcher,
    DirectStitcher,
    LinearStitcher,
    ProcrustesStitcher,
    SpatialLinearStitcher,
    Stitcher,
    load_stitcher,
    make_stitcher,
    not_applicable,
    save_stitcher,
    stitcher_class,
)

__all__ = [
    "STITCHERS",
    "ConstantStitcher",
    "ConvLSStitcher",
    "ConvStitcher",
    "DirectStitcher",
    "LinearStitcher",
    "ProcrustesStitcher",
    "SpatialLinearStitcher",
    "Stitcher",
    "load_stitcher",
    "make_stitcher",
    "not_applicable",
    "save_stitcher",
    "stitcher_class",
]
