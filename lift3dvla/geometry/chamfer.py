"""Chamfer L2 distance between point sets (Point-MAE's cdl2), one value per set pair."""

from __future__ import annotations

from typing import Literal

import torch


def chamfer_l2(
    pred: torch.Tensor, target: torch.Tensor, reduction: Literal["mean", "none"] = "mean"
) -> torch.Tensor:
    """Mean squared nearest-neighbour distance from pred to target plus from target to pred.

    pred: (M, P, 3), target: (M, Q, 3) -> (M,) with reduction "none", else the mean over M.
    Each of the M pairs (e.g. masked groups) is matched only within itself, so a per-group
    Chamfer is this function on (B*G, k, 3); one Chamfer over a whole cloud is (B, N, 3).
    """
    if pred.dim() != 3 or target.dim() != 3 or pred.shape[-1] != 3 or target.shape[-1] != 3:
        raise ValueError(f"pred and target must have shape (M, P, 3), got {tuple(pred.shape)}, {tuple(target.shape)}")
    if pred.shape[0] != target.shape[0]:
        raise ValueError(f"pred and target must hold the same number of sets, got {pred.shape[0]} and {target.shape[0]}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    # Float32 at least, with autocast off: the expanded form below cancels |p|^2 + |q|^2 against 2 p.q,
    # and autocast (bf16-mixed training) would run that matmul in bfloat16. On groups of spread 0.1 that
    # errs by 0.4% of the loss for predictions 0.02 off, by 50% for predictions 0.005 off (a converged
    # branch), and by 1-5% of each point's gradient (tests/test_precision.py).
    dtype = torch.promote_types(torch.promote_types(pred.dtype, target.dtype), torch.float32)
    with torch.autocast(pred.device.type, enabled=False):
        pred, target = pred.to(dtype), target.to(dtype)
        # Squared distances from the expanded form: one matmul instead of an (M, P, Q, 3) tensor.
        sq = (
            pred.pow(2).sum(-1, keepdim=True)
            + target.pow(2).sum(-1).unsqueeze(1)
            - 2 * pred @ target.transpose(1, 2)
        ).clamp_min(0)  # M P Q
        per_set = sq.min(2).values.mean(1) + sq.min(1).values.mean(1)
    return per_set.mean() if reduction == "mean" else per_set
