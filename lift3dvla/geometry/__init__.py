"""Pure, batched point-cloud geometry (torch; CPU and CUDA; FPS on CPUs runs cloud by cloud in numba). Shapes are in each docstring."""

from lift3dvla.geometry.camera import (
    camera_intrinsics,
    camera_to_world,
    crop_mask,
    depth_to_camera_points,
    depth_to_world_points,
    transform_points,
)
from lift3dvla.geometry.chamfer import chamfer_l2
from lift3dvla.geometry.grouping import knn, knn_group
from lift3dvla.geometry.sampling import farthest_point_sample, gather_groups, gather_points, resample_indices

__all__ = [
    "camera_intrinsics",
    "camera_to_world",
    "chamfer_l2",
    "crop_mask",
    "depth_to_camera_points",
    "depth_to_world_points",
    "farthest_point_sample",
    "gather_groups",
    "gather_points",
    "knn",
    "knn_group",
    "resample_indices",
    "transform_points",
]
