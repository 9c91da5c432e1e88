"""Action heads."""

from __future__ import annotations

import torch
from torch import nn


class MLPActionHead(nn.Module):
    """Lift3D's policy head: BatchNorm MLP, ``num_layers`` hidden layers of ``hidden_dim``.

    features: (B, F) -> actions (B, H, A) for a chunk of ``horizon`` steps of ``action_dim``.
    """

    def __init__(self, in_dim: int, action_dim: int, horizon: int = 1, hidden_dim: int = 256, num_layers: int = 3) -> None:
        super().__init__()
        if action_dim < 1 or horizon < 1 or num_layers < 1:
            raise ValueError(f"action_dim, horizon and num_layers must be >= 1, got {action_dim}, {horizon}, {num_layers}")
        layers: list[nn.Module] = []
        width = in_dim
        for _ in range(num_layers):
            layers += [nn.Linear(width, hidden_dim), nn.BatchNorm1d(hidden_dim), nn.ReLU(inplace=True)]
            width = hidden_dim
        layers.append(nn.Linear(width, horizon * action_dim))
        self.mlp = nn.Sequential(*layers)
        self.horizon, self.action_dim = horizon, action_dim

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp(features).view(-1, self.horizon, self.action_dim)
