"""Training throughput: the real fit loop on a real store against the bare model step, in float32 and
in bf16-mixed.

    python benchmarks/train.py --stage gcmae|vla [--data DIR --tasks reach] [--steps 30] [--batch 32] [--threads 1]
    python benchmarks/train.py --stage gcmae --backbone vit_small_patch16_224 --depth 12   # a larger CPU encoder

``samples_per_s``: Lightning's fit loop (DataLoader over the zarr store, grouping in its workers,
logging to TensorBoard), the median batch after warm-up. ``bare_samples_per_s``: the same model's
optimiser step (forward, backward, AdamW) on in-memory batches (GC-MAE: pre-grouped clouds; VLA:
dataset items, the frozen encoder's forward included), one run right after each fit batch, so the two
alternate (``StepTimer``). ``ratio`` is the share of the fit loop's time the model step itself takes. Without ``--data`` a small store is collected first (two tasks for ``vla``).

The same in bf16-mixed as ``lift3dvla.training.precision.Bf16WhereSupported`` runs it (CPU autocast,
attention in fp32): ``bf16_bare_step_ms`` beside ``bare_step_ms`` (medians), measured in alternation
(an fp32 step, a bf16 step, ...) so that a machine busy with other work slows both alike, and
``bf16_speedup``, their ratio; ``plain_bf16_bare_step_ms``: Lightning's own ``bf16-mixed`` (attention in
bf16 too, slower backward on CPU), in the same alternation; ``bf16_samples_per_s`` and
``bf16_fit_speedup`` for the fit loop (the two fits run one after the other). ``bf16_native``: whether
this CPU has bf16 instructions (AMX-BF16, AVX512-BF16); without them bf16 is emulated and slower, and
the bf16 runs are skipped (their fields null) unless ``--bf16 on``: emulated, they took over ten
minutes at the defaults on a 2-core AVX2 machine, to show what ``Bf16WhereSupported`` avoids there.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch
from lightning.pytorch import Callback, Trainer
from lightning.pytorch.loggers import TensorBoardLogger

sys.path.insert(0, os.path.dirname(__file__))
from common import interleaved_median_ms, preset_model_args, report  # noqa: E402

from lift3dvla.data import ActionChunkDataModule, GeometryDataModule  # noqa: E402
from lift3dvla.models import LiftedPointEncoder  # noqa: E402
from lift3dvla.training import GCMAE, LayerwiseVLA  # noqa: E402
from lift3dvla.training.precision import Bf16WhereSupported, cpu_bf16_autocast, cpu_bf16_support  # noqa: E402

# bare-step precisions: what each runs its forward under
CONTEXTS = {
    "fp32": contextlib.nullcontext,
    "bf16": cpu_bf16_autocast,
    "plain_bf16": lambda: torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False),
}


def collect_store(out: str, tasks: str) -> None:
    cmd = [sys.executable, "-m", "lift3dvla.cli", "collect", "--tasks", tasks, "--episodes", "4", "--out", out, "--no-rgb", "--no-progress"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


ENCODER: dict = {}  # --backbone / --depth: the GC-MAE encoder's (default: the CPU preset's)


def build_module(stage: str, datamodule) -> GCMAE | LayerwiseVLA:
    if stage == "gcmae":
        return GCMAE(encoder=LiftedPointEncoder(**ENCODER))
    # The CPU preset on a frozen CPU-size encoder.
    return LayerwiseVLA(**preset_model_args("policy/vla-cpu.yaml", LayerwiseVLA, encoder=LiftedPointEncoder(trainable="none"),
                                            state_dim=datamodule.state_dim, action_dim=datamodule.action_dim))


def build_datamodule(stage: str, data: str, tasks: str, batch: int, workers: int):
    if stage == "gcmae":
        return GeometryDataModule(data, tasks, batch_size=batch, num_workers=workers, val_episodes=0.25)
    return ActionChunkDataModule(data, tasks, batch_size=batch, num_workers=workers, val_episodes=0.25, horizon=4, balance_tasks=True)


def fit_and_bare_samples_per_s(stage: str, datamodule, steps: int, warmup: int, logdir: str, bf16: bool) -> tuple[float, float]:
    """Samples/s of Lightning's fit loop and of the bare step in the same precision, in alternation."""
    torch.manual_seed(0)
    timer = StepTimer(warmup, BareStep(stage, datamodule, "bf16" if bf16 else "fp32"))
    trainer = Trainer(
        accelerator="cpu", devices=1, max_steps=warmup + steps + 1, logger=TensorBoardLogger(logdir, name="bench"),
        log_every_n_steps=10, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        limit_val_batches=0, callbacks=[timer], plugins=[Bf16WhereSupported(force=True)] if bf16 else None,
    )
    trainer.fit(build_module(stage, datamodule), datamodule=datamodule)
    size = timer.batch_size
    return size / statistics.median(timer.fit_ms) * 1000, size / statistics.median(timer.bare_ms) * 1000


