"""Action heads."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from lift3dvla.models.pointnet import shared_mlp


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over the valid steps of action chunks: pred, target (B, H, A), mask (B, H)
    (1: a step of the episode, 0: padding past its end; None: all valid) -> scalar.

    In float32 at least with autocast off, whatever precision the forward ran in: under bf16-mixed a
    head's output is bfloat16, and the error, its square and the sums stay in float32 (the weights'
    gradients start from them).
    """
    dtype = torch.promote_types(torch.promote_types(pred.dtype, target.dtype), torch.float32)
    with torch.autocast(pred.device.type, enabled=False):
        error = F.mse_loss(pred.to(dtype), target.to(dtype), reduction="none")  # B H A
        if mask is None:
            return error.mean()
        mask = mask[..., None].to(error)
        return (error * mask).sum() / (mask.sum() * error.shape[-1]).clamp_min(1)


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


class TokenKeypoints(nn.Module):
    """Spatial soft-argmax over a set of tokens (Levine et al. 2016's keypoints, robomimic's
    ``SpatialSoftmax``, read over tokens instead of a feature map): ``num_keypoints`` learned scores per
    token, a softmax over the tokens for each, and each keypoint the expected position under its softmax.

    tokens (B, T, D), positions (B, T, 3) -> (B, 3 K). A head reads positions from this linearly in the
    tokens' positions, so it interpolates between the positions it was trained on; read from pooled
    sinusoidal embeddings it need not (docs/results.md, "Stage 2: where the block is"). The temperature
    learns (robomimic's ``learnable_temperature``) from ``temperature``: at 1, the scores of LayerNorm-scale
    tokens spread the softmax over all tokens and every keypoint starts at their centroid.

    ``with_features``: each keypoint also carries its softmax's mean token, (B, (3 + D) K): attention
    pooling with ``num_keypoints`` learned queries whose values are the tokens and their positions. The
    head then reads what sits at each keypoint beside where it is, and the scores learn from both.

    ``zero_init``: the scores start at zero, so every keypoint starts on all tokens equally (their centroid
    and mean token) whatever the temperature, rather than on the few tokens a random score picks out; the
    head's distinct weights for each keypoint break the symmetry from the first step.
    """

    def __init__(self, embed_dim: int, num_keypoints: int, temperature: float = 1.0, with_features: bool = False,
                 zero_init: bool = False) -> None:
        super().__init__()
        if num_keypoints < 1 or not temperature > 0:
            raise ValueError(f"num_keypoints must be >= 1 and temperature > 0, got {num_keypoints} and {temperature}")
        self.score = nn.Linear(embed_dim, num_keypoints)
        if zero_init:
            nn.init.zeros_(self.score.weight)
            nn.init.zeros_(self.score.bias)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(temperature)))
        self.num_keypoints, self.with_features, self.zero_init = num_keypoints, with_features, zero_init
        self.out_dim = num_keypoints * (3 + embed_dim if with_features else 3)

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        weights = torch.softmax(self.score(tokens).float() / self.log_temperature.exp(), dim=1)  # B T K
        values = torch.cat([positions.float(), tokens.float()], dim=-1) if self.with_features else positions.float()
        return torch.einsum("btk,btc->bkc", weights, values).flatten(1)


class TokenPointNet(nn.Module):
    """PointNet's readout over a set of tokens: a shared MLP of each token and its position, then the
    max over the tokens. tokens (B, T, D), positions (B, T, 3) -> (B, width).

    A channel can be "the x of the tokens that look like the block" (the MLP's product of what a token
    is and where it is), which mean or max pooling of the tokens cannot form and PointNet's own
    features do: the lifted tokens single out the block to ~1.3 cm (a soft-argmax fitted to it) where
    their pooled feature misses it by ~4 cm (docs/results.md, "Stage 2: reading the tokens by position").
    Trained from the action loss on shelf-place's 18 demonstrations it does not: ~3.7 cm (docs/results.md,
    "Stage 2: more demonstrations, and readouts that must use positions").
    """

    def __init__(self, embed_dim: int, width: int = 256, depth: int = 2) -> None:
        super().__init__()
        if width < 1 or depth < 1:
            raise ValueError(f"TokenPointNet needs width >= 1 and depth >= 1, got {width} and {depth}")
        self.mlp = shared_mlp(embed_dim + 3, (width,) * depth)
        self.width = width

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([tokens.float(), positions.float()], dim=-1)).amax(1)
