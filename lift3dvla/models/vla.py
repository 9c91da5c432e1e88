"""Lift3D-VLA's layer-wise temporal action model: an LLM whose selected layers each denoise a group of
action steps (METHOD.md, "Layer-wise temporal action model").

Sequence (one forward pass): [instruction tokens | point tokens (| image tokens) | state] = the prefix,
then [diffusion timestep | H noisy action tokens] = the suffix. Attention is causal, so the prefix never
sees the suffix: at inference its keys and values are computed once and reused by every denoising step
(``prefix_cache.PrefixCache``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn
from transformers import LlamaModel

from lift3dvla.models.heads import masked_mse
from lift3dvla.models.prefix_cache import DecoderLayers, PrefixCache


@dataclass(frozen=True)
class ActionLayersConfig:
    """Which LLM layers predict actions (``model.init_args.action_layers``): ``count`` n layers
    ``stride`` s apart, ending at the last (``action_layers``; paper: n = 4, s = 4)."""

    count: int = 4
    stride: int = 2


@dataclass(frozen=True)
class DiffusionConfig:
    """The action denoising (``model.init_args.diffusion``): DDPM with ``train_timesteps`` steps for
    training, DDIM with ``inference_steps`` for sampling (100 and 4); ``use_cache`` reuses the prefix's
    key/value cache across denoising steps at inference."""

    train_timesteps: int = 100
    inference_steps: int = 4
    use_cache: bool = True


def action_layers(num_layers: int, num_action_layers: int, layer_stride: int) -> list[int]:
    """The 1-based LLM layers that predict actions: l_i = L - s*(n-1-i), i = 0..n-1, ending at L.

    L = 32, n = 4, s = 4 -> [20, 24, 28, 32]; n = 1 -> [L].
    """
    if num_action_layers < 1 or layer_stride < 1:
        raise ValueError(f"action_layers.count and action_layers.stride must be >= 1, got {num_action_layers} and {layer_stride}")
    if layer_stride * (num_action_layers - 1) >= num_layers:
        raise ValueError(
            f"action_layers.stride * (action_layers.count - 1) = {layer_stride} * {num_action_layers - 1} must be < the "
            f"LLM's {num_layers} layers (the first action layer would be layer {num_layers - layer_stride * (num_action_layers - 1)})"
        )
    return [num_layers - layer_stride * (num_action_layers - 1 - i) for i in range(num_action_layers)]


def step_groups(horizon: int, num_action_layers: int) -> list[range]:
    """The chunk's H steps split into n consecutive groups, group i for action layer i.

    H = 8, n = 4 -> [0, 1], [2, 3], [4, 5], [6, 7].
    """
    if num_action_layers > horizon:
        raise ValueError(f"action_layers.count={num_action_layers} must be <= horizon={horizon}")
    if horizon % num_action_layers:
        raise ValueError(f"horizon={horizon} must be a multiple of action_layers.count={num_action_layers}")
    size = horizon // num_action_layers
    return [range(i * size, (i + 1) * size) for i in range(num_action_layers)]


class TimestepEmbedding(nn.Module):
    """Diffusion timesteps (B,) -> (B, D): sinusoidal features through an MLP (as in Diffusion Policy)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, timesteps: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10_000) * torch.arange(half, device=timesteps.device) / max(half - 1, 1))
        angles = timesteps.float()[:, None] * freqs[None]
        features = torch.cat([angles.sin(), angles.cos()], dim=-1)
        return self.mlp(nn.functional.pad(features, (0, self.dim - 2 * half)))


