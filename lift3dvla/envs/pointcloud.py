"""Workspace point clouds from cameras: lift depth, crop to a world-frame box, fuse the cameras, then
farthest point sampling.

METHOD.md "Point clouds from depth": crop in world coordinates, FPS to a fixed count, repeat points
when too few survive the crop (the count is kept so stores can say so), and an empty crop is an error.
``collect`` (MetaWorld renders) and ``import`` (a user's RGB-D or clouds) both go through
``camera_rays`` -> ``DepthCrop`` -> ``fuse_views`` / ``sample_cloud`` -> ``resample_cloud``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch

from lift3dvla.geometry import crop_mask, depth_to_world_points, resample_indices
from lift3dvla.geometry.cloud_fps import farthest_point_indices
from lift3dvla.geometry.workspace import METAWORLD_WORKSPACE

# The crop box (world frame, metres) of the environments, the collector and the CLI: MetaWorld's
# table-top workspace without the table plane, the same box the encoders normalise by.
DEFAULT_CROP_BOX = METAWORLD_WORKSPACE

# Depth slack (metres) of the ray-box prefilter; crop_mask then decides exactly.
_DEPTH_SLACK = 1e-4


class EmptyCropError(ValueError):
    """The crop box keeps no point of the camera's cloud."""


@dataclass
class CloudSample:
    """points: (num_points, 3) float32 world frame; colors: (num_points, 3) uint8 or None;
    source_count: points inside the crop before sampling (< num_points means points were repeated)."""

    points: np.ndarray
    colors: np.ndarray | None
    source_count: int


@dataclass
class DepthView:
    """One camera's depth image ready for lifting. depth: (H, W) float32 metres along the optical axis
    (<= 0 or NaN: no reading, never lifted); rays: (H*W, 3) world offsets at unit depth and origin (3,)
    (``camera_rays``); colors: (H*W, 3) uint8 pixel colours or None."""

    depth: np.ndarray
    rays: np.ndarray
    origin: np.ndarray
    colors: np.ndarray | None = None


