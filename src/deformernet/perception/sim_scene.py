"""Segmenting the simulator's raw RGB-D scene cloud like a real sensor's (`--segment`).

The scene cloud itself (table, tool, object, with colours and the ground-truth object label)
is rendered by `deformernet.sim.scene_cloud` (`scene_cloud`, `MAX_DEPTH_M`);
this module only runs the real-sensor path, `segment_object`, on it. No mujoco import here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from deformernet.perception.segmentation import SegmentationConfig, segment_object
from deformernet.sim.scene_cloud import scene_cloud

if TYPE_CHECKING:
    from deformernet.sim.world import SimWorld


def sim_segmentation_config() -> SegmentationConfig:
    """Settings for the simulated scene: world frame (table normal +z); the grey instrument shaft
    is removed by saturation, not intensity (the simulator's shadows make parts of the object as
    dark as the tool); a looser outlier cut (256 x 256 pixels leave the silhouette sparse)."""
    return SegmentationConfig(up=(0.0, 0.0, 1.0), outlier_std_ratio=3.0, min_saturation=0.3)


class SimSceneCamera:
    """A `Camera` that segments the simulator's raw scene cloud with `segment_object`, the way a
    real sensor's cloud is handled (`--segment`)."""

    def __init__(self, world: SimWorld, config: SegmentationConfig | None = None) -> None:
        self.world = world
        self.config = config or sim_segmentation_config()
        self.last_segmentation: dict | None = None

    def object_cloud(self) -> np.ndarray:
        data, _ = scene_cloud(self.world)
        seg = segment_object(data.points, data.colors, self.config)
        self.last_segmentation = seg.summary()
        return seg.points


__all__ = ["SimSceneCamera", "sim_segmentation_config"]
