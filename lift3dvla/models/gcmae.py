"""Geometry-Centric MAE (stage 1): reconstruct the masked neighbourhoods of the present cloud (static
branch) and forecast the next frame's geometry around the visible centres (dynamic branch).

Parts in the order of METHOD.md: masking, lifted encoder on visible tokens, static decoder, dynamic
decoder, per-group Chamfer L2 losses, L = L_static + lambda * L_dynamic.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from timm.models.vision_transformer import Block
from torch import nn

from lift3dvla.geometry import chamfer_l2, gather_groups, gather_points, knn_group
from lift3dvla.models.encoder import LiftedPointEncoder
from lift3dvla.models.masking import MaskType, TokenMask, mask_tokens, num_masked_tokens
from lift3dvla.models.tokenizer import group_points
from lift3dvla.models.workspace import WorkspaceNormalization

Objective = Literal["full", "static", "dynamic"]
OBJECTIVES = ("full", "static", "dynamic")
DecoderPositions = Literal["all", "queries"]
DECODER_POSITIONS = ("all", "queries")


class PointDecoder(nn.Module):
    """Transformer blocks over (token + position) that end in a point head: (B, T, D) -> (B, T, k, 3).

    Positions are added before every block, as in Point-MAE's decoder.
    """

    def __init__(self, dim: int, depth: int, num_heads: int, group_size: int) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"decoder_depth must be >= 1, got {depth}")
        if dim % num_heads:
            raise ValueError(f"decoder_heads={num_heads} must divide the encoder width {dim}")
        self.blocks = nn.ModuleList(Block(dim, num_heads, qkv_bias=True) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, group_size * 3)
        self.group_size = group_size

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor, num_out: int) -> torch.Tensor:
        """Predict point groups for the last ``num_out`` tokens."""
        x = tokens
        for block in self.blocks:
            x = block(x + positions)
        out = self.head(self.norm(x[:, -num_out:]))  # B T' k*3
        return out.reshape(*out.shape[:2], self.group_size, 3)


class GroupedFrames(NamedTuple):
    """centers: (B, G, 3); neighborhoods: (B, G, k, 3) of frame t and future: (B, G, k, 3) of frame
    t + d, both relative to the centres of frame t."""

    centers: torch.Tensor
    neighborhoods: torch.Tensor
    future: torch.Tensor


@dataclass(frozen=True)
class FrameGrouping:
    """``GCMAEModel.group`` as a small picklable callable, so that DataLoader workers can run it on each
    batch (``lift3dvla.data.GeometryDataModule.grouping``): the encoder's workspace transform and its
    tokenizer's sizes, no learnable part. (points, next_points) (B, N, 3) world frame -> GroupedFrames
    in workspace units; ``future`` holds, for every centre of frame t, its k nearest points of frame
    t + d relative to that centre."""

    workspace: WorkspaceNormalization
    num_groups: int
    group_size: int
    fps_start: int | None

    def __call__(self, points: torch.Tensor, next_points: torch.Tensor) -> GroupedFrames:
        points, next_points = self.workspace(points), self.workspace(next_points)
        centers, neighborhoods = group_points(points, self.num_groups, self.group_size, self.fps_start)
        future, _ = knn_group(next_points, centers, self.group_size)
        return GroupedFrames(centers, neighborhoods, future)


class GCMAEOutput(NamedTuple):
    """Losses (scalars; a branch that is off is zero) and what the views need: mask, static
    prediction (B, M, k, 3) and dynamic forecast (B, V, k, 3), each relative to its centre (None when off)."""

    loss: torch.Tensor
    static: torch.Tensor
    dynamic: torch.Tensor
    mask: TokenMask
    centers: torch.Tensor
    static_pred: torch.Tensor | None
    dynamic_pred: torch.Tensor | None


class GCMAEReferences(NamedTuple):
    """What trivial predictors score on a batch, beside the learned branches (scalars, workspace units).

    static: the fixed ``reference_shape`` output for every masked group (ignores the input: the floor
    any encoder must beat). dynamic_copy: the current neighbourhood of each visible centre given as the
    forecast of the next frame's (what a branch that learned no motion scores)."""

    static: torch.Tensor
    dynamic_copy: torch.Tensor