class BareStep:
    """One model's optimiser step on a few in-memory batches, its forward under ``CONTEXTS[precision]``."""

    def __init__(self, stage: str, datamodule, precision: str) -> None:
        self.stage, self.precision, self.calls = stage, precision, 0
        self.module = module = build_module(stage, datamodule)
        if stage == "vla":
            module.policy.adopt_data(*datamodule.training_frames(), datamodule.observation_settings(), list(datamodule.tasks))
        self.optimizer = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
        loader = iter(datamodule.train_dataloader())
        self.batches = []
        with torch.no_grad():
            while len(self.batches) < 4:  # a few distinct batches, grouped once, kept in memory
                try:
                    batch = next(loader)
                except StopIteration:
                    loader = iter(datamodule.train_dataloader())
                    continue
                self.batches.append(batch if stage == "vla" else (module.model.group(batch["point_cloud"], batch["next_point_cloud"]), batch["camera_to_world"]))

    def __call__(self) -> int:
        """One step; -> its batch size."""
        batch = self.batches[self.calls % len(self.batches)]
        self.calls += 1
        self.optimizer.zero_grad(set_to_none=True)
        with CONTEXTS[self.precision]():
            if self.stage == "vla":
                loss, size = self.module.policy.compute_loss(batch), len(batch["state"])
            else:
                loss, size = self.module.model.forward_grouped(*batch).loss, len(batch[1])
        loss.backward()
        self.optimizer.step()
        return size


class StepTimer(Callback):
    """Wall time of each training batch after ``warmup`` of them, from one batch's start to the next's
    (data loading included). With ``bare``, one bare step (``BareStep``) runs right after each batch,
    timed apart and left out of the batch's time: fit and bare steps alternate, so that a machine busy
    with other work slows both alike (measured one after the other, their ratio swung by 20% here)."""

    def __init__(self, warmup: int, bare: BareStep | None = None) -> None:
        self.warmup, self.bare = warmup, bare
        self.fit_ms: list[float] = []
        self.bare_ms: list[float] = []
        self.batch_size, self._last, self._bare_s = 0, None, 0.0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        now = time.perf_counter()
        if self._last is not None and trainer.global_step > self.warmup:
            self.fit_ms.append((now - self._last - self._bare_s) * 1000)
        self._last, self._bare_s, self.batch_size = now, 0.0, len(batch["camera_to_world"])

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.bare is not None and trainer.global_step > self.warmup:
            start = time.perf_counter()
            self.bare()
            self._bare_s = time.perf_counter() - start
            self.bare_ms.append(self._bare_s * 1000)


def bare_step_ms(stage: str, datamodule, steps: int, warmup: int, precisions) -> tuple[dict[str, float], int]:
    """Median step time (ms) per precision of ``precisions`` (keys of ``CONTEXTS``), the models stepped in
    turn; the batch size."""
    models = {}
    for precision in precisions:
        torch.manual_seed(0)
        models[precision] = BareStep(stage, datamodule, precision)
    times = interleaved_median_ms(models, repeats=steps, warmup=warmup, alternate=True)
    return times, models["fp32"]()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage", choices=["gcmae", "vla"], default="gcmae")
    parser.add_argument("--data", help="directory of collected stores (default: collect a small one)")
    parser.add_argument("--tasks", default=None, help="default: reach (gcmae), reach,button-press (vla)")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1, help="DataLoader workers of the fit loop")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: torch's); 1 where other work holds the cores, whose "
                             "descheduled threads stall every parallel op (2 threads took 4.5x as long as 1 here)")
    parser.add_argument("--backbone", help="GC-MAE: the encoder's timm ViT (default: the CPU preset's vit_tiny_patch16_224)")
    parser.add_argument("--depth", type=int, help="GC-MAE: the encoder's number of ViT blocks (default: the CPU preset's 6)")
    parser.add_argument("--bf16", choices=["auto", "on", "off"], default="auto",
                        help="measure bf16 too: auto (where this CPU has bf16 instructions; emulated bf16 is slow), on, off")
    args = parser.parse_args()
    native = cpu_bf16_support().native
    bf16 = args.bf16 == "on" or (args.bf16 == "auto" and native)
    ENCODER.update({key: value for key, value in (("backbone", args.backbone), ("depth", args.depth)) if value is not None})
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    tasks = args.tasks or ("reach" if args.stage == "gcmae" else "reach,button-press")
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or os.path.join(tmp, "data")
        if args.data is None:
            collect_store(data, tasks)
        dm = build_datamodule(args.stage, data, tasks, args.batch, args.workers)
        dm.setup("fit")
        step_ms, size = bare_step_ms(args.stage, dm, args.steps, args.warmup, list(CONTEXTS) if bf16 else ["fp32"])
        fit, bare = fit_and_bare_samples_per_s(args.stage, dm, args.steps, args.warmup, tmp, bf16=False)
        bf16_fit, bf16_bare = (fit_and_bare_samples_per_s(args.stage, dm, args.steps, args.warmup, tmp, bf16=True)
                               if bf16 else (None, None))
    ratio = lambda a, b: a / b if a is not None and b is not None else None  # noqa: E731  (None: bf16 not measured)
    bf16_step, plain_bf16_step = step_ms.get("bf16"), step_ms.get("plain_bf16")
    report({
        "stage": args.stage, "batch": args.batch, "steps": args.steps, "threads": torch.get_num_threads(), **ENCODER,
        "samples_per_s": fit, "bare_samples_per_s": bare, "ratio": fit / bare,
        "bf16_native": native, "bare_step_ms": step_ms["fp32"], "bf16_bare_step_ms": bf16_step,
        "plain_bf16_bare_step_ms": plain_bf16_step, "bf16_speedup": ratio(step_ms["fp32"], bf16_step),
        "bf16_samples_per_s": bf16_fit, "bf16_bare_samples_per_s": bf16_bare, "bf16_ratio": ratio(bf16_fit, bf16_bare),
        "bf16_fit_speedup": ratio(bf16_fit, fit),
    })


if __name__ == "__main__":
    main()
