"""Pinhole camera geometry for MuJoCo cameras: depth images to world-frame points, workspace crops.

MuJoCo cameras look along their local -z axis with +y up and +x right; ``cam_xmat`` holds these
axes as columns in world coordinates, so camera-to-world is [cam_xmat | cam_xpos].
"""

from __future__ import annotations

import math

import torch


def camera_intrinsics(fovy_deg: float, height: int, width: int) -> torch.Tensor:
    """Intrinsics K (3, 3) of a MuJoCo camera: square pixels, f = (H/2) / tan(fovy/2), centred."""
    if not 0 < fovy_deg < 180:
        raise ValueError(f"fovy_deg must be in (0, 180), got {fovy_deg}")
    if height < 1 or width < 1:
        raise ValueError(f"height and width must be >= 1, got {height}x{width}")
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def camera_to_world(cam_xpos: torch.Tensor, cam_xmat: torch.Tensor) -> torch.Tensor:
    """Homogeneous camera-to-world transform (4, 4) from MuJoCo's cam_xpos (3,) and cam_xmat (3, 3) or (9,)."""
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = torch.as_tensor(cam_xmat, dtype=torch.float64).reshape(3, 3)
    pose[:3, 3] = torch.as_tensor(cam_xpos, dtype=torch.float64).reshape(3)
    return pose


def depth_to_camera_points(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Back-project depth images into the camera frame (MuJoCo convention: looking along -z, y up).

    depth: (B, H, W) metric distance along the optical axis, row 0 at the top of the image;
    intrinsics: (3, 3) or (B, 3, 3) -> points (B, H*W, 3), row-major pixel order.
    """
    if depth.dim() != 3:
        raise ValueError(f"depth must have shape (B, H, W), got {tuple(depth.shape)}")
    batch, height, width = depth.shape
    k = intrinsics.to(depth).expand(batch, 3, 3)
    v, u = torch.meshgrid(
        torch.arange(height, device=depth.device, dtype=depth.dtype) + 0.5,
        torch.arange(width, device=depth.device, dtype=depth.dtype) + 0.5,
        indexing="ij",
    )
    fx, fy = k[:, 0, 0, None, None], k[:, 1, 1, None, None]
    cx, cy = k[:, 0, 2, None, None], k[:, 1, 2, None, None]
    x = (u - cx) / fx * depth
    y = -(v - cy) / fy * depth  # image rows grow downwards, camera y points up
    z = -depth  # the camera looks along -z
    return torch.stack([x, y, z], dim=-1).reshape(batch, height * width, 3)


def transform_points(points: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """Apply homogeneous transforms. points: (B, N, 3), transform: (4, 4) or (B, 4, 4) -> (B, N, 3)."""
    t = transform.to(points).expand(points.shape[0], 4, 4)
    return points @ t[:, :3, :3].transpose(1, 2) + t[:, None, :3, 3]


def depth_to_world_points(
    depth: torch.Tensor, intrinsics: torch.Tensor, camera_to_world: torch.Tensor
) -> torch.Tensor:
    """World-frame points of depth images. depth: (B, H, W), intrinsics: (3, 3) or (B, 3, 3),
    camera_to_world: (4, 4) or (B, 4, 4) -> (B, H*W, 3)."""
    return transform_points(depth_to_camera_points(depth, intrinsics), camera_to_world)


def crop_mask(points: torch.Tensor, box_min, box_max) -> torch.Tensor:
    """Points inside the axis-aligned world box [box_min, box_max]. points: (..., 3) -> bool (...)."""
    lo = torch.as_tensor(box_min, dtype=points.dtype, device=points.device)
    hi = torch.as_tensor(box_max, dtype=points.dtype, device=points.device)
    if lo.shape != (3,) or hi.shape != (3,) or not bool((lo < hi).all()):
        raise ValueError(f"crop box must be two xyz triples with min < max per axis, got min={box_min}, max={box_max}")
    return ((points >= lo) & (points <= hi)).all(-1)
