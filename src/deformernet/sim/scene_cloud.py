"""The simulator as a raw RGB-D sensor: the whole scene's cloud (table, tool, object) with colours.

The simulator normally hands out object-only clouds from its segmentation mask. `scene_cloud`
renders what a real depth camera would give instead, so the real-sensor path (`segment_object`,
`--segment`, in `perception.sim_scene`) can be run and checked end to end in simulation; ground
truth is the mask. It lives in sim/ because it reads MuJoCo's renderer and camera state.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from deformernet.geometry.io import CloudData

if TYPE_CHECKING:
    from deformernet.sim.world import SimWorld

MAX_DEPTH_M = 2.0
"""Pixels farther than this are the background (nothing rendered) and are dropped."""


def scene_cloud(world: SimWorld) -> tuple[CloudData, np.ndarray]:
    """Every rendered pixel of the world's camera as a world-frame point with its RGB colour,
    and the boolean ground-truth object label of each point (from the segmentation render).

    Depth noise configured on the camera (`CameraConfig.noise`) is included, extrinsic error too.
    """
    world.update_positions()
    cam = world.camera
    frame = cam.capture(world.data)
    rgb = cam.render_rgb(world.data).astype(np.float64) / 255.0
    m = world.scene.model
    cid = world.scene.camera_id
    h, w = frame.depth.shape
    f = 0.5 * h / np.tan(np.deg2rad(m.cam_fovy[cid]) / 2)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - w / 2) / f, -(v - h / 2) / f, -np.ones_like(u)], axis=-1)
    rot = world.data.cam_xmat[cid].reshape(3, 3)
    pos = world.data.cam_xpos[cid].copy()
    if cam.noise is not None:
        rot = cam.noise.extrinsic_rotation @ rot
        pos = pos + cam.noise.extrinsic_translation
    depth = np.asarray(frame.depth, dtype=np.float64)
    valid = (depth > 0) & (depth < MAX_DEPTH_M)
    pts = (rays[valid] * depth[valid][:, None]) @ rot.T + pos
    # The object label of the camera's own (noise-aware) mask, before its table-margin cut.
    label = object_pixels(world)[valid]
    return CloudData(pts, rgb[valid], source="simulated scene"), label


def object_pixels(world: SimWorld) -> np.ndarray:
    """(H, W) bool: the pixels of the world's camera that see the deformable object (a
    segmentation render of its flex)."""
    r = world.camera.renderer
    r.update_scene(world.data, world.scene.camera_id)
    r.enable_segmentation_rendering()
    seg = r.render()
    r.disable_segmentation_rendering()
    return (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_FLEX)) & (seg[..., 0] == world.scene.flex_id)


__all__ = ["MAX_DEPTH_M", "object_pixels", "scene_cloud"]
