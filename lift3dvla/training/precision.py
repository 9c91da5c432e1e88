"""Training precision on CPU: whether this CPU runs bfloat16 natively, and a precision plugin that
trains in bf16-mixed where it does and in float32 elsewhere, saying which it chose.

``bf16-mixed`` (Lightning's ``torch.autocast``) keeps weights, optimiser state and gradients in float32
and runs matmuls and convolutions in bfloat16; our losses (per-group Chamfer, the policies' MSE) run in
float32 with autocast off (``lift3dvla.geometry.chamfer_l2``, ``lift3dvla.models.heads.masked_mse``), so
a bf16-trained checkpoint holds float32 weights like any other and evaluates the same way. On a CPU with
AMX-BF16 or AVX512-BF16, forward + backward of ViT blocks at batch 32 x 129 tokens on one thread took
990 vs 713 ms (ViT-tiny, 6 blocks: 1.4x) and 7.3 vs 2.85 s (ViT-small, 12 blocks: 2.6x), fp32 vs bf16
(issue #15). Without those instructions oneDNN emulates bfloat16 and the same step is slower than
float32, so a preset that is to run anywhere asks for ``Bf16WhereSupported``, not for ``bf16-mixed``.

Attention stays in float32 (``Fp32Attention``): PyTorch's CPU flash attention is faster in bfloat16
forward but 2-3x slower backward (fwd + bwd at batch 32, 129 tokens: 8 heads of 24, GC-MAE's decoders,
165 ms in bf16 against 52 ms in fp32; 3 heads of 64, the ViT-tiny encoder, 83 against 35 ms). A GC-MAE
step of the CPU preset's model (batch 32, one thread, AMX) took 1.50 s in fp32, 1.42 s in plain
bf16-mixed and 0.90 s with attention in fp32 (1.7x); the matmuls around attention (QKV, projections,
MLPs) keep bf16, 3-4x faster than fp32 with AMX.

    trainer:
      plugins:
        - class_path: lift3dvla.training.precision.Bf16WhereSupported

A plugin, not a value of ``trainer.precision``: that field's type is Lightning's list of precision
names, so a new name would not parse, and a top-level option of our own would have to be taught to
every LightningCLI that parses presets (the sweeps' override check among them); a plugin parses in any.
``--trainer.precision bf16-mixed`` still works as in any Lightning project (bf16 whatever the CPU, bf16
attention).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from lightning.pytorch.plugins.precision import MixedPrecision
from lightning.pytorch.utilities import rank_zero_info
from torch.overrides import TorchFunctionMode

# x86: AMX-BF16 (Intel Sapphire Rapids and later), AVX512-BF16 (Cooper Lake, AMD Zen 4 and later);
# aarch64: the BF16 extension (Armv8.6-A: Graviton 3, Neoverse V1/N2).
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16", "bf16")


class Bf16Support(NamedTuple):
    """native: whether this CPU has bfloat16 instructions; reason: what that was read from (for the log)."""

    native: bool
    reason: str


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str] | None:
    """The feature flags the kernel reports for the first CPU (x86 ``flags``, aarch64 ``Features``);
    None where the file cannot be read (not Linux)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return set(value.split())
    return set()


def cpu_bf16_support(flags: set[str] | None = None, capability: str | None = None) -> Bf16Support:
    """Whether bf16-mixed pays off on this CPU: one of ``BF16_CPU_FLAGS`` in /proc/cpuinfo. ATen's
    vector capability (``torch.backends.cpu.get_cpu_capability()``: DEFAULT, AVX2, AVX512, ...) does
    not tell bf16 apart (AVX512 CPUs with and without AVX512-BF16 both say AVX512): it goes in the reason.
    ``flags`` and ``capability`` default to this machine's."""
    flags = cpu_flags() if flags is None else flags
    capability = torch.backends.cpu.get_cpu_capability() if capability is None else capability
    if flags is None:
        return Bf16Support(False, f"no /proc/cpuinfo to read bf16 flags from; ATen CPU capability {capability}")
    found = [flag for flag in BF16_CPU_FLAGS if flag in flags]
    if found:
        return Bf16Support(True, f"CPU flags {', '.join(found)}; ATen CPU capability {capability}")
    return Bf16Support(False, f"CPU flags have none of {', '.join(BF16_CPU_FLAGS)}; ATen CPU capability {capability}")


class Fp32Attention(TorchFunctionMode):
    """Inside CPU autocast, ``F.scaled_dot_product_attention`` runs in float32 with autocast off (its
    output cast back to the autocast dtype, what the next bf16 matmul reads); every other call passes
    through. Catches timm's and transformers' attention alike, since both call that function.
    ``calls`` counts the attention calls it ran in float32."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is not F.scaled_dot_product_attention or not torch.is_autocast_enabled("cpu"):
            return func(*args, **kwargs)
        self.calls += 1
        args, kwargs = [_float32(a) for a in args], {k: _float32(v) for k, v in kwargs.items()}
        with torch.autocast("cpu", enabled=False):
            out = func(*args, **kwargs)
        return out.to(torch.get_autocast_dtype("cpu"))


def _float32(x):
    return x.float() if isinstance(x, torch.Tensor) and x.is_floating_point() else x


@contextlib.contextmanager
def cpu_bf16_autocast() -> Iterator[Fp32Attention]:
    """bf16-mixed as ``Bf16WhereSupported`` runs it: CPU autocast to bfloat16 (without its weight-cast
    cache, as Lightning's), attention in float32."""
    with torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False), Fp32Attention() as attention:
        yield attention


class Bf16WhereSupported(MixedPrecision):
    """Lightning precision plugin: ``bf16-mixed`` (attention in float32, ``cpu_bf16_autocast``) on a
    CPU with native bfloat16 (``cpu_bf16_support``), ``32-true`` elsewhere; ``force``: bf16-mixed on
    any CPU. The choice is made once, when the plugin is built (before the Trainer), is logged with its
    reason, and is what ``trainer.precision`` reports.

    For CPU training (``accelerator: cpu``); GPU presets name ``precision: bf16-mixed`` themselves.
    """

    def __init__(self, force: bool = False) -> None:
        super().__init__("bf16-mixed", "cpu")
        self.support = cpu_bf16_support()
        if not (self.support.native or force):
            self.precision = "32-true"
        forced = " (forced)" if force and not self.support.native else ""
        rank_zero_info(f"Bf16WhereSupported: training in {self.precision}{forced} ({self.support.reason})")

    @contextlib.contextmanager
    def forward_context(self) -> Iterator[None]:
        with contextlib.nullcontext() if self.precision == "32-true" else cpu_bf16_autocast():
            yield
