"""Write the pretrained encoder alone next to the checkpoints, for stage 2 to load by path."""

from __future__ import annotations

import logging
from pathlib import Path

from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_only

log = logging.getLogger(__name__)


class EncoderExport(Callback):
    """Each time a checkpoint is saved, write ``<checkpoint dir>/<filename>`` with the module's
    ``encoder`` (weights + config; ``lift3dvla.models.load_encoder`` reads it)."""

    def __init__(self, filename: str = "encoder.pt") -> None:
        self.filename = filename

    @rank_zero_only
    def on_save_checkpoint(self, trainer: Trainer, pl_module: LightningModule, checkpoint: dict) -> None:
        dirpath = getattr(trainer.checkpoint_callback, "dirpath", None) or trainer.default_root_dir
        path = Path(dirpath) / self.filename
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        pl_module.encoder.save_export(tmp)
        tmp.replace(path)  # atomic: a kill never leaves a half-written export
        log.info("encoder exported to %s", path)
