"""k-nearest-neighbour search and grouping of points around centres."""

from __future__ import annotations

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
    dist = torch.cdist(query.float(), points.float())  # B S N
    return dist.topk(k, dim=-1, largest=False, sorted=True).indices


def knn_group(points: torch.Tensor, centers: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbourhoods of the k nearest points around each centre, relative to that centre.

    points: (B, N, 3), centers: (B, G, 3) -> neighbourhoods (B, G, k, 3), indices (B, G, k).
    """
    index = knn(centers, points, k)
    neighbourhoods = gather_points(points, index) - centers.unsqueeze(2)
    return neighbourhoods, index
