"""Optimiser and schedule shared by the training modules."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from lightning.pytorch import LightningModule
from torch import nn


@dataclass(frozen=True)
class AdamWConfig:
    """AdamW with cosine decay after a linear warm-up over the first ``warmup_fraction`` of the steps
    (``model.init_args.optimizer`` of the VLA; ``adamw_cosine``)."""

    lr: float = 1e-4
    weight_decay: float = 0.0
    warmup_fraction: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)


def parameter_groups(
    module: nn.Module, lr: float, weight_decay: float, lr_scales: Mapping[nn.Module, float] | None = None,
    split_decay: bool = True,
) -> list[dict]:
    """The optimiser's parameter groups over ``module``'s trainable parameters: weight decay on matrices
    only (no decay on norms, biases and embeddings, the 1-D tensors, as in MAE / timm), and each
    submodule of ``lr_scales`` at ``lr`` times its scale (e.g. a pretrained encoder fine-tuned slower than
    the head on top of it). For each scale, the matrices' group comes first; ``split_decay`` False keeps
    one group per scale (the constant-rate Adam's single group, so its older checkpoints resume)."""
    scale_of: dict[int, float] = {}
    for submodule, scale in (lr_scales or {}).items():
        if not scale > 0:
            raise ValueError(f"a learning-rate scale must be > 0 (freeze the parameters instead), got {scale}")
        scale_of.update((id(p), scale) for p in submodule.parameters())
    params = [p for p in module.parameters() if p.requires_grad]
    if not params:
        raise ValueError("no trainable parameters: check the encoder's `trainable` setting")
    groups: dict[float, dict[bool, list[nn.Parameter]]] = {}
    for p in params:
        groups.setdefault(scale_of.get(id(p), 1.0), {True: [], False: []})[p.ndim >= 2 or not split_decay].append(p)
    return [
        {"params": ps, "lr": lr * scale, "weight_decay": weight_decay if decays else 0.0}
        for scale, by_decay in groups.items()
        for decays, ps in by_decay.items()
        if ps
    ]


def adamw_cosine(
    module: LightningModule,
    lr: float,
    weight_decay: float,
    betas: tuple[float, float],
    warmup_fraction: float,
    lr_scales: Mapping[nn.Module, float] | None = None,
) -> dict:
    """AdamW over ``parameter_groups``, cosine decay after a linear warm-up over the first
    ``warmup_fraction`` of all optimisation steps (GC-MAE: 10%), stepped every batch."""
    if not 0 <= warmup_fraction < 1:
        raise ValueError(f"warmup_fraction must be in [0, 1), got {warmup_fraction}")
    optimizer = torch.optim.AdamW(parameter_groups(module, lr, weight_decay, lr_scales), lr=lr, betas=betas)
    total = max(1, int(module.trainer.estimated_stepping_batches))
    scheduler = get_cosine_schedule_with_warmup(optimizer, int(warmup_fraction * total), total)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
