"""The LLM backbone of the layer-wise VLA: a LLaMA decoder from transformers, and its tokenizer.

CPU default: a small LLaMA built from a config, with a byte-level tokenizer that needs no files.
Paper: LLaMA-2 7B (or a Prismatic VLM's LLM) from a local directory written by ``save_pretrained``,
with its tokenizer beside it. Nothing is ever downloaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from peft import LoraConfig, inject_adapter_in_model
from transformers import AutoTokenizer, LlamaConfig, LlamaModel

WEIGHT_PATTERNS = ("*.safetensors", "*.bin", "*.safetensors.index.json", "*.bin.index.json")
TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model", "vocab.json")
LLM_LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj"]


@dataclass(frozen=True)
class LLMConfig:
    """The VLA's LLM (``model.init_args.llm`` in a config).

    Args:
        pretrained_path: a local LLaMA directory (``save_pretrained``; weights and tokenizer); None builds
            a fresh LLaMA of ``layers`` x ``width`` with ``heads`` (``intermediate``: 4 x width when None)
            and the byte tokenizer.
        lora_rank: LoRA on the LLM's attention (0: full fine-tuning, the paper's).
        max_instruction_tokens: the instruction context: every instruction is padded to it; a longer one
            is an error.
    """

    pretrained_path: str | None = None
    layers: int = 8
    width: int = 256
    heads: int = 4
    intermediate: int | None = None
    lora_rank: int = 0
    max_instruction_tokens: int = 72


class ByteTokenizer:
    """UTF-8 bytes as token ids 3..258 after pad 0, bos 1, eos 2: any instruction, no vocabulary file."""

    pad_token_id, bos_token_id, eos_token_id = 0, 1, 2
    vocab_size = 259

    def encode(self, text: str) -> list[int]:
        return [self.bos_token_id, *(b + 3 for b in text.encode("utf-8")), self.eos_token_id]


class InstructionTokenizer:
    """Instructions -> fixed-length token ids (B, max_tokens), right-padded with the pad token.

    Every sequence has the same length, so no attention mask is needed: padding is deterministic
    content the later tokens attend to alike in training and at inference, and batches of mixed
    tasks line up (which also lets every sample share one prefix length for the key/value cache).
    """

    def __init__(self, tokenizer, max_tokens: int) -> None:
        if max_tokens < 1:
            raise ValueError(f"llm.max_instruction_tokens must be >= 1, got {max_tokens}")
        self.tokenizer, self.max_tokens = tokenizer, max_tokens
        pad = getattr(tokenizer, "pad_token_id", None)
        self.pad_id = pad if pad is not None else tokenizer.eos_token_id
        self._cache: dict[str, list[int]] = {}

    def ids(self, text: str) -> list[int]:
        if text not in self._cache:
            ids = list(self.tokenizer.encode(text))
            if len(ids) > self.max_tokens:
                raise ValueError(
                    f"instruction {text!r} has {len(ids)} tokens, longer than llm.max_instruction_tokens={self.max_tokens}; "
                    "raise llm.max_instruction_tokens or shorten the instruction"
                )
            self._cache[text] = ids + [self.pad_id] * (self.max_tokens - len(ids))
        return self._cache[text]

    def __call__(self, texts: list[str], device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.tensor([self.ids(t) for t in texts], dtype=torch.long, device=device)


def _check_pretrained_dir(path: Path) -> None:
    if not path.is_dir() or not (path / "config.json").is_file():
        raise ValueError(f"pretrained_path {str(path)!r} must be a directory written by save_pretrained (with config.json)")
    if not any(any(path.glob(p)) for p in WEIGHT_PATTERNS):
        raise ValueError(f"pretrained_path {str(path)!r} has no weights ({', '.join(WEIGHT_PATTERNS)})")
    if not any((path / f).is_file() for f in TOKENIZER_FILES):
        raise ValueError(f"pretrained_path {str(path)!r} has no tokenizer (one of {', '.join(TOKENIZER_FILES)})")


def build_llm(
    pretrained_path: str | None,
    num_layers: int,
    width: int,
    num_heads: int,
    intermediate_size: int | None,
    max_positions: int,
) -> tuple[LlamaModel, object]:
    """(LlamaModel, tokenizer): from ``pretrained_path`` (a LlamaModel or LlamaForCausalLM directory; its
    architecture wins over the size arguments), or a fresh model of the given size with ByteTokenizer."""
    if pretrained_path is not None:
        path = Path(pretrained_path)
        _check_pretrained_dir(path)
        llm = LlamaModel.from_pretrained(path)
        tokenizer = AutoTokenizer.from_pretrained(path)
        return llm, tokenizer
    if width % num_heads:
        raise ValueError(f"llm.width={width} must be a multiple of llm.heads={num_heads}")
    config = LlamaConfig(
        vocab_size=ByteTokenizer.vocab_size,
        hidden_size=width,
        intermediate_size=intermediate_size or 4 * width,
        num_hidden_layers=num_layers,
        num_attention_heads=num_heads,
        num_key_value_heads=num_heads,
        max_position_embeddings=max_positions,
        pad_token_id=ByteTokenizer.pad_token_id,
        bos_token_id=ByteTokenizer.bos_token_id,
        eos_token_id=ByteTokenizer.eos_token_id,
    )
    return LlamaModel(config), ByteTokenizer()


def add_llm_lora(llm: LlamaModel, rank: int, alpha: float | None = None, dropout: float = 0.0) -> LlamaModel:
    """LoRA on the attention projections of every decoder layer (peft, in place); freezes the rest."""
    if rank < 1:
        raise ValueError(f"llm.lora_rank must be >= 1 to add LoRA, got {rank}")
    config = LoraConfig(r=rank, lora_alpha=alpha if alpha is not None else 2 * rank, lora_dropout=dropout,
                        target_modules=LLM_LORA_TARGETS)
    llm = inject_adapter_in_model(config, llm)
    for name, param in llm.named_parameters():
        param.requires_grad_("lora_" in name)
    return llm
