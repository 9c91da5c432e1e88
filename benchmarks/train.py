"""Training throughput: the real fit loop on a real store against the bare model step.

    python benchmarks/train.py --stage gcmae|vla [--data DIR --tasks reach] [--steps 30] [--batch 32]

``samples_per_s``: Lightning's fit loop (DataLoader over the zarr store, tokenising, logging to
TensorBoard) timed after warm-up. ``bare_samples_per_s``: the same model's optimiser step
(forward, backward, AdamW) on in-memory batches, in the same run (GC-MAE: pre-grouped clouds; VLA:
dataset items, the frozen encoder's forward included). ``ratio`` is the share of the step the model
itself takes. Without ``--data`` a small store is collected first (two tasks for ``vla``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import torch
from lightning.pytorch import Callback, Trainer
from lightning.pytorch.loggers import TensorBoardLogger

sys.path.insert(0, os.path.dirname(__file__))
from common import preset_model_args, report  # noqa: E402

from lift3dvla.data import ActionChunkDataModule, GeometryDataModule  # noqa: E402
from lift3dvla.models import LiftedPointEncoder  # noqa: E402
from lift3dvla.training import GCMAE, LayerwiseVLA  # noqa: E402


class StepTimer(Callback):
    """Wall time of training batches after ``warmup`` of them (data loading included)."""

    def __init__(self, warmup: int) -> None:
        self.warmup, self.start, self.samples = warmup, None, 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.warmup:
            self.start = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.start is not None:
            self.samples += len(batch["camera_to_world"])
            self.end = time.perf_counter()


def collect_store(out: str, tasks: str) -> None:
    cmd = [sys.executable, "-m", "lift3dvla.cli", "collect", "--tasks", tasks, "--episodes", "4", "--out", out, "--no-rgb", "--no-progress"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def build_module(stage: str, datamodule) -> GCMAE | LayerwiseVLA:
    if stage == "gcmae":
        return GCMAE()
    # The CPU preset on a frozen CPU-size encoder.
    return LayerwiseVLA(**preset_model_args("policy/vla-cpu.yaml", encoder=LiftedPointEncoder(trainable="none"),
                                            state_dim=datamodule.state_normalizer.dim, action_dim=datamodule.action_normalizer.dim))


def build_datamodule(stage: str, data: str, tasks: str, batch: int, workers: int):
    if stage == "gcmae":
        return GeometryDataModule(data, tasks, batch_size=batch, num_workers=workers, val_episodes=0.25)
    return ActionChunkDataModule(data, tasks, batch_size=batch, num_workers=workers, val_episodes=0.25, horizon=4, balance_tasks=True)


def fit_samples_per_s(stage: str, datamodule, steps: int, warmup: int, logdir: str) -> float:
    timer = StepTimer(warmup)
    trainer = Trainer(
        accelerator="cpu", devices=1, max_steps=warmup + steps, logger=TensorBoardLogger(logdir, name="bench"),
        log_every_n_steps=10, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        limit_val_batches=0, callbacks=[timer],
    )
    trainer.fit(build_module(stage, datamodule), datamodule=datamodule)
    return timer.samples / (timer.end - timer.start)


def bare_samples_per_s(stage: str, datamodule, steps: int, warmup: int) -> float:
    module = build_module(stage, datamodule)
    if stage == "vla":
        module.state_normalizer.load_state_dict(datamodule.state_normalizer.state_dict())
        module.action_normalizer.load_state_dict(datamodule.action_normalizer.state_dict())
    optimizer = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    loader = iter(datamodule.train_dataloader())
    batches = []
    with torch.no_grad():
        while len(batches) < 4:  # a few distinct batches, grouped once, kept in memory
            try:
                batch = next(loader)
            except StopIteration:
                loader = iter(datamodule.train_dataloader())
                continue
            batches.append(batch if stage == "vla" else (module.model.group(batch["points"], batch["next_points"]), batch["camera_to_world"]))
    samples, start = 0, None
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
        batch = batches[i % len(batches)]
        optimizer.zero_grad(set_to_none=True)
        if stage == "vla":
            loss, size = module.compute_loss(batch), len(batch["state"])
        else:
            loss, size = module.model.forward_grouped(*batch).loss, len(batch[1])
        loss.backward()
        optimizer.step()
        samples += size if start is not None else 0
    return samples / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage", choices=["gcmae", "vla"], default="gcmae")
    parser.add_argument("--data", help="directory of collected stores (default: collect a small one)")
    parser.add_argument("--tasks", default=None, help="default: reach (gcmae), reach,button-press (vla)")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1, help="DataLoader workers of the fit loop")
    args = parser.parse_args()
    torch.manual_seed(0)
    tasks = args.tasks or ("reach" if args.stage == "gcmae" else "reach,button-press")
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or os.path.join(tmp, "data")
        if args.data is None:
            collect_store(data, tasks)
        dm = build_datamodule(args.stage, data, tasks, args.batch, args.workers)
        dm.setup("fit")
        bare = bare_samples_per_s(args.stage, dm, args.steps, args.warmup)
        fit = fit_samples_per_s(args.stage, dm, args.steps, args.warmup, tmp)
    report({
        "stage": args.stage, "batch": args.batch, "steps": args.steps, "threads": torch.get_num_threads(),
        "samples_per_s": fit, "bare_samples_per_s": bare, "ratio": fit / bare,
    })


if __name__ == "__main__":
    main()
