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

A 5-token pass is then mostly small ops and weight reads, not math, so each layer's matrices are also
kept fused and transposed across chunks (``DecoderLayers``): one (D, (H + 2 H_kv) d) matrix for the
query, key and value projections and one (D, 2 I) for gate and up, each with the preceding RMSNorm's
weight folded into its rows, and the output and down projections, whose products add onto the residual
stream in the same call (``addmm``); queries and keys rotate in one call. On CPU a plain product with a
transposed copy beats ``F.linear`` (5.4 against 8.4 us for (5, 128) x (128, 384)), one product for q, k
and v beats three (139 against 155 us at 206 rows), and a layer is ~35 torch calls instead of ~49. Building the copies takes ~7 ms for the CPU
preset's 8 layers, more than a chunk saves, hence keeping them, and rebuilding them when the layers'
modules or parameters change (checked in ~60 us a chunk). A decoder of more than
``FUSE_MAX_PARAMETERS`` gets none (a copy of LLaMA-2 7B's would add 13 GB, for products that are
math-bound there); projections that are not plain bias-free ``nn.Linear`` (peft's LoRA modules) run as
their modules, the norm's weight applied first.

The glue is attention (``scaled_dot_product_attention``), ``rotate`` and ``normalize``: transformers'
arithmetic in fewer small ops, which on a few tokens cost more than the math. Measured on the CPU
preset with 1 thread beside a background job (``benchmarks/rollout.py --chunk-only``), a 4-step chunk
cost 1.46-1.56 full forwards before these changes and 1.20-1.27 after; timed in one process, 1.45
before, 1.32 with the fused copies, 1.23 with ``LayerwiseActionModel.sample`` also in inference mode (a
full forward in inference mode took 0.93-0.99 of one under ``no_grad``).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from transformers import LlamaModel
from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaMLP

# Decoders whose layers up to the top action layer hold at most this many parameters get fused copies
# (the CPU preset's 8 layers: 2.1M).
FUSE_MAX_PARAMETERS = 2**24


def rotary_tables(cos: torch.Tensor, sin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """transformers' rotary tables (1, T, d) -> (1, 1, T, d) for ``rotate``: the sign of
    ``rotate_half`` moved into the sine table, so each rotation is a roll and two products."""
    half = sin.shape[-1] // 2
    return cos[:, None], torch.cat([-sin[..., :half], sin[..., half:]], dim=-1)[:, None]


def rotate(x: torch.Tensor, cos: torch.Tensor, signed_sin: torch.Tensor) -> torch.Tensor:
    """(B, H, T, d) rotated as transformers' ``apply_rotary_pos_emb`` does, x cos + rotate_half(x) sin,
    with rotate_half(x) sin = roll(x, d/2) signed_sin (exact: only signs move)."""
    return torch.addcmul(x * cos, x.roll(x.shape[-1] // 2, dims=-1), signed_sin)


def normalize(x: torch.Tensor, eps: float) -> torch.Tensor:
    """``LlamaRMSNorm``'s arithmetic (in float32) without its weight, which is folded into the next
    matrix product or applied by the module path. Float32 inputs skip the two no-op casts (2 us a call);
    this beat ``F.rms_norm`` (a composite of ~10 ops on CPU) by 3% of a chunk."""
    x32 = x if x.dtype == torch.float32 else x.float()
    normalized = x32 * x32.square().mean(-1, keepdim=True).add_(eps).rsqrt_()
    return normalized if normalized.dtype == x.dtype else normalized.to(x.dtype)


def _bias_free_linears(*modules: nn.Module) -> bool:
    """Whether ``modules`` are plain bias-free ``nn.Linear`` (not a subclass or peft's LoRA wrapper), so
    that their weights alone give their outputs."""
    return all(type(m) is nn.Linear and m.bias is None for m in modules)


def _fused_transposed(linears: list[nn.Linear], norm_weight: torch.Tensor | None = None) -> torch.Tensor:
    """The linears' weights stacked (out_1 + out_2 + ..., in), times ``norm_weight`` over ``in``,
    transposed to a contiguous (in, out_1 + ...) matrix."""
    weight = torch.cat([m.weight for m in linears]) if len(linears) > 1 else linears[0].weight
    if norm_weight is not None:
        weight = weight * norm_weight
    return weight.t().contiguous()


class _Layer(NamedTuple):
    """One decoder layer as ``PrefixCache`` runs it: its input RMS-normalized without the norm's weight
    goes to ``projections`` -> (B rows, (H + 2 H_kv) d) queries, keys and values;
    ``add_attention_output(attention, residual)`` and ``add_mlp_output(normalized, residual)`` return the
    residual stream plus that sub-layer's output. Fused matrices where ``fuse`` and the modules are plain
    bias-free ``nn.Linear``, else the modules (with the norms' weights applied first)."""

    input_eps: float
    projections: Callable[[torch.Tensor], torch.Tensor]
    add_attention_output: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    post_eps: float
    add_mlp_output: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    heads: int
    kv_heads: int
    head_dim: int
    scaling: float
    gqa: dict  # fewer key/value heads than query heads: SDPA's enable_gqa (torch >= 2.5); else nothing

    @classmethod
    def of(cls, layer: LlamaDecoderLayer, fuse: bool) -> _Layer:
        attn, mlp = layer.self_attn, layer.mlp
        input_norm, post_norm = layer.input_layernorm.weight, layer.post_attention_layernorm.weight
        q, k, v, o = attn.q_proj, attn.k_proj, attn.v_proj, attn.o_proj
        if fuse and _bias_free_linears(q, k, v):
            qkv = _fused_transposed([q, k, v], input_norm)
            projections = lambda x: torch.mm(x, qkv)  # noqa: E731
        else:
            def projections(x: torch.Tensor) -> torch.Tensor:
                x = input_norm * x
                return torch.cat([q(x), k(x), v(x)], dim=-1)
        if fuse and _bias_free_linears(o):
            out = _fused_transposed([o])
            add_attention_output = lambda x, residual: torch.addmm(residual, x, out)  # noqa: E731
        else:
            add_attention_output = lambda x, residual: residual + o(x)  # noqa: E731
        if fuse and type(mlp) is LlamaMLP and _bias_free_linears(mlp.gate_proj, mlp.up_proj, mlp.down_proj):
            gate_up, down, act = _fused_transposed([mlp.gate_proj, mlp.up_proj], post_norm), _fused_transposed([mlp.down_proj]), mlp.act_fn

            def add_mlp_output(x: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
                gate, up = torch.mm(x, gate_up).chunk(2, dim=-1)
                return torch.addmm(residual, act(gate).mul_(up), down)
        else:
            add_mlp_output = lambda x, residual: residual + mlp(post_norm * x)  # noqa: E731
        heads, kv_heads = attn.config.num_attention_heads, attn.config.num_key_value_heads
        return cls(layer.input_layernorm.variance_epsilon, projections, add_attention_output, layer.post_attention_layernorm.variance_epsilon,
                   add_mlp_output, heads, kv_heads, attn.head_dim, attn.scaling, {"enable_gqa": True} if kv_heads < heads else {})


class DecoderLayers:
    """The first ``depth`` decoder layers of an LLM as ``PrefixCache`` runs them, kept across chunks
    (one per model: ``LayerwiseActionModel`` holds one) and rebuilt when the module tree under those
    layers changes (a module replaced, as peft does) or any of its parameters does (its storage or its
    version counter). Weights edited through ``.data``, which bypasses the version counter, are not seen."""

    def __init__(self) -> None:
        self.llm: LlamaModel | None = None
        self.layers: list[_Layer] = []
        self.children: list[tuple[nn.Module, str, nn.Module]] = []  # (parent, name, child) as built from
        self.parameter_states: list[tuple[nn.Parameter, int, int]] = []  # (parameter, data_ptr, version) as built from

    def __getstate__(self) -> dict:
        return {}  # a copied model builds its own: these closures hold the original's tensors

    def __setstate__(self, state: dict) -> None:
        self.__init__()

    def _built_from(self, llm: LlamaModel, depth: int) -> bool:
        # ~60 us a chunk on the CPU preset (a key from ``Module.parameters()`` walks cost ~0.4 ms).
        return (llm is self.llm and len(self.layers) == depth
                and all(parent._modules.get(name) is child for parent, name, child in self.children)
                and all(p.data_ptr() == ptr and p._version == version for p, ptr, version in self.parameter_states))

    @torch.no_grad()
    def of(self, llm: LlamaModel, depth: int) -> list[_Layer]:
        if not self._built_from(llm, depth):
            layers = list(llm.layers[:depth])
            parameters = [p for layer in layers for p in layer.parameters()]
            fuse = sum(p.numel() for p in parameters) <= FUSE_MAX_PARAMETERS
            self.llm, self.layers = llm, [_Layer.of(layer, fuse) for layer in layers]
            self.children = [(llm, "layers", llm.layers)] + [(llm.layers, str(index), layer) for index, layer in enumerate(layers)]
            self.children += [(parent, name, child) for layer in layers for parent in layer.modules() for name, child in parent._modules.items()]
            self.parameter_states = [(p, p.data_ptr(), p._version) for p in parameters]
        return self.layers


class PrefixCache:
    """The keys and values of one action chunk: ``prefill`` runs [prefix | suffix] (B, P + S, D),
    ``step`` a new suffix (B, S, D); both return the suffix rows (B, S, D) after each of ``layers``
    (1-based; layer L's RMS-normed, as ``LlamaModel``'s last hidden state). ``decoder``: the model's
    ``DecoderLayers`` (None: built for this chunk alone).

    No layer above the highest of ``layers`` runs, and in that one the prefix rows only give their keys
    and values (their queries come out of the same matrix product, unused; nothing reads their outputs).
    """

    def __init__(self, llm: LlamaModel, layers: list[int], prefix_length: int, suffix_length: int,
                 decoder: DecoderLayers | None = None) -> None:
        self.llm, self.layers, self.depth = llm, layers, max(layers)
        self.decoder_layers = (decoder or DecoderLayers()).of(llm, self.depth)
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
        batch, heads = len(hidden) // rows, layer.heads
        cos, sin = (self.cos, self.sin) if start == 0 else (self.suffix_cos, self.suffix_sin)
        projected = layer.projections(normalize(hidden, layer.input_eps)).view(batch, rows, -1, layer.head_dim).transpose(1, 2)
        rotated = rotate(projected[:, : heads + layer.kv_heads], cos, sin)  # B (H + H_kv) rows d: queries, keys
        query, key, value = rotated[:, :heads], rotated[:, heads:], projected[:, heads + layer.kv_heads :]
        if start == 0:
            self.keys[index], self.values[index] = key, value
        else:
            self.keys[index].narrow(2, start, rows).copy_(key)
            self.values[index].narrow(2, start, rows).copy_(value)
        if queries < rows:  # the top layer's prefix rows: keys and values only, their queries dropped
            hidden, query = hidden.view(batch, rows, -1)[:, -queries:].reshape(batch * queries, -1), query[:, :, -queries:]
        causal = queries == rows == self.keys[index].shape[2]  # the whole sequence: SDPA's own causal mask
        out = F.scaled_dot_product_attention(query, self.keys[index], self.values[index], attn_mask=None if causal else self.suffix_mask,
                                             is_causal=causal, scale=layer.scaling, **layer.gqa)  # B H Q d
        hidden = layer.add_attention_output(out.transpose(1, 2).reshape(batch * queries, -1), hidden)
        return layer.add_mlp_output(normalize(hidden, layer.post_eps), hidden)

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
            norm = self.llm.norm
            outputs[self.depth] = norm.weight * normalize(outputs[self.depth], norm.variance_epsilon)
        return [outputs[layer] for layer in self.layers]

    @torch.inference_mode()
    def prefill(self, sequence: torch.Tensor) -> list[torch.Tensor]:
        """The first step: (B, P + S, D) -> the suffix rows (B, S, D) after each of ``layers``."""
        if sequence.shape[1] != self.prefix_length + self.suffix_length:
            raise ValueError(f"prefill takes P + S = {self.prefix_length + self.suffix_length} tokens, got {sequence.shape[1]}")
        self._tables(sequence)
        self.keys, self.values = [None] * self.depth, [None] * self.depth
        return self._run(sequence, 0)

    @torch.inference_mode()
    def step(self, suffix: torch.Tensor) -> list[torch.Tensor]:
        """A later step: (B, S, D) against the prefilled prefix -> (B, S, D) after each of ``layers``."""
        if not self.keys:
            raise RuntimeError("PrefixCache.step before prefill")
        return self._run(suffix, self.prefix_length)