class DDIMSteps:
    """``DDIMScheduler.step`` over the timesteps its ``set_timesteps`` chose (epsilon prediction, x_0
    clipped, eta = 0: the sampler built here), with the factors sqrt(a_t), sqrt(1 - a_t), sqrt(a_prev),
    sqrt(1 - a_prev) (a = alphas_cumprod) computed once, by diffusers' own float32 arithmetic, instead of
    in ~20 small tensor ops at every step (~0.1 ms a step on the CPU preset, a few percent of a cached
    chunk). The results are bitwise diffusers' (``tests/test_vla.py``)."""

    def __init__(self, scheduler: DDIMScheduler) -> None:
        config = scheduler.config
        if config.prediction_type != "epsilon" or config.thresholding or not config.clip_sample:
            raise ValueError(f"DDIMSteps covers prediction_type='epsilon' with clip_sample=True and thresholding=False, got "
                             f"{config.prediction_type!r}, {config.clip_sample}, {config.thresholding}")
        gap = config.num_train_timesteps // scheduler.num_inference_steps
        self.timesteps, self.clip, self.factors = scheduler.timesteps, config.clip_sample_range, []
        for t in scheduler.timesteps.tolist():
            alpha = scheduler.alphas_cumprod[t]
            alpha_prev = scheduler.alphas_cumprod[t - gap] if t - gap >= 0 else scheduler.final_alpha_cumprod
            self.factors.append(tuple(f.item() for f in (alpha**0.5, (1 - alpha) ** 0.5, alpha_prev**0.5, (1 - alpha_prev) ** 0.5)))

    def __call__(self, step: int, noise: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """x_t (B, H, A) and the predicted noise -> x_prev of step ``step`` (0: the first timestep)."""
        alpha, beta, alpha_prev, beta_prev = self.factors[step]
        original = ((x - beta * noise) / alpha).clamp(-self.clip, self.clip)
        return alpha_prev * original + beta_prev * noise


class LayerwiseActionModel(nn.Module):
    """Prefix embeddings + noisy actions -> predicted noise, each step group read from its own LLM layer.

    Args:
        llm: a transformers LlamaModel (its width D and layer count L).
        state_dim, action_dim: S and A.
        horizon: H action steps per chunk; ``layers`` (n layers, stride s) selects the layers
            (``action_layers``); H must be a multiple of n.
        diffusion: DDPM steps for training (100, squared-cosine betas, noise prediction), DDIM steps at
            inference (4, "trailing" spacing so sampling starts at step 99), the key/value cache.

    Shapes: prefix (B, P, D) from ``state_token`` and the caller's tokens; noisy actions (B, H, A);
    timesteps (B,). Actions live in the normaliser's [-1, 1] range (samples are clipped to it).
    """

    def __init__(
        self,
        llm: LlamaModel,
        state_dim: int,
        action_dim: int,
        horizon: int = 4,
        layers: ActionLayersConfig = ActionLayersConfig(),
        diffusion: DiffusionConfig = DiffusionConfig(),
    ) -> None:
        super().__init__()
        width, num_layers = llm.config.hidden_size, llm.config.num_hidden_layers
        self.layers = action_layers(num_layers, layers.count, layers.stride)
        self.groups = step_groups(horizon, layers.count)
        train_timesteps, inference_steps = diffusion.train_timesteps, diffusion.inference_steps
        if not 1 <= inference_steps <= train_timesteps:
            raise ValueError(f"diffusion.inference_steps must be in [1, diffusion.train_timesteps={train_timesteps}], got {inference_steps}")
        self.llm, self.horizon, self.action_dim, self.inference_steps = llm, horizon, action_dim, inference_steps
        self.use_cache = diffusion.use_cache
        self.cache_layers = DecoderLayers()  # the prefix cache's fused matrices, kept across chunks
        self.state_proj = nn.Linear(state_dim, width)
        self.timestep_embed = TimestepEmbedding(width)
        self.action_proj = nn.Linear(action_dim, width)
        self.action_step_embed = nn.Parameter(torch.zeros(1, horizon, width))
        # Layer l's residual stream has its own scale (only the last one is RMS-normed by the LLM).
        self.heads = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.SiLU(), nn.Linear(width, action_dim))
            for _ in self.layers
        )
        schedule = dict(num_train_timesteps=train_timesteps, beta_schedule="squaredcos_cap_v2",
                        prediction_type="epsilon", clip_sample=True, clip_sample_range=1.0)
        self.train_scheduler = DDPMScheduler(**schedule)
        self.sample_scheduler = DDIMScheduler(**schedule, timestep_spacing="trailing", set_alpha_to_one=True)
        self.sample_scheduler.set_timesteps(inference_steps)
        self.ddim = DDIMSteps(self.sample_scheduler)

    @property
    def width(self) -> int:
        return self.llm.config.hidden_size

    def state_token(self, state: torch.Tensor) -> torch.Tensor:
        """(B, S) normalised state -> (B, 1, D)."""
        return self.state_proj(state)[:, None]

    def suffix(self, noisy_actions: torch.Tensor, timestep_tokens: torch.Tensor) -> torch.Tensor:
        """(B, H, A), (B, D) from ``timestep_embed`` -> (B, 1 + H, D): the timestep token, then one token
        per noisy action step."""
        actions = self.action_proj(noisy_actions) + self.action_step_embed
        return torch.cat([timestep_tokens[:, None], actions], dim=1)

    def action_heads(self, hidden: list[torch.Tensor]) -> torch.Tensor:
        """Noise (B, H, A) from the suffix rows (B, 1 + H, D) after each action layer (``self.layers``
        order): head i reads its step group's action tokens from layer i."""
        parts = [head(rows[:, 1 + group.start : 1 + group.stop]) for rows, group, head in zip(hidden, self.groups, self.heads)]
        return torch.cat(parts, dim=1)

    def forward(self, prefix: torch.Tensor, noisy_actions: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """Predicted noise (B, H, A), one pass over prefix + suffix."""
        sequence = torch.cat([prefix, self.suffix(noisy_actions, self.timestep_embed(timesteps))], dim=1)
        out = self.llm(inputs_embeds=sequence, output_hidden_states=True, use_cache=False)
        return self.action_heads([out.hidden_states[layer][:, prefix.shape[1] :] for layer in self.layers])

    def loss(self, prefix: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """DDPM noise-prediction MSE averaged over the H steps (and the valid ones of ``mask`` (B, H))."""
        noise = torch.randn_like(actions)
        timesteps = torch.randint(0, self.train_scheduler.config.num_train_timesteps, (len(actions),), device=actions.device)
        noisy = self.train_scheduler.add_noise(actions, noise, timesteps)
        return masked_mse(self(prefix, noisy, timesteps), noise, mask)

    def sample(self, prefix: torch.Tensor, generator: torch.Generator | None = None, use_cache: bool | None = None) -> torch.Tensor:
        """Actions (B, H, A) by DDIM from Gaussian noise.

        With ``use_cache`` (None: the diffusion config's) the first step runs the whole sequence once and
        keeps every layer's prefix keys and values (``PrefixCache``); every later step runs only the 1 + H
        suffix tokens against them (the prefix is causal, so its keys and values do not depend on the
        suffix). Without, every step is a full ``forward``: the reference the cache must match."""
        use_cache = self.use_cache if use_cache is None else use_cache
        # Inference mode: no version counters or view bookkeeping on a cached chunk's ~1300 small torch
        # calls (7% of its time on the CPU preset).
        with torch.inference_mode():
            timesteps = self.ddim.timesteps.to(prefix.device)
            shape = (len(prefix), self.horizon, self.action_dim)
            x = torch.randn(shape, generator=generator, device=generator.device if generator else prefix.device)
            x = x.to(device=prefix.device, dtype=prefix.dtype)
            cache = PrefixCache(self.llm, self.layers, prefix.shape[1], 1 + self.horizon, self.cache_layers) if use_cache else None
            if cache is not None:
                tokens = self.timestep_embed(timesteps)  # steps D: the chunk's timestep tokens at once
            for step, t in enumerate(timesteps):
                if cache is None:
                    noise = self(prefix, x, t.expand(len(prefix)))
                else:
                    suffix = self.suffix(x, tokens[step].expand(len(prefix), -1))
                    noise = self.action_heads(cache.prefill(torch.cat([prefix, suffix], dim=1)) if step == 0 else cache.step(suffix))
                x = self.ddim(step, noise, x)
        return x.clone()  # a normal tensor, which callers may edit in place or keep for autograd
