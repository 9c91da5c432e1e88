"""Optimiser and schedule shared by the training modules."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from lightning.pytorch import LightningModule


@dataclass(frozen=True)
class AdamWConfig:
    """AdamW with cosine decay after a linear warm-up over the first ``warmup_fraction`` of the steps
    (``model.init_args.optimizer`` of the VLA; ``adamw_cosine``)."""

    lr: float = 1e-4
    weight_decay: float = 0.0
    warmup_fraction: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)


def adamw_cosine(
    module: LightningModule,
    lr: float,
    weight_decay: float,
    betas: tuple[float, float],
    warmup_fraction: float,
) -> dict:
    """AdamW over the trainable parameters, cosine decay after a linear warm-up over the first
    ``warmup_fraction`` of all optimisation steps (GC-MAE: 10%), stepped every batch."""
    if not 0 <= warmup_fraction < 1:
        raise ValueError(f"warmup_fraction must be in [0, 1), got {warmup_fraction}")
    params = [p for p in module.parameters() if p.requires_grad]
    if not params:
        raise ValueError("no trainable parameters: check the encoder's `trainable` setting")
    # No weight decay on norms, biases and embeddings (1-D tensors), as in MAE / timm.
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=betas
    )
    total = max(1, int(module.trainer.estimated_stepping_batches))
    scheduler = get_cosine_schedule_with_warmup(optimizer, int(warmup_fraction * total), total)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
