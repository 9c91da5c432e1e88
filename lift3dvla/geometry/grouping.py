"""k-nearest-neighbour search and grouping of points around centres."""

from __future__ import annotations

import numba
import numpy as np
import torch

from lift3dvla.geometry.checks import check_points
from lift3dvla.geometry.sampling import gather_points


def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest points to each query, nearest first.

    query: (B, S, 3), points: (B, N, 3) -> (B, S, k).
    """
    check_points(query, "query")
    check_points(points)
    n = points.shape[1]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, N={n}] (the cloud's point count), got {k}")
    if query.shape[0] != points.shape[0]:
        raise ValueError(f"query and points must share the batch size, got {query.shape[0]} and {points.shape[0]}")
    if points.device.type == "cpu":
        # One pass over the points per query keeping the k nearest: ~2.4x faster than cdist + topk on a
        # CPU thread (the tokenizer's 128 x 32 of 1024 points, batch 32: benchmarks/geometry.py).
        q, p = (np.ascontiguousarray(x.detach().float().numpy()) for x in (query, points))
        return torch.from_numpy(_knn_cloud_by_cloud(q, p, k))
    dist = torch.cdist(query.float(), points.float())  # B S N
    return dist.topk(k, dim=-1, largest=False, sorted=True).indices


@numba.njit(cache=True)
def _knn_cloud_by_cloud(query: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    """``knn`` on CPU: query (B, S, 3), points (B, N, 3) float32 -> (B, S, k) int64, nearest first, equal
    distances in index order. Squared distances from coordinate differences (no |q|^2 + |p|^2 - 2 q.p
    cancellation); the k best kept sorted, a point entering by insertion."""
    batch, queries, n = query.shape[0], query.shape[1], points.shape[1]
    index = np.empty((batch, queries, k), np.int64)
    best = np.empty(k, np.float32)
    best_index = np.empty(k, np.int64)
    dist = np.empty(n, np.float32)
    for b in range(batch):
        px, py, pz = points[b, :, 0].copy(), points[b, :, 1].copy(), points[b, :, 2].copy()
        for s in range(queries):
            qx, qy, qz = query[b, s, 0], query[b, s, 1], query[b, s, 2]
            for j in range(n):
                dx, dy, dz = px[j] - qx, py[j] - qy, pz[j] - qz
                dist[j] = dx * dx + dy * dy + dz * dz
            count = 0
            for j in range(n):
                d = dist[j]
                if count < k:
                    slot = count
                    count += 1
                elif d < best[k - 1]:
                    slot = k - 1
                else:
                    continue
                while slot > 0 and best[slot - 1] > d:  # strictly larger: an equal distance keeps its earlier point first
                    best[slot] = best[slot - 1]
                    best_index[slot] = best_index[slot - 1]
                    slot -= 1
                best[slot] = d
                best_index[slot] = j
            index[b, s] = best_index
    return index


def knn_group(points: torch.Tensor, centers: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbourhoods of the k nearest points around each centre, relative to that centre.

    points: (B, N, 3), centers: (B, G, 3) -> neighbourhoods (B, G, k, 3), indices (B, G, k).
    """
    index = knn(centers, points, k)
    neighbourhoods = gather_points(points, index) - centers.unsqueeze(2)
    return neighbourhoods, index
