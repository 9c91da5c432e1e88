"""GC-MAE training on a real collected store: learning, CLI configs, resume, DDP, export, views."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Callback, Trainer
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from lift3dvla.data import GeometryDataModule
from lift3dvla.models import LiftedPointEncoder, load_lifted_encoder
from lift3dvla.training import GCMAE

ROOT = Path(__file__).resolve().parents[1]
# The small store has 64-point clouds: a tokenizer of 16 groups of 8 points, one block.
TINY = [
    "--model.init_args.encoder.init_args.depth=1",
    "--model.init_args.encoder.init_args.num_groups=16",
    "--model.init_args.encoder.init_args.group_size=8",
    "--model.init_args.decoder_depth=1",
    "--model.init_args.reference_steps=10",
    "--data.init_args.num_points=64",
    "--data.init_args.tasks=reach",
    "--data.init_args.batch_size=8",
    "--data.init_args.num_workers=0",
    "--data.init_args.val_episodes=0.34",
    "--trainer.limit_val_batches=2",
    "--trainer.log_every_n_steps=2",
]


def tiny_module(**kwargs) -> GCMAE:
    encoder = LiftedPointEncoder(depth=1, num_groups=16, group_size=8)
    return GCMAE(encoder=encoder, decoder_depth=1, **{"reference_steps": 10, **kwargs})


def datamodule(store_dir, **kwargs) -> GeometryDataModule:
    return GeometryDataModule(str(store_dir), "reach", **{"batch_size": 8, "num_points": 64, "val_episodes": 0.34, **kwargs})


def fit(*args: str) -> None:
    """``lift3dvla fit ...`` in this process (the console script's ``main``)."""
    from lift3dvla.cli import main

    assert main(["fit", *args]) == 0


def run_cli(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "lift3dvla.cli", *args]
    result = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def test_a_few_steps_on_one_batch_halve_its_loss(small_store_dir):
    torch.manual_seed(0)
    dm = datamodule(small_store_dir)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    model = tiny_module().model
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):  # the same mask every step: the batch is to be memorised
        out = model(batch["point_cloud"], batch["next_point_cloud"], batch["camera_to_world"], torch.Generator().manual_seed(1))
        optimizer.zero_grad()
        out.loss.backward()
        optimizer.step()
        losses.append(out.loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.slow
def test_a_few_hundred_steps_lower_the_validation_loss(small_store_dir, tmp_path):
    torch.manual_seed(0)
    module = tiny_module(lr=2e-3, warmup_fraction=0.05)
    dm = datamodule(small_store_dir)
    trainer = Trainer(accelerator="cpu", max_steps=300, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    before = trainer.validate(module, datamodule=dm, verbose=False)[0]["val/loss"]
    trainer.fit(module, datamodule=dm)
    after = trainer.validate(module, datamodule=dm, verbose=False)[0]["val/loss"]
    assert after < 0.5 * before, (before, after)


def test_the_data_workers_group_each_batch_as_the_model_does(small_store_dir, tmp_path):
    class Batches(Callback):
        def __init__(self) -> None:
            self.seen: list[dict] = []

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            self.seen.append(batch)

    module, dm, batches = tiny_module(), datamodule(small_store_dir, num_workers=1), Batches()
    dm.setup("fit")
    assert "frames" not in next(iter(dm.train_dataloader()))  # only once the model says how
    trainer = Trainer(accelerator="cpu", max_steps=2, logger=False, enable_checkpointing=False, callbacks=[batches],
                      enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0, default_root_dir=tmp_path)
    trainer.fit(module, datamodule=dm)
    assert len(batches.seen) == 2
    for batch in batches.seen:  # what the step would otherwise compute itself, to the bit
        expected = module.model.group(batch["point_cloud"], batch["next_point_cloud"])
        for got, want in zip(batch["frames"], expected, strict=True):
            torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_clouds_smaller_than_the_tokenizer_fail_before_training(small_store_dir, tmp_path):
    module = GCMAE(encoder=LiftedPointEncoder(depth=1, num_groups=128, group_size=8), decoder_depth=1)
    trainer = Trainer(accelerator="cpu", max_steps=1, logger=False, default_root_dir=tmp_path, enable_progress_bar=False)
    with pytest.raises(ValueError, match="num_points=64"):
        trainer.fit(module, datamodule=datamodule(small_store_dir))


def test_cli_fit_resume_export_and_views(small_store_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = str(ROOT / "configs/gcmae/cpu.yaml")
    common = ["-c", config, f"--data.init_args.data_dir={small_store_dir}", *TINY,
              "--trainer.val_check_interval=3", "--trainer.check_val_every_n_epoch=null"]
    fit(*common, "--trainer.max_steps=6")
    run_dir = tmp_path / "runs/gcmae-cpu/version_0"
    last = run_dir / "checkpoints/last.ckpt"
    first = torch.load(last, weights_only=False)
    assert first["global_step"] == 6 and first["optimizer_states"][0]["state"]

    # Resume after a "kill", the same command plus --ckpt_path last: the same run goes on (no version_1),
    # its step counter and optimiser state carry on.
    fit(*common, "--trainer.max_steps=12", "--ckpt_path=last")
    assert sorted(p.name for p in (tmp_path / "runs/gcmae-cpu").iterdir()) == ["version_0"]
    resumed = last
    second = torch.load(resumed, weights_only=False)
    assert second["global_step"] == 12
    step_a = first["optimizer_states"][0]["state"][0]["step"]
    step_b = second["optimizer_states"][0]["state"][0]["step"]
    assert float(step_b) == float(step_a) + 6

    # The encoder export reloads into an identical encoder.
    module = GCMAE.load_from_checkpoint(resumed)
    exported = load_lifted_encoder(resumed.parent / "encoder.pt")
    from_ckpt = load_lifted_encoder(resumed)
    points = torch.rand(2, 64, 3) * 0.4 + torch.tensor([-0.2, 0.4, 0.05])
    camera = torch.eye(4).expand(2, 4, 4)
    module.eval(), exported.eval(), from_ckpt.eval()
    with torch.no_grad():
        reference = module.encoder(points, camera).pooled
        torch.testing.assert_close(exported(points, camera).pooled, reference)
        torch.testing.assert_close(from_ckpt(points, camera).pooled, reference)

    # TensorBoard has the scalars and the point-cloud views.
    events = EventAccumulator(str(run_dir), size_guidance={"tensors": 0, "images": 0}).Reload()
    scalars = set(events.Tags()["scalars"])
    assert {"train/loss", "train/static", "train/dynamic", "val/loss"} <= scalars
    assert any(t.startswith("lr-") for t in scalars)
    assert "views/projections" in events.Tags()["images"]
    assert any(t.startswith("views/point_cloud") for t in events.Tags()["tensors"])


@pytest.mark.slow  # two processes; DDP is Lightning's own strategy, the preset only names it (test_presets)
def test_ddp_two_cpu_processes_end_with_identical_weights(small_store_dir, tmp_path):
    probe = tmp_path / "probe"
    run_cli(
        "fit", "-c", str(ROOT / "configs/gcmae/cpu.yaml"), "-c", str(ROOT / "configs/trainer/ddp.yaml"),
        f"--data.init_args.data_dir={small_store_dir}", *TINY,
        "--trainer.accelerator=cpu", "--trainer.devices=2", "--trainer.max_steps=4", "--trainer.limit_val_batches=1",
        "--trainer.callbacks+=ddp_probe.SaveRankWeights", f"--trainer.callbacks.out_dir={probe}",
        cwd=tmp_path, env={"PYTHONPATH": str(ROOT / "tests/helpers")},
    )
    rank0, rank1 = (torch.load(probe / f"rank{r}.pt") for r in (0, 1))
    assert rank0["world_size"] == rank1["world_size"] == 2
    for key, value in rank0["state"].items():
        torch.testing.assert_close(rank1["state"][key], value, rtol=0, atol=0, msg=key)
    initial = tiny_module().state_dict()
    assert any(not torch.equal(initial[k], v) for k, v in rank0["state"].items() if k in initial)
    # Each rank read its own shard: no frame trained on by both.
    a, b = rank0["seen"], rank1["seen"]
    assert not (torch.cdist(a, b) == 0).any()
