"""Perception for real sensors: find the object in a raw scene cloud (table, clamp, tool, noise)."""

from deformernet.perception.segmentation import (
    SegmentationConfig,
    SegmentationResult,
    fit_table_plane,
    segment_object,
)

__all__ = ["SegmentationConfig", "SegmentationResult", "fit_table_plane", "segment_object"]