def camera_rays(intrinsics: np.ndarray, camera_to_world: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel world offsets at unit depth (H*W, 3) float32 and the camera origin (3,) float32 of a
    MuJoCo-convention camera (looking along -z, y up; ``lift3dvla.geometry.camera``), so that a pixel
    at depth d lies at origin + d * ray. intrinsics: (3, 3), camera_to_world: (4, 4)."""
    # float32 throughout, as MetaWorld's renders: stores recorded before this function stay bit-identical.
    pose = np.asarray(camera_to_world, dtype=np.float32)
    k = torch.from_numpy(np.asarray(intrinsics, dtype=np.float32))
    unit = depth_to_world_points(torch.ones(1, height, width), k, torch.from_numpy(pose))[0]
    origin = pose[:3, 3]
    return (unit.numpy() - origin).astype(np.float32), origin.astype(np.float32)


def check_crop_box(crop_min, crop_max) -> None:
    """Raise ValueError unless the box is two xyz triples with min < max on every axis."""
    crop_mask(torch.zeros(0, 3), crop_min, crop_max)


def resample_cloud(inside: np.ndarray, num_points: int, colors: np.ndarray | None, crop_min, crop_max) -> CloudSample:
    """Bring the points inside the box (N, 3) (and their colours (N, 3)) to ``num_points``: FPS when
    N >= num_points, every point once then repeats when fewer (``resample_indices``), and
    EmptyCropError naming the box when N == 0."""
    n = inside.shape[0]
    if n == 0:
        raise EmptyCropError(
            f"the crop box min={tuple(crop_min)}, max={tuple(crop_max)} (world frame, metres) keeps none of "
            f"the camera's points; widen it (the default is {DEFAULT_CROP_BOX})"
        )
    if n >= num_points:
        index = farthest_point_indices(inside, num_points)
    else:
        index = resample_indices(torch.from_numpy(inside), num_points).numpy()
    return CloudSample(np.ascontiguousarray(inside[index], dtype=np.float32), None if colors is None else colors[index], n)


def sample_cloud(points: np.ndarray, crop_min, crop_max, num_points: int, colors: np.ndarray | None = None) -> CloudSample:
    """Crop any world-frame points (M, 3) (colours (M, 3) uint8 alongside) to [crop_min, crop_max] and
    bring them to ``num_points`` (see ``resample_cloud``)."""
    mask = crop_mask(torch.from_numpy(points), crop_min, crop_max).numpy()
    return resample_cloud(points[mask], num_points, None if colors is None else colors[mask], crop_min, crop_max)


class DepthCrop:
    """The pixels of a depth image whose world points fall in the crop box, lifting only those.

    A pixel's point is origin + d * ray (its ray scaled to unit depth), and a box is convex, so the
    point is inside exactly when d lies in that ray's entry-exit interval (the slab method), computed
    once per camera pose. The interval is widened by 0.1 mm and the survivors checked against the box
    as ``crop_mask`` does, so the result equals cropping every lifted pixel, at a fraction of the cost
    (a 224 x 224 image is 50 k pixels; a few thousand are in the box), in one compiled loop (float32,
    as both renders and imports give depth).
    """

    def __init__(self, crop_min, crop_max) -> None:
        check_crop_box(crop_min, crop_max)
        self.crop_min, self.crop_max = tuple(map(float, crop_min)), tuple(map(float, crop_max))
        self._rays: np.ndarray | None = None  # the rays the cached intervals belong to
        self._near = self._far = np.zeros(0, dtype=np.float32)

    def _intervals(self, rays: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if rays is not self._rays:
            lo, hi = np.float32(self.crop_min) - origin, np.float32(self.crop_max) - origin
            with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a face: +-inf bounds
                t_lo, t_hi = lo / rays, hi / rays  # HW 3
            near = np.fmax.reduce(np.fmin(t_lo, t_hi), axis=1)
            far = np.fmin.reduce(np.fmax(t_lo, t_hi), axis=1)
            self._near, self._far, self._rays = near - _DEPTH_SLACK, far + _DEPTH_SLACK, rays
        return self._near, self._far

    def __call__(self, depth: np.ndarray, rays: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """depth: (H, W); rays: (H*W, 3) world offsets at unit depth; origin: (3,) -> points in the box
        (M, 3) float32 and their pixel indices (M,) in row-major order."""
        near, far = self._intervals(rays, origin)
        d = np.ascontiguousarray(depth, dtype=np.float32).reshape(-1)
        if d.shape[0] != near.shape[0]:
            raise ValueError(f"depth has {d.shape[0]} pixels but the rays {near.shape[0]}")
        return _lift_in_box(d, near, far, np.ascontiguousarray(rays, dtype=np.float32), np.asarray(origin, dtype=np.float32),
                            np.float32(self.crop_min), np.float32(self.crop_max))


@numba.njit(cache=True)
def _lift_in_box(depth, near, far, rays, origin, lo, hi):
    """``DepthCrop.__call__``'s loop: each pixel whose depth is in its ray's interval lifted to
    origin + d * ray (float32, as numpy computes it) and kept when ``crop_mask`` would keep it."""
    points = np.empty((depth.shape[0], 3), np.float32)
    pixels = np.empty(depth.shape[0], np.int64)
    count = 0
    for i in range(depth.shape[0]):
        d = depth[i]
        # A depth <= 0 is no reading (real sensors write 0; NaN fails every comparison): never lifted,
        # also where the camera sits inside the box and the ray's interval starts below 0.
        if not (d >= near[i] and d <= far[i] and d > 0):
            continue
        inside = True
        for axis in range(3):
            value = d * rays[i, axis] + origin[axis]
            points[count, axis] = value
            inside = inside and lo[axis] <= value <= hi[axis]
        if inside:
            pixels[count] = i
            count += 1
    return points[:count].copy(), pixels[:count].copy()


def fuse_views(views: list[DepthView], crops: list[DepthCrop], num_points: int, colors: bool = False) -> CloudSample:
    """One cloud from several cameras: each view's pixels in the box lifted by its own ``DepthCrop``
    (one per camera: it caches that camera's ray intervals), the points of all views concatenated, then
    brought to ``num_points`` by ``resample_cloud`` (exact FPS). colors: keep the pixels' colours."""
    points, point_colors = [], []
    for view, crop in zip(views, crops, strict=True):
        inside, pixels = crop(view.depth, view.rays, view.origin)
        points.append(inside)
        if colors:
            point_colors.append(view.colors[pixels])
    first = crops[0]
    return resample_cloud(
        np.concatenate(points), num_points, np.concatenate(point_colors) if colors else None, first.crop_min, first.crop_max
    )
