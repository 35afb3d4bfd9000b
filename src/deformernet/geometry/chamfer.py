"""The two Chamfer metrics of docs/design.md section 3; every figure says which one it shows."""

from __future__ import annotations

import numpy as np

from deformernet.geometry.validation import check_cloud

# scipy loads on first use (~0.5 s): every command's --help imports this module.


def chamfer_paper(goal: np.ndarray, current: np.ndarray) -> float:
    """The original code's metric: Euclidean norm of goal->current nearest-neighbour distances.

    One-directional and in metres; with 1024-point clouds it equals 32 x the RMS distance, so the
    paper's success threshold 0.2 is ~6.25 mm RMS. Callers FPS both clouds to 1024 points first.
    """
    g = check_cloud(goal, "goal")
    c = check_cloud(current, "current")
    from scipy.spatial import cKDTree

    d, _ = cKDTree(c).query(g, k=1)
    return float(np.linalg.norm(d))


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer (mm): mean of the two directed mean nearest-neighbour distances."""
    pa = check_cloud(a, "a")
    pb = check_cloud(b, "b")
    from scipy.spatial import cKDTree

    dab, _ = cKDTree(pb).query(pa, k=1)
    dba, _ = cKDTree(pa).query(pb, k=1)
    return float(500.0 * (dab.mean() + dba.mean()))
