"""Per-dimension min-max normalisation to [-1, 1] (3D Diffusion Policy's "limits" normaliser).

The statistics are buffers of an ``nn.Module``: the policy (``lift3dvla.policies``) owns its normalisers,
fits them on its training data once, and carries them in its checkpoint, so rollouts reproduce the
training-time scaling.
"""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """x (..., D) -> 2 (x - low) / (high - low) - 1. Dimensions whose range is below ``eps`` (constant in
    the data) are only centred, so they map to 0 instead of dividing by ~0."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        self.eps = eps
        self.register_buffer("low", torch.full((dim,), -1.0))
        self.register_buffer("high", torch.ones(dim))
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def dim(self) -> int:
        return self.low.shape[0]

    @classmethod
    def from_stats(cls, low, high, eps: float = 1e-6) -> Normalizer:
        """A normaliser with given per-dimension minima and maxima (D,)."""
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != high.shape or low.dim() != 1:
            raise ValueError(f"low and high must both have shape (D,), got {tuple(low.shape)} and {tuple(high.shape)}")
        if bool((high < low).any()):
            raise ValueError(f"high must be >= low in every dimension, got low={low.tolist()}, high={high.tolist()}")
        normalizer = cls(low.shape[0], eps)
        normalizer.low.copy_(low)
        normalizer.high.copy_(high)
        normalizer.fitted.fill_(True)
        return normalizer

    def fit(self, data: torch.Tensor) -> Normalizer:
        """Set the statistics from data (N, D) and return self."""
        data = torch.as_tensor(data, dtype=torch.float32)
        if data.dim() != 2 or data.shape[1] != self.dim or data.shape[0] == 0:
            raise ValueError(f"data must have shape (N >= 1, {self.dim}), got {tuple(data.shape)}")
        self.low.copy_(data.min(0).values)
        self.high.copy_(data.max(0).values)
        self.fitted.fill_(True)
        return self

    def _centre_scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        if not bool(self.fitted):
            raise RuntimeError("Normalizer used before fit() / from_stats() / load_state_dict()")
        span = self.high - self.low
        scale = torch.where(span > self.eps, 2.0 / span.clamp_min(self.eps), torch.ones_like(span))
        return (self.high + self.low) / 2, scale

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        centre, scale = self._centre_scale()
        return (x - centre.to(x)) * scale.to(x)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        centre, scale = self._centre_scale()
        return y / scale.to(y) + centre.to(y)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    def stats(self) -> dict[str, list[float]]:
        return {"low": self.low.tolist(), "high": self.high.tolist()}
