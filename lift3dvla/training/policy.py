"""Stage 2, single task: the LightningModule that fits Lift3D-VLA-dagger (``lift3dvla.policies.MLPPolicy``),
and what every policy's LightningModule shares."""

from __future__ import annotations

from typing import Literal, get_args

import torch
from lightning.pytorch import LightningModule
from torch import nn

from lift3dvla.models import LiftedPointEncoder, PointNetEncoder, load_lifted_encoder
from lift3dvla.models.encoder import Pooling, Trainable
from lift3dvla.policies import MLPPolicy, Policy, policy_record
from lift3dvla.policies.checkpoint import is_legacy, upgrade_checkpoint
from lift3dvla.policies.mlp import Observation
from lift3dvla.training.optim import adamw_cosine, parameter_groups

LrSchedule = Literal["constant", "cosine"]


def stage1_encoder(
    encoder_path: str | None, encoder: nn.Module | None, trainable: Trainable, lora_rank: int,
    centre_embedding: bool = False, absolute_points: bool = False,
) -> nn.Module | None:
    """The encoder a policy fine-tunes: the stage-1 export or GC-MAE checkpoint at ``encoder_path``, with
    ``trainable``, fresh LoRA of ``lora_rank`` (0: the file's own), the centre embedding and the
    tokenizer's absolute inputs if asked (``LiftedPointEncoder.add_centre_embedding``,
    ``add_absolute_points``), else the ``encoder`` given."""
    if encoder_path is not None:
        return load_lifted_encoder(encoder_path, trainable=trainable, lora_rank=lora_rank or None,
                                   centre_embedding=centre_embedding, absolute_points=absolute_points)
    return encoder


class DemonstrationPolicy(LightningModule):
    """Fits ``self.policy`` (a ``lift3dvla.policies.Policy``, set by the subclass's ``__init__``) on
    demonstration stores: at setup the policy adopts the data (normalisers fitted on the training
    frames once, observation settings, tasks), the steps log ``compute_loss``, and checkpoints carry the
    record that ``lift3dvla.evaluation.load_policy`` rebuilds the policy from (``policy_record``).
    """

    policy: Policy

    @property
    def encoder(self) -> nn.Module:
        return self.policy.encoder

    def configure_model(self) -> None:
        # Lightning's WeightAveraging callbacks (EMAWeightAveraging: the ``+ema`` rows) copy the module in
        # their own ``setup``, which runs before ours, calling this hook first: so the copy has the data's
        # normalisers. Lightning calls it again after ``setup``; adopting the data twice changes nothing.
        if self._trainer is not None and self._trainer.state.fn is not None:
            self.setup(self._trainer.state.fn.value)

    def setup(self, stage: str) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is None or not hasattr(datamodule, "training_frames"):
            return
        policy = self.policy
        if (datamodule.state_dim, datamodule.action_dim) != (policy.state_dim, policy.action_dim):
            raise ValueError(
                f"the data has state_dim={datamodule.state_dim}, action_dim={datamodule.action_dim} but the policy was "
                f"built for state_dim={policy.state_dim}, action_dim={policy.action_dim}"
            )
        if datamodule.horizon < policy.horizon:
            raise ValueError(f"data horizon={datamodule.horizon} is shorter than the policy horizon={policy.horizon}")
        if stage == "fit":
            policy.adopt_data(*datamodule.training_frames(), datamodule.observation_settings(), list(datamodule.tasks))

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        loss = self.policy.compute_loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["state"]))
        return loss

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self.log("val/loss", self.policy.compute_loss(batch), batch_size=len(batch["state"]), sync_dist=True)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # Evaluators rebuild the policy from its checkpoint alone, without the stage-1 file it was built from.
        checkpoint.update(policy_record(self.policy))

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        # A checkpoint written before the policies left training/ resumes too: its keys are remapped.
        if is_legacy(checkpoint):
            checkpoint.update(upgrade_checkpoint(checkpoint, "checkpoint"))


