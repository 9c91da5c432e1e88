"""Point-cloud tokenizer: FPS centres, kNN neighbourhoods, a shared point MLP with max-pooling."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from lift3dvla.geometry import farthest_point_sample, gather_points, knn_group


class PointTokens(NamedTuple):
    """tokens: (B, G, D); centers: (B, G, 3) world frame; neighborhoods: (B, G, k, 3) relative to centres."""

    tokens: torch.Tensor
    centers: torch.Tensor
    neighborhoods: torch.Tensor


def group_points(points: torch.Tensor, num_groups: int, group_size: int, fps_start: int | None = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The tokenizer's grouping, with no learnable part: ``num_groups`` FPS centres (from ``fps_start``;
    None: random) and their ``group_size`` nearest points relative to them. (B, N, 3) -> centers
    (B, G, 3), neighborhoods (B, G, k, 3)."""
    n = points.shape[1] if points.dim() == 3 else 0
    if num_groups > n:
        raise ValueError(f"num_groups={num_groups} is larger than the cloud's {n} points; use num_groups <= {n}")
    if group_size > n:
        raise ValueError(f"group_size={group_size} is larger than the cloud's {n} points; use group_size <= {n}")
    centers = gather_points(points, farthest_point_sample(points, num_groups, fps_start))
    neighborhoods, _ = knn_group(points, centers, group_size)
    return centers, neighborhoods


class PointGroupEmbed(nn.Module):
    """A mini-PointNet shared by all groups (as Point-MAE's group encoder): per-point MLP, max-pool over the
    group, then a normalised projection to the encoder width. (B, G, k, 3) -> (B, G, D).

    The per-point layers run on B*G*k points (131k for a batch of 32), so they are kept narrow and
    without per-point normalisation: on a CPU they would otherwise cost more than the whole ViT.

    ``add_absolute_inputs``: the first layer also reads each point's coordinates (its offset plus the
    group's centre), so a token can carry its points' extremes (where a block's edge is) as PointNet's
    features do, not only the FPS centre, which falls anywhere on the block.
    """

    def __init__(self, embed_dim: int, hidden_dims: tuple[int, ...] = (32, 64), offset_scale: float = 1.0) -> None:
        super().__init__()
        if not offset_scale > 0:
            raise ValueError(f"offset_scale must be > 0, got {offset_scale}")
        self.offset_scale = offset_scale
        layers: list[nn.Module] = []
        width = 3
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
            width = hidden
        # The last ReLU moves after the max-pool (ReLU is monotone, so the result is the same) and
        # then touches G values per group instead of k.
        self.point_mlp = nn.Sequential(*layers[:-1])
        self.proj = nn.Sequential(nn.ReLU(), nn.LayerNorm(width), nn.Linear(width, embed_dim))
        self.absolute: nn.Linear | None = None

    def add_absolute_inputs(self) -> None:
        """Weights for the points' coordinates beside their offsets, zero at first: the embedding computes
        what it did until they learn."""
        if self.absolute is None:
            self.absolute = nn.Linear(3, self.point_mlp[0].out_features, bias=False)
            nn.init.zeros_(self.absolute.weight)

    def forward(self, neighborhoods: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
        """neighborhoods (B, G, k, 3) relative to centers (B, G, 3), workspace units -> (B, G, D)."""
        features = self.point_mlp[0](neighborhoods * self.offset_scale if self.offset_scale != 1 else neighborhoods)  # B G k C
        if self.absolute is not None:  # linear: A (offset + centre) = A offset + A centre, one row per group
            features = features + self.absolute(neighborhoods + centers[..., None, :])
        features = self.point_mlp[1:](features)
        return self.proj(features.max(dim=2).values)  # B G D


class PointTokenizer(nn.Module):
    """Points (B, N, 3) -> PointTokens with G = ``num_groups`` tokens of ``group_size`` points each.

    ``fps_start``: index of the first FPS centre (deterministic); None draws it at random per cloud.
    ``offset_scale``: the point MLP reads the offsets times this (``PointGroupEmbed``).
    """

    def __init__(
        self,
        embed_dim: int,
        num_groups: int = 128,
        group_size: int = 32,
        hidden_dims: tuple[int, ...] = (32, 64),
        fps_start: int | None = 0,
        offset_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if num_groups < 1 or group_size < 1:
            raise ValueError(f"num_groups and group_size must be >= 1, got {num_groups} and {group_size}")
        self.num_groups, self.group_size, self.fps_start = num_groups, group_size, fps_start
        self.embed = PointGroupEmbed(embed_dim, hidden_dims, offset_scale)

    def group(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3) -> centers (B, G, 3), neighborhoods (B, G, k, 3)."""
        return group_points(points, self.num_groups, self.group_size, self.fps_start)

    def forward(self, points: torch.Tensor) -> PointTokens:
        centers, neighborhoods = self.group(points)
        return PointTokens(self.embed(neighborhoods, centers), centers, neighborhoods)