def fit_reference_shape(neighborhoods: torch.Tensor, steps: int = 300, lr: float = 0.02, seed: int = 0) -> torch.Tensor:
    """The one k-point shape with the lowest mean Chamfer L2 to the given neighbourhoods (M, k, 3),
    by Adam from a random one of them. -> (k, 3)."""
    if neighborhoods.dim() != 3 or neighborhoods.shape[0] < 1:
        raise ValueError(f"neighborhoods must have shape (M >= 1, k, 3), got {tuple(neighborhoods.shape)}")
    generator = torch.Generator().manual_seed(seed)
    targets = neighborhoods.detach().float().cpu()
    start = targets[torch.randint(len(targets), (1,), generator=generator)][0]
    shape = (start + 0.01 * torch.randn(start.shape, generator=generator)).requires_grad_(True)
    optimizer = torch.optim.Adam([shape], lr=lr)
    with torch.enable_grad():
        for step in range(steps):
            batch = targets[torch.randint(len(targets), (min(len(targets), 512),), generator=generator)]
            loss = chamfer_l2(shape.expand(len(batch), -1, -1), batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            for group in optimizer.param_groups:  # cosine decay, so the shape settles
                group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * (step + 1) / steps))
    return shape.detach()


class GCMAEModel(nn.Module):
    """The lifted encoder plus the two GC-MAE decoders.

    Args:
        encoder: the lifted encoder being pretrained (kept after stage 1; the decoders are dropped).
        mask_ratio: fraction of the G tokens hidden from the encoder (paper best: 0.6).
        mask_type: "random" or "block".
        decoder_depth, decoder_heads: each decoder's shape (paper: 4 layers, 8 heads).
        objective: "full", "static" or "dynamic" (the component ablation).
        dynamic_weight: lambda in L = L_static + lambda * L_dynamic.
        dynamic_residual: the dynamic decoder predicts each visible point's displacement to the next
            frame (forecast = current neighbourhood + output), so a branch that learned no motion
            scores exactly the copy reference and anything below it is learned dynamics; False: it
            predicts the next frame's points outright, re-learning the visible geometry first.
        decoder_positions: where the decoders add the lifted positions before each block: "all"
            (Point-MAE: visible tokens and mask queries) or "queries" (the mask queries only, so the
            encoder's visible tokens have to carry where they are: the dynamic branch, which has no
            queries, then reads positions only from the encoder's output).
    """

    def __init__(
        self,
        encoder: LiftedPointEncoder,
        mask_ratio: float = 0.6,
        mask_type: MaskType = "random",
        decoder_depth: int = 4,
        decoder_heads: int = 8,
        objective: Objective = "full",
        dynamic_weight: float = 1.0,
        dynamic_residual: bool = True,
        decoder_positions: DecoderPositions = "all",
    ) -> None:
        super().__init__()
        if decoder_positions not in DECODER_POSITIONS:
            raise ValueError(f"decoder_positions must be one of {DECODER_POSITIONS}, got {decoder_positions!r}")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        if dynamic_weight < 0:
            raise ValueError(f"dynamic_weight (lambda) must be >= 0, got {dynamic_weight}")
        if mask_type not in ("random", "block"):
            raise ValueError(f"mask_type must be 'random' or 'block', got {mask_type!r}")
        num_masked_tokens(encoder.tokenizer.num_groups, mask_ratio)  # fail now, not at the first batch
        self.encoder = encoder
        self.mask_ratio, self.mask_type, self.objective, self.dynamic_weight = mask_ratio, mask_type, objective, dynamic_weight
        self.dynamic_residual, self.decoder_positions = dynamic_residual, decoder_positions
        dim, k = encoder.embed_dim, encoder.tokenizer.group_size
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.trunc_normal_(self.mask_token, std=0.02)
        self.static_decoder = PointDecoder(dim, decoder_depth, decoder_heads, k)
        self.dynamic_decoder = PointDecoder(dim, decoder_depth, decoder_heads, k)
        if dynamic_residual:  # start from "no motion": the forecast is the copy until motion is learned
            nn.init.zeros_(self.dynamic_decoder.head.weight)
            nn.init.zeros_(self.dynamic_decoder.head.bias)
        # A branch switched off by ``objective`` is kept (checkpoints of every ablation look alike)
        # but frozen, so optimisers and DDP see only the parameters that get gradients.
        self.static_decoder.requires_grad_(objective != "dynamic")
        self.dynamic_decoder.requires_grad_(objective != "static")
        self.mask_token.requires_grad_(objective != "dynamic")
        # The static branch's trivial reference (``fit_reference_shape``); saved with checkpoints so a
        # resumed run scores against the same shape. Zero until fitted.
        self.register_buffer("reference_shape", torch.zeros(k, 3))

    def encode_visible(self, tokens: torch.Tensor, positions: torch.Tensor, mask: TokenMask) -> torch.Tensor:
        """The encoder sees the visible tokens only. tokens, positions: (B, G, D) -> (B, V, D)."""
        return self.encoder.encode_tokens(gather_points(tokens, mask.visible), gather_points(positions, mask.visible)).tokens

    def frame_grouping(self, for_workers: bool = False) -> FrameGrouping:
        """The geometry GC-MAE needs, as a callable with no learnable part (see ``FrameGrouping``).
        for_workers: with a CPU copy of the workspace transform, for DataLoader workers."""
        tokenizer, workspace = self.encoder.tokenizer, self.encoder.workspace
        workspace = copy.deepcopy(workspace).cpu() if for_workers else workspace
        return FrameGrouping(workspace, tokenizer.num_groups, tokenizer.group_size, tokenizer.fps_start)

    def group(self, points: torch.Tensor, next_points: torch.Tensor) -> GroupedFrames:
        """(B, N, 3) world-frame clouds at t and t + d -> GroupedFrames (``FrameGrouping``)."""
        return self.frame_grouping()(points, next_points)

    def forward_grouped(
        self, frames: GroupedFrames, camera_to_world: torch.Tensor | None = None, generator: torch.Generator | None = None
    ) -> GCMAEOutput:
        """Mask, encode the visible tokens, decode both branches and score them (losses in workspace units)."""
        encoder = self.encoder
        centers, neighborhoods, future = frames
        tokens = encoder.tokenizer.embed(neighborhoods, centers)
        positions = encoder.lifted_positions(centers, camera_to_world)
        mask = mask_tokens(centers, self.mask_ratio, self.mask_type, generator)
        visible = self.encode_visible(tokens, positions, mask)
        visible_pos = gather_points(positions, mask.visible)
        if self.decoder_positions == "queries":  # the encoder's output must say where each visible token is
            visible_pos = torch.zeros_like(visible_pos)
        static = dynamic = centers.new_zeros(())
        static_pred = dynamic_pred = None

        if self.objective in ("full", "static"):
            masked_pos = gather_points(positions, mask.masked)
            num_masked = masked_pos.shape[1]
            queries = self.mask_token.expand(centers.shape[0], num_masked, -1)
            static_pred = self.static_decoder(
                torch.cat([visible, queries], 1), torch.cat([visible_pos, masked_pos], 1), num_masked
            )
            static = chamfer_l2(static_pred.flatten(0, 1), gather_groups(neighborhoods, mask.masked).flatten(0, 1))

        if self.objective in ("full", "dynamic"):
            dynamic_pred = self.dynamic_decoder(visible, visible_pos, visible.shape[1])
            if self.dynamic_residual:
                dynamic_pred = dynamic_pred + gather_groups(neighborhoods, mask.visible)
            dynamic = chamfer_l2(dynamic_pred.flatten(0, 1), gather_groups(future, mask.visible).flatten(0, 1))

        loss = static + self.dynamic_weight * dynamic
        return GCMAEOutput(loss, static, dynamic, mask, centers, static_pred, dynamic_pred)

    def references(self, frames: GroupedFrames, mask: TokenMask) -> GCMAEReferences:
        """The trivial references on the same groups the losses of ``forward_grouped`` score."""
        masked = gather_groups(frames.neighborhoods, mask.masked).flatten(0, 1)
        static = chamfer_l2(self.reference_shape.expand(len(masked), -1, -1).to(masked), masked)
        dynamic_copy = chamfer_l2(
            gather_groups(frames.neighborhoods, mask.visible).flatten(0, 1), gather_groups(frames.future, mask.visible).flatten(0, 1)
        )
        return GCMAEReferences(static, dynamic_copy)

    def forward(
        self,
        points: torch.Tensor,
        next_points: torch.Tensor,
        camera_to_world: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> GCMAEOutput:
        """points, next_points: (B, N, 3) world-frame clouds at t and t + d; camera_to_world: (B, 4, 4)."""
        return self.forward_grouped(self.group(points, next_points), camera_to_world, generator)

