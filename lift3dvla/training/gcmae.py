"""Stage 1: Geometry-Centric MAE pretraining of the lifted encoder."""

from __future__ import annotations

import torch
from lightning.pytorch import LightningModule

from lift3dvla.models import LiftedPointEncoder
from lift3dvla.models.gcmae import DecoderPositions, GCMAEModel, GCMAEOutput, GroupedFrames, Objective, fit_reference_shape
from lift3dvla.models.masking import MaskType
from lift3dvla.training.optim import adamw_cosine


class GCMAE(LightningModule):
    """GC-MAE pretraining. Batches are dicts with ``point_cloud`` and ``next_point_cloud`` (B, N, 3) world frame
    and ``camera_to_world`` (B, 4, 4) (``lift3dvla.data.GeometryDataModule``), and ``frames``, their
    ``GroupedFrames``, where the data module's workers group them (``setup`` hands it the model's
    ``frame_grouping`` when training on CPU: FPS and kNN then run beside the training step, not in it).

    Args:
        encoder: the lifted encoder; its ``trainable`` declares what learns (LoRA + tokenizer for a
            pretrained backbone, everything for the from-scratch CPU default).
        mask_ratio, mask_type, decoder_depth, decoder_heads, objective, dynamic_weight, dynamic_residual,
            decoder_positions: see GCMAEModel.
        lr, weight_decay, betas, warmup_fraction: AdamW with cosine decay after linear warm-up.
        reference_batches, reference_steps: training batches the static reference shape is fitted on at
            the start of fitting, and its Adam steps (``GCMAEModel.reference_shape``); validation logs
            ``val/static_reference`` and ``val/dynamic_copy_reference``, the scores of the two trivial
            predictors, on its own batches.
    """

    def __init__(
        self,
        encoder: LiftedPointEncoder | None = None,
        mask_ratio: float = 0.6,
        mask_type: MaskType = "random",
        decoder_depth: int = 4,
        decoder_heads: int = 8,
        objective: Objective = "full",
        dynamic_weight: float = 1.0,
        dynamic_residual: bool = True,
        decoder_positions: DecoderPositions = "all",
        lr: float = 1e-4,
        weight_decay: float = 0.05,
        betas: tuple[float, float] = (0.9, 0.999),
        warmup_fraction: float = 0.1,
        reference_batches: int = 4,
        reference_steps: int = 300,
    ) -> None:
        super().__init__()
        for name, value in (("reference_batches", reference_batches), ("reference_steps", reference_steps)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.save_hyperparameters()
        encoder = encoder if encoder is not None else LiftedPointEncoder()
        self.model = GCMAEModel(
            encoder, mask_ratio, mask_type, decoder_depth, decoder_heads, objective, dynamic_weight, dynamic_residual,
            decoder_positions,
        )

    @property
    def encoder(self) -> LiftedPointEncoder:
        return self.model.encoder

    def setup(self, stage: str) -> None:
        # A data module whose clouds are too small for the tokenizer fails here, before any step.
        datamodule = getattr(self.trainer, "datamodule", None)
        num_points = getattr(datamodule, "num_points", None)
        tokenizer = self.encoder.tokenizer
        if num_points is not None and num_points < max(tokenizer.num_groups, tokenizer.group_size):
            raise ValueError(
                f"data num_points={num_points} is smaller than the tokenizer's num_groups={tokenizer.num_groups} "
                f"or group_size={tokenizer.group_size}; use num_points >= {max(tokenizer.num_groups, tokenizer.group_size)}"
            )
        # On CPUs FPS and kNN run in the DataLoader workers, off the training step; on an accelerator the
        # step's batched torch loop beats CPU workers, so the batches stay clouds.
        if hasattr(datamodule, "grouping") and self.trainer.strategy.root_device.type == "cpu":
            datamodule.grouping = self.model.frame_grouping(for_workers=True)

    def on_train_start(self) -> None:
        # Once per run: a resumed run keeps the shape its checkpoint holds.
        if bool((self.model.reference_shape == 0).all()):
            groups = []
            for _, batch in zip(range(self.hparams.reference_batches), self.trainer.train_dataloader):
                batch = self.transfer_batch_to_device(batch, self.device, 0)
                groups.append(self._frames(batch).neighborhoods.flatten(0, 1))
            self.model.reference_shape.copy_(fit_reference_shape(torch.cat(groups), steps=self.hparams.reference_steps))

    def forward(self, batch: dict) -> GCMAEOutput:
        return self.model(batch["point_cloud"], batch["next_point_cloud"], batch.get("camera_to_world"))

    def _frames(self, batch: dict) -> GroupedFrames:
        """The batch's grouped frames: from the DataLoader workers where they ran it, else grouped here."""
        return batch["frames"] if "frames" in batch else self.model.group(batch["point_cloud"], batch["next_point_cloud"])

    def _common_step(self, batch: dict, stage: str) -> GCMAEOutput:
        frames = self._frames(batch)
        out = self.model.forward_grouped(frames, batch.get("camera_to_world"))
        metrics = {f"{stage}/loss": out.loss, f"{stage}/static": out.static, f"{stage}/dynamic": out.dynamic}
        if stage != "train":  # what trivial predictors score on the same groups
            references = self.model.references(frames, out.mask)
            metrics.update({f"{stage}/static_reference": references.static, f"{stage}/dynamic_copy_reference": references.dynamic_copy})
        self.log_dict(metrics, prog_bar=stage == "train", batch_size=batch["point_cloud"].shape[0], sync_dist=stage != "train")
        return out

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        return self._common_step(batch, "train").loss

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._common_step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._common_step(batch, "test")

    def configure_optimizers(self) -> dict:
        h = self.hparams
        return adamw_cosine(self, h.lr, h.weight_decay, tuple(h.betas), h.warmup_fraction)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # The encoder alone, with its config, inside every checkpoint: stage 2 loads it by path
        # (lift3dvla.models.load_lifted_encoder) without knowing about GC-MAE or its decoders.
        checkpoint["encoder_export"] = self.encoder.export()
