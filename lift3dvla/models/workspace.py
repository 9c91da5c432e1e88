"""World-frame points into workspace units, as a module so the transform travels with checkpoints."""

from __future__ import annotations

import torch
from torch import nn

from lift3dvla.geometry.workspace import workspace_similarity


class WorkspaceNormalization(nn.Module):
    """p -> (p - centre) / scale: the box's centre to 0 and its longest half-side to 1.

    Group offsets then have Point-MAE's unit-sphere scale, shapes are kept, and the orientation of
    the world (and of the camera relative to it) is unchanged. points: (..., 3) -> (..., 3).
    """

    def __init__(self, workspace_min: tuple[float, float, float], workspace_max: tuple[float, float, float]) -> None:
        super().__init__()
        center, scale = workspace_similarity(workspace_min, workspace_max)
        self.register_buffer("center", center, persistent=False)
        self.register_buffer("scale", scale, persistent=False)
        self.box = (
            tuple(((torch.tensor(workspace_min) - center) / scale).tolist()),
            tuple(((torch.tensor(workspace_max) - center) / scale).tolist()),
        )

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return (points - self.center) / self.scale
