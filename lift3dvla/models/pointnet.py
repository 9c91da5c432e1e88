"""Plain PointNet: the 3D baseline row of the paper's single-task table."""

from __future__ import annotations

import torch
from torch import nn

from lift3dvla.models.encoder import DEFAULT_WORKSPACE, EncoderOutput
from lift3dvla.models.workspace import WorkspaceNormalization


def shared_mlp(in_dim: int, hidden_dims: tuple[int, ...]) -> nn.Sequential:
    """PointNet's shared MLP: Linear, LayerNorm, ReLU per layer, applied to each element of a set alike."""
    layers: list[nn.Module] = []
    for hidden in hidden_dims:
        layers += [nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True)]
        in_dim = hidden
    return nn.Sequential(*layers)


class PointNetEncoder(nn.Module):
    """Shared per-point MLP with max-pooling over the cloud (as 3D Diffusion Policy's DP3 encoder:
    LayerNorm between layers, a normalised projection at the end).

    points: (B, N, 3) world frame -> EncoderOutput(tokens (B, N, D) per-point features, pooled (B, D),
    positions (B, N, 3) the points in workspace units).
    Same call signature as LiftedPointEncoder, so policies take either.
    """

    def __init__(
        self,
        embed_dim: int = 256,
        hidden_dims: tuple[int, ...] = (64, 128, 256),
        workspace_min: tuple[float, float, float] = DEFAULT_WORKSPACE[0],
        workspace_max: tuple[float, float, float] = DEFAULT_WORKSPACE[1],
    ) -> None:
        super().__init__()
        self.config = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        self.point_mlp = shared_mlp(3, hidden_dims)
        self.proj = nn.Sequential(nn.Linear(hidden_dims[-1], embed_dim), nn.LayerNorm(embed_dim))
        self.embed_dim = embed_dim
        self.workspace = WorkspaceNormalization(workspace_min, workspace_max)

    def forward(self, points: torch.Tensor, camera_to_world: torch.Tensor | None = None) -> EncoderOutput:
        points = self.workspace(points)
        features = self.point_mlp(points)  # B N C
        return EncoderOutput(features, self.proj(features.max(dim=1).values), points)

    @classmethod
    def from_config(cls, config: dict) -> "PointNetEncoder":
        return cls(**config)
