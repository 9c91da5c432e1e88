"""Denoising against a fixed prefix: a LLaMA's decoder layers run once over [prefix | suffix], keeping
every layer's keys and values, then over the S suffix tokens alone at each later DDIM step (METHOD.md,
"Layer-wise temporal action model"; attention is causal, so the prefix's keys and values do not depend
on the suffix).

Why not transformers' ``DynamicCache`` through ``LlamaModel.forward``: on the CPU preset (8 layers of
width 128, 201 prefix tokens, S = 5) each suffix pass cost about a third of a full 206-token forward,
nearly all of it per-layer overhead: concatenating the new keys and values onto the cache and cropping
them off again, building the causal mask, recording hidden states. Here each layer's keys and values
live in one buffer (B, H_kv, P + S, d): the first step writes all P + S rows, every later step
overwrites only the last S in place; the rotary tables and the suffix's mask are built once per chunk,
and only the requested layers' suffix rows are kept. The layers' own projections and MLPs do the math, with
their norms' weights; only the attention glue is here (``rotate``, ``rms_norm``: the same results in
fewer ops).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from transformers import LlamaModel
from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaRMSNorm


def rotary_tables(cos: torch.Tensor, sin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """transformers' rotary tables (1, T, d) -> (1, 1, T, d) for ``rotate``: the sign of
    ``rotate_half`` moved into the sine table, so each rotation is a roll and two products."""
    half = sin.shape[-1] // 2
    return cos[:, None], torch.cat([-sin[..., :half], sin[..., half:]], dim=-1)[:, None]


def rotate(x: torch.Tensor, cos: torch.Tensor, signed_sin: torch.Tensor) -> torch.Tensor:
    """(B, H, T, d) rotated as transformers' ``apply_rotary_pos_emb`` does, x cos + rotate_half(x) sin,
    with rotate_half(x) sin = roll(x, d/2) signed_sin (exact: only signs move); one tensor at a time, as
    queries and keys can cover different rows here."""
    return torch.addcmul(x * cos, x.roll(x.shape[-1] // 2, dims=-1), signed_sin)


def rms_norm(norm: LlamaRMSNorm, x: torch.Tensor) -> torch.Tensor:
    """``LlamaRMSNorm``'s own arithmetic (the same bits) without its module call and dtype round trips,
    which cost more than the math on a few tokens; faster here than ``F.rms_norm``, a composite on CPU."""
    x32 = x.float()
    return norm.weight * (x32 * torch.rsqrt(x32.square().mean(-1, keepdim=True) + norm.variance_epsilon)).to(x.dtype)


class PrefixCache:
    """The key/value buffers of one action chunk: ``prefill`` runs [prefix | suffix] (B, P + S, D),
    ``step`` a new suffix (B, S, D); both return the suffix rows (B, S, D) after each of ``layers``
    (1-based; layer L's RMS-normed, as ``LlamaModel``'s last hidden state).

    No layer above the highest of ``layers`` runs, and in that one the prefix rows only give their keys
    and values (nothing reads their outputs).
    """

    def __init__(self, llm: LlamaModel, layers: list[int], prefix_length: int, suffix_length: int) -> None:
        self.llm, self.layers, self.depth = llm, layers, max(layers)
        self.decoder_layers: list[LlamaDecoderLayer] = list(llm.layers[: self.depth])
        self.prefix_length, self.suffix_length = prefix_length, suffix_length
        self.keys: list[torch.Tensor] = []
        self.values: list[torch.Tensor] = []

    def _setup(self, sequence: torch.Tensor) -> None:
        """Buffers, rotary tables and the suffix mask for a (B, P + S, D) sequence."""
        batch, length, _ = sequence.shape
        positions = torch.arange(length, device=sequence.device)
        cos, sin = self.llm.rotary_emb(sequence, positions[None])  # 1 T d
        self.cos, self.sin = rotary_tables(cos, sin)  # 1 1 T d
        self.suffix_cos, self.suffix_sin = self.cos[:, :, self.prefix_length :], self.sin[:, :, self.prefix_length :]
        # Suffix row i (position P + i) sees the prefix and suffix rows up to itself; an additive mask,
        # which SDPA takes without converting it per call.
        visible = positions[None] <= positions[self.prefix_length :, None]  # S T
        self.suffix_mask = torch.zeros(visible.shape, dtype=sequence.dtype, device=sequence.device).masked_fill(~visible, float("-inf"))
        attn = self.decoder_layers[0].self_attn
        kv_heads = self.llm.config.num_key_value_heads
        shape = (batch, kv_heads, length, attn.head_dim)
        self.keys = [sequence.new_empty(shape) for _ in range(self.depth)]
        self.values = [sequence.new_empty(shape) for _ in range(self.depth)]

    def _layer(self, index: int, hidden: torch.Tensor, start: int, rows: int, queries: int, mask: torch.Tensor | None) -> torch.Tensor:
        """Decoder layer ``index`` (0-based) over ``rows`` tokens of the sequence from ``start``, (B, rows, D)
        flattened to (B rows, D) (each projection one plain matrix product): their keys and values into
        the buffers; (B queries, D): the last ``queries`` rows' outputs, attending with ``mask`` (None:
        causal over the whole sequence)."""
        layer = self.decoder_layers[index]
        attn = layer.self_attn
        keys, values = self.keys[index], self.values[index]
        batch = len(keys)
        normed = rms_norm(layer.input_layernorm, hidden)
        cos, sin = (self.cos, self.sin) if rows == keys.shape[2] else (self.suffix_cos, self.suffix_sin)
        keys.narrow(2, start, rows).copy_(rotate(attn.k_proj(normed).view(batch, rows, -1, attn.head_dim).transpose(1, 2), cos, sin))
        values.narrow(2, start, rows).copy_(attn.v_proj(normed).view(batch, rows, -1, attn.head_dim).transpose(1, 2))
        if queries < rows:  # the top layer's prefix rows: keys and values only
            hidden, normed = (rearrange(t, "(b t) d -> b t d", b=batch)[:, -queries:].flatten(0, 1) for t in (hidden, normed))
            cos, sin = self.suffix_cos, self.suffix_sin
        query = rotate(attn.q_proj(normed).view(batch, queries, -1, attn.head_dim).transpose(1, 2), cos, sin)  # B H Q d
        out = F.scaled_dot_product_attention(query, keys, values, attn_mask=mask, is_causal=mask is None, scale=attn.scaling,
                                             enable_gqa=attn.num_key_value_groups > 1)  # B H Q d
        hidden = hidden + attn.o_proj(out.transpose(1, 2).reshape(batch * queries, -1))
        return hidden + layer.mlp(rms_norm(layer.post_attention_layernorm, hidden))

    def _run(self, hidden: torch.Tensor, start: int) -> list[torch.Tensor]:
        """(B, T, D) rows from ``start`` through the layers -> the suffix rows (B, S, D) after each of
        ``layers``. The buffers always end with these rows, so attention reads them whole."""
        (batch, rows, width), suffix, outputs = hidden.shape, self.suffix_length, {}
        hidden = hidden.flatten(0, 1)
        for index in range(self.depth):
            queries = suffix if index + 1 == self.depth else rows
            hidden = self._layer(index, hidden, start, rows, queries, self.suffix_mask if queries == suffix else None)
            if index + 1 in self.layers:
                outputs[index + 1] = hidden.view(batch, -1, width)[:, -suffix:]
        if self.depth == self.llm.config.num_hidden_layers:
            outputs[self.depth] = self.llm.norm(outputs[self.depth])
        return [outputs[layer] for layer in self.layers]

    @torch.no_grad()
    def prefill(self, sequence: torch.Tensor) -> list[torch.Tensor]:
        """The first step: (B, P + S, D) -> the suffix rows (B, S, D) after each of ``layers``."""
        if sequence.shape[1] != self.prefix_length + self.suffix_length:
            raise ValueError(f"prefill takes P + S = {self.prefix_length + self.suffix_length} tokens, got {sequence.shape[1]}")
        self._setup(sequence)
        return self._run(sequence, 0)

    @torch.no_grad()
    def step(self, suffix: torch.Tensor) -> list[torch.Tensor]:
        """A later step: (B, S, D) against the prefilled prefix -> (B, S, D) after each of ``layers``."""
        if not self.keys:
            raise RuntimeError("PrefixCache.step before prefill")
        return self._run(suffix, self.prefix_length)
