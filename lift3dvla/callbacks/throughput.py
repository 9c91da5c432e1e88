"""Samples per second of the training loop, logged as ``train/samples_per_s``."""

from __future__ import annotations

import time

from lightning.pytorch import Callback, LightningModule, Trainer


class Throughput(Callback):
    """Wall-clock training throughput over the last ``window`` batches (data loading included)."""

    def __init__(self, window: int = 10, batch_key: str = "point_cloud") -> None:
        self.window, self.batch_key = window, batch_key
        self._start: float | None = None
        self._samples = 0
        self._batches = 0

    def on_train_batch_end(self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx: int) -> None:
        now = time.perf_counter()
        if self._start is None:  # the first batch includes start-up; measure from its end
            self._start = now
            return
        self._samples += len(batch[self.batch_key]) * trainer.world_size
        self._batches += 1
        if self._batches >= self.window:
            pl_module.log("train/samples_per_s", self._samples / (now - self._start), rank_zero_only=True)
            self._start, self._samples, self._batches = now, 0, 0

    def on_train_epoch_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._start, self._samples, self._batches = None, 0, 0
