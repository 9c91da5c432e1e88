"""timm ViT backbones: built by name, loaded from local weights (no network), with LoRA through peft."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Literal

import timm
import torch
from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.lora import LoraLayer
from timm.layers import build_sincos2d_pos_embed
from timm.models.vision_transformer import VisionTransformer
from torch import nn

log = logging.getLogger(__name__)

WEIGHT_SUFFIXES = (".safetensors", ".pth", ".pt", ".bin", ".pth.tar")
ScratchGrid = Literal["oriented", "axis"]
SCRATCH_GRIDS = ("oriented", "axis")


def _weights_overlay(pretrained_path: str) -> dict:
    """timm's pretrained_cfg overlay for a local weights file or a directory holding one."""
    path = Path(pretrained_path).expanduser()
    if path.is_dir():
        if not any(p.name.endswith(WEIGHT_SUFFIXES) for p in path.iterdir()):
            raise FileNotFoundError(f"pretrained_path {path} holds no weights file (one of {', '.join(WEIGHT_SUFFIXES)})")
        return {"source": "local-dir", "file": str(path)}
    if not path.is_file():
        raise FileNotFoundError(f"pretrained_path {path} does not exist; give a local weights file or directory")
    return {"file": str(path)}


def create_vit(
    name: str, pretrained_path: str | None = None, depth: int | None = None, scratch_grid: ScratchGrid = "oriented", **kwargs
) -> VisionTransformer:
    """A timm VisionTransformer with an absolute 2D positional-embedding grid and no classifier head.

    From scratch (``pretrained_path=None``) the grid is a fixed 2D sine-cosine embedding, so lifted
    points get spatial structure without pretraining: ``scratch_grid`` "oriented" (default, see
    ``oriented_sincos_grid``) or "axis" (MAE's, timm's ``build_sincos2d_pos_embed``). With weights, the model is built whole,
    loaded through timm's own checkpoint filters (CLIP / DINOv2 / SigLIP conversions, grid resampling),
    then cut to its first ``depth`` blocks if asked.
    """
    if scratch_grid not in SCRATCH_GRIDS:
        raise ValueError(f"scratch_grid must be one of {SCRATCH_GRIDS}, got {scratch_grid!r}")
    if name not in timm.list_models():
        raise ValueError(f"backbone {name!r} is not a timm model; e.g. vit_tiny_patch16_224, vit_base_patch16_clip_224")
    kwargs = {"num_classes": 0, **kwargs}
    if pretrained_path is None:
        model = timm.create_model(name, pretrained=False, **({"depth": depth} if depth else {}), **kwargs)
    else:
        try:
            model = timm.create_model(name, pretrained=True, pretrained_cfg_overlay=_weights_overlay(pretrained_path), **kwargs)
        except RuntimeError as err:  # strict state-dict loading: wrong architecture or size
            detail = str(err).strip().splitlines()[:4]
            raise ValueError(
                f"pretrained_path {pretrained_path} does not match backbone {name!r}: " + " ".join(detail)
            ) from err
    if not isinstance(model, VisionTransformer) or getattr(model, "pos_embed", None) is None:
        raise ValueError(
            f"backbone {name!r} has no absolute positional-embedding grid (pos_embed) to lift; "
            "use a timm VisionTransformer with learned or fixed absolute embeddings (e.g. vit_*, vit_*_clip_*, vit_*_dinov2, vit_*_siglip_*)"
        )
    if model.dynamic_img_size:
        raise ValueError(f"backbone {name!r} uses dynamic_img_size; lifting needs a fixed positional grid")
    if depth is not None:
        if not 1 <= depth <= len(model.blocks):
            raise ValueError(f"depth must be in [1, {len(model.blocks)}] for {name!r}, got {depth}")
        model.blocks = model.blocks[:depth]
    if pretrained_path is None:
        _set_sincos_grid(model, scratch_grid)
    return model


def oriented_sincos_grid(height: int, width: int, dim: int) -> torch.Tensor:
    """A fixed 2D sine-cosine grid (h*w, D) made for the few cells lifting reads.

    MAE's grid (timm's ``build_sincos2d_pos_embed``) spends half the dimensions on each axis, with
    frequencies made for thousands of positions: on a 14 x 14 grid 94 of 192 dimensions vary by
    less than 0.05, and every dimension is a function of one axis, so the grid is a sum of a
    function of u and one of v. Here each of the D/2 (sin, cos) pairs is a plane wave along its own
    direction (golden-angle steps), with frequencies log-spaced from a quarter cycle to ~0.35 cycles
    per cell across the grid: every dimension varies over the cells, and u and v mix.
    """
    if dim % 2:
        raise ValueError(f"the grid width must be even, got {dim}")
    waves = torch.arange(dim // 2, dtype=torch.float64)
    angle = waves * math.pi * (3 - math.sqrt(5))
    cycles = torch.logspace(math.log10(0.25), math.log10(0.35 * max(height, width)), dim // 2, dtype=torch.float64)
    rows, cols = torch.meshgrid(
        torch.linspace(1, -1, height, dtype=torch.float64), torch.linspace(-1, 1, width, dtype=torch.float64), indexing="ij"
    )  # v up, u right, in [-1, 1] as lifting reads them
    phase = (cols.reshape(-1, 1) * angle.cos() + rows.reshape(-1, 1) * angle.sin()) * cycles * math.pi  # (h*w, D/2)
    return torch.cat([phase.sin(), phase.cos()], dim=1).float()


def _set_sincos_grid(model: VisionTransformer, scratch_grid: ScratchGrid) -> None:
    grid_h, grid_w = model.patch_embed.grid_size
    dim = model.pos_embed.shape[-1]
    if scratch_grid == "oriented":
        sincos = oriented_sincos_grid(grid_h, grid_w, dim)
    else:
        sincos = build_sincos2d_pos_embed([grid_h, grid_w], dim=dim)  # (h*w, D)
    prefix = 0 if model.no_embed_class else model.num_prefix_tokens
    with torch.no_grad():
        model.pos_embed[0, prefix:] = sincos
        model.pos_embed[0, :prefix] = 0
    model.pos_embed.requires_grad_(False)  # fixed, as in MAE


def positional_grid(model: VisionTransformer) -> torch.Tensor:
    """The ViT's 2D positional-embedding grid without prefix (class / register) tokens: (D, h, w)."""
    grid_h, grid_w = model.patch_embed.grid_size
    prefix = 0 if model.no_embed_class else model.num_prefix_tokens
    return model.pos_embed[0, prefix:].reshape(grid_h, grid_w, -1).permute(2, 0, 1)


def merge_lora(model: nn.Module) -> nn.Module:
    """Fold every LoRA update into its base weight and remove the adapters (peft's merge), in place:
    the model computes the same function with plain layers, ready for new adapters."""
    for name, module in list(model.named_modules()):
        if isinstance(module, LoraLayer):
            module.merge()
            parent, _, child = name.rpartition(".")
            setattr(model.get_submodule(parent) if parent else model, child, module.get_base_layer())
    return model


def add_lora(model: nn.Module, rank: int, alpha: float | None = None, dropout: float = 0.0) -> nn.Module:
    """LoRA on every attention block's fused qkv projection (one low-rank update shared by q, k and v;
    Lift3D adapted them separately). peft injects in place and keeps the module tree as it is."""
    if rank < 1:
        raise ValueError(f"lora_rank must be >= 1 to add LoRA, got {rank}")
    config = LoraConfig(r=rank, lora_alpha=alpha if alpha is not None else rank, lora_dropout=dropout, target_modules=["qkv"])
    return inject_adapter_in_model(config, model)
