"""Coordinate-only geometry computed once per cloud, outside the training step.

FPS centres, kNN neighbours and KDE densities depend only on a cloud's coordinates, never on
the weights, so `GeometryCache` computes them once per distinct cloud (keyed by a hash of its
bytes, so a goal cloud shared by many pairs is computed once) and `collate_pairs` batches
them. Indices are stored as int16 (clouds have <= 32767 points), densities as float32:
~56 KB per 1024-point cloud with the default architecture.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

import torch
from torch.utils.data import Dataset

from deformernet.models.pointconv import (
    CloudGeometry,
    EncoderConfig,
    compute_geometry,
    stack_geometry,
)


def _compact(geom: CloudGeometry) -> CloudGeometry:
    small = torch.int16
    return CloudGeometry(
        tuple(c.to(small) for c in geom.centers),
        tuple(n.to(small) for n in geom.neighbors),
        tuple(d.float().contiguous() for d in geom.densities),
    )


class GeometryCache(Dataset):
    """Wrap a pair dataset; each item gains `cloud_geometry` and `goal_geometry`.

    Deterministic: the geometry is a pure function of the coordinates (see
    `compute_geometry`). With DataLoader workers, call `prefill()` first so the forked workers
    inherit the filled cache instead of each filling its own copy.
    """

    def __init__(self, dataset: Dataset, cfg: EncoderConfig, cache: bool = True) -> None:
        self.dataset = dataset
        self.cfg = cfg
        self.cache = cache
        self._store: dict[bytes, CloudGeometry] = {}
        self.computed = 0

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def geometry(self, cloud: torch.Tensor) -> CloudGeometry:
        """The geometry of one (N, 3) cloud, from the cache when this exact cloud was seen."""
        if cloud.dim() != 2 or cloud.shape[-1] != 3:
            raise ValueError(f"cloud: expected (N, 3), got {tuple(cloud.shape)}")
        pts = cloud.detach().to("cpu", torch.float32).contiguous()
        key = b""
        if self.cache:
            key = hashlib.blake2b(pts.numpy().tobytes(), digest_size=20).digest()
            hit = self._store.get(key)
            if hit is not None:
                return hit
        geom = _compact(compute_geometry(pts, self.cfg))
        self.computed += 1
        if self.cache:
            self._store[key] = geom
        return geom

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = dict(self.dataset[index])
        item["cloud_geometry"] = self.geometry(item["cloud"])
        item["goal_geometry"] = self.geometry(item["goal"])
        return item

    def prefill(self, progress: bool = False, desc: str = "geometry") -> None:
        """Compute every item's geometry now (shows a tqdm bar when `progress`)."""
        indices: Sequence[int] = range(len(self))
        if progress:
            from tqdm import tqdm

            indices = tqdm(indices, desc=desc, leave=False, dynamic_ncols=True)
        for i in indices:
            self[i]

    @property
    def cached_clouds(self) -> int:
        return len(self._store)


def collate_pairs(batch: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack clouds, goals and labels; batch both geometries (indices become int64)."""
    out: dict[str, Any] = {
        "cloud": torch.stack([b["cloud"] for b in batch]).float(),
        "goal": torch.stack([b["goal"] for b in batch]).float(),
        "dx": torch.stack([torch.as_tensor(b["dx"]) for b in batch]).float(),
    }
    if "cloud_geometry" in batch[0]:
        out["cloud_geometry"] = stack_geometry([b["cloud_geometry"] for b in batch])
        out["goal_geometry"] = stack_geometry([b["goal_geometry"] for b in batch])
    return out


__all__ = ["GeometryCache", "collate_pairs"]
