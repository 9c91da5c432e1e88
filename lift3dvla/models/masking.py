"""Token masking for GC-MAE: exactly round(ratio * G) masked tokens per sample."""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch

MaskType = Literal["random", "block"]


class TokenMask(NamedTuple):
    """visible: (B, V) and masked: (B, M) token indices, V + M = G, disjoint per row."""

    visible: torch.Tensor
    masked: torch.Tensor


def num_masked_tokens(num_tokens: int, ratio: float) -> int:
    """round(ratio * G), checked to leave at least one visible and one masked token."""
    if not 0 < ratio < 1:
        raise ValueError(f"mask_ratio must be in (0, 1), got {ratio}")
    masked = round(ratio * num_tokens)
    if not 0 < masked < num_tokens:
        raise ValueError(
            f"mask_ratio={ratio} masks {masked} of {num_tokens} tokens; it must leave at least one visible "
            f"and one masked token (ratio in [{0.5 / num_tokens:.3f}, {1 - 0.5 / num_tokens:.3f}) for G={num_tokens})"
        )
    return masked


def mask_tokens(
    centers: torch.Tensor, ratio: float, mask_type: MaskType = "random", generator: torch.Generator | None = None
) -> TokenMask:
    """Choose tokens to hide. centers: (B, G, 3) -> TokenMask.

    "random": a uniform random subset (MAE). "block": the tokens nearest to a random centre, a
    contiguous region of the cloud (Point-MAE's block masking).
    """
    if mask_type not in ("random", "block"):
        raise ValueError(f"mask_type must be 'random' or 'block', got {mask_type!r}")
    batch, groups, _ = centers.shape
    masked = num_masked_tokens(groups, ratio)
    noise = torch.rand(batch, groups, device=centers.device, generator=generator)
    if mask_type == "block":
        seed = centers[torch.arange(batch, device=centers.device), noise.argmax(-1)]  # B 3
        noise = -(centers - seed[:, None]).square().sum(-1)  # nearest first after descending sort
    order = noise.argsort(dim=1, descending=True)
    return TokenMask(visible=order[:, masked:].sort(1).values, masked=order[:, :masked].sort(1).values)
