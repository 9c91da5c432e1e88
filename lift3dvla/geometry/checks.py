"""Input checks shared by the geometry functions: errors name the argument and what is allowed."""

from __future__ import annotations

import torch


def check_points(points: torch.Tensor, name: str = "points", batched: bool = True) -> None:
    """Raise ValueError unless ``points`` is a finite floating tensor of shape (B, N, 3) (or (N, 3))."""
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    want = "(B, N, 3)" if batched else "(N, 3)"
    if points.dim() != (3 if batched else 2) or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape {want}, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor (float16/32/64, bfloat16), got {points.dtype}")
    if not torch.isfinite(points).all():
        bad = (~torch.isfinite(points)).any(-1).sum().item()
        raise ValueError(f"{name} contains {bad} point(s) with NaN or inf coordinates; all must be finite")
