"""Distances from points to a triangle surface (open3d ray-casting scene), for accuracy checks."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from deformernet.geometry.validation import check_cloud


def distance_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) of each point to the closest point of the triangle mesh."""
    pts = check_cloud(points, "points")
    verts = check_cloud(vertices, "vertices", min_points=3)
    tris = np.asarray(faces, dtype=np.uint32)
    if tris.ndim != 2 or tris.shape[1] != 3 or len(tris) == 0:
        raise ValueError(f"faces: expected an (M, 3) array of triangles, got shape {tris.shape}")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris))
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32)))
    return d.numpy().astype(np.float64)
