"""Denoising against a fixed prefix: a LLaMA's decoder layers run once over [prefix | suffix], keeping
every layer's keys and values, then over the S suffix tokens alone at each later DDIM step (METHOD.md,
"Layer-wise temporal action model"; attention is causal, so the prefix's keys and values do not depend
on the suffix).

Why not transformers' ``DynamicCache`` through ``LlamaModel.forward``: on the CPU preset (8 layers of
width 128, 201 prefix tokens, S = 5) a 4-step chunk that way cost 2.05 full forwards, each 5-token
suffix pass about a third of a 206-token one, most of it per-layer overhead: concatenating the new keys
and values onto the cache and cropping them off again, building the causal mask and rotary tables,
recording every layer's hidden states. Here the first step keeps each layer's keys and values
(B, H_kv, P + S, d) as computed, every later step overwrites their last S rows in place; rotary tables
and the suffix's mask are built once per chunk, and only the action layers' suffix rows are kept.

The layers' own projection and MLP modules do the math (LoRA included), with their norms' weights; the
glue is attention (``scaled_dot_product_attention``), ``rotate`` and ``rms_norm``: transformers'
arithmetic in fewer small ops, which on a few tokens cost more than the math.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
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
    """``LlamaRMSNorm``'s own arithmetic (the same bits) without its module call and dtype round trips;
    faster here than ``F.rms_norm``, a composite of more ops on CPU."""
    x32 = x.float()
    return norm.weight * (x32 * torch.rsqrt(x32.square().mean(-1, keepdim=True) + norm.variance_epsilon)).to(x.dtype)


class _Layer(NamedTuple):
    """One decoder layer's modules and sizes, looked up once (module attribute lookups add up over
    ~30 calls a layer and step)."""

    input_norm: LlamaRMSNorm
    q_proj: nn.Module
    k_proj: nn.Module
    v_proj: nn.Module
    o_proj: nn.Module
    post_norm: LlamaRMSNorm
    mlp: nn.Module
    head_dim: int
    scaling: float
    gqa: dict  # fewer key/value heads than query heads: SDPA's enable_gqa (torch >= 2.5); else nothing

    @classmethod
    def of(cls, layer: LlamaDecoderLayer) -> _Layer:
        attn = layer.self_attn
        return cls(layer.input_layernorm, attn.q_proj, attn.k_proj, attn.v_proj, attn.o_proj, layer.post_attention_layernorm,
                   layer.mlp, attn.head_dim, attn.scaling, {"enable_gqa": True} if attn.num_key_value_groups > 1 else {})


class PrefixCache:
    """The keys and values of one action chunk: ``prefill`` runs [prefix | suffix] (B, P + S, D),
    ``step`` a new suffix (B, S, D); both return the suffix rows (B, S, D) after each of ``layers``
    (1-based; layer L's RMS-normed, as ``LlamaModel``'s last hidden state).

    No layer above the highest of ``layers`` runs, and in that one the prefix rows only give their keys
    and values (nothing reads their outputs).
    """

    def __init__(self, llm: LlamaModel, layers: list[int], prefix_length: int, suffix_length: int) -> None:
        self.llm, self.layers, self.depth = llm, layers, max(layers)
        self.decoder_layers = [_Layer.of(layer) for layer in llm.layers[: self.depth]]
        self.prefix_length, self.suffix_length = prefix_length, suffix_length
        self.keys: list[torch.Tensor] = []  # per layer B H_kv (P + S) d, after rotation
        self.values: list[torch.Tensor] = []

    def _tables(self, sequence: torch.Tensor) -> None:
        """Rotary tables and the suffix's mask for a (B, P + S, D) sequence."""
        positions = torch.arange(sequence.shape[1], device=sequence.device)
        self.cos, self.sin = rotary_tables(*self.llm.rotary_emb(sequence, positions[None]))  # 1 1 T d
        self.suffix_cos, self.suffix_sin = self.cos[:, :, self.prefix_length :], self.sin[:, :, self.prefix_length :]
        # Suffix row i (position P + i) sees the prefix and the suffix up to itself; an additive mask,
        # which SDPA takes without converting it at every call.
        visible = positions[None] <= positions[self.prefix_length :, None]  # S T
        self.suffix_mask = torch.zeros(visible.shape, dtype=sequence.dtype, device=sequence.device).masked_fill(~visible, float("-inf"))

    def _layer(self, index: int, hidden: torch.Tensor, start: int, rows: int, queries: int) -> torch.Tensor:
        """Decoder layer ``index`` (0-based) over ``rows`` tokens of the sequence from ``start`` (0: the
        whole sequence, whose keys and values it keeps; P: the suffix, whose rows it overwrites), (B, rows, D)
        flattened to (B rows, D) so that each projection is one plain matrix product -> (B queries, D): the
        last ``queries`` rows' outputs."""
        layer = self.decoder_layers[index]
        batch = len(hidden) // rows
        normed = rms_norm(layer.input_norm, hidden)
        cos, sin = (self.cos, self.sin) if start == 0 else (self.suffix_cos, self.suffix_sin)
        key = rotate(layer.k_proj(normed).view(batch, rows, -1, layer.head_dim).transpose(1, 2), cos, sin)  # B H_kv rows d
        value = layer.v_proj(normed).view(batch, rows, -1, layer.head_dim).transpose(1, 2)
        if start == 0:
            self.keys[index], self.values[index] = key, value
        else:
            self.keys[index].narrow(2, start, rows).copy_(key)
            self.values[index].narrow(2, start, rows).copy_(value)
        if queries < rows:  # the top layer's prefix rows: keys and values only
            hidden, normed = (t.view(batch, rows, -1)[:, -queries:].reshape(batch * queries, -1) for t in (hidden, normed))
            cos, sin = self.suffix_cos, self.suffix_sin
        query = rotate(layer.q_proj(normed).view(batch, queries, -1, layer.head_dim).transpose(1, 2), cos, sin)  # B H Q d
        causal = queries == rows == self.keys[index].shape[2]  # the whole sequence: SDPA's own causal mask
        out = F.scaled_dot_product_attention(query, self.keys[index], self.values[index], attn_mask=None if causal else self.suffix_mask,
                                             is_causal=causal, scale=layer.scaling, **layer.gqa)  # B H Q d
        hidden = hidden + layer.o_proj(out.transpose(1, 2).reshape(batch * queries, -1))
        return hidden + layer.mlp(rms_norm(layer.post_norm, hidden))

    def _run(self, hidden: torch.Tensor, start: int) -> list[torch.Tensor]:
        """(B, T, D) from position ``start`` through the layers -> the suffix rows (B, S, D) after each of
        ``layers``."""
        (batch, rows, width), suffix, outputs = hidden.shape, self.suffix_length, {}
        hidden = hidden.flatten(0, 1)
        for index in range(self.depth):
            hidden = self._layer(index, hidden, start, rows, suffix if index + 1 == self.depth else rows)
            if index + 1 in self.layers:
                outputs[index + 1] = hidden.view(batch, -1, width)[:, -suffix:]
        if self.depth == self.llm.config.num_hidden_layers:
            outputs[self.depth] = rms_norm(self.llm.norm, outputs[self.depth])
        return [outputs[layer] for layer in self.layers]

    @torch.no_grad()
    def prefill(self, sequence: torch.Tensor) -> list[torch.Tensor]:
        """The first step: (B, P + S, D) -> the suffix rows (B, S, D) after each of ``layers``."""
        if sequence.shape[1] != self.prefix_length + self.suffix_length:
            raise ValueError(f"prefill takes P + S = {self.prefix_length + self.suffix_length} tokens, got {sequence.shape[1]}")
        self._tables(sequence)
        self.keys, self.values = [None] * self.depth, [None] * self.depth
        return self._run(sequence, 0)

    @torch.no_grad()
    def step(self, suffix: torch.Tensor) -> list[torch.Tensor]:
        """A later step: (B, S, D) against the prefilled prefix -> (B, S, D) after each of ``layers``."""
        if not self.keys:
            raise RuntimeError("PrefixCache.step before prefill")
        return self._run(suffix, self.prefix_length)
