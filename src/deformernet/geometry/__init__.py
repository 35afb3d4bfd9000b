"""Point-cloud geometry shared by every stage: validation, sampling and the paper's metrics."""

from deformernet.geometry.chamfer import chamfer_mm, chamfer_paper
from deformernet.geometry.fusion import fuse_clouds
from deformernet.geometry.sampling import farthest_point_sample, resample_cloud
from deformernet.geometry.validation import check_cloud

__all__ = [
    "chamfer_mm",
    "chamfer_paper",
    "check_cloud",
    "farthest_point_sample",
    "fuse_clouds",
    "resample_cloud",
]
