"""Farthest point sampling and resampling to a fixed point count."""

from __future__ import annotations

import numpy as np
import torch

from lift3dvla.geometry.checks import check_points
from lift3dvla.geometry.cloud_fps import tree_fps


def gather_points(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Pick points by index, per batch element.

    points: (B, N, C), index: (B, *S) long -> (B, *S, C).
    """
    batch = points.shape[0]
    flat = index.reshape(batch, -1)
    out = torch.gather(points, 1, flat.unsqueeze(-1).expand(-1, -1, points.shape[-1]))
    return out.reshape(*index.shape, points.shape[-1])


def gather_groups(groups: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Pick whole groups by index, per batch element. groups: (B, G, k, C), index: (B, T) -> (B, T, k, C)."""
    return gather_points(groups.flatten(2), index).unflatten(-1, groups.shape[2:])


def farthest_point_sample(
    points: torch.Tensor,
    num_samples: int,
    start_index: int | None = 0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """True farthest point sampling (each new point maximises its distance to those already picked).

    points: (B, N, 3) -> indices (B, num_samples), distinct within each row.
    start_index: the first point of every cloud (deterministic); None draws it at random.
    """
    check_points(points)
    batch, n, _ = points.shape
    if not 1 <= num_samples <= n:
        raise ValueError(f"num_samples must be in [1, N={n}] (the cloud's point count), got {num_samples}")
    if start_index is not None and not 0 <= start_index < n:
        raise ValueError(f"start_index must be in [0, {n}) or None, got {start_index}")
    device = points.device
    pts = points.detach().float()
    if start_index is None:
        starts = torch.randint(0, n, (batch,), device=device, generator=generator)
    else:
        starts = torch.full((batch,), start_index, dtype=torch.long, device=device)
    if device.type == "cpu" and batch > 0:  # the tree-pruned loop cloud by cloud (checked above): the same sequence, faster
        clouds = np.ascontiguousarray(pts.numpy())
        return torch.from_numpy(np.stack([tree_fps(cloud, num_samples, s) for cloud, s in zip(clouds, starts.tolist())]))
    return farthest_point_sample_loop(pts, num_samples, starts)


def farthest_point_sample_loop(points: torch.Tensor, num_samples: int, starts: torch.Tensor) -> torch.Tensor:
    """``farthest_point_sample`` as one batched torch loop (the accelerators' path). points: (B, N, 3)
    float32, starts: (B,) long first indices -> (B, num_samples)."""
    batch, n, _ = points.shape
    device = points.device
    index = torch.empty(batch, num_samples, dtype=torch.long, device=device)
    farthest = starts
    min_dist = torch.full((batch, n), float("inf"), device=device)
    rows = torch.arange(batch, device=device)
    for i in range(num_samples):
        index[:, i] = farthest
        latest = points[rows, farthest].unsqueeze(1)  # B 1 3
        # In-place ops: at B=32, N=1024 this loop is bound by allocations, not arithmetic.
        torch.minimum(min_dist, torch.sub(points, latest).square_().sum(-1), out=min_dist)
        min_dist[rows, farthest] = -1.0  # never pick a point twice, even among duplicates
        farthest = min_dist.argmax(-1)
    return index


def resample_indices(points: torch.Tensor, num_points: int, start_index: int | None = 0) -> torch.Tensor:
    """Indices that bring one cloud to exactly ``num_points`` points.

    points: (N, 3) -> (num_points,). N >= num_points: farthest point sampling. 0 < N < num_points:
    every point once, then points repeated in order. N == 0: ValueError (never silent zero padding).
    """
    check_points(points, batched=False)
    n = points.shape[0]
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if n == 0:
        raise ValueError("the point cloud is empty (0 points, e.g. after cropping); check the crop box")
    if n >= num_points:
        return farthest_point_sample(points.unsqueeze(0), num_points, start_index)[0]
    return torch.arange(num_points, device=points.device) % n
