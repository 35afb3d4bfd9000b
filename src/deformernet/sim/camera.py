"""Depth + segmentation rendering into an object-only, partial-view cloud in the world frame."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from deformernet.sim.noise import DepthNoise
from deformernet.sim.scene import BuiltScene, CameraConfig


@dataclass
class CameraFrame:
    """One rendered view: depth (m), object mask, and world coordinates of every pixel."""

    depth: np.ndarray
    mask: np.ndarray
    points: np.ndarray
    """H x W x 3 world coordinates; zero where the pixel is not the object (the organized cloud)."""

    @property
    def cloud(self) -> np.ndarray:
        return self.points[self.mask]


class DepthCamera:
    """Renders the scene headless on the CPU (MUJOCO_GL=egl or osmesa) and unprojects depth."""

    def __init__(self, scene: BuiltScene, config: CameraConfig, seed: int = 0) -> None:
        self.scene = scene
        self.config = config
        self.noise = None if config.noise is None else DepthNoise(config.noise, seed)
        self.renderer = mujoco.Renderer(scene.model, config.height, config.width)
        h, w = config.height, config.width
        f = 0.5 * h / np.tan(np.deg2rad(scene.model.cam_fovy[scene.camera_id]) / 2)
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        # Camera frame rays (x right, y up, looking down -z), scaled by depth along -z.
        self._rays = np.stack([(u - w / 2) / f, -(v - h / 2) / f, -np.ones_like(u)], axis=-1)

    def close(self) -> None:
        self.renderer.close()

    def render_rgb(self, data: mujoco.MjData) -> np.ndarray:
        self.renderer.disable_depth_rendering()
        self.renderer.disable_segmentation_rendering()
        self.renderer.update_scene(data, self.scene.camera_id)
        return self.renderer.render().copy()

    def project(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (u = column, v = row) of world points; NaN behind the camera."""
        cam = self.scene.camera_id
        rot = data.cam_xmat[cam].reshape(3, 3)
        local = (np.asarray(points, dtype=np.float64) - data.cam_xpos[cam]) @ rot
        h, w = self.config.height, self.config.width
        f = 0.5 * h / np.tan(np.deg2rad(self.scene.model.cam_fovy[cam]) / 2)
        depth = -local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = f * local[:, 0] / depth + w / 2
            v = -f * local[:, 1] / depth + h / 2
        uv = np.stack([u, v], axis=1)
        uv[depth <= 0] = np.nan
        return uv

    def render_depth_and_segmentation(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The two GPU-free renders one observation needs: depth (m) and (id, type) labels."""
        r = self.renderer
        r.update_scene(data, self.scene.camera_id)
        r.enable_depth_rendering()
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        return depth, seg

    def capture(self, data: mujoco.MjData) -> CameraFrame:
        depth, seg = self.render_depth_and_segmentation(data)
        is_flex = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_FLEX)) & (
            seg[..., 0] == self.scene.flex_id
        )
        cam = self.scene.camera_id
        rot = data.cam_xmat[cam].reshape(3, 3)
        pos = data.cam_xpos[cam]
        if self.noise is not None:  # sensor noise model (sim/noise.py), off by default
            depth, is_flex, rot, pos = self.noise(depth, is_flex, rot, pos)
        mask = is_flex & (depth > 0)
        obj = (self._rays[mask] * depth[mask][:, None]) @ rot.T + pos
        keep = obj[:, 2] > self.config.table_margin
        mask[mask] = keep
        pts = np.zeros((*depth.shape, 3))
        pts[mask] = obj[keep]
        return CameraFrame(depth=depth, mask=mask, points=pts)
