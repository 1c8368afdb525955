"""Perception models (encoders, decoders, heads)."""

from .perception import (
    REPRESENTATIONS,
    SUPERVISIONS,
    BEVDecoder,
    BEVFusionEncoder,
    DetectionHead,
    PerceptionConfig,
    PerceptionModel,
    decode_detections,
    detection_loss,
    detection_targets,
    load_perception,
)

__all__ = [
    "REPRESENTATIONS",
    "SUPERVISIONS",
    "BEVDecoder",
    "BEVFusionEncoder",
    "DetectionHead",
    "PerceptionConfig",
    "PerceptionModel",
    "decode_detections",
    "detection_loss",
    "detection_targets",
    "load_perception",
]