class SingleTaskPolicy(DemonstrationPolicy):
    """Fits an ``MLPPolicy``: pooled encoder feature + normalised state -> BatchNorm MLP -> ``horizon`` actions.

    Args:
        state_dim, action_dim: the data's sizes; ``lift3dvla fit`` takes them from the data module.
        encoder_path: a stage-1 encoder export (``encoder.pt``) or GC-MAE checkpoint. It is loaded
            frozen with LoRA of rank ``lora_rank`` (paper: 2) and ``encoder_trainable`` ("lora").
        encoder: used when ``encoder_path`` is None: a fresh LiftedPointEncoder (the no-pretraining
            ablation; set its ``trainable``), a PointNetEncoder (the paper's PointNet row; the default),
            or the lifted encoder's image path with ``observation: rgb`` (the RGB baseline).
        observation, pooling, horizon, execute_steps, hidden_dim, num_layers, keypoints, keypoint_temperature,
        keypoint_features, keypoint_zero_init, token_pointnet: see ``MLPPolicy``.
        lr: Adam's learning rate (paper: 1e-3). lr_schedule: "constant" (the paper's, for 100 epochs with
            the best of 20 rollout evaluations kept) or "cosine" (decayed to 0 over the fit, stepped every
            batch: the last epoch's weights stop moving, so a fit scored from its last checkpoint is not
            scored at a random point of its last-iterate noise; docs/results.md, "Stage-2 budget").
        centre_embedding: with ``encoder_path``, give the loaded encoder a linear embedding of its token
            centres, zero at first (``LiftedPointEncoder``'s ``centre_embedding``; a fresh ``encoder`` takes
            its own argument).
        absolute_points: with ``encoder_path``, let the loaded encoder's tokenizer read its points'
            coordinates beside their offsets, zero at first (``LiftedPointEncoder``'s ``absolute_points``).
        encoder_lr_scale: the encoder's learning rate as a fraction of ``lr`` (1: one rate for all). A
            pretrained encoder fine-tuned at the head's rate can lose what pretraining put in it within
            the first steps, while the head is still random (docs/results.md, "Stage-2 learning rates").
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        encoder_path: str | None = None,
        encoder: LiftedPointEncoder | PointNetEncoder | None = None,
        observation: Observation = "points",
        pooling: Pooling = "encoder",
        lora_rank: int = 2,
        encoder_trainable: Trainable = "lora",
        horizon: int = 1,
        execute_steps: int = 1,
        hidden_dim: int = 256,
        num_layers: int = 3,
        lr: float = 1e-3,
        lr_schedule: LrSchedule = "constant",
        encoder_lr_scale: float = 1.0,
        centre_embedding: bool = False,
        absolute_points: bool = False,
        keypoints: int = 0,
        keypoint_temperature: float = 1.0,
        keypoint_features: bool = False,
        keypoint_zero_init: bool = False,
        token_pointnet: int = 0,
    ) -> None:
        super().__init__()
        if lr_schedule not in get_args(LrSchedule):
            raise ValueError(f"lr_schedule must be one of {', '.join(get_args(LrSchedule))}, got {lr_schedule!r}")
        if not encoder_lr_scale > 0:
            raise ValueError(f"encoder_lr_scale must be > 0 (to freeze the encoder: encoder_trainable), got {encoder_lr_scale}")
        # The policy is rebuilt from the record in each checkpoint (load_policy), not from these.
        self.save_hyperparameters(ignore=["encoder"])
        for name, on in (("centre_embedding", centre_embedding), ("absolute_points", absolute_points)):
            if on and encoder_path is None:
                raise ValueError(f"{name} applies to the encoder loaded from encoder_path; a fresh encoder takes "
                                 f"--model.init_args.encoder.init_args.{name}")
        encoder = stage1_encoder(encoder_path, encoder, encoder_trainable, lora_rank, centre_embedding, absolute_points)
        if encoder is None and observation == "rgb":
            raise ValueError("observation='rgb' needs `encoder`: a LiftedPointEncoder with image_path=True")
        encoder = encoder if encoder is not None else PointNetEncoder()
        self.policy = MLPPolicy(encoder, state_dim, action_dim, observation, pooling, horizon, execute_steps, hidden_dim, num_layers,
                                keypoints, keypoint_temperature, keypoint_features, keypoint_zero_init, token_pointnet)
        self.lr, self.lr_schedule, self.encoder_lr_scale = lr, lr_schedule, encoder_lr_scale

    def configure_optimizers(self) -> torch.optim.Optimizer | dict:
        scales = {self.policy.encoder: self.encoder_lr_scale}
        if self.lr_schedule == "cosine":  # AdamW without weight decay is Adam
            return adamw_cosine(self, self.lr, weight_decay=0.0, betas=(0.9, 0.999), warmup_fraction=0.0, lr_scales=scales)
        return torch.optim.Adam(parameter_groups(self, self.lr, weight_decay=0.0, lr_scales=scales, split_decay=False), lr=self.lr)
