"""The workspace box: where the crop keeps points and what the encoders normalise by."""

from __future__ import annotations

import torch

# MetaWorld's table-top workspace in world coordinates (metres): the table plane (z = 0) is left out,
# the robot's reach and every task's objects are inside.
METAWORLD_WORKSPACE: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-0.5, 0.2, 0.005), (0.5, 1.0, 0.6))


def workspace_similarity(box_min, box_max) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre (3,) and scale () of the similarity transform p -> (p - centre) / scale that maps the box
    into [-1, 1] along its longest side (shapes are kept: one scale for all axes)."""
    lo = torch.as_tensor(box_min, dtype=torch.float32)
    hi = torch.as_tensor(box_max, dtype=torch.float32)
    if lo.shape != (3,) or hi.shape != (3,) or not bool((lo < hi).all()):
        raise ValueError(f"workspace box must be two xyz triples with min < max per axis, got {box_min}, {box_max}")
    return (lo + hi) / 2, ((hi - lo) / 2).max()
