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

    def __init__(
        self, scene: BuiltScene, config: CameraConfig, seed: int = 0, camera_id: int | None = None
    ) -> None:
        self.scene = scene
        self.config = config
        self.camera_id = scene.camera_id if camera_id is None else int(camera_id)
        """Which of the scene's cameras this one renders (default the first)."""
        self.noise = None if config.noise is None else DepthNoise(config.noise, seed)
        self.renderer = mujoco.Renderer(scene.model, config.height, config.width)
        h, w = config.height, config.width
        self.intrinsics = self._intrinsics()
        fx, fy, cx, cy = self.intrinsics
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        # Camera frame rays (x right, y up, looking down -z), scaled by depth along -z.
        self._rays = np.stack([(u - cx) / fx, -(v - cy) / fy, -np.ones_like(u)], axis=-1)

    def _intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) pixels: the config's pinhole, or the model's fovy (square pixels,
        centred principal point) as the renderer draws it."""
        if self.config.fx is not None:
            return self.config.intrinsics()
        h, w = self.config.height, self.config.width
        f = 0.5 * h / np.tan(np.deg2rad(self.scene.model.cam_fovy[self.camera_id]) / 2)
        return f, f, w / 2, h / 2

    def close(self) -> None:
        self.renderer.close()

    def render_rgb(self, data: mujoco.MjData) -> np.ndarray:
        self.renderer.disable_depth_rendering()
        self.renderer.disable_segmentation_rendering()
        self.renderer.update_scene(data, self.camera_id)
        return self.renderer.render().copy()

    def project(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (u = column, v = row) of world points; NaN behind the camera."""
        cam = self.camera_id
        rot = data.cam_xmat[cam].reshape(3, 3)
        local = (np.asarray(points, dtype=np.float64) - data.cam_xpos[cam]) @ rot
        fx, fy, cx, cy = self.intrinsics
        depth = -local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = fx * local[:, 0] / depth + cx
            v = -fy * local[:, 1] / depth + cy
        uv = np.stack([u, v], axis=1)
        uv[depth <= 0] = np.nan
        return uv

    def render_depth_and_segmentation(
        self, data: mujoco.MjData, single_pass: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth (m) and (object id, object type) labels of one view.

        `mujoco.Renderer` draws its depth mode with the segmentation flags on (mjRND_SEGMENT,
        mjRND_IDCOLOR), so that one draw already holds the label colours: `single_pass` reads
        both buffers from it (the same arrays as the two `render()` calls, half the drawing).
        `single_pass=False` is the two-render path (kept for benchmarks); it is also used when
        the renderer lacks the context attributes the single pass reads.
        """
        r = self.renderer
        r.update_scene(data, self.camera_id)
        if single_pass and self._can_single_pass():
            depth, segid, lut = self._render_single_pass(r)
            return depth, lut[segid]
        r.enable_depth_rendering()
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        return depth, seg

    def _can_single_pass(self) -> bool:
        r = self.renderer
        return all(hasattr(r, a) for a in ("_mjr_context", "_rect", "_gl_context"))

    @staticmethod
    def _render_single_pass(r: mujoco.Renderer) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One mjr_render with the segmentation flags, then depth and colour read together.

        Returns depth (m), the per-pixel segment index and the table from segment index to
        (object id, object type): `table[index]` is what the Renderer's segmentation mode
        returns; the conversions are `mujoco.Renderer.render`'s.
        """
        scene, ctx, rect = r.scene, r._mjr_context, r._rect
        if ctx is None:
            raise RuntimeError("camera: render called after close")
        h, w = r.height, r.width
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        raw = np.empty((h, w), dtype=np.float32)
        flags = scene.flags.copy()
        try:
            scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
            scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            if r._gl_context:
                r._gl_context.make_current()
            mujoco.mjr_render(rect, scene, ctx)
            mujoco.mjr_readPixels(rgb, raw, rect, ctx)
        finally:
            np.copyto(scene.flags, flags)
        # Reversed-Z depth buffer -> metres (float32 planes, float64 maths, as the Renderer).
        extent = r.model.stat.extent
        zfar = np.float32(r.model.vis.map.zfar * extent)
        znear = np.float32(r.model.vis.map.znear * extent)
        z = raw.astype(np.float64)
        if scene.camera[0].orthographic:
            z = zfar - z * (zfar - znear)
        else:
            c_coef = -(zfar + znear) / (zfar - znear)
            d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
            c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
            d_coef = np.float32(-0.5) * d_coef
            z = d_coef / (z + c_coef)
        depth = z.astype(np.float32)
        # Colour -> segment id -> (object id, object type); id 0 (background) -> (-1, -1).
        img = rgb.astype(np.uint32)
        segid = img[:, :, 0] + img[:, :, 1] * (2**8) + img[:, :, 2] * (2**16)
        lut = np.full((scene.ngeom + 1, 2), -1, dtype=np.int32)
        visible = [g for g in scene.geoms[: scene.ngeom] if g.segid != -1]
        if visible:
            ids = np.array([g.segid + 1 for g in visible], np.int32)
            lut[ids, 0] = np.array([g.objid for g in visible], np.int32)
            lut[ids, 1] = np.array([g.objtype for g in visible], np.int32)
        if r._gl_context:  # EGL/OSMesa/GLFW images come out bottom-up
            depth, segid = np.flipud(depth).copy(), np.flipud(segid)
        return depth, segid, lut

    def capture(self, data: mujoco.MjData, single_pass: bool = True) -> CameraFrame:
        """Render, segment and unproject one view (`single_pass`: see
        `render_depth_and_segmentation`)."""
        flex = int(mujoco.mjtObj.mjOBJ_FLEX)
        if single_pass and self._can_single_pass():
            self.renderer.update_scene(data, self.camera_id)
            depth, segid, lut = self._render_single_pass(self.renderer)
            is_flex = ((lut[:, 1] == flex) & (lut[:, 0] == self.scene.flex_id))[segid]
        else:
            depth, seg = self.render_depth_and_segmentation(data, single_pass)
            is_flex = (seg[..., 1] == flex) & (seg[..., 0] == self.scene.flex_id)
        cam = self.camera_id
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
