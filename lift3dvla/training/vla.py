"""Stage 2, multi-task: the LightningModule that fits Lift3D-VLA (``lift3dvla.policies.VLAPolicy``)."""

from __future__ import annotations

from dataclasses import asdict

from lift3dvla.models import LiftedPointEncoder
from lift3dvla.models.encoder import Trainable
from lift3dvla.models.language import LLMConfig
from lift3dvla.models.vla import ActionLayersConfig, DiffusionConfig
from lift3dvla.policies import VLAPolicy
from lift3dvla.training.optim import AdamWConfig, adamw_cosine
from lift3dvla.training.policy import DemonstrationPolicy, stage1_encoder


class LayerwiseVLA(DemonstrationPolicy):
    """Fits a ``VLAPolicy``: instruction + frozen stage-1 point tokens (+ image tokens) + state -> a chunk
    of H actions by DDIM, the chunk's steps split over ``action_layers.count`` LLM layers.

    Args:
        state_dim, action_dim: the data's sizes; ``lift3dvla fit`` takes them from the data module.
        encoder_path: stage-1 ``encoder.pt`` or GC-MAE checkpoint, loaded with ``encoder_trainable``
            (paper: frozen, "none") and optional fresh LoRA ``lora_rank``. ``encoder``: used when no path.
        image_tokens, llm, action_layers, horizon, execute_steps, diffusion, sample_seed: see ``VLAPolicy``.
        optimizer: AdamW with cosine decay (paper: lr 1e-4).
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        encoder_path: str | None = None,
        encoder: LiftedPointEncoder | None = None,
        encoder_trainable: Trainable = "none",
        lora_rank: int = 0,
        image_tokens: bool = False,
        llm: LLMConfig = LLMConfig(),
        action_layers: ActionLayersConfig = ActionLayersConfig(),
        horizon: int = 4,
        execute_steps: int | None = None,
        diffusion: DiffusionConfig = DiffusionConfig(),
        optimizer: AdamWConfig = AdamWConfig(),
        sample_seed: int = 0,
    ) -> None:
        super().__init__()
        groups = {"llm": llm, "action_layers": action_layers, "diffusion": diffusion, "optimizer": optimizer}
        self.save_hyperparameters(ignore=["encoder", *groups])
        self.hparams.update({name: asdict(group) for name, group in groups.items()})  # plain data: files are read weights-only
        encoder = stage1_encoder(encoder_path, encoder, encoder_trainable, lora_rank)
        self.policy = VLAPolicy(encoder, state_dim, action_dim, llm, action_layers, horizon, execute_steps, diffusion,
                                image_tokens, sample_seed)
        self.optimizer_config = optimizer

    def setup(self, stage: str) -> None:
        super().setup(stage)
        # An instruction longer than the context fails here, before the first batch.
        self.policy.check_instructions(getattr(getattr(self.trainer, "datamodule", None), "instructions", None) or [])

    def configure_optimizers(self) -> dict:
        o = self.optimizer_config
        return adamw_cosine(self, o.lr, o.weight_decay, tuple(o.betas), o.warmup_fraction)
