"""A callback for the DDP test: each rank writes its final weights and the frames it trained on."""

from __future__ import annotations

import os

import torch
from lightning.pytorch import Callback


class SaveRankWeights(Callback):
    def __init__(self, out_dir: str) -> None:
        self.out_dir = out_dir
        self.seen: list[torch.Tensor] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.seen.append(batch["point_cloud"].flatten(1).detach().clone())  # the whole cloud identifies a frame

    def on_fit_end(self, trainer, pl_module) -> None:
        os.makedirs(self.out_dir, exist_ok=True)
        state = {k: v.detach().cpu() for k, v in pl_module.state_dict().items()}
        torch.save({"state": state, "seen": torch.cat(self.seen), "world_size": trainer.world_size},
                   os.path.join(self.out_dir, f"rank{trainer.global_rank}.pt"))
