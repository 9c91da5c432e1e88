"""BatchNorm running statistics recomputed with the epoch's final weights ("precise BN")."""

from __future__ import annotations

import itertools

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import move_data_to_device
from torch import nn
from torch.optim.swa_utils import update_bn
from torch.utils.data import DataLoader


class _LossForward(nn.Module):
    """``update_bn`` calls ``model(batch)``: here that is the policy's training forward."""

    def __init__(self, policy: nn.Module, device: torch.device) -> None:
        super().__init__()
        self.policy, self.device = policy, device

    def forward(self, batch: dict) -> None:
        self.policy.compute_loss(move_data_to_device(batch, self.device))


class PreciseBatchNorm(Callback):
    """At the end of every training epoch, recompute each BatchNorm's running mean and variance from
    ``num_batches`` training batches (at most one pass) with the weights as they are now
    (``torch.optim.swa_utils.update_bn``), so that epoch-end validation, rollouts and checkpoints
    see statistics of these weights (Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021).

    Why: the running averages mix the last ~1/momentum batches, each normalised under other
    weights. The policy's BatchNorm head amplifies small frame-to-frame changes of the pooled
    feature (the first layer's inputs vary by a few hundredths), so while the encoder or its LoRA
    still moves, that lag alone left eval-mode losses 2 to 100 times those of recomputed statistics
    (docs/results.md).

    The LightningModule's ``policy`` must implement ``compute_loss(batch)`` (every
    ``lift3dvla.policies.Policy`` does). Each rank
    recomputes on its own shard; DDP broadcasts rank 0's buffers at the next forward.
    """

    def __init__(self, num_batches: int = 50) -> None:
        if num_batches < 1:
            raise ValueError(f"num_batches must be >= 1, got {num_batches}")
        self.num_batches = num_batches

    def on_train_batch_end(self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx: int) -> None:
        # The last batch's hook runs before the epoch-end validation and on_train_epoch_end.
        if not (trainer.is_last_batch or batch_idx + 1 >= trainer.num_training_batches):
            return
        loader = trainer.train_dataloader
        # A loader of its own, in this process: the training loader's persistent workers keep one iterator.
        batches = DataLoader(loader.dataset, batch_sampler=loader.batch_sampler, collate_fn=loader.collate_fn)
        update_bn(itertools.islice(batches, self.num_batches), _LossForward(pl_module.policy, pl_module.device))
