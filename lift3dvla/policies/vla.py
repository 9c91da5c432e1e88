"""Lift3D-VLA (multi-task): the instruction, the frozen stage-1 encoder's point tokens (and image
tokens) and the state as an LLM prefix; a chunk of H actions denoised by DDIM, the chunk's steps split
over ``action_layers.count`` LLM layers (METHOD.md, "Layer-wise temporal action model")."""

from __future__ import annotations

from dataclasses import asdict

import torch
from torch import nn

from lift3dvla.models.encoder import LiftedPointEncoder
from lift3dvla.models.language import InstructionTokenizer, LLMConfig, add_llm_lora, build_llm
from lift3dvla.models.vla import ActionLayersConfig, DiffusionConfig, LayerwiseActionModel, step_groups
from lift3dvla.models.vla import action_layers as selected_layers
from lift3dvla.policies.base import Policy

MAX_POSITIONS = 2048  # a fresh LLaMA's context


def _projector(in_dim: int, width: int) -> nn.Module:
    """Encoder tokens -> LLM width: Prismatic's two-layer GELU MLP projector."""
    return nn.Sequential(nn.Linear(in_dim, width), nn.GELU(), nn.Linear(width, width))


class VLAPolicy(Policy):
    """Instruction + point tokens (+ image tokens) + state -> a chunk of H actions by DDIM.

    Args:
        encoder: the stage-1 LiftedPointEncoder (the paper's: frozen).
        state_dim, action_dim, env, trained_tasks: see ``Policy``.
        llm: the LLaMA backbone, its LoRA and the instruction context (``LLMConfig``).
        action_layers: n layers s apart, ending at the LLM's last, predict the steps (``ActionLayersConfig``).
        horizon, execute_steps: H steps per chunk (a multiple of n); steps run before re-planning
            (None: the whole chunk).
        diffusion: DDPM / DDIM steps and the key/value cache (``DiffusionConfig``).
        image_tokens: also feed the encoder's image tokens (needs an encoder with ``image_path``).
        sample_seed: the sampler's noise is seeded from it at every ``reset()``, so rollouts repeat.
    """

    def __init__(
        self,
        encoder: LiftedPointEncoder,
        state_dim: int,
        action_dim: int,
        llm: LLMConfig = LLMConfig(),
        action_layers: ActionLayersConfig = ActionLayersConfig(),
        horizon: int = 4,
        execute_steps: int | None = None,
        diffusion: DiffusionConfig = DiffusionConfig(),
        image_tokens: bool = False,
        sample_seed: int = 0,
        env: dict | None = None,
        trained_tasks: list[str] | None = None,
    ) -> None:
        super().__init__(encoder, state_dim, action_dim, horizon, horizon if execute_steps is None else execute_steps,
                         env, trained_tasks)
        if llm.lora_rank < 0:
            raise ValueError(f"llm.lora_rank must be >= 0 (0: full fine-tuning), got {llm.lora_rank}")
        if not isinstance(encoder, LiftedPointEncoder):
            raise ValueError("the VLA needs a stage-1 encoder: set encoder_path (encoder.pt) or encoder (LiftedPointEncoder)")
        if image_tokens and not encoder.image_path:
            raise ValueError("image_tokens=True needs an encoder built with image_path=True")
        self.llm_config, self.action_layers, self.diffusion = llm, action_layers, diffusion
        self.image_tokens, self.sample_seed = image_tokens, sample_seed

        model, tokenizer = build_llm(llm.pretrained_path, llm.layers, llm.width, llm.heads, llm.intermediate, MAX_POSITIONS)
        self.instruction_tokenizer = InstructionTokenizer(tokenizer, llm.max_instruction_tokens)
        width, context = model.config.hidden_size, model.config.max_position_embeddings
        image_count = encoder.vit.patch_embed.num_patches if image_tokens else 0
        length = llm.max_instruction_tokens + encoder.tokenizer.num_groups + image_count + 2 + horizon
        if length > context:
            raise ValueError(f"the sequence ({length} tokens) exceeds the LLM's context of {context}: lower llm.max_instruction_tokens")
        # Bad n, s, H fail here, before LoRA, the projectors or any data.
        selected_layers(model.config.num_hidden_layers, action_layers.count, action_layers.stride)
        step_groups(horizon, action_layers.count)
        if llm.lora_rank:
            add_llm_lora(model, llm.lora_rank)
        self.point_projector = _projector(encoder.embed_dim, width)
        self.image_projector = _projector(encoder.embed_dim, width) if image_tokens else None
        self.action_model = LayerwiseActionModel(model, state_dim, action_dim, horizon, action_layers, diffusion)
        self.reset()

    @property
    def config(self) -> dict:
        return {**super().config, "llm": asdict(self.llm_config), "action_layers": asdict(self.action_layers),
                "diffusion": asdict(self.diffusion), "image_tokens": self.image_tokens, "sample_seed": self.sample_seed}

    @classmethod
    def from_config(cls, config: dict, encoder: nn.Module) -> VLAPolicy:
        groups = {"llm": LLMConfig, "action_layers": ActionLayersConfig, "diffusion": DiffusionConfig}
        return cls(encoder, **{**config, **{name: group(**config.get(name, {})) for name, group in groups.items()}})

    def needs_images(self) -> bool:
        return self.image_tokens

    def reset(self) -> None:
        super().reset()
        self.generator = torch.Generator().manual_seed(self.sample_seed)

    def check_instructions(self, instructions: list[str]) -> None:
        """An instruction longer than the context fails here, before the first batch."""
        for text in instructions:
            self.instruction_tokenizer.ids(text)

    def prefix(self, batch: dict) -> torch.Tensor:
        """(B, P, D): instruction token embeddings, projected point (and image) tokens, the state token."""
        encoder_learns = any(p.requires_grad for p in self.encoder.parameters())
        with torch.set_grad_enabled(torch.is_grad_enabled() and encoder_learns):  # no activations kept for a frozen encoder
            points = self.encoder(batch["point_cloud"].float(), batch["camera_to_world"].float()).tokens
            images = self.encoder.forward_image(self.encoder.normalize_images(batch["rgb"])).tokens if self.image_projector else None
        ids = self.instruction_tokenizer(list(batch["instruction"]), device=self.device)
        parts = [self.action_model.llm.get_input_embeddings()(ids), self.point_projector(points)]
        if images is not None:
            parts.append(self.image_projector(images))
        parts.append(self.action_model.state_token(self.state_normalizer(batch["state"].float())))
        return torch.cat(parts, dim=1)

    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, H, A) actions in the environment's units: DDIM with ``diffusion.inference_steps`` steps."""
        actions = self.action_model.sample(self.prefix(batch), self.generator)
        return self.action_normalizer.unnormalize(actions)

    def compute_loss(self, batch: dict) -> torch.Tensor:
        """DDPM noise-prediction MSE over the valid steps of each chunk."""
        actions = self.action_normalizer(batch["action"][:, : self.horizon].float())
        return self.action_model.loss(self.prefix(batch), actions, batch["action_mask"][:, : self.horizon])
