"""Stage 2, multi-task: Lift3D-VLA, the layer-wise temporal action model on a LLaMA backbone."""

from __future__ import annotations

import torch
from torch import nn

from lift3dvla.models import LiftedPointEncoder, load_lifted_encoder
from lift3dvla.models.encoder import Trainable
from lift3dvla.models.language import InstructionTokenizer, add_llm_lora, build_llm
from lift3dvla.models.vla import LayerwiseActionModel, action_layers, step_groups
from lift3dvla.training.optim import adamw_cosine
from lift3dvla.training.policy import DemonstrationPolicy, _check_execute_steps


def _projector(in_dim: int, width: int) -> nn.Module:
    """Encoder tokens -> LLM width: Prismatic's two-layer GELU MLP projector."""
    return nn.Sequential(nn.Linear(in_dim, width), nn.GELU(), nn.Linear(width, width))


class LayerwiseVLA(DemonstrationPolicy):
    """Instruction + frozen stage-1 point tokens (+ image tokens) + state -> a chunk of H actions by
    DDIM, the chunk's steps split over ``num_action_layers`` LLM layers ``layer_stride`` apart.

    Args:
        encoder_path: stage-1 ``encoder.pt`` or GC-MAE checkpoint, loaded with ``encoder_trainable``
            (paper: frozen, "none") and optional LoRA ``lora_rank``. ``encoder``: used when no path.
        image_tokens: also feed the encoder's image tokens (needs an encoder with ``image_path``).
        pretrained_path: a local LLaMA directory (``save_pretrained``; weights and tokenizer); None builds
            a fresh LLaMA of ``llm_layers`` x ``llm_width`` with ``llm_heads`` and a byte tokenizer.
        llm_lora_rank: LoRA on the LLM's attention (0: full fine-tuning, the paper's).
        max_instruction_tokens: the instruction context: every instruction is padded to it; a longer one
            is an error.
        num_action_layers, layer_stride: n and s; layers L - s*(n-1) ... L predict the steps (METHOD.md).
        horizon, execute_steps: H steps per chunk (a multiple of n); steps run before re-planning
            (None: the whole chunk).
        train_timesteps, inference_steps: DDPM steps for training, DDIM steps for sampling (100 and 4).
        use_cache: reuse the prefix's key/value cache across denoising steps at inference.
        point_dim, num_point_tokens: the projector's input width and token count; taken from the encoder
            when None, and checked against it when given.
        lr, weight_decay, warmup_fraction: AdamW with cosine decay (paper: lr 1e-4).
        sample_seed: the sampler's noise is seeded from it at every ``reset()``, so rollouts repeat.
    """

    def __init__(
        self,
        encoder_path: str | None = None,
        encoder: LiftedPointEncoder | None = None,
        encoder_trainable: Trainable = "none",
        lora_rank: int = 0,
        image_tokens: bool = False,
        pretrained_path: str | None = None,
        llm_layers: int = 8,
        llm_width: int = 256,
        llm_heads: int = 4,
        llm_intermediate: int | None = None,
        llm_lora_rank: int = 0,
        max_instruction_tokens: int = 72,
        num_action_layers: int = 4,
        layer_stride: int = 2,
        horizon: int = 4,
        execute_steps: int | None = None,
        train_timesteps: int = 100,
        inference_steps: int = 4,
        use_cache: bool = True,
        point_dim: int | None = None,
        num_point_tokens: int | None = None,
        state_dim: int | None = None,
        action_dim: int | None = None,
        lr: float = 1e-4,
        weight_decay: float = 0.0,
        warmup_fraction: float = 0.05,
        sample_seed: int = 0,
        trained_tasks: list[str] | None = None,
        env: dict | None = None,
    ) -> None:
        super().__init__()
        execute_steps = horizon if execute_steps is None else execute_steps
        _check_execute_steps(execute_steps, horizon)
        if llm_lora_rank < 0:
            raise ValueError(f"llm_lora_rank must be >= 0 (0: full fine-tuning), got {llm_lora_rank}")
        self.save_hyperparameters(ignore=["encoder"])
        if encoder_path is not None:
            encoder = load_lifted_encoder(encoder_path, trainable=encoder_trainable, lora_rank=lora_rank or None)
        if not isinstance(encoder, LiftedPointEncoder):
            raise ValueError("LayerwiseVLA needs a stage-1 encoder: set encoder_path (encoder.pt) or encoder (LiftedPointEncoder)")
        if image_tokens and not encoder.config.get("image_path"):
            raise ValueError("image_tokens=True needs an encoder built with image_path=True")
        tokens = encoder.config["num_groups"]
        for field, want, have in (("point_dim", point_dim, encoder.embed_dim), ("num_point_tokens", num_point_tokens, tokens)):
            if want is not None and want != have:
                raise ValueError(f"{field}={want} disagrees with the stage-1 encoder, which gives {have}; "
                                 f"set {field}: {have} or null, or load the encoder the projector was trained on")
        self.hparams.update(point_dim=encoder.embed_dim, num_point_tokens=tokens)
        self.encoder = encoder
        self.execute_steps = execute_steps

        llm, tokenizer = build_llm(pretrained_path, llm_layers, llm_width, llm_heads, llm_intermediate, max_positions=2048)
        self.instruction_tokenizer = InstructionTokenizer(tokenizer, max_instruction_tokens)
        width, context = llm.config.hidden_size, llm.config.max_position_embeddings
        image_count = encoder.vit.patch_embed.num_patches if image_tokens else 0
        length = max_instruction_tokens + tokens + image_count + 2 + horizon
        if length > context:
            raise ValueError(f"the sequence ({length} tokens) exceeds the LLM's context of {context}: lower max_instruction_tokens")
        action_layers(llm.config.num_hidden_layers, num_action_layers, layer_stride)  # bad n, s, H fail here,
        step_groups(horizon, num_action_layers)  # before any data is read
        if llm_lora_rank:
            add_llm_lora(llm, llm_lora_rank)
        # The LLM belongs to the action model, which needs the data's state/action sizes (known at setup);
        # held outside the module tree until then so its parameters are registered once.
        self.__dict__["_llm"] = llm
        self.point_projector = _projector(encoder.embed_dim, width)
        self.image_projector = _projector(encoder.embed_dim, width) if image_tokens else None
        self._init_head(state_dim, action_dim)

    def make_head(self, state_dim: int, action_dim: int) -> LayerwiseActionModel:
        h = self.hparams
        return LayerwiseActionModel(self.__dict__.pop("_llm"), state_dim, action_dim, h.horizon, h.num_action_layers,
                                    h.layer_stride, h.train_timesteps, h.inference_steps)

    def setup(self, stage: str) -> None:
        super().setup(stage)
        # An instruction longer than the context fails here, before the first batch.
        for text in getattr(getattr(self.trainer, "datamodule", None), "instructions", None) or []:
            self.instruction_tokenizer.ids(text)

    def needs_images(self) -> bool:
        return self.hparams.image_tokens

    def reset(self) -> None:
        super().reset()
        self.generator = torch.Generator().manual_seed(self.hparams.sample_seed)

    def prefix(self, batch: dict) -> torch.Tensor:
        """(B, P, D): instruction token embeddings, projected point (and image) tokens, the state token."""
        encoder_learns = any(p.requires_grad for p in self.encoder.parameters())
        with torch.set_grad_enabled(torch.is_grad_enabled() and encoder_learns):  # no activations kept for a frozen encoder
            points = self.encoder(batch["point_cloud"].float(), batch["camera_to_world"].float()).tokens
            images = self.encoder.forward_image(self.encoder.normalize_images(batch["rgb"])).tokens if self.image_projector else None
        ids = self.instruction_tokenizer(list(batch["instruction"]), device=self.device)
        parts = [self.head.llm.get_input_embeddings()(ids), self.point_projector(points)]
        if images is not None:
            parts.append(self.image_projector(images))
        parts.append(self.head.state_token(self.state_normalizer(batch["state"].float())))
        return torch.cat(parts, dim=1)

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, H, A) actions in the environment's units: DDIM with ``inference_steps`` steps."""
        actions = self.head.sample(self.prefix(batch), self.generator, use_cache=self.hparams.use_cache)
        return self.action_normalizer.unnormalize(actions)

    def compute_loss(self, batch: dict) -> torch.Tensor:
        """DDPM noise-prediction MSE over the valid steps of each chunk."""
        horizon = self.hparams.horizon
        actions = self.action_normalizer(batch["action"][:, :horizon].float())
        return self.head.loss(self.prefix(batch), actions, batch["action_mask"][:, :horizon])

    def configure_optimizers(self) -> dict:
        return adamw_cosine(self, self.hparams.lr, self.hparams.weight_decay, (0.9, 0.95), self.hparams.warmup_fraction)
